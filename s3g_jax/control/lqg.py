"""KL-constrained maximum-entropy LQG: backward pass, forward pass, KL, Laplace cost, dual search on eta.

Reference 4.4. Dynamics x_{t+1} ~ N(F_t [x_t; u_t] + f_t, cov_t); controller u_t ~ N(K_t x_t + k_t, S_t);
quadratic cost 0.5 y^T C_t y + c_t^T y + c0_t, y = [x; u].

backward: with the dual variable eta of the KL bound and the entropy weight omega, the modified cost
    C'_t = C_t / (eta + omega) + eta / (eta + omega) P_t,  c'_t = c_t / (eta + omega) + eta / (eta + omega) p_t,
    P_t = [[Kb^T Sb^-1 Kb, -Kb^T Sb^-1], [-Sb^-1 Kb, Sb^-1]],  p_t = [Kb^T Sb^-1 kb; -Sb^-1 kb]
(Kb, kb, Sb the reference controller) is minimised by the Riccati recursion t = T-1..0:
    Q = C'_t + F^T V_{t+1} F,  q = c'_t + F^T (v_{t+1} + V_{t+1} f)  (V_T = 0, v_T = 0),
    S_t = Q_uu^-1, K_t = -Q_uu^-1 Q_ux, k_t = -Q_uu^-1 q_u, V_t = Q_xx + Q_xu K_t, v_t = q_x + Q_xu k_t.
S_t = Q_uu^-1 makes it the maximum-entropy solution of min E[cost] - omega H s.t. KL <= epsilon. Without a
reference (or eta = 0) the cost is simply divided by omega (by 1 if eta + omega = 0: plain LQR).

solve: eta is found by the original's bracketed geometric bisection (moves capped at a factor 10 per
round, at most 50 rounds, converged when |KL - epsilon| < 0.1 epsilon) inside one ``lax.while_loop``. A
non-positive-definite Q_uu (or a non-finite KL) counts as "eta too small": the lower bracket end moves up
to eta (and if eta already sits at the upper end, the upper end is pushed up by 10x, up to
max(max_eta, 1e16), as the original's del0 retries grow eta beyond max_eta). The returned controller is
the last positive-definite iterate; if there was none, the reference itself (the eta -> infinity limit).

Factorisations use the loop-based ``s3g_jax.linalg`` (batched LAPACK calls can deadlock on small CPU hosts).
"""

from __future__ import annotations

from typing import Optional

import chex
import jax
import jax.numpy as jnp

from s3g_jax import linalg
from s3g_jax.types import LinearDynamics, LinearGaussianPolicy, QuadraticCost, symmetrize

Array = jax.Array

MAX_ROUNDS = 50
"""DGD_MAX_ITER of the original dual search."""
HARD_MAX_ETA = 1e16
"""Largest eta the search may reach to restore positive definiteness."""


def _check(dynamics: LinearDynamics, cost: QuadraticCost, policy: Optional[LinearGaussianPolicy] = None):
    chex.assert_rank([dynamics.F, dynamics.f, dynamics.cov, dynamics.x0_mean, dynamics.x0_cov],
                     [3, 2, 3, 1, 2])
    t_len, dx, dxu = dynamics.F.shape
    chex.assert_shape(dynamics.f, (t_len, dx))
    chex.assert_shape(dynamics.cov, (t_len, dx, dx))
    chex.assert_shape(dynamics.x0_mean, (dx,))
    chex.assert_shape(dynamics.x0_cov, (dx, dx))
    if cost is not None:
        chex.assert_shape(cost.C, (t_len, dxu, dxu))
        chex.assert_shape(cost.c, (t_len, dxu))
        chex.assert_shape(cost.c0, (t_len,))
    if policy is not None:
        _check_policy(policy, t_len, dx, dxu - dx)
    return t_len, dx, dxu - dx


def _check_policy(policy: LinearGaussianPolicy, t_len=None, dx=None, du=None):
    chex.assert_rank([policy.K, policy.k, policy.cov], [3, 2, 3])
    chex.assert_shape(policy.K, (t_len, du, dx))
    t_len, du, dx = policy.K.shape
    chex.assert_shape(policy.k, (t_len, du))
    chex.assert_shape(policy.cov, (t_len, du, du))


