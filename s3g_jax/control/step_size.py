"""Step-size adaptation of the KL bound (reference 4.6) and the initial LG controllers (reference 4.10).

Step size: given the predicted improvement P and the actual improvement A (Laplace estimates),
    new = clip(P / (2 max(1e-4, P - A)), 0.1, 5.0),  step_mult <- clip(step_mult * new, min_mult, max_mult).
The KL bound of the C-step is then epsilon = T * kl_step * step_mult.

Initial controllers:
- ``init_pd``: K_t = -pos_gains [I, vel_gains_mult I, 0] on the first dU (positions) and next dU
  (velocities) state dims, k_t = -K_t x0 (hold x0), cov_t = init_var I.
- ``init_lqr``: an unconstrained LQR on guessed double-integrator dynamics
  q' = q + dt qd + dt^2 diag(gains) u + dt^2 acc, qd' = qd + dt diag(gains) u + dt acc (other dims -> 0)
  and the cost 0.5 (y - [x0; 0])^T H (y - [x0; 0]),
  H = diag(stiffness, stiffness * stiffness_vel, 0..., 1 on u) / init_var, times final_weight at T-1;
  K, k from the recursion and cov = Q_uu^-1.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from s3g_jax.control import lqg
from s3g_jax.types import LinearDynamics, LinearGaussianPolicy, QuadraticCost

Array = jax.Array


def update_multiplier(predicted, actual, step_mult, min_mult=0.01, max_mult=10.0) -> Array:
    """New step multiplier from predicted and actual improvements (scalars; reference 4.6)."""
    predicted = jnp.asarray(predicted)
    actual = jnp.asarray(actual)
    chex.assert_rank([predicted, actual], 0)
    new_mult = predicted / (2.0 * jnp.maximum(1e-4, predicted - actual))
    new_mult = jnp.clip(new_mult, 0.1, 5.0)
    return jnp.clip(new_mult * step_mult, min_mult, max_mult)


def laplace_cost(dynamics: LinearDynamics, policy: LinearGaussianPolicy, cost: QuadraticCost) -> Array:
    """Laplace estimate of the total expected cost of ``policy`` under a (dynamics, cost) model."""
    mean, cov = lqg.forward(dynamics, policy)
    return lqg.expected_cost(cost, mean, cov)


def trajopt_improvement(prev_dynamics: LinearDynamics, prev_cost: QuadraticCost,
                        prev_policy: LinearGaussianPolicy, cur_dynamics: LinearDynamics,
                        cur_cost: QuadraticCost, cur_policy: LinearGaussianPolicy) -> tuple[Array, Array]:
    """(predicted, actual) improvement of the trajectory-optimisation rule (one condition).

    prev_policy generated the previous samples, cur_policy (the last C-step's output) the current ones;
    prev_* models were fitted on the previous samples, cur_* on the current ones (with IOC: current
    samples, previous cost). P = L(prev_policy; prev) - L(cur_policy; prev),
    A = L(prev_policy; prev) - L(cur_policy; cur).
    """
    base = laplace_cost(prev_dynamics, prev_policy, prev_cost)
    predicted = base - laplace_cost(prev_dynamics, cur_policy, prev_cost)
    actual = base - laplace_cost(cur_dynamics, cur_policy, cur_cost)
    return predicted, actual


def mdgps_improvement(prev_dynamics: LinearDynamics, prev_cost: QuadraticCost,
                      prev_linearization: LinearGaussianPolicy, prev_new_policy: LinearGaussianPolicy,
                      cur_dynamics: LinearDynamics, cur_cost: QuadraticCost,
                      cur_linearization: LinearGaussianPolicy) -> tuple[Array, Array]:
    """(predicted, actual) improvement of MDGPS's 'laplace' rule for one condition.

    P = L(prev NN linearisation; prev) - L(prev C-step controller; prev),
    A = L(prev NN linearisation; prev) - L(cur NN linearisation; cur).
    MDGPS shares one multiplier: ``vmap`` this over conditions and pass the means of P and A to
    ``update_multiplier`` (the original averages each Laplace term over conditions; the same numbers).
    """
    base = laplace_cost(prev_dynamics, prev_linearization, prev_cost)
    predicted = base - laplace_cost(prev_dynamics, prev_new_policy, prev_cost)
    actual = base - laplace_cost(cur_dynamics, cur_linearization, cur_cost)
    return predicted, actual


def init_pd(x0: Array, dU: int, T: int, init_var, pos_gains, vel_gains_mult) -> LinearGaussianPolicy:
    """PD controller holding x0 (reference 4.10, ``init_pd``).

    x0: [dX] (dX >= 2 dU); dU, T: static ints; init_var: scalar; pos_gains: scalar or [dU] (per action);
    vel_gains_mult: scalar. Returns K [T, dU, dX], k [T, dU], cov [T, dU, dU].
    """
    chex.assert_rank(x0, 1)
    dx = x0.shape[0]
    if dx < 2 * dU:
        raise ValueError("init_pd needs dX >= 2 dU (positions then velocities)")
    dtype = x0.dtype
    eye = jnp.eye(dU, dtype=dtype)
    gains = jnp.concatenate([eye, vel_gains_mult * eye, jnp.zeros((dU, dx - 2 * dU), dtype)], axis=1)
    pos_gains = jnp.asarray(pos_gains, dtype)
    gains = -(pos_gains[:, None] if pos_gains.ndim == 1 else pos_gains) * gains
    gain = jnp.broadcast_to(gains, (T, dU, dx))
    bias = jnp.broadcast_to(-gains @ x0, (T, dU))
    cov = jnp.broadcast_to(init_var * eye, (T, dU, dU))
    return LinearGaussianPolicy(gain, bias, cov)


def guess_dynamics(gains: Array, acc: Array, dX: int, dt) -> tuple[Array, Array]:
    """Double-integrator guess (reference 4.10). gains, acc: [dU]. Returns (F [dX, dX+dU], f [dX])."""
    du = gains.shape[0]
    if dX < 2 * du:
        raise ValueError("guess_dynamics needs dX >= 2 dU")
    dtype = gains.dtype
    eye = jnp.eye(du, dtype=dtype)
    rest = dX - 2 * du
    zeros = lambda r, c: jnp.zeros((r, c), dtype)
    top = jnp.concatenate([eye, dt * eye, zeros(du, rest), dt ** 2 * jnp.diag(gains)], axis=1)
    mid = jnp.concatenate([zeros(du, du), eye, zeros(du, rest), dt * jnp.diag(gains)], axis=1)
    fmat = jnp.concatenate([top, mid, zeros(rest, dX + du)], axis=0)
    fvec = jnp.concatenate([acc * dt ** 2, acc * dt, jnp.zeros((rest,), dtype)])
    return fmat, fvec


def init_lqr(x0: Array, dX: int, dU: int, T: int, dt, init_var, init_gains, init_acc, stiffness,
             stiffness_vel, final_weight) -> LinearGaussianPolicy:
    """LQR controller on guessed dynamics (reference 4.10, ``init_lqr``).

    x0: [dX]; dX, dU, T: static ints; dt, init_var, stiffness, stiffness_vel, final_weight: scalars;
    init_gains, init_acc: [dU]. Returns K [T, dU, dX], k [T, dU], cov [T, dU, dU] = Q_uu^-1.
    With zero gains u does not move x: K = 0, k = 0, cov = init_var I (init_var / final_weight at T-1).
    """
    chex.assert_shape(x0, (dX,))
    dtype = x0.dtype
    gains = jnp.broadcast_to(jnp.asarray(init_gains, dtype), (dU,))
    acc = jnp.broadcast_to(jnp.asarray(init_acc, dtype), (dU,))
    fmat, fvec = guess_dynamics(gains, acc, dX, dt)
    hdiag = jnp.concatenate([
        stiffness * jnp.ones((dU,), dtype), stiffness * stiffness_vel * jnp.ones((dU,), dtype),
        jnp.zeros((dX - 2 * dU,), dtype), jnp.ones((dU,), dtype)]) / init_var
    hess = jnp.diag(hdiag)
    lin = -hess @ jnp.concatenate([x0, jnp.zeros((dU,), dtype)])
    weight = jnp.ones((T,), dtype).at[T - 1].set(final_weight)
    cost = QuadraticCost(weight[:, None, None] * hess, weight[:, None] * lin, jnp.zeros((T,), dtype))
    dynamics = LinearDynamics(
        F=jnp.broadcast_to(fmat, (T, dX, dX + dU)), f=jnp.broadcast_to(fvec, (T, dX)),
        cov=jnp.broadcast_to(jnp.eye(dX, dtype=dtype), (T, dX, dX)), x0_mean=x0,
        x0_cov=jnp.eye(dX, dtype=dtype))
    return lqg.backward(dynamics, cost, None, 0.0, 1.0)
