"""LQG backward/forward/KL/Laplace cost and the eta dual search against independent NumPy derivations."""

import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s3g_jax.control import lqg
from s3g_jax.types import LinearDynamics, LinearGaussianPolicy, QuadraticCost

_REF_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "numpy_reference.py"
_spec = importlib.util.spec_from_file_location("numpy_reference", _REF_PATH)
npref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(npref)


# ------------------------------------------------------------------------------------------------
# random problems (float64 NumPy; converted to float32 JAX where needed)


def random_problem(seed, T=5, dX=3, dU=2, indefinite=False):
    rng = np.random.default_rng(seed)
    D = dX + dU
    F = rng.normal(size=(T, dX, D)) * 0.4
    F[:, :, :dX] += np.eye(dX) * 0.5
    f = rng.normal(size=(T, dX)) * 0.1
    A = rng.normal(size=(T, dX, dX)) * 0.1
    dyn_cov = A @ A.transpose(0, 2, 1) + 0.01 * np.eye(dX)
    x0_mean = rng.normal(size=dX)
    B = rng.normal(size=(dX, dX)) * 0.2
    x0_cov = B @ B.T + 0.01 * np.eye(dX)
    G = rng.normal(size=(T, D, D))
    C = G @ G.transpose(0, 2, 1) / D + 0.1 * np.eye(D)
    if indefinite:
        H = rng.normal(size=(T, D, D))
        C = 0.5 * (H + H.transpose(0, 2, 1))  # symmetric with negative eigenvalues
    c = rng.normal(size=(T, D))
    c0 = rng.normal(size=T)
    Kb = rng.normal(size=(T, dU, dX)) * 0.2
    kb = rng.normal(size=(T, dU)) * 0.2
    E = rng.normal(size=(T, dU, dU)) * 0.3
    Sb = E @ E.transpose(0, 2, 1) + 0.3 * np.eye(dU)
    return (F, f, dyn_cov, x0_mean, x0_cov), (C, c, c0), (Kb, kb, Sb)


def to_jax(problem):
    dyn, cost, ref = problem
    j = lambda a: jnp.asarray(a, jnp.float32)
    return (LinearDynamics(*map(j, dyn)), QuadraticCost(*map(j, cost)),
            LinearGaussianPolicy(*map(j, ref)))


def stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def riccati(F, f, C, c):
    """Plain LQR by dynamic programming on an exact quadratic cost. Returns K, k, Quu per step."""
    T, dX, D = F.shape
    dU = D - dX
    V = np.zeros((dX, dX))
    v = np.zeros(dX)
    K = np.zeros((T, dU, dX))
    k = np.zeros((T, dU))
    Quu = np.zeros((T, dU, dU))
    for t in reversed(range(T)):
        Q = C[t] + F[t].T @ V @ F[t]
        q = c[t] + F[t].T @ (v + V @ f[t])
        Quu[t] = Q[dX:, dX:]
        K[t] = -np.linalg.solve(Q[dX:, dX:], Q[dX:, :dX])
        k[t] = -np.linalg.solve(Q[dX:, dX:], q[dX:])
        V = Q[:dX, :dX] - K[t].T @ Q[dX:, dX:] @ K[t]
        v = q[:dX] - K[t].T @ Q[dX:, dX:] @ k[t]
    return K, k, Quu


def kl_cost_terms(Kb, kb, Sb):
    """-log N(u; Kb x + kb, Sb) as 0.5 y^T P y + p^T y + const."""
    T, dU, dX = Kb.shape
    P = np.zeros((T, dX + dU, dX + dU))
    p = np.zeros((T, dX + dU))
    for t in range(T):
        W = np.linalg.inv(Sb[t])
        J = np.concatenate([-Kb[t], np.eye(dU)], axis=1)  # u - Kb x = J y
        P[t] = J.T @ W @ J
        p[t] = -J.T @ W @ kb[t]
    return P, p


