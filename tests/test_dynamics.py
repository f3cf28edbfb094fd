"""Dynamics fit with the GMM NIW prior: recovery of known systems, prior vs data, NumPy reference."""

import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s3g_jax.control import dynamics, gmm

_REF_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "numpy_reference.py"
_spec = importlib.util.spec_from_file_location("numpy_reference", _REF_PATH)
npref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(npref)

T, dX, dU = 6, 3, 2
K, ITERS = 4, 10

_fit = jax.jit(dynamics.fit)
_update = jax.jit(dynamics.update_prior, static_argnums=(4, 5, 6))


@jax.jit
def _prior_gains(prior, pts):
    """F of the prior's NIW mean covariance alone, for query points [N, D]."""
    mu0, phi, _, _ = gmm.inference(prior.gmm, pts, prior.n_init)
    return dynamics.condition(mu0, phi, dX + dU)[0]


def random_system(rng, time_varying=True):
    steps = T if time_varying else 1
    F = rng.normal(size=(steps, dX, dX + dU)) * 0.4
    F[:, :, :dX] += 0.6 * np.eye(dX)
    f = rng.normal(size=(steps, dX)) * 0.2
    return np.broadcast_to(F, (T, dX, dX + dU)).copy(), np.broadcast_to(f, (T, dX)).copy()


def simulate(rng, F, f, n, noise=0.05, x0_std=1.0):
    x = np.zeros((n, T, dX))
    u = rng.normal(size=(n, T, dU))
    x[:, 0] = 0.3 + x0_std * rng.normal(size=(n, dX))
    for t in range(T - 1):
        y = np.concatenate([x[:, t], u[:, t]], axis=1)
        x[:, t + 1] = y @ F[t].T + f[t] + noise * rng.normal(size=(n, dX))
    return x, u


def j(a):
    return jnp.asarray(a, jnp.float32)


def gain_error(fit, F):
    return float(np.mean(np.abs(np.asarray(fit.F[:-1]) - F[:-1])))


