"""Step-size rule, its Laplace-estimate helpers and the initial controllers."""

import functools
import importlib.util
import itertools
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from s3g_jax.control import step_size
from s3g_jax.types import LinearDynamics, LinearGaussianPolicy, QuadraticCost

_REF_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "numpy_reference.py"
_spec = importlib.util.spec_from_file_location("numpy_reference", _REF_PATH)
npref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(npref)

T, dX, dU = 5, 6, 2


def test_update_multiplier_matches_reference_rule():
    grid = list(itertools.product([-1.0, 0.0, 1e-5, 0.5, 2.0], [-2.0, 0.0, 0.4, 1.9, 3.0], [0.01, 1.0, 9.0]))
    p, a, m = (jnp.asarray(v, jnp.float32) for v in zip(*grid))
    got = jax.jit(jax.vmap(step_size.update_multiplier, in_axes=(0, 0, 0, None, None)))(p, a, m, 0.01, 10.0)
    expected = [npref.new_step_mult(*g, 0.01, 10.0) for g in grid]
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    # unbatched call: P = 1, A = 0.5 -> new = 1 / (2 * 0.5) = 1 -> unchanged
    np.testing.assert_allclose(step_size.update_multiplier(1.0, 0.5, 2.0, 0.01, 10.0), 2.0, rtol=1e-6)
    # A > P (better than predicted): grow by at most 5; A << P: shrink by at most 10
    np.testing.assert_allclose(step_size.update_multiplier(1.0, 1.5, 1.0, 0.01, 10.0), 5.0, rtol=1e-6)
    np.testing.assert_allclose(step_size.update_multiplier(1.0, -100.0, 1.0, 0.01, 10.0), 0.1, rtol=1e-6)


def random_model(seed):
    rng = np.random.default_rng(seed)
    D = dX + dU
    F = rng.normal(size=(T, dX, D)) * 0.3
    F[:, :, :dX] += 0.7 * np.eye(dX)
    A = rng.normal(size=(T, dX, dX)) * 0.1
    dyn = (F, rng.normal(size=(T, dX)) * 0.1, A @ A.transpose(0, 2, 1) + 0.01 * np.eye(dX),
           rng.normal(size=dX), 0.05 * np.eye(dX))
    G = rng.normal(size=(T, D, D))
    cost = (G @ G.transpose(0, 2, 1) / D + 0.1 * np.eye(D), rng.normal(size=(T, D)), rng.normal(size=T))
    return dyn, cost


def random_policy(seed):
    rng = np.random.default_rng(seed)
    E = rng.normal(size=(T, dU, dU)) * 0.3
    return (rng.normal(size=(T, dU, dX)) * 0.2, rng.normal(size=(T, dU)), E @ E.transpose(0, 2, 1) + 0.2 * np.eye(dU))


def j(arrays, cls):
    return cls(*(jnp.asarray(a, jnp.float32) for a in arrays))


def laplace_np(dyn, pol, cost):
    mu, sigma = npref.forward(dyn, pol)
    return npref.estimate_cost(cost, mu, sigma)


