"""GMM init, EM and NIW inference against the sequential NumPy implementation of the original."""

import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from s3g_jax.control import gmm

_REF_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "numpy_reference.py"
_spec = importlib.util.spec_from_file_location("numpy_reference", _REF_PATH)
npref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(npref)

P, D, K = 90, 3, 3
ITERS = 20

_init = jax.jit(gmm.init_from_assignment, static_argnums=2)
_fit = jax.jit(gmm.fit, static_argnums=2)
_loglik = jax.jit(gmm.loglik)
_inference = jax.jit(gmm.inference)


def blobs(seed, p=P, d=D, k=K, spread=3.0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(k, d)) * spread
    labels = rng.integers(0, k, size=p)
    a = rng.normal(size=(k, d, d)) * 0.5
    pts = centres[labels] + np.einsum("nij,nj->ni", a[labels], rng.normal(size=(p, d)))
    return pts, rng.integers(0, k, size=p)


def to_np(g):
    return dict(mu=np.asarray(g.mu, np.float64), sigma=np.asarray(g.sigma, np.float64),
                logmass=np.asarray(g.logmass, np.float64))


def test_init_matches_numpy():
    pts, assign = blobs(0)
    g = _init(jnp.asarray(pts, jnp.float32), jnp.asarray(assign), K)
    ref = npref.gmm_init(pts, K, assignment=assign)
    np.testing.assert_allclose(g.mu, ref["mu"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(g.sigma, ref["sigma"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(g.logmass, ref["logmass"], rtol=1e-6)
    # random init: every point assigned, masses equal, no NaN
    g2 = jax.jit(gmm.init, static_argnums=2)(jax.random.PRNGKey(0), jnp.asarray(pts, jnp.float32), K)
    assert all(np.all(np.isfinite(np.asarray(a))) for a in g2)


def test_em_increases_loglik_and_matches_numpy():
    pts, assign = blobs(1)
    x = jnp.asarray(pts, jnp.float32)
    g0 = _init(x, jnp.asarray(assign), K)
    g, hist = _fit(x, g0, ITERS)
    hist = np.asarray(hist)
    assert np.all(np.diff(hist) >= -1e-5 * np.abs(hist[1:])), hist
    assert hist[-1] > hist[0]
    ll_final = float(_loglik(g, x))
    assert ll_final >= hist[-1] - 1e-5 * abs(hist[-1])

    start = dict(to_np(g0), N=P)
    ref, ref_hist = npref.gmm_update(pts, start, ITERS, early_stop=False)
    np.testing.assert_allclose(hist, ref_hist, rtol=1e-3)
    np.testing.assert_allclose(g.mu, ref["mu"], rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(g.sigma, ref["sigma"], rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(g.logmass, ref["logmass"], rtol=1e-3, atol=1e-3)


def test_weights_equal_subset():
    pts, assign = blobs(2)
    x = jnp.asarray(pts, jnp.float32)
    g0 = _init(x, jnp.asarray(assign), K)
    w = jnp.asarray(np.arange(P) < P // 2, jnp.float32)
    gw, hw = _fit(x, g0, ITERS, w)
    gs, hs = _fit(x[: P // 2], g0, ITERS)
    np.testing.assert_allclose(hw, hs, rtol=1e-5)
    for a, b in zip(gw, gs):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # weighted init ignores zero-weight points
    gi = _init(x, jnp.asarray(assign), K, w)
    ref = npref.gmm_init(pts[: P // 2], K, assignment=assign[: P // 2])
    np.testing.assert_allclose(gi.mu, ref["mu"], rtol=1e-5, atol=1e-5)


def test_small_cluster_reboot_and_empty_cluster():
    pts, assign = blobs(3)
    x = jnp.asarray(pts, jnp.float32)
    assign = np.where(assign == 2, 1, assign)  # cluster 2 empty at init
    g0 = _init(x, jnp.asarray(assign), K)
    assert all(np.all(np.isfinite(np.asarray(a))) for a in g0)
    np.testing.assert_allclose(g0.mu[2], pts.mean(axis=0), rtol=1e-5, atol=1e-5)
    # a cluster far from every point gets ~0 mass and is refitted on all points with uniform weights
    far = g0._replace(mu=g0.mu.at[2].set(1e3))
    g1, _ = _fit(x, far, 1)
    np.testing.assert_allclose(g1.mu[2], pts.mean(axis=0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(g1.sigma[2], np.cov(pts.T, bias=True) + 1e-6 * np.eye(D), rtol=1e-3, atol=1e-4)
    ref, _ = npref.gmm_update(pts, dict(to_np(far), N=P), 1, early_stop=False)
    for name in ("mu", "sigma"):
        np.testing.assert_allclose(getattr(g1, name), ref[name], rtol=1e-3, atol=1e-4)


def test_inference_matches_numpy():
    pts, assign = blobs(4)
    x = jnp.asarray(pts, jnp.float32)
    g, _ = _fit(x, _init(x, jnp.asarray(assign), K), ITERS)
    query = pts[:7] + 0.1
    mu0, phi, m, n0 = _inference(g, jnp.asarray(query, jnp.float32), float(P), 2.0)
    r_mu0, r_phi, r_m, r_n0 = npref.gmm_inference(dict(to_np(g), N=P), query, strength=2.0)
    np.testing.assert_allclose(mu0, r_mu0, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(phi, r_phi, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(m, r_m, rtol=1e-6)
    np.testing.assert_allclose(n0, r_n0, rtol=1e-5)
    np.testing.assert_allclose(n0, 2.0 * (P - 2 - D) / P, rtol=1e-5)


def test_degenerate_points_no_nan():
    rng = np.random.default_rng(5)
    basis = rng.normal(size=(2, 6))
    pts = (rng.normal(size=(P, 2)) * 10.0) @ basis + 5.0  # rank-2 points in 6-D, large offset
    x = jnp.asarray(pts, jnp.float32)
    g0 = jax.jit(gmm.init, static_argnums=2)(jax.random.PRNGKey(1), x, 4)
    g, hist = _fit(x, g0, 30)
    for leaf in jax.tree.leaves((g, hist)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.linalg.eigvalsh(np.asarray(g.sigma, np.float64)) > 0)
    assert np.all(np.isfinite(np.linalg.cholesky(np.asarray(g.sigma))))


def test_jit_and_vmap_equal_unbatched_and_no_nan_over_seeds():
    seeds = range(10, 30)  # 20 data sets in one vmap, every fourth one degenerate (rank 1, offset)
    data = []
    for s in seeds:
        pts, _ = blobs(s)
        if s % 4 == 0:
            pts = np.outer(pts[:, 0], np.ones(D)) * 10.0 + 50.0
        data.append(pts)
    xs = jnp.asarray(np.stack(data), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), len(data))

    def run(key, x):
        g0 = gmm.init(key, x, K)
        g, h = gmm.fit(x, g0, ITERS)
        return g, h, gmm.inference(g, x[:5], float(P))

    batched = jax.jit(jax.vmap(run))(keys, xs)
    for leaf in jax.tree.leaves(batched):
        assert np.all(np.isfinite(np.asarray(leaf)))
    single = jax.jit(run)
    # (data set 2 has a collapsing cluster: EM amplifies rounding differences there, so not compared)
    for i in (1, 3, 5):
        out = single(keys[i], xs[i])
        for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(batched)):
            np.testing.assert_allclose(a, b[i], rtol=2e-4, atol=2e-4)


def test_em_step_offset_data_matches_float64():
    """One EM step against float64 NumPy on data with a large common offset (100) and clusters of
    spreads 1 to 0.03: the centred covariances keep float32 accuracy relative to each cluster's own
    scale, where E[x x^T] - mu mu^T would lose it (cancellation of order (100 / 0.03)^2)."""
    rng = np.random.default_rng(7)
    d, k, p = 12, 4, 400
    centres = rng.normal(size=(k, d)) * 2.0 + 100.0
    spreads = np.array([1.0, 0.3, 0.1, 0.03])
    labels = rng.integers(0, k, size=p)
    pts = centres[labels] + rng.normal(size=(p, d)) * spreads[labels][:, None]
    x = jnp.asarray(pts, jnp.float32)
    g0 = _init(x, jnp.asarray(labels), k)
    g1, ll = jax.jit(gmm.em_step)(g0, x)
    ref, ref_hist = npref.gmm_update(pts, dict(to_np(g0), N=p), 1, early_stop=False)
    np.testing.assert_allclose(ll, ref_hist[0], rtol=1e-4)
    np.testing.assert_allclose(g1.mu, ref["mu"], rtol=1e-5)
    for c in range(k):  # each cluster's covariance relative to its own scale
        scale = np.max(np.abs(ref["sigma"][c]))
        np.testing.assert_allclose(g1.sigma[c], ref["sigma"][c], atol=1e-4 * scale)
    assert np.all(np.linalg.eigvalsh(np.asarray(g1.sigma, np.float64)) > 0)


_fit_stop = jax.jit(lambda x, g0: gmm.fit(x, g0, 40, early_stop=True))


def _reference_stop(hist, max_iters):
    """M-steps the reference's rule keeps, given the log-likelihoods before each M-step."""
    prev = -np.inf
    for i, ll in enumerate(hist[:max_iters]):
        if ll < prev or abs(ll - prev) < 1e-5 * prev:
            return i
        prev = ll
    return max_iters


def test_early_stop_follows_the_reference_rule():
    """EM with the reference's stop (the log-likelihood fell, or changed by less than 1e-5 of a
    positive value). (1) The stopping point and the mixture equal those of the fixed-length EM's
    history cut by the rule (same float32 arithmetic, so exact), on tight clusters (positive
    log-likelihood: the tolerance test fires) and wide ones; (2) on a well-conditioned case the
    float64 NumPy EM with the same rule stops at the same iteration with the same mixture; (3)
    under vmap every data set stops at its own iteration."""
    fixed_fit = jax.jit(lambda x, g0, n: gmm.fit(x, g0, n), static_argnums=2)
    xs, g0s, stops = [], [], []
    for seed, scale in ((40, 0.01), (41, 0.02), (42, 1.0), (43, 0.01)):
        pts, assign = blobs(seed)
        x = jnp.asarray(pts * scale, jnp.float32)
        g0 = _init(x, jnp.asarray(assign), K)
        _, full_hist = fixed_fit(x, g0, 40)
        n = _reference_stop(np.asarray(full_hist), 40)
        g, hist = _fit_stop(x, g0)
        hist = np.asarray(hist)
        computed = min(n + 1, 40)  # E-steps run: the kept M-steps, plus the one that stopped
        np.testing.assert_array_equal(hist[:computed], np.asarray(full_hist)[:computed])
        assert np.all(hist[n:] == hist[min(n, 39)])  # after the stop: the last value repeated
        want = fixed_fit(x, g0, n)[0] if n > 0 else g0
        for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(want)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        xs.append(x), g0s.append(g0), stops.append(n)
    assert stops[0] < 40 and stops[1] < 40 and stops[3] < 40, stops  # tight clusters: it fired
    # (2) float64 NumPy with the same rule, seed 40 (converges cleanly: no rounding-level decrease)
    pts, assign = blobs(40)
    ref, ref_hist = npref.gmm_update(pts * 0.01, dict(to_np(g0s[0]), N=P), 40, early_stop=True)
    assert len(ref_hist) - 1 == stops[0], (len(ref_hist), stops[0])
    g = _fit_stop(xs[0], g0s[0])[0]
    np.testing.assert_allclose(g.mu, ref["mu"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(g.sigma, ref["sigma"], rtol=1e-2, atol=1e-8)
    # (3) vmap: members stop at different iterations, each equal to its own run
    xb, gb = jnp.stack(xs), jax.tree.map(lambda *a: jnp.stack(a), *g0s)
    batched = jax.jit(jax.vmap(lambda x, g0: gmm.fit(x, g0, 40, early_stop=True)))(xb, gb)
    assert len(set(stops)) > 1, stops
    for i in range(len(xs)):
        single = _fit_stop(xs[i], g0s[i])
        for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(batched)):
            np.testing.assert_allclose(np.asarray(b[i]), np.asarray(a), rtol=1e-4, atol=1e-8)


def test_em_on_dimensions_of_very_different_scales_follows_float64():
    """Dimensions of scales 0.01 to 100 with a common offset (as a robot's transitions: positions,
    velocities, actions): float32 EM must follow the float64 NumPy EM. Run on the raw points, the
    float32 rounding guard (10 eps trace(Sigma) on the diagonal, trace set by the largest scale)
    swamps the smallest dimension's variance and the log-likelihood stays far below float64's
    (-4353 against -2807 here); ``fit(standardize=True)`` iterates on standardised points and does
    not. The standardised EM equals the raw one where the raw one is accurate (the blobs)."""
    rng = np.random.default_rng(6)
    p, k, d = 400, 3, 5
    scales = np.array([0.01, 0.1, 1.0, 10.0, 100.0])
    lab = rng.integers(0, k, p)
    centres = rng.normal(size=(k, d)) * 3
    a = rng.normal(size=(k, d, d)) * 0.4 + np.eye(d)
    pts = (centres[lab] + np.einsum("nij,nj->ni", a[lab], rng.normal(size=(p, d)))) * scales + 50 * scales
    x = jnp.asarray(pts, jnp.float32)
    g0 = _init(x, jnp.asarray(rng.integers(0, k, p)), k)
    g, hist = jax.jit(lambda x, g0: gmm.fit(x, g0, 30, standardize=True))(x, g0)
    _, raw_hist = jax.jit(lambda x, g0: gmm.fit(x, g0, 30))(x, g0)
    ref, ref_hist = npref.gmm_update(pts, dict(to_np(g0), N=p), 30, early_stop=False)
    assert float(raw_hist[-1]) < ref_hist[-1] - 1000.0  # the raw-point float32 EM falls short
    pts_b, assign_b = blobs(1)
    xb = jnp.asarray(pts_b, jnp.float32)
    gb0 = _init(xb, jnp.asarray(assign_b), K)
    for a, b in zip(jax.tree.leaves(gmm.fit(xb, gb0, ITERS, standardize=True)),
                    jax.tree.leaves(gmm.fit(xb, gb0, ITERS))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-3)
    # (EM passes a saddle around iteration 17 where rounding shifts the path by an iteration)
    np.testing.assert_allclose(np.asarray(hist), ref_hist, rtol=2e-2)
    np.testing.assert_allclose(np.asarray(hist)[-1], ref_hist[-1], rtol=3e-3)
    np.testing.assert_allclose(np.asarray(g.mu) / scales, ref["mu"] / scales, atol=2e-2)
    sd = np.sqrt(np.einsum("kii->ki", ref["sigma"]))
    np.testing.assert_allclose(np.einsum("kii->ki", np.asarray(g.sigma)) / sd ** 2, np.ones_like(sd), rtol=3e-2)
    np.testing.assert_allclose(float(_loglik(g, x)), float(npref.gmm_update(pts, ref, 1, early_stop=False)[1][0]),
                               rtol=3e-3)


def test_log_joint_matches_scipy_far_tight_clusters():
    """log N(x | mu_k, Sigma_k) + log mass_k against SciPy in float64, on random mixtures whose
    clusters lie far from the mixture's mean relative to their own spread (offsets of 10, spreads
    down to 1e-3) and far from the origin (1000): the one-product form L^-1 (x - c) - L^-1 (mu - c),
    c the mixture's mean, keeps float32 accuracy (with c = 0 the two terms reach 1e6 and it fails)."""
    from scipy.stats import multivariate_normal
    rng = np.random.default_rng(11)
    d, k, p = 9, 4, 200
    for _ in range(3):
        mu = rng.normal(size=(k, d)) * 10.0 + 1000.0
        spreads = np.array([1.0, 0.1, 0.01, 1e-3])
        a = rng.normal(size=(k, d, d)) / np.sqrt(d)
        sigma = np.einsum("kij,klj->kil", a, a) * spreads[:, None, None] ** 2 + 1e-6 * np.eye(d)
        logmass = np.log(rng.dirichlet(np.ones(k)))
        labels = rng.integers(0, k, size=p)
        chol = np.linalg.cholesky(sigma)
        pts = mu[labels] + np.einsum("nij,nj->ni", chol[labels], rng.normal(size=(p, d)))
        # the reference sees the float32 inputs themselves (at 1000 their rounding is 6e-5)
        mu, sigma, logmass, pts = (np.asarray(np.float32(v), np.float64) for v in (mu, sigma, logmass, pts))
        g = gmm.GMM(jnp.asarray(mu, jnp.float32), jnp.asarray(sigma, jnp.float32),
                    jnp.asarray(logmass, jnp.float32))
        got = np.asarray(jax.jit(gmm.log_joint)(g, jnp.asarray(pts, jnp.float32)), np.float64)
        ref = np.stack([multivariate_normal(mu[c], sigma[c]).logpdf(pts) + logmass[c] for c in range(k)], 1)
        own = ref[np.arange(p), labels]  # each point under its own cluster: log-density up to about 60
        np.testing.assert_allclose(got[np.arange(p), labels], own, atol=2e-2, rtol=1e-4)
        # under the other clusters: -1e3 to -1e12; relative accuracy
        np.testing.assert_allclose(got, ref, rtol=2e-4, atol=2e-2)