def rollouts(dyn, policy, n, rng):
    F, f, dyn_cov, x0_mean, x0_cov = dyn
    K, k, S = policy
    T, dU, dX = K.shape
    xs = np.zeros((n, T, dX))
    us = np.zeros((n, T, dU))
    x = rng.multivariate_normal(x0_mean, x0_cov, size=n)
    for t in range(T):
        u = x @ K[t].T + k[t] + rng.multivariate_normal(np.zeros(dU), S[t], size=n)
        xs[:, t], us[:, t] = x, u
        y = np.concatenate([x, u], axis=1)
        x = y @ F[t].T + f[t] + rng.multivariate_normal(np.zeros(dX), dyn_cov[t], size=n)
    return xs, us


def log_gauss(u, mean, cov):
    d = u.shape[-1]
    diff = u - mean
    L = np.linalg.cholesky(cov)
    z = np.linalg.solve(L, diff.T)
    return -0.5 * np.sum(z ** 2, axis=0) - np.sum(np.log(np.diag(L))) - 0.5 * d * np.log(2 * np.pi)


# ------------------------------------------------------------------------------------------------
# compiled entry points shared by the tests (one compilation per shape)

_backward = jax.jit(lqg.backward_with_status)
_forward = jax.jit(lqg.forward)
_kl = jax.jit(lqg.kl)
_kl_steps = jax.jit(lqg.kl_per_step)
_cost = jax.jit(lqg.expected_cost)
_solve1 = jax.jit(lqg.solve_with_info)
_solveB = jax.jit(jax.vmap(lqg.solve_with_info, in_axes=(0, 0, 0, 0, 0, None, None, None)))
_backwardB = jax.jit(jax.vmap(lqg.backward, in_axes=(0, 0, 0, 0, None)))
B = 8  # batch size of every vmapped test


def batch(seeds, *shape, indefinite=False):
    probs = [to_jax(random_problem(s, *shape, indefinite=indefinite)) for s in seeds]
    return probs, tuple(stack(p) for p in zip(*probs))


def reachable_np(problem, bound, min_eta=1e-4):
    """The bound is reachable iff KL at min_eta exceeds it (or Q_uu is not PD there)."""
    dyn, cost, ref = problem
    try:
        pol, _ = npref.backward(dyn, cost, ref, min_eta, 0.0, retry=False)
    except npref.NotPositiveDefinite:
        return True
    mu, sigma = npref.forward(dyn, pol)
    return npref.traj_kl(mu, sigma, pol, ref) > bound


# ------------------------------------------------------------------------------------------------
# backward