def test_improvement_helpers_match_numpy_laplace_estimates():
    (dyn0, cost0), (dyn1, cost1) = random_model(0), random_model(1)
    pols = [random_policy(s) for s in (2, 3, 4)]
    jd = lambda d: j(d, LinearDynamics)
    jc = lambda c: j(c, QuadraticCost)
    jp = lambda p: j(p, LinearGaussianPolicy)
    pred, act = jax.jit(step_size.trajopt_improvement)(jd(dyn0), jc(cost0), jp(pols[0]), jd(dyn1), jc(cost1),
                                                       jp(pols[1]))
    base = laplace_np(dyn0, pols[0], cost0)
    np.testing.assert_allclose(pred, base - laplace_np(dyn0, pols[1], cost0), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(act, base - laplace_np(dyn1, pols[1], cost1), rtol=1e-3, atol=1e-3)
    pred, act = jax.jit(step_size.mdgps_improvement)(jd(dyn0), jc(cost0), jp(pols[0]), jp(pols[1]), jd(dyn1),
                                                     jc(cost1), jp(pols[2]))
    np.testing.assert_allclose(pred, base - laplace_np(dyn0, pols[1], cost0), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(act, base - laplace_np(dyn1, pols[2], cost1), rtol=1e-3, atol=1e-3)
    # same controller and same model: no improvement predicted or observed
    pred, act = jax.jit(step_size.trajopt_improvement)(jd(dyn0), jc(cost0), jp(pols[0]), jd(dyn0), jc(cost0),
                                                       jp(pols[0]))
    assert abs(float(pred)) < 1e-4 and abs(float(act)) < 1e-4


def test_init_pd_holds_x0():
    x0 = jnp.asarray(np.random.default_rng(0).normal(size=dX), jnp.float32)
    for gains in (2.0, jnp.asarray([1.0, 3.0])):
        pol = step_size.init_pd(x0, dU, T, 0.3, gains, 0.5)
        g = np.broadcast_to(np.asarray(gains), (dU,))
        expected_K = -g[:, None] * np.concatenate([np.eye(dU), 0.5 * np.eye(dU), np.zeros((dU, dX - 2 * dU))], 1)
        np.testing.assert_allclose(pol.K, np.broadcast_to(expected_K, (T, dU, dX)), rtol=1e-6)
        np.testing.assert_allclose(np.einsum("tux,x->tu", pol.K, x0) + pol.k, 0.0, atol=1e-5)
        np.testing.assert_allclose(pol.cov, np.broadcast_to(0.3 * np.eye(dU), (T, dU, dU)), rtol=1e-6)


def init_lqr_np(x0, dt, init_var, gains, acc, stiffness, stiffness_vel, final_weight):
    """The original's init_lqr dynamic programme, written out in NumPy."""
    rest = dX - 2 * dU
    Fd = np.vstack([
        np.hstack([np.eye(dU), dt * np.eye(dU), np.zeros((dU, rest)), dt ** 2 * np.diag(gains)]),
        np.hstack([np.zeros((dU, dU)), np.eye(dU), np.zeros((dU, rest)), dt * np.diag(gains)]),
        np.zeros((rest, dX + dU))])
    fc = np.hstack([acc * dt ** 2, acc * dt, np.zeros(rest)])
    Ltt = np.diag(np.hstack([stiffness * np.ones(dU), stiffness * stiffness_vel * np.ones(dU), np.zeros(rest),
                             np.ones(dU)])) / init_var
    lt = -Ltt @ np.r_[x0, np.zeros(dU)]
    K, k, S = np.zeros((T, dU, dX)), np.zeros((T, dU)), np.zeros((T, dU, dU))
    Vxx, vx = np.zeros((dX, dX)), np.zeros(dX)
    for t in range(T - 1, -1, -1):
        w = final_weight if t == T - 1 else 1.0
        Q = w * Ltt + Fd.T @ Vxx @ Fd
        q = w * lt + Fd.T @ (vx + Vxx @ fc)
        Quu = Q[dX:, dX:]
        S[t] = np.linalg.inv(Quu)
        K[t] = -np.linalg.solve(Quu, Q[dX:, :dX])
        k[t] = -np.linalg.solve(Quu, q[dX:])
        Vxx = Q[:dX, :dX] + Q[:dX, dX:] @ K[t]
        vx = q[:dX] + Q[:dX, dX:] @ k[t]
        Vxx = 0.5 * (Vxx + Vxx.T)
    return K, k, S


_init_lqr = jax.jit(step_size.init_lqr, static_argnums=(1, 2, 3))


def test_init_lqr_zero_gains_is_pure_noise():
    x0 = jnp.asarray(np.random.default_rng(1).normal(size=dX), jnp.float32)
    pol = _init_lqr(x0, dX, dU, T, 0.05, 0.3, jnp.zeros(dU), jnp.zeros(dU), 1.0, 0.5, 10.0)
    np.testing.assert_allclose(pol.K, 0.0, atol=1e-7)
    np.testing.assert_allclose(pol.k, 0.0, atol=1e-7)
    np.testing.assert_allclose(pol.cov[:-1], np.broadcast_to(0.3 * np.eye(dU), (T - 1, dU, dU)), rtol=1e-5)
    np.testing.assert_allclose(pol.cov[-1], 0.3 / 10.0 * np.eye(dU), rtol=1e-5)  # final_weight at T-1


def test_init_lqr_matches_numpy_dynamic_programme():
    rng = np.random.default_rng(2)
    x0 = rng.normal(size=dX)
    gains = rng.uniform(0.5, 2.0, size=dU)
    acc = rng.normal(size=dU) * 0.1
    args = (0.05, 0.3, gains, acc, 2.0, 0.5, 10.0)
    pol = _init_lqr(jnp.asarray(x0, jnp.float32), dX, dU, T, *args)
    K, k, S = init_lqr_np(x0, *args)
    np.testing.assert_allclose(pol.K, K, rtol=2e-3, atol=1e-3)
    np.testing.assert_allclose(pol.k, k, rtol=2e-3, atol=1e-3)
    np.testing.assert_allclose(pol.cov, S, rtol=2e-3, atol=1e-6)


def test_vmap_over_conditions_equals_unbatched():
    x0s = jnp.asarray(np.random.default_rng(3).normal(size=(3, dX)), jnp.float32)
    gains = jnp.asarray([1.0, 0.5], jnp.float32)
    acc = jnp.zeros(dU)
    fn = functools.partial(step_size.init_lqr, dX=dX, dU=dU, T=T, dt=0.05, init_var=0.3, init_gains=gains,
                           init_acc=acc, stiffness=2.0, stiffness_vel=0.5, final_weight=10.0)
    batched = jax.jit(jax.vmap(fn))(x0s)
    pd_batched = jax.vmap(lambda x: step_size.init_pd(x, dU, T, 0.3, 2.0, 0.5))(x0s)
    for i in range(3):
        single = _init_lqr(x0s[i], dX, dU, T, 0.05, 0.3, gains, acc, 2.0, 0.5, 10.0)
        for a, b in zip(single, batched):
            np.testing.assert_allclose(a, b[i], rtol=1e-5, atol=1e-6)
        for a, b in zip(step_size.init_pd(x0s[i], dU, T, 0.3, 2.0, 0.5), pd_batched):
            np.testing.assert_allclose(a, b[i], rtol=1e-6, atol=1e-7)