def _precision(cov: Array) -> tuple[Array, Array]:
    """(inverse, log-determinant) of SPD matrices [..., d, d]."""
    chol = linalg.cholesky(cov)
    eye = jnp.broadcast_to(jnp.eye(cov.shape[-1], dtype=cov.dtype), cov.shape)
    inv = symmetrize(linalg.cho_solve(chol, eye))
    logdet = linalg.logdet_from_cholesky(chol)
    return inv, logdet


def reference_cost(reference: LinearGaussianPolicy) -> tuple[Array, Array]:
    """Quadratic and linear terms (P [T, dX+dU, dX+dU], p [T, dX+dU]) of -log reference(u | x)."""
    _check_policy(reference)
    prec, _ = _precision(reference.cov)  # [T, dU, dU]
    kt_p = jnp.einsum("tux,tuv->txv", reference.K, prec)  # Kb^T Sb^-1: [T, dX, dU]
    pxx = jnp.einsum("txv,tvy->txy", kt_p, reference.K)
    top = jnp.concatenate([pxx, -kt_p], axis=-1)
    bottom = jnp.concatenate([-jnp.swapaxes(kt_p, -1, -2), prec], axis=-1)
    big_p = symmetrize(jnp.concatenate([top, bottom], axis=-2))
    small_p = jnp.concatenate([jnp.einsum("txv,tv->tx", kt_p, reference.k),
                               -jnp.einsum("tuv,tv->tu", prec, reference.k)], axis=-1)
    return big_p, small_p


def _modify(cost: QuadraticCost, kl_terms, eta, entropy_weight) -> QuadraticCost:
    """(cost + eta (-log reference)) / (eta + omega) from precomputed ``reference_cost`` terms (or None)."""
    dtype = cost.C.dtype
    omega = jnp.asarray(entropy_weight, dtype)
    eta = jnp.asarray(0.0 if kl_terms is None else eta, dtype)
    div = eta + omega
    div = jnp.where(div > 0, div, jnp.ones_like(div))
    big_c = cost.C / div
    small_c = cost.c / div
    if kl_terms is not None:
        big_p, small_p = kl_terms
        big_c = big_c + (eta / div) * big_p
        small_c = small_c + (eta / div) * small_p
    return QuadraticCost(symmetrize(big_c), small_c, cost.c0 / div)


def modified_cost(cost: QuadraticCost, reference: Optional[LinearGaussianPolicy], eta,
                  entropy_weight) -> QuadraticCost:
    """The cost the backward pass minimises: (cost + eta (-log reference)) / (eta + omega).

    With ``reference`` None the KL term is absent and eta is ignored. If eta + omega is not positive the
    divisor is 1.
    """
    kl_terms = None if reference is None else reference_cost(reference)
    return _modify(cost, kl_terms, eta, entropy_weight)


def _riccati(dynamics: LinearDynamics, mcost: QuadraticCost) -> tuple[LinearGaussianPolicy, Array]:
    """Riccati recursion on an already modified cost. Returns (policy, all Q_uu positive definite)."""
    dx = dynamics.F.shape[1]
    du = dynamics.F.shape[2] - dx
    dtype = mcost.C.dtype
    eye_u = jnp.eye(du, dtype=dtype)

    def step(carry, inp):
        vxx, vx = carry
        fmat, fvec, cmat, cvec = inp
        qmat = symmetrize(cmat + fmat.T @ vxx @ fmat)
        qvec = cvec + fmat.T @ (vx + vxx @ fvec)
        quu = qmat[dx:, dx:]
        qux = qmat[dx:, :dx]
        qxu = qmat[:dx, dx:]
        chol = linalg.cholesky(quu)
        # one solve for [Q_ux | q_u | I]: gains, bias and covariance
        sol = linalg.cho_solve(chol, jnp.concatenate([qux, qvec[dx:, None], eye_u], axis=1))
        gain = -sol[:, :dx]
        bias = -sol[:, dx]
        cov = symmetrize(sol[:, dx + 1:])
        ok = jnp.all(jnp.isfinite(sol)) & jnp.all(jnp.diagonal(chol) > 0)
        vxx_new = symmetrize(qmat[:dx, :dx] + qxu @ gain)
        vx_new = qvec[:dx] + qxu @ bias
        return (vxx_new, vx_new), (gain, bias, cov, ok)

    init = (jnp.zeros((dx, dx), dtype), jnp.zeros((dx,), dtype))
    _, (gain, bias, cov, ok) = jax.lax.scan(
        step, init, (dynamics.F.astype(dtype), dynamics.f.astype(dtype), mcost.C, mcost.c), reverse=True)
    return LinearGaussianPolicy(gain, bias, cov), jnp.all(ok)


