"""IOC (paper Eq. 3): log q vs SciPy, closed-form partition function, stability, archive, update."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import multivariate_normal

from s3g_jax.reward import cost_net as C
from s3g_jax.reward import ioc
from s3g_jax.types import LinearGaussianPolicy


def _random_proposals(key, P, T, dU, dX):
    k1, k2, k3 = jax.random.split(key, 3)
    K = jax.random.normal(k1, (P, T, dU, dX)) * 0.5
    k = jax.random.normal(k2, (P, T, dU))
    A = jax.random.normal(k3, (P, T, dU, dU)) * 0.5
    cov = A @ jnp.swapaxes(A, -1, -2) + 0.5 * jnp.eye(dU)
    return LinearGaussianPolicy(K, k, cov)


def test_trajectory_log_density_matches_scipy_mixture_with_padding():
    P, T, dU, dX, N = 4, 3, 2, 3, 6
    props = _random_proposals(jax.random.key(0), P, T, dU, dX)
    counts = jnp.array([5.0, 0.0, 10.0, 0.0])
    # padding entries hold garbage: they must not matter
    props = LinearGaussianPolicy(props.K.at[1].set(jnp.nan), props.k.at[3].set(jnp.nan),
                                 props.cov.at[1].set(0.0).at[3].set(jnp.nan))
    x = jax.random.normal(jax.random.key(1), (N, T, dX))
    u = jax.random.normal(jax.random.key(2), (N, T, dU))
    got = ioc.trajectory_log_density(x, u, props, counts)
    assert bool(jnp.all(jnp.isfinite(got)))

    K, k, cov, xn, un = (np.asarray(a, np.float64) for a in (props.K, props.k, props.cov, x, u))
    w = np.asarray(counts) / np.asarray(counts).sum()
    for n in range(N):
        dens = 0.0
        for p in range(P):
            if w[p] == 0:
                continue
            lp = sum(multivariate_normal(K[p, t] @ xn[n, t] + k[p, t], cov[p, t]).logpdf(un[n, t])
                     for t in range(T))
            dens += w[p] * np.exp(lp)
        np.testing.assert_allclose(got[n], np.log(dens), rtol=1e-5, atol=1e-4)

    # jit and vmap (e.g. over conditions) equal the plain call; gradients are NaN-free
    np.testing.assert_allclose(jax.jit(ioc.trajectory_log_density)(x, u, props, counts), got,
                               atol=1e-5)
    vm = jax.vmap(ioc.trajectory_log_density, in_axes=(0, 0, None, None))(
        jnp.stack([x, x]), jnp.stack([u, 2 * u]), props, counts)
    np.testing.assert_allclose(vm[1], ioc.trajectory_log_density(x, 2 * u, props, counts),
                               atol=1e-5)
    g = jax.grad(lambda uu: ioc.trajectory_log_density(x, uu, props, counts).sum())(u)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_log_partition_stable_for_huge_costs():
    costs = jnp.array([1e4, 1e4 + 1.0, 5e4], jnp.float32)
    log_q = jnp.array([-2e3, -2e3, 100.0], jnp.float32)
    v = ioc.log_partition(costs, log_q)
    a = -np.asarray(costs, np.float64) - np.asarray(log_q, np.float64)
    ref = a.max() + np.log(np.exp(a - a.max()).sum()) - np.log(3)
    assert np.isfinite(float(v))
    np.testing.assert_allclose(v, ref, rtol=1e-6)
    # very negative costs too (exp would overflow)
    v2 = ioc.log_partition(-costs, jnp.zeros(3))
    np.testing.assert_allclose(v2, 5e4 - np.log(3), rtol=1e-6)
    g = jax.grad(ioc.log_partition)(costs, log_q)
    assert bool(jnp.all(jnp.isfinite(g)))
    np.testing.assert_allclose(jax.jit(ioc.log_partition)(costs, log_q), v)
    vm = jax.vmap(ioc.log_partition)(jnp.stack([costs, costs + 1]), jnp.stack([log_q, log_q]))
    np.testing.assert_allclose(vm, [v, v - 1.0], rtol=1e-6)


def test_loss_equals_exact_nll_closed_form_partition():
    """One step, tau = u in R^d, C(u) = 0.5 (u - a)^T Q (u - a): Z = (2 pi)^{d/2} det(Q)^{-1/2}."""
    d, Ns, Nd = 3, 200_000, 2_000
    rng = np.random.default_rng(0)
    B = rng.normal(size=(d, d))
    Q = B @ B.T + d * np.eye(d)
    a = rng.normal(size=d)
    # proposal q = N(m, S), wider than exp(-C) ∝ N(a, Q^-1)
    m = a + 0.3 * rng.normal(size=d)
    S = 2.0 * np.linalg.inv(Q) + 0.1 * np.eye(d)
    samples = rng.multivariate_normal(m, S, size=Ns)
    demos = rng.multivariate_normal(a, np.linalg.inv(Q), size=Nd)

    # log q through trajectory_log_density (T = 1, dX = 1, K = 0)
    props = LinearGaussianPolicy(jnp.zeros((1, 1, d, 1)), jnp.asarray(m[None, None], jnp.float32),
                                 jnp.asarray(S[None, None], jnp.float32))
    log_q = ioc.trajectory_log_density(jnp.zeros((Ns, 1, 1)), jnp.asarray(samples[:, None],
                                                                          jnp.float32),
                                       props, jnp.ones(1))
    np.testing.assert_allclose(log_q[:5], multivariate_normal(m, S).logpdf(samples[:5]), rtol=1e-4)

    Qj = jnp.asarray(Q, jnp.float32)
    samples_j, demos_j = jnp.asarray(samples, jnp.float32), jnp.asarray(demos, jnp.float32)

    def cost(aa, u):
        r = u - aa
        return 0.5 * jnp.einsum("ni,ij,nj->n", r, Qj, r)

    def L(aa):
        return ioc.loss(cost(aa, demos_j), cost(aa, samples_j), log_q)

    aj = jnp.asarray(a, jnp.float32)
    log_Z = 0.5 * d * np.log(2 * np.pi) - 0.5 * np.linalg.slogdet(Q)[1]
    exact = float(np.mean(0.5 * np.einsum("ni,ij,nj->n", demos - a, Q, demos - a))) + log_Z
    # Monte Carlo error of log Z-hat: std of the weights / (mean sqrt(Ns)) ~ 1e-3 here
    np.testing.assert_allclose(float(L(aj)), exact, atol=0.02)
    # the estimated partition function alone
    lz = ioc.log_partition(cost(aj, samples_j), log_q)
    np.testing.assert_allclose(float(lz), log_Z, atol=0.02)

    # gradient w.r.t. a equals a finite difference of the loss (same samples) ...
    g = np.asarray(jax.grad(L)(aj))
    eps = 1e-2
    fd = np.array([(float(L(aj + eps * e)) - float(L(aj - eps * e))) / (2 * eps)
                   for e in jnp.eye(d)])
    np.testing.assert_allclose(g, fd, rtol=0.02, atol=0.02)
    # ... and the exact NLL gradient: d/da [mean C(demos)] (d log Z / da = 0)
    exact_g = -Q @ (demos.mean(0) - a)
    np.testing.assert_allclose(g, exact_g, atol=0.1)


def test_monotonic_regularizer_matches_loop():
    rng = np.random.default_rng(1)
    cq = rng.normal(size=(3, 7)).astype(np.float32) * 2
    ref = 0.0
    for dd in range(3):
        for t in range(1, 6):
            ref += 0.5 * max(0.0, cq[dd, t + 1] - cq[dd, t] + 1.0) ** 2
    np.testing.assert_allclose(ioc.monotonic_regularizer(jnp.asarray(cq)), ref, rtol=1e-5)
    np.testing.assert_allclose(jax.jit(ioc.monotonic_regularizer)(cq), ref, rtol=1e-5)
    # strictly decreasing by >= 1 per step: no penalty
    assert float(ioc.monotonic_regularizer(-2.0 * jnp.arange(7.0)[None])) == 0.0
    vm = jax.vmap(ioc.monotonic_regularizer)(jnp.stack([cq, cq]))
    np.testing.assert_allclose(vm, [ref, ref], rtol=1e-5)


def test_archive_append_ring_buffer():
    T, dO, dU, dX = 3, 2, 1, 2
    arc = ioc.empty_archive(5, jnp.zeros((T, dO)), jnp.zeros((T, dU)), jnp.zeros((T, dX)))
    assert arc.valid.shape == (5,) and not bool(arc.valid.any())
    append = jax.jit(ioc.append)
    for i in range(3):
        n = 2
        vals = jnp.arange(i * n, (i + 1) * n, dtype=jnp.float32)
        arc = append(arc, vals[:, None, None] * jnp.ones((n, T, dO)),
                     vals[:, None, None] * jnp.ones((n, T, dU)),
                     vals[:, None, None] * jnp.ones((n, T, dX)), vals)
    # 6 appended into 5 slots: slot 0 overwritten by trajectory 5
    np.testing.assert_array_equal(arc.log_q, [5, 1, 2, 3, 4])
    np.testing.assert_array_equal(arc.u[:, 0, 0], [5, 1, 2, 3, 4])
    assert int(arc.count) == 6 and bool(arc.valid.all())


def _toy_archives(key, T, dO, dU, cap_d, cap_s, nd, ns, poison=True):
    """Demos concentrated near 0, samples broad; log q exact for both; invalid slots NaN."""
    kd, ks, ku = jax.random.split(key, 3)
    sd_demo, sd_samp = 0.1, 1.0
    demo_o = sd_demo * jax.random.normal(kd, (nd, T, dO))
    samp_o = sd_samp * jax.random.normal(ks, (ns, T, dO))
    demo_u = 0.1 * jax.random.normal(ku, (nd, T, dU))
    samp_u = 0.1 * jax.random.normal(ku, (ns, T, dU))

    def gauss_logpdf(z, sd):
        return jnp.sum(-0.5 * (z / sd) ** 2 - jnp.log(sd) - 0.5 * np.log(2 * np.pi), axis=(1, 2))

    # q = 50/50 mixture of the two generating distributions (observations only; u cancels)
    def log_q(o):
        return jnp.logaddexp(gauss_logpdf(o, sd_demo), gauss_logpdf(o, sd_samp)) - np.log(2.0)

    def make(cap, o, u):
        fill = jnp.nan if poison else 0.0
        arc = ioc.empty_archive(cap, o[0], u[0], o[0])
        arc = arc._replace(obs=jnp.full_like(arc.obs, fill), u=jnp.full_like(arc.u, fill),
                           x=jnp.full_like(arc.x, fill), log_q=jnp.full_like(arc.log_q, fill))
        return ioc.append(arc, o, u, o, log_q(o))

    return make(cap_d, demo_o, demo_u), make(cap_s, samp_o, samp_u)


def _full_loss(params, fns, demos, samples, mono_weight):
    v, s = demos.valid, samples.valid
    d = ioc.IOCBatch(demos.obs[v], demos.u[v], demos.log_q[v])
    sb = ioc.IOCBatch(samples.obs[s], samples.u[s], samples.log_q[s])
    return float(ioc.ioc_loss(params, fns, d, sb, mono_weight))


def test_ioc_update_decreases_loss_and_ignores_invalid_entries():
    T, dO, dU = 4, 2, 1
    demos, samples = _toy_archives(jax.random.key(0), T, dO, dU, cap_d=12, cap_s=40, nd=8, ns=30)
    mod = C.CostNet(wu=(0.01,), hidden=(16, 16), feature_dim=8, init_std=0.3)
    params = C.init_cost(mod, jax.random.key(1), jnp.zeros(dO), jnp.zeros(dU))
    fns = C.make_cost_fns(mod)
    opt = ioc.default_optimizer(1e-2)
    mono = 0.0
    before = _full_loss(params, fns, demos, samples, mono)
    run = jax.jit(functools.partial(ioc.ioc_update, optimizer=opt, cost_fns=fns, num_steps=150,
                                    demo_batch_size=5, sample_batch_size=5, mono_weight=mono))
    new, _, metrics = run(params, opt.init(params), demos=demos, samples=samples,
                          key=jax.random.key(2))
    assert metrics["loss"].shape == (150,)
    assert all(bool(jnp.all(jnp.isfinite(m))) for m in jax.tree.leaves(metrics))
    assert all(bool(jnp.all(jnp.isfinite(l))) for l in jax.tree.leaves(new))
    after = _full_loss(new, fns, demos, samples, mono)
    assert after < before - 0.5, (before, after)
    # demos now cheaper than samples
    tc = jax.vmap(fns.trajectory_cost, in_axes=(None, 0, 0))
    dc = tc(new, demos.obs[demos.valid], demos.u[demos.valid]).mean()
    sc = tc(new, samples.obs[samples.valid], samples.u[samples.valid]).mean()
    assert float(dc) < float(sc)

    # the same ioc_loss on a batch equals its definition
    d = ioc.IOCBatch(demos.obs[:3], demos.u[:3], demos.log_q[:3])
    s = ioc.IOCBatch(samples.obs[:4], samples.u[:4], samples.log_q[:4])
    dcs, scs = tc(new, d.obs, d.u), tc(new, s.obs, s.u)
    cq = jax.vmap(fns.quadratic_parts, in_axes=(None, 0))(new, d.obs)
    expected = (ioc.loss(dcs, jnp.concatenate([dcs, scs]), jnp.concatenate([d.log_q, s.log_q]))
                + 100.0 * ioc.monotonic_regularizer(cq))
    np.testing.assert_allclose(ioc.ioc_loss(new, fns, d, s), expected, rtol=1e-5)


def test_sample_indices_never_draw_invalid():
    valid = jnp.zeros(50, bool).at[jnp.array([3, 17, 49])].set(True)
    idx = jax.jit(ioc.sample_indices, static_argnums=2)(jax.random.key(0), valid, 2000)
    assert set(np.unique(np.asarray(idx)).tolist()) == {3, 17, 49}


def test_refresh_log_q():
    T, dU, dX = 3, 2, 2
    props = _random_proposals(jax.random.key(3), 2, T, dU, dX)
    x = jax.random.normal(jax.random.key(4), (4, T, dX))
    u = jax.random.normal(jax.random.key(5), (4, T, dU))
    arc = ioc.empty_archive(6, x[0], u[0], x[0])
    arc = arc._replace(x=arc.x.at[4:].set(jnp.nan))
    arc = ioc.append(arc, x, u, x)
    arc = ioc.refresh_log_q(arc, props, jnp.array([1.0, 3.0]))
    np.testing.assert_allclose(arc.log_q[:4],
                               ioc.trajectory_log_density(x, u, props, jnp.array([1.0, 3.0])),
                               atol=1e-5)
    np.testing.assert_array_equal(arc.log_q[4:], 0.0)