def test_recovers_known_system_without_prior():
    rng = np.random.default_rng(0)
    F, f = random_system(rng)
    noise = 0.05
    x, u = simulate(rng, F, f, 200, noise)
    fit = _fit(j(x), j(u), None, 1e-6, 1.0, 1e-6)
    np.testing.assert_allclose(fit.F[:-1], F[:-1], atol=0.02)
    np.testing.assert_allclose(fit.f[:-1], f[:-1], atol=0.02)
    np.testing.assert_allclose(fit.cov[:-1], np.broadcast_to(noise ** 2 * np.eye(dX), (T - 1, dX, dX)),
                               atol=0.3 * noise ** 2)
    assert np.all(np.asarray(fit.F[-1]) == 0) and np.all(np.asarray(fit.f[-1]) == 0)
    np.testing.assert_allclose(fit.x0_mean, x[:, 0].mean(axis=0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(fit.x0_cov, np.diag(x[:, 0].var(axis=0)), rtol=1e-4, atol=1e-6)
    # plain regression equals the NumPy reference (diagonal ridge)
    ref = npref.fit_dynamics(x, u, None, 1e-6)
    np.testing.assert_allclose(fit.F[:-1], ref[0][:-1], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(fit.f[:-1], ref[1][:-1], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(fit.cov[:-1], ref[2][:-1], rtol=1e-2, atol=1e-5)


def _prior_from(rng, F, f, n=40):
    x, u = simulate(rng, F, f, n)
    prior = _update(None, jax.random.PRNGKey(0), j(x), j(u), K, ITERS, n)
    return prior, x, u


def _pull(fit, F_a, F_b):
    """Where the fitted gains lie along the segment from the prior's system (0) to the data's (1)."""
    d = (F_b - F_a)[:-1]
    e = np.asarray(fit.F[:-1], np.float64) - F_a[:-1]
    return float(np.sum(d * e) / np.sum(d * d))


def test_prior_dominates_with_two_samples_data_with_two_hundred():
    for seed in (1, 2, 3):
        rng = np.random.default_rng(seed)
        F_a, f_a = random_system(rng, time_varying=False)  # the prior's system
        prior, _, _ = _prior_from(rng, F_a, f_a)
        F_b = F_a + 0.3 * rng.normal(size=F_a.shape[1:])[None]  # the data's system
        x, u = simulate(rng, F_b, f_a, 200)
        few = _fit(j(x[:2]), j(u[:2]), prior, 1e-6, 1.0, 1e-6)
        many = _fit(j(x), j(u), prior, 1e-6, 1.0, 1e-6)
        none = _fit(j(x[:2]), j(u[:2]), None, 1e-6, 1.0, 1e-6)
        # the prior alone (its NIW mean conditioned) is the prior's system
        pts = dynamics.transition_points(j(x[:2]), j(u[:2]))[:, 0]
        assert np.mean(np.abs(np.asarray(_prior_gains(prior, pts)) - F_a[0])) < 0.06
        # N = 2: the fit stays nearer the prior's system (one pseudo-observation against two samples
        # spanning two of the five input directions)
        assert _pull(few, F_a, F_b) < 0.6
        assert gain_error(few, F_a) < gain_error(many, F_a)
        # ... and is far better than regression on the two samples alone
        assert gain_error(few, F_b) < gain_error(none, F_b)
        for leaf in jax.tree.leaves(none):
            assert np.all(np.isfinite(np.asarray(leaf)))
        # N = 200: the data dominates
        assert _pull(many, F_a, F_b) > 0.95
        assert gain_error(many, F_b) < 0.03 < 0.15 * gain_error(many, F_a)


def test_fit_with_prior_matches_numpy_reference():
    rng = np.random.default_rng(2)
    F, f = random_system(rng, time_varying=False)
    prior, xp, up = _prior_from(rng, F, f)
    x, u = simulate(rng, F, f, 200, x0_std=0.5)
    x, u = x[:2] + 0.1, u[:2]  # two samples, slightly off the prior's data
    fit = _fit(j(x), j(u), prior, 1e-6, 1.0, 1e-6)
    prior_np = npref.DynamicsPriorGMM()
    prior_np.X, prior_np.U = xp, up
    prior_np.gmm = dict(mu=np.asarray(prior.gmm.mu, np.float64), sigma=np.asarray(prior.gmm.sigma, np.float64),
                        logmass=np.asarray(prior.gmm.logmass, np.float64), N=float(prior.n_init))
    assert float(prior.n_init) == 40 * (T - 1)
    F_r, f_r, cov_r, x0m_r, x0c_r = npref.fit_dynamics(x, u, prior_np, 1e-6)
    np.testing.assert_allclose(fit.F[:-1], F_r[:-1], rtol=2e-3, atol=2e-4)
    np.testing.assert_allclose(fit.f[:-1], f_r[:-1], rtol=2e-3, atol=2e-4)
    np.testing.assert_allclose(fit.cov[:-1], cov_r[:-1], rtol=2e-3, atol=1e-5)
    np.testing.assert_allclose(fit.x0_mean, x0m_r, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(fit.x0_cov, x0c_r, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(prior.x0_mean, xp[:, 0].mean(axis=0), rtol=1e-5, atol=1e-6)


def test_degenerate_data_gives_finite_spd_fit():
    rng = np.random.default_rng(3)
    F, f = random_system(rng)
    F[:, 2, :] = 0.0  # state dim 2 is always 0
    f[:, 2] = 0.0
    x, u = simulate(rng, F, f, 200, noise=0.0, x0_std=0.0)  # deterministic, identical x0
    x[:, 0, 2] = 0.0
    prior = _update(None, jax.random.PRNGKey(1), j(x[:40]), j(u[:40]), K, ITERS, 40)
    for n in (2, 200):
        for p in (None, prior):
            fit = _fit(j(x[:n]), j(u[:n]), p, 1e-6, 1.0, 1e-6)
            for leaf in jax.tree.leaves(fit):
                assert np.all(np.isfinite(np.asarray(leaf)))
            assert np.all(np.linalg.eigvalsh(np.asarray(fit.cov, np.float64)) > 0)
            assert np.all(np.linalg.eigvalsh(np.asarray(fit.x0_cov, np.float64)) > 0)
    for leaf in jax.tree.leaves(prior):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_update_prior_buffer_and_warm_start():
    rng = np.random.default_rng(4)
    F, f = random_system(rng)
    batches = [simulate(rng, F, f, 5) for _ in range(3)]
    upd = _update
    p1 = upd(None, jax.random.PRNGKey(0), j(batches[0][0]), j(batches[0][1]), K, ITERS, 8)
    np.testing.assert_array_equal(p1.buffer_weight, [0, 0, 0, 1, 1, 1, 1, 1])
    assert float(p1.n_init) == 5 * (T - 1)
    np.testing.assert_allclose(p1.x0_mean, batches[0][0][:, 0].mean(axis=0), rtol=1e-5, atol=1e-6)
    p2 = upd(p1, jax.random.PRNGKey(1), j(batches[1][0]), j(batches[1][1]), K, ITERS, 8)
    p3 = upd(p2, jax.random.PRNGKey(2), j(batches[2][0]), j(batches[2][1]), K, ITERS, 8)
    np.testing.assert_array_equal(p3.buffer_weight, np.ones(8))
    newest = np.concatenate([batches[1][0][2:], batches[2][0]])
    np.testing.assert_allclose(p3.buffer_x, newest, rtol=1e-6)
    assert float(p3.n_init) == 5 * (T - 1)  # warm start keeps N_init of the fresh init
    # the buffered prior's mixture equals EM run on the valid points only
    pts = dynamics.transition_points(j(newest), p3.buffer_u).reshape(-1, 2 * dX + dU)
    ref, _ = jax.jit(gmm.fit, static_argnums=2)(pts, p2.gmm, ITERS)
    for a, b in zip(ref, p3.gmm):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)
    # another cluster count: fresh init on the 8 stored trajectories
    p4 = upd(p3, jax.random.PRNGKey(3), j(batches[2][0]), j(batches[2][1]), K + 1, ITERS, 8)
    assert p4.gmm.mu.shape[0] == K + 1 and float(p4.n_init) == 8 * (T - 1)


def test_update_prior_fresh_flag_equals_both_calls_under_vmap():
    """fresh=True on an existing prior is the prior=None call, fresh=False the warm call, also
    with the flag batched under vmap (the seeds of one program at different iterations)."""
    rng = np.random.default_rng(6)
    F, f = random_system(rng)
    (x1, u1), (x2, u2) = [simulate(rng, F, f, 5) for _ in range(2)]
    key = jax.random.PRNGKey(7)
    p1 = _update(None, key, j(x1), j(u1), K, ITERS, 8)
    want = {True: _update(None, key, j(x2), j(u2), K, ITERS, 8), False: _update(p1, key, j(x2), j(u2), K, ITERS, 8)}
    flagged = jax.jit(jax.vmap(lambda fl: dynamics.update_prior(p1, key, j(x2), j(u2), K, ITERS, fresh=fl)))(
        jnp.array([True, False]))
    for i, fl in enumerate((True, False)):
        for a, b in zip(jax.tree.leaves(want[fl]), jax.tree.leaves(flagged)):
            np.testing.assert_allclose(b[i], a, rtol=1e-5, atol=1e-6)

def test_jit_and_vmap_equal_unbatched_and_no_nan_over_seeds():
    rng = np.random.default_rng(5)
    data = []
    for i in range(20):  # 20 conditions in one vmap; every fourth deterministic with a constant state
        F, f = random_system(rng)
        if i % 4 == 0:
            F[:, 0, :] = 0.0
            f[:, 0] = 1.0
            data.append(simulate(rng, F, f, 10, noise=0.0, x0_std=0.0))
        else:
            data.append(simulate(rng, F, f, 10))
    xs = j(np.stack([d[0] for d in data]))
    us = j(np.stack([d[1] for d in data]))
    keys = jax.random.split(jax.random.PRNGKey(0), len(data))

    def run(key, x, u):
        prior = dynamics.update_prior(None, key, x, u, K, ITERS, 10)
        return prior, dynamics.fit(x, u, prior), dynamics.fit(x[:2], u[:2])

    batched = jax.jit(jax.vmap(run))(keys, xs, us)
    for leaf in jax.tree.leaves(batched):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.linalg.eigvalsh(np.asarray(batched[1].cov, np.float64)) > 0)
    single = jax.jit(run)
    for i in (0, 1, 2):
        out = single(keys[i], xs[i], us[i])
        for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(batched)):
            np.testing.assert_allclose(a, b[i], rtol=1e-3, atol=1e-4)


# ---------------------------------------------------------------------- fixed state dimensions
FREE, FIXED_VALUES = 3, (0.7, 0.0)  # the test system's free state dims and its two fixed dims' values


def _with_fixed(x):
    """x [N, T, FREE] -> [N, T, FREE + 2] with the fixed dims at state indices 1 and 4 (interleaved)."""
    n, t, _ = x.shape
    out = np.empty((n, t, FREE + 2))
    out[..., [0, 2, 3]] = x
    out[..., 1], out[..., 4] = FIXED_VALUES
    return out


FIXED = (1, 4)


def test_fixed_point_dims_and_errors():
    keep = dynamics.fixed_point_dims(5, 2, FIXED)
    # points [x_t (5), u_t (2), x_t+1 (5)]: x_t's 1 and 4, x_t+1's 8 and 11 left out
    np.testing.assert_array_equal(keep, [0, 2, 3, 5, 6, 7, 9, 10])
    assert dynamics.fixed_point_dims(5, 2, ()) is None
    for bad in ((5,), (-1,), tuple(range(5))):
        with pytest.raises(ValueError, match="fixed_dims"):
            dynamics.fixed_point_dims(5, 2, bad)
    rng = np.random.default_rng(11)
    F, f = random_system(rng)
    x, u = simulate(rng, F, f, 8)
    prior = dynamics.update_prior(None, jax.random.PRNGKey(0), j(_with_fixed(x)), j(u), K, ITERS, 8,
                                  fixed_dims=FIXED)
    with pytest.raises(ValueError, match="give fit the fixed_dims"):
        dynamics.fit(j(_with_fixed(x)), j(u), prior)


def test_em_without_fixed_dims_matches_float64_em_over_all():
    """EM on the free dimensions (float32, const_dims for the log-likelihood) against the float64
    NumPy EM over all dimensions, fixed ones included: the same mixture on the free block, the
    fixed block at (value, EM_RIDGE, no covariance), the same log-likelihoods. Float32 EM over all
    dimensions is farther off: a constant dimension's variance there is rounding jitter."""
    rng = np.random.default_rng(12)
    F, f = random_system(rng)
    x, u = simulate(rng, F, f, 20)
    xf = _with_fixed(x)
    pts = np.asarray(dynamics.transition_points(xf, u)).reshape(-1, 2 * (FREE + 2) + dU).astype(np.float64)
    keep = dynamics.fixed_point_dims(FREE + 2, dU, FIXED)
    drop = np.setdiff1d(np.arange(pts.shape[1]), keep)
    assignment = rng.integers(0, K, size=pts.shape[0])
    g0_red = gmm.init_from_assignment(jnp.asarray(pts[:, keep], jnp.float32), jnp.asarray(assignment), K)
    # the same start over all dimensions, as a float64 init makes it: the fixed block (value, 2e-6 I)
    mu0 = np.broadcast_to(pts[0], (K, pts.shape[1])).copy()
    mu0[:, keep] = np.asarray(g0_red.mu, np.float64)
    sigma0 = np.broadcast_to(gmm.INIT_RIDGE * np.eye(pts.shape[1]), (K,) + (pts.shape[1],) * 2).copy()
    sigma0[:, keep[:, None], keep[None, :]] = np.asarray(g0_red.sigma, np.float64)
    iters = 8
    ref, hist_ref = npref.gmm_update(pts, dict(mu=mu0, sigma=sigma0, logmass=np.asarray(g0_red.logmass, np.float64),
                                               N=len(pts)), iters, early_stop=False)
    red, hist = jax.jit(gmm.fit, static_argnums=(2, 4, 5, 6))(jnp.asarray(pts[:, keep], jnp.float32), g0_red,
                                                            iters, None, False, False, len(drop),
                                                            gmm.INIT_RIDGE)
    np.testing.assert_allclose(hist, hist_ref, rtol=1e-4)
    err = lambda mu, logmass: max(np.abs(np.asarray(mu) - ref["mu"][:, keep]).max(),
                                  np.abs(np.asarray(logmass) - ref["logmass"]).max())
    assert err(red.mu, red.logmass) < 5e-3  # 8 float32 EM iterations against float64
    np.testing.assert_allclose(red.sigma, ref["sigma"][:, keep][:, :, keep], rtol=5e-3, atol=5e-3)
    # the float64 full EM's fixed block is what prior_moments puts back
    np.testing.assert_allclose(ref["mu"][:, drop], np.broadcast_to(pts[0, drop], (K, len(drop))), atol=1e-12)
    np.testing.assert_allclose(ref["sigma"][:, drop][:, :, drop],
                               np.broadcast_to(gmm.EM_RIDGE * np.eye(len(drop)), (K, len(drop), len(drop))),
                               rtol=1e-6, atol=1e-18)
    np.testing.assert_allclose(ref["sigma"][:, drop][:, :, keep], 0.0, atol=1e-12)
    # float32 over all dimensions: the constant dimensions' variance is the rounding jitter
    full32, _ = jax.jit(gmm.fit, static_argnums=2)(jnp.asarray(pts, jnp.float32), g0_red._replace(
        mu=jnp.asarray(mu0, jnp.float32), sigma=jnp.asarray(sigma0, jnp.float32)), iters)
    var32 = np.asarray(full32.sigma)[:, drop, drop]
    assert np.all(var32 > 2 * gmm.EM_RIDGE)
    assert err(full32.mu[:, keep], full32.logmass) > 20 * err(red.mu, red.logmass)  # here 1.2 against 2e-3


def test_fit_with_fixed_dims_matches_numpy_full_prior():
    """dynamics.fit with a prior fitted without the fixed dims equals the NumPy fit whose prior is
    the same mixture over all dimensions, the fixed block as exact EM makes it."""
    rng = np.random.default_rng(13)
    F, f = random_system(rng)
    xp, up = simulate(rng, F, f, 40)
    xp = _with_fixed(xp)
    prior = dynamics.update_prior(None, jax.random.PRNGKey(2), j(xp), j(up), K, ITERS, 40, fixed_dims=FIXED)
    x, u = simulate(rng, F, f, 3, x0_std=0.5)
    x = _with_fixed(x + 0.1)
    fit = jax.jit(lambda a, b, p: dynamics.fit(a, b, p, fixed_dims=FIXED))(j(x), j(u), prior)
    d = 2 * (FREE + 2) + dU
    keep = dynamics.fixed_point_dims(FREE + 2, dU, FIXED)
    drop = np.setdiff1d(np.arange(d), keep)
    mu = np.zeros((K, d))
    mu[:, keep] = np.asarray(prior.gmm.mu, np.float64)
    mu[:, drop] = np.concatenate([FIXED_VALUES, FIXED_VALUES])
    sigma = np.broadcast_to(gmm.EM_RIDGE * np.eye(d), (K, d, d)).copy()
    sigma[:, keep[:, None], keep[None, :]] = np.asarray(prior.gmm.sigma, np.float64)
    prior_np = npref.DynamicsPriorGMM()
    prior_np.X, prior_np.U = np.asarray(prior.buffer_x, np.float64), np.asarray(prior.buffer_u, np.float64)
    prior_np.gmm = dict(mu=mu, sigma=sigma, logmass=np.asarray(prior.gmm.logmass, np.float64),
                        N=float(prior.n_init))
    F_r, f_r, cov_r, x0m_r, x0c_r = npref.fit_dynamics(x, u, prior_np, 1e-6)
    np.testing.assert_allclose(fit.F[:-1], F_r[:-1], rtol=2e-3, atol=2e-4)
    np.testing.assert_allclose(fit.f[:-1], f_r[:-1], rtol=2e-3, atol=2e-4)
    np.testing.assert_allclose(fit.cov[:-1], cov_r[:-1], rtol=2e-3, atol=1e-5)
    # under vmap over conditions the same as one by one
    both = jax.jit(jax.vmap(lambda a, b, p: dynamics.fit(a, b, p, fixed_dims=FIXED), in_axes=(0, 0, None)))(
        j(np.stack([x, x[::-1]])), j(np.stack([u, u[::-1]])), prior)
    for a, b in zip(jax.tree.leaves(fit), jax.tree.leaves(both)):
        np.testing.assert_allclose(b[0], a, rtol=1e-5, atol=1e-6)