@linalg.full_precision
def backward_with_status(dynamics: LinearDynamics, cost: QuadraticCost,
                         reference: Optional[LinearGaussianPolicy], eta,
                         entropy_weight) -> tuple[LinearGaussianPolicy, Array]:
    """LQG backward pass; also whether every Q_uu was positive definite.

    dynamics: T steps, dX, dU; cost: QuadraticCost [T, ...]; reference: LinearGaussianPolicy or None;
    eta, entropy_weight: scalars (traced). Returns (LinearGaussianPolicy K [T, dU, dX], k [T, dU],
    cov [T, dU, dU]; ok: bool scalar). If ok is False the policy holds NaN from the failing step on.
    """
    _check(dynamics, cost, reference)
    return _riccati(dynamics, modified_cost(cost, reference, eta, entropy_weight))


@linalg.full_precision
def backward(dynamics: LinearDynamics, cost: QuadraticCost, reference: Optional[LinearGaussianPolicy],
             eta, entropy_weight) -> LinearGaussianPolicy:
    """LQG backward pass (see module docstring); the policy of ``backward_with_status``."""
    return backward_with_status(dynamics, cost, reference, eta, entropy_weight)[0]


@linalg.full_precision
def forward(dynamics: LinearDynamics, policy: LinearGaussianPolicy) -> tuple[Array, Array]:
    """State-action marginals of the controller under the dynamics.

    Returns (mean [T, dX+dU], cov [T, dX+dU, dX+dU]) of y_t = [x_t; u_t].
    """
    t_len, dx, du = _check(dynamics, None, policy)
    dtype = dynamics.F.dtype

    def step(carry, inp):
        mu_x, sig_x = carry
        fmat, fvec, dyn_cov, gain, bias, pcov = inp
        mu_u = gain @ mu_x + bias
        sig_xu = sig_x @ gain.T
        sig_uu = gain @ sig_x @ gain.T + pcov
        mean = jnp.concatenate([mu_x, mu_u])
        cov = symmetrize(jnp.block([[sig_x, sig_xu], [sig_xu.T, sig_uu]]))
        mu_next = fmat @ mean + fvec
        sig_next = symmetrize(fmat @ cov @ fmat.T + dyn_cov)
        return (mu_next, sig_next), (mean, cov)

    init = (dynamics.x0_mean.astype(dtype), symmetrize(dynamics.x0_cov.astype(dtype)))
    _, (mean, cov) = jax.lax.scan(
        step, init, (dynamics.F, dynamics.f, dynamics.cov, policy.K, policy.k, policy.cov))
    return mean, cov


def _reference_stats(reference: LinearGaussianPolicy) -> tuple[Array, Array]:
    """(precision [T, dU, dU], logdet [T]) of the reference covariances."""
    return _precision(reference.cov)