@pytest.mark.parametrize("omega", [0.0, 0.5])
def test_backward_without_kl_is_max_entropy_lqr(omega):
    problem = random_problem(0)
    (F, f, _, _, _), (C, c, _), _ = problem
    dyn, cost, ref = to_jax(problem)
    K, k, Quu = riccati(F, f, C, c)
    # The cost is divided by omega (by 1 when omega = 0): same gains, covariance omega * Quu^-1.
    scale = omega if omega > 0 else 1.0
    for reference, eta in [(None, 3.0), (ref, 0.0)]:
        pol, ok = _backward(dyn, cost, reference, eta, omega)
        assert bool(ok)
        np.testing.assert_allclose(pol.K, K, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(pol.k, k, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(pol.cov, scale * np.linalg.inv(Quu), rtol=1e-3, atol=1e-5)
    # the un-jitted call gives the same
    pol_eager = lqg.backward(dyn, cost, None, 0.0, omega)
    np.testing.assert_allclose(pol_eager.K, K, rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("eta,omega", [(0.7, 0.0), (2.0, 0.3)])
def test_backward_with_kl_term_is_riccati_on_modified_cost(eta, omega):
    problem = random_problem(1)
    (F, f, _, _, _), (C, c, _), (Kb, kb, Sb) = problem
    dyn, cost, ref = to_jax(problem)
    P, p = kl_cost_terms(Kb, kb, Sb)
    Cm = (C + eta * P) / (eta + omega)
    cm = (c + eta * p) / (eta + omega)
    K, k, Quu = riccati(F, f, Cm, cm)
    pol, ok = _backward(dyn, cost, ref, eta, omega)
    assert bool(ok)
    np.testing.assert_allclose(pol.K, K, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(pol.k, k, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(pol.cov, np.linalg.inv(Quu), rtol=1e-3, atol=1e-5)
    pol_np, _ = npref.backward(problem[0], problem[1], problem[2], eta, omega)
    np.testing.assert_allclose(pol.K, pol_np[0], rtol=1e-3, atol=1e-4)


def test_backward_large_eta_returns_reference():
    dyn, cost, ref = to_jax(random_problem(2))
    pol, _ = _backward(dyn, cost, ref, 1e12, 0.0)
    for a, b in zip(pol, ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_backward_flags_non_pd():
    dyn, cost, ref = to_jax(random_problem(3))
    neg = cost._replace(C=cost.C.at[:, 3:, 3:].set(-jnp.eye(2)))
    _, ok = _backward(dyn, neg, None, 0.0, 1.0)
    assert not bool(ok)
    _, ok = _backward(dyn, cost, None, 0.0, 1.0)
    assert bool(ok)


# ------------------------------------------------------------------------------------------------
# forward, KL, Laplace cost against Monte Carlo


def test_forward_kl_and_expected_cost_match_monte_carlo():
    problem = random_problem(4)
    dyn_np, cost_np, ref_np = problem
    dyn, cost, ref = to_jax(problem)
    pol, _ = _backward(dyn, cost, ref, 1.0, 0.0)
    pol_np = tuple(np.asarray(a, np.float64) for a in pol)
    mean, cov = _forward(dyn, pol)
    n = 20000
    xs, us = rollouts(dyn_np, pol_np, n, np.random.default_rng(0))
    ys = np.concatenate([xs, us], axis=2)  # [n, T, D]
    mc_mean = ys.mean(axis=0)
    mc_cov = np.einsum("nti,ntj->tij", ys - mc_mean, ys - mc_mean) / (n - 1)
    var = np.diagonal(np.asarray(cov), axis1=1, axis2=2)
    np.testing.assert_array_less(np.abs(mc_mean - mean), 5 * np.sqrt(var / n) + 1e-4)
    cov_se = np.sqrt((var[:, :, None] * var[:, None, :] + np.asarray(cov) ** 2) / n)
    np.testing.assert_array_less(np.abs(mc_cov - cov), 5 * cov_se + 1e-4)

    # KL: E[log q(u|x) - log p(u|x)] over the rollouts, summed over t.
    T = xs.shape[1]
    log_ratio = np.zeros((n, T))
    for t in range(T):
        mq = xs[:, t] @ pol_np[0][t].T + pol_np[1][t]
        mp = xs[:, t] @ ref_np[0][t].T + ref_np[1][t]
        log_ratio[:, t] = log_gauss(us[:, t], mq, pol_np[2][t]) - log_gauss(us[:, t], mp, ref_np[2][t])
    per_step = np.asarray(_kl_steps(mean, cov, pol, ref))
    assert np.all(per_step > 0)
    total = log_ratio.sum(axis=1)
    kl_val = float(_kl(mean, cov, pol, ref))
    assert abs(total.mean() - kl_val) < 5 * total.std() / np.sqrt(n) + 1e-4
    # and the original's quadratic-form expression on the (float64) marginals
    mu64, sig64 = npref.forward(dyn_np, pol_np)
    np.testing.assert_allclose(kl_val, npref.traj_kl(mu64, sig64, pol_np, ref_np), rtol=1e-3)
    np.testing.assert_allclose(mean, mu64, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(cov, sig64, rtol=1e-4, atol=1e-4)

    # Laplace cost = exact expectation of the quadratic cost
    C, c, c0 = cost_np
    mc_cost = (0.5 * np.einsum("nti,tij,ntj->n", ys, C, ys) + np.einsum("nti,ti->n", ys, c) + c0.sum())
    est = float(_cost(cost, mean, cov))
    assert abs(mc_cost.mean() - est) < 5 * mc_cost.std() / np.sqrt(n) + 1e-3
    np.testing.assert_allclose(est, npref.estimate_cost(cost_np, mu64, sig64), rtol=1e-4, atol=1e-3)


def test_kl_of_reference_to_itself_is_zero():
    dyn, _, ref = to_jax(random_problem(5))
    mean, cov = _forward(dyn, ref)
    assert abs(float(_kl(mean, cov, ref, ref))) < 1e-5


# ------------------------------------------------------------------------------------------------
# dual search


@pytest.mark.parametrize("T,dX,dU", [(5, 3, 2), (10, 6, 2)])
def test_solve_lands_within_ten_percent_of_bound(T, dX, dU):
    seeds = list(range(10, 10 + B))
    probs, (dyn, cost, ref) = batch(seeds, T, dX, dU)
    bounds = np.random.default_rng(T).uniform(0.05, 2.0, size=B) * T
    etas = np.random.default_rng(dX).choice([1e-3, 1.0, 1e3], size=B)
    pol, eta, kl_val, info = _solveB(dyn, cost, ref, jnp.asarray(bounds, jnp.float32),
                                     jnp.asarray(etas, jnp.float32), 0.0, 1e-4, 1e16)
    reachable = [reachable_np(random_problem(s, T, dX, dU), b) for s, b in zip(seeds, bounds)]
    assert sum(reachable) >= B - 1
    assert np.all(np.asarray(info["pd_ok"]))
    assert np.all(np.asarray(info["rounds"]) <= 50)
    for i in np.flatnonzero(reachable):
        assert bool(info["converged"][i]), (i, kl_val[i], bounds[i])
        assert abs(float(kl_val[i]) - bounds[i]) < 0.1 * bounds[i]
    if T == 5:  # the returned kl is that of the returned policy
        for i in range(2):
            pol_i = jax.tree.map(lambda a: a[i], pol)
            mean, cov = _forward(probs[i][0], pol_i)
            np.testing.assert_allclose(_kl(mean, cov, pol_i, probs[i][2]), kl_val[i], rtol=1e-4, atol=1e-6)


def test_solve_agrees_with_numpy_dual_search():
    problem = random_problem(20)
    dyn, cost, ref = to_jax(problem)
    bound = 2.0
    _, eta, kl_val, info = _solve1(dyn, cost, ref, bound, 1.0, 0.0, 1e-4, 1e16)
    _, eta_np, kl_np, _ = npref.dual_search(*problem, bound, 1.0)
    assert bool(info["converged"])
    assert abs(float(kl_val) - bound) < 0.1 * bound
    assert abs(kl_np - bound) < 0.1 * bound
    np.testing.assert_allclose(float(eta), eta_np, rtol=0.05)


def test_solve_indefinite_cost_ends_pd_without_nan():
    probs, (dyn, cost, ref) = batch(range(30, 30 + B), indefinite=True)
    assert np.min(np.linalg.eigvalsh(np.asarray(cost.C))) < 0
    bounds = jnp.full((B,), 1.0, jnp.float32)
    etas = jnp.full((B,), 1e-4, jnp.float32)
    pol, eta, kl_val, info = _solveB(dyn, cost, ref, bounds, etas, 0.0, 1e-4, 1e16)
    for leaf in jax.tree.leaves((pol, eta, kl_val)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.asarray(info["pd_ok"]))
    assert np.all(np.linalg.eigvalsh(np.asarray(pol.cov)) > 0)
    assert np.all(np.asarray(kl_val) < 1.1 * np.asarray(bounds))
    # the search had to raise eta past non-PD values for some problems
    not_pd = [not bool(_backward(d, c, r, 1e-4, 0.0)[1]) for d, c, r in probs]
    assert any(not_pd)


def test_solve_bracket_ends():
    dyn, cost, ref = to_jax(random_problem(40))
    # max_eta caps: bound unreachable, last (PD) iterate at max_eta
    _, eta, kl_val, info = _solve1(dyn, cost, ref, 1e-4, 1e-2, 0.0, 1e-4, 1e-3)
    assert not bool(info["converged"]) and bool(info["pd_ok"])
    np.testing.assert_allclose(float(eta), 1e-3, rtol=1e-5)
    assert float(kl_val) > 1e-4 and int(info["rounds"]) < 50
    # very loose bound: KL below it even at min_eta, search stops there
    _, eta, kl_val, info = _solve1(dyn, cost, ref, 1e6, 1.0, 0.0, 1e-4, 1e16)
    np.testing.assert_allclose(float(eta), 1e-4, rtol=1e-5)
    assert float(kl_val) < 1e6 and int(info["rounds"]) < 50


def test_solve_without_reference_raises():
    dyn, cost, _ = to_jax(random_problem(0))
    with pytest.raises(ValueError):
        lqg.solve(dyn, cost, None, 1.0, 1.0, 0.0)


# ------------------------------------------------------------------------------------------------
# jit / vmap consistency and robustness


def test_jit_and_vmap_equal_unbatched():
    probs, (dyn, cost, ref) = batch(range(50, 50 + B))
    rng = np.random.default_rng(1)
    bounds = jnp.asarray(rng.uniform(0.5, 3.0, size=B), jnp.float32)
    etas = jnp.asarray(10.0 ** rng.uniform(-2, 2, size=B), jnp.float32)
    pol_b, eta_b, kl_b, info_b = _solveB(dyn, cost, ref, bounds, etas, 0.0, 1e-4, 1e16)
    back_b = _backwardB(dyn, cost, ref, etas, 0.1)
    for i, (d, c, r) in enumerate(probs[:3]):
        pol, eta, kl_val, info = _solve1(d, c, r, bounds[i], etas[i], 0.0, 1e-4, 1e16)
        assert int(info["rounds"]) == int(info_b["rounds"][i])
        np.testing.assert_allclose(eta, eta_b[i], rtol=1e-5)
        np.testing.assert_allclose(kl_val, kl_b[i], rtol=1e-4, atol=1e-6)
        for a, b in zip(pol, pol_b):
            np.testing.assert_allclose(a, b[i], rtol=1e-4, atol=1e-6)
        back, _ = _backward(d, c, r, etas[i], 0.1)
        for a, b in zip(back, back_b):
            np.testing.assert_allclose(a, b[i], rtol=1e-4, atol=1e-6)


def test_no_nan_over_many_seeds():
    rng = np.random.default_rng(0)
    for chunk in range(3):  # 24 random problems, a third of them with indefinite costs
        seeds = range(100 + B * chunk, 100 + B * (chunk + 1))
        _, (dyn, cost, ref) = batch(seeds, indefinite=(chunk == 2))
        bounds = jnp.asarray(rng.uniform(0.01, 5.0, size=B), jnp.float32)
        etas = jnp.asarray(10.0 ** rng.uniform(-4, 4, size=B), jnp.float32)
        pol, eta, kl_val, info = _solveB(dyn, cost, ref, bounds, etas, 0.0, 1e-4, 1e16)
        for leaf in jax.tree.leaves((pol, eta, kl_val)):
            assert np.all(np.isfinite(np.asarray(leaf)))
        assert np.all(np.asarray(info["pd_ok"]))
        assert np.all(np.asarray(kl_val) < 1.1 * np.asarray(bounds))