def _kl_steps(mean, cov, policy, reference, ref_stats) -> Array:
    dx = policy.K.shape[-1]
    du = policy.K.shape[-2]
    mu_x = mean[:, :dx]
    sig_x = cov[:, :dx, :dx]
    prec_ref, logdet_ref = ref_stats
    logdet_new = linalg.logdet_from_cholesky(linalg.cholesky(policy.cov))
    dgain = policy.K - reference.K
    dmean = jnp.einsum("tux,tx->tu", dgain, mu_x) + policy.k - reference.k
    trace_term = jnp.einsum("tuv,tvu->t", prec_ref, policy.cov)
    mean_term = jnp.einsum("tu,tuv,tv->t", dmean, prec_ref, dmean)
    gain_term = jnp.einsum("tux,tuv,tvy,tyx->t", dgain, prec_ref, dgain, sig_x)
    return 0.5 * (trace_term - du + logdet_ref - logdet_new + mean_term + gain_term)


def kl_per_step(mean: Array, cov: Array, policy: LinearGaussianPolicy,
                reference: LinearGaussianPolicy) -> Array:
    """Expected KL_t = E_{x_t}[KL(policy(.|x_t) || reference(.|x_t))] under the state marginal.

    mean: [T, dX+dU]; cov: [T, dX+dU, dX+dU] (only the x block is used). Returns [T] (not clipped).
    Closed form: 0.5 [tr(Sb^-1 S) - dU + logdet Sb - logdet S + (dK mu + dk)^T Sb^-1 (dK mu + dk)
    + tr(dK^T Sb^-1 dK Sigma_x)], dK = K - Kb, dk = k - kb; algebraically the original's expression.
    """
    _check_policy(policy)
    t_len, du, dx = policy.K.shape
    _check_policy(reference, t_len, dx, du)
    chex.assert_shape(mean, (t_len, dx + du))
    chex.assert_shape(cov, (t_len, dx + du, dx + du))
    return _kl_steps(mean, cov, policy, reference, _reference_stats(reference))


@linalg.full_precision
def kl(mean: Array, cov: Array, policy: LinearGaussianPolicy, reference: LinearGaussianPolicy) -> Array:
    """sum_t max(0, KL_t) of ``kl_per_step`` (reference 4.4, ``traj_distr_kl``). Returns a scalar."""
    return jnp.sum(jnp.maximum(kl_per_step(mean, cov, policy, reference), 0.0))


def expected_cost(cost: QuadraticCost, mean: Array, cov: Array) -> Array:
    """Laplace estimate sum_t c0 + 0.5 tr(C Sigma) + 0.5 mu^T C mu + mu^T c. mean: [T, D]; cov: [T, D, D]."""
    chex.assert_rank([mean, cov], [2, 3])
    chex.assert_equal_shape([cost.C, cov])
    chex.assert_equal_shape([cost.c, mean])
    per_step = (cost.c0 + 0.5 * jnp.einsum("tij,tji->t", cost.C, cov)
                + 0.5 * jnp.einsum("ti,tij,tj->t", mean, cost.C, mean)
                + jnp.einsum("ti,ti->t", mean, cost.c))
    return jnp.sum(per_step)


def _geomean(a: Array, b: Array) -> Array:
    return jnp.exp(0.5 * (jnp.log(a) + jnp.log(b)))


@linalg.full_precision
def solve_with_info(dynamics: LinearDynamics, cost: QuadraticCost, reference: LinearGaussianPolicy,
                    kl_bound, eta_init, entropy_weight, min_eta=1e-4, max_eta=1e16,
                    max_rounds: int = MAX_ROUNDS) -> tuple[LinearGaussianPolicy, Array, Array, dict]:
    """KL-constrained C-step: dual search on eta (see module docstring).

    dynamics, cost: one condition (T, dX, dU); reference: the KL reference controller (required);
    kl_bound: epsilon (scalar, traced); eta_init: starting eta (scalar, traced, clipped to the bracket);
    entropy_weight: omega; min_eta, max_eta: the bracket; max_rounds: static.
    Returns (policy, eta, kl, info) with info = {"rounds": int32 backward passes done, "converged":
    |kl - epsilon| < 0.1 epsilon, "pd_ok": the returned policy came from a positive-definite pass}.
    """
    if reference is None:
        raise ValueError("solve needs a reference controller; use backward(..., None, ...) without KL")
    _check(dynamics, cost, reference)
    dtype = cost.C.dtype
    bound = jnp.asarray(kl_bound, dtype)
    lo0 = jnp.asarray(min_eta, dtype)
    hi0 = jnp.asarray(max_eta, dtype)
    hard_max = jnp.maximum(hi0, jnp.asarray(HARD_MAX_ETA, dtype))
    eta0 = jnp.clip(jnp.asarray(eta_init, dtype), lo0, hi0)
    tol = 1e-5  # relative slack of the bracket-end tests

    kl_terms = reference_cost(reference)  # computed once, outside the loop
    ref_stats = _reference_stats(reference)

    def attempt(eta):
        pol, ok = _riccati(dynamics, _modify(cost, kl_terms, eta, entropy_weight))
        mean, cov = forward(dynamics, pol)
        kl_val = jnp.sum(jnp.maximum(_kl_steps(mean, cov, pol, reference, ref_stats), 0.0))
        good = ok & jnp.isfinite(kl_val)
        return pol, good, kl_val

    def cond(state):
        return ~state["done"]

    def body(state):
        eta, lo, hi = state["eta"], state["lo"], state["hi"]
        pol, good, kl_val = attempt(eta)
        converged = good & (jnp.abs(kl_val - bound) < 0.1 * bound)
        too_big = good & (kl_val < bound)  # constraint slack: decrease eta
        too_small = ~too_big  # KL too large, or non-PD / non-finite: increase eta
        at_top = eta >= hi * (1.0 - tol)
        at_bottom = eta <= lo * (1.0 + tol)
        # Bracket updates of the original; a bad pass at the upper end pushes the upper end up.
        hi_new = jnp.where(too_big, eta, hi)
        hi_new = jnp.where(~good & at_top, jnp.minimum(10.0 * eta, hard_max), hi_new)
        lo_new = jnp.where(too_small, eta, lo)
        eta_dec = jnp.maximum(_geomean(lo_new, hi_new), 0.1 * hi_new)
        eta_inc = jnp.minimum(_geomean(lo_new, hi_new), 10.0 * lo_new)
        eta_next = jnp.where(too_big, eta_dec, eta_inc)
        stuck_low = too_big & at_bottom  # bound inactive even at min_eta
        stuck_high = too_small & at_top & (good | (eta >= hard_max * (1.0 - tol)))  # max_eta caps
        rounds = state["rounds"] + 1
        done = converged | stuck_low | stuck_high | (rounds >= max_rounds)
        keep = lambda new, old: jnp.where(good, new, old)
        best = jax.tree.map(keep, pol, state["policy"])
        return dict(
            eta=eta_next, lo=lo_new, hi=hi_new, rounds=rounds, done=done, converged=converged,
            policy=best, best_eta=keep(eta, state["best_eta"]), best_kl=keep(kl_val, state["best_kl"]),
            pd_ok=state["pd_ok"] | good)

    ref = LinearGaussianPolicy(*(jnp.asarray(a, dtype) for a in reference))
    state0 = dict(
        eta=eta0, lo=lo0, hi=hi0, rounds=jnp.zeros((), jnp.int32), done=jnp.zeros((), bool),
        converged=jnp.zeros((), bool), policy=ref, best_eta=hi0, best_kl=jnp.zeros((), dtype),
        pd_ok=jnp.zeros((), bool))
    state = jax.lax.while_loop(cond, body, state0)
    info = {"rounds": state["rounds"], "converged": state["converged"], "pd_ok": state["pd_ok"]}
    return state["policy"], state["best_eta"], state["best_kl"], info


@linalg.full_precision
def solve(dynamics: LinearDynamics, cost: QuadraticCost, reference: LinearGaussianPolicy, kl_bound,
          eta_init, entropy_weight, min_eta=1e-4, max_eta=1e16) -> tuple[LinearGaussianPolicy, Array, Array]:
    """KL-constrained C-step. Returns (policy, eta, kl); see ``solve_with_info``."""
    policy, eta, kl_val, _ = solve_with_info(dynamics, cost, reference, kl_bound, eta_init,
                                             entropy_weight, min_eta, max_eta)
    return policy, eta, kl_val
