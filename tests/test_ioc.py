"""IOC (paper Eq. 3): log q vs SciPy, closed-form partition function, stability, archive, update."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import multivariate_normal

from s3g_jax.reward import cost_net as C
from s3g_jax.reward import ioc
from s3g_jax.types import LinearGaussianPolicy


def _randn(seed, shape):
    """Test data from NumPy (cheaper than compiling a JAX random op per call)."""
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)


def _random_proposals(seed, P, T, dU, dX):
    K = _randn(seed, (P, T, dU, dX)) * 0.5
    k = _randn(seed + 100, (P, T, dU))
    A = _randn(seed + 200, (P, T, dU, dU)) * 0.5
    cov = A @ jnp.swapaxes(A, -1, -2) + 0.5 * jnp.eye(dU)
    return LinearGaussianPolicy(K, k, cov)


def test_trajectory_log_density_matches_scipy_mixture_with_padding():
    P, T, dU, dX, N = 4, 3, 2, 3, 6
    props = _random_proposals(0, P, T, dU, dX)
    counts = jnp.array([5.0, 0.0, 10.0, 0.0])
    # padding entries hold garbage: they must not matter
    props = LinearGaussianPolicy(props.K.at[1].set(jnp.nan), props.k.at[3].set(jnp.nan),
                                 props.cov.at[1].set(0.0).at[3].set(jnp.nan))
    x = _randn(1, (N, T, dX))
    u = _randn(2, (N, T, dU))
    tld = jax.jit(ioc.trajectory_log_density)
    got = tld(x, u, props, counts)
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

    # vmap (e.g. over conditions) equals per-condition calls; gradients are NaN-free
    vm = jax.jit(jax.vmap(ioc.trajectory_log_density, in_axes=(0, 0, None, None)))(
        jnp.stack([x, x]), jnp.stack([u, 2 * u]), props, counts)
    np.testing.assert_allclose(vm[0], got, atol=1e-5)
    np.testing.assert_allclose(vm[1], tld(x, 2 * u, props, counts), atol=1e-5)
    g = jax.jit(jax.grad(lambda uu: ioc.trajectory_log_density(x, uu, props, counts).sum()))(u)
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


def test_partition_diagnostics_match_numpy():
    rng = np.random.default_rng(7)
    for scale in (1.0, 30.0, 1e3):  # from even weights to one trajectory carrying them all
        costs = jnp.asarray(rng.normal(size=12) * scale, jnp.float32)
        log_q = jnp.asarray(rng.normal(size=12) * scale, jnp.float32)
        ess, share = ioc.partition_diagnostics(costs, log_q, 4)
        a = -np.asarray(costs, np.float64) - np.asarray(log_q, np.float64)
        w = np.exp(a - a.max())
        np.testing.assert_allclose(ess, w.sum() ** 2 / np.sum(w ** 2), rtol=1e-4)
        np.testing.assert_allclose(share, w[:4].sum() / w.sum(), rtol=1e-4, atol=1e-7)
        assert 1.0 - 1e-5 <= float(ess) <= 12.0 + 1e-4
    # equal weights: ess = Ns, the demos' share their fraction; no demos: share 0
    ess, share = ioc.partition_diagnostics(jnp.ones(8), jnp.zeros(8), 2)
    np.testing.assert_allclose([ess, share], [8.0, 0.25], rtol=1e-6)
    assert float(ioc.partition_diagnostics(jnp.ones(8), jnp.zeros(8), 0)[1]) == 0.0
    with pytest.raises(ValueError, match="num_demos"):
        ioc.partition_diagnostics(jnp.ones(3), jnp.zeros(3), 4)
    # jit and vmap equal the direct call
    c2 = jnp.stack([jnp.arange(5.0), -jnp.arange(5.0)])
    vm = jax.jit(jax.vmap(lambda c: ioc.partition_diagnostics(c, jnp.zeros(5), 2)))(c2)
    for i in range(2):
        one = ioc.partition_diagnostics(c2[i], jnp.zeros(5), 2)
        np.testing.assert_allclose([vm[0][i], vm[1][i]], one, rtol=1e-6)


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
    log_q = jax.jit(ioc.trajectory_log_density)(jnp.zeros((Ns, 1, 1)), jnp.asarray(samples[:, None],
                                                                          jnp.float32),
                                       props, jnp.ones(1))
    np.testing.assert_allclose(log_q[:5], multivariate_normal(m, S).logpdf(samples[:5]), rtol=1e-4)

    Qj = jnp.asarray(Q, jnp.float32)
    samples_j, demos_j = jnp.asarray(samples, jnp.float32), jnp.asarray(demos, jnp.float32)

    def cost(aa, u):
        r = u - aa
        return 0.5 * jnp.einsum("ni,ij,nj->n", r, Qj, r)

    @jax.jit
    def L(aa):
        return ioc.loss(cost(aa, demos_j), cost(aa, samples_j), log_q)

    aj = jnp.asarray(a, jnp.float32)
    log_Z = 0.5 * d * np.log(2 * np.pi) - 0.5 * np.linalg.slogdet(Q)[1]
    exact = float(np.mean(0.5 * np.einsum("ni,ij,nj->n", demos - a, Q, demos - a))) + log_Z
    # Monte Carlo error of log Z-hat: std of the weights / (mean sqrt(Ns)) ~ 1e-3 here
    np.testing.assert_allclose(float(L(aj)), exact, atol=0.02)
    # the estimated partition function alone
    lz = jax.jit(ioc.log_partition)(cost(aj, samples_j), log_q)
    np.testing.assert_allclose(float(lz), log_Z, atol=0.02)

    # gradient w.r.t. a equals a finite difference of the loss (same samples) ...
    g = np.asarray(jax.jit(jax.grad(L))(aj))
    eps = 1e-2
    fd = np.array([(float(L(aj + eps * e)) - float(L(aj - eps * e))) / (2 * eps)
                   for e in jnp.eye(d)])
    np.testing.assert_allclose(g, fd, rtol=0.02, atol=0.02)
    # ... and the exact NLL gradient: d/da [mean C(demos)] (d log Z / da = 0)
    exact_g = -Q @ (demos.mean(0) - a)
    np.testing.assert_allclose(g, exact_g, atol=0.1)


def _mono_loop(cq, margin=1.0):
    """The monotonic regulariser by explicit loops over demos and steps t = 1..T-2."""
    return sum(0.5 * max(0.0, cq[d, t + 1] - cq[d, t] + margin) ** 2
               for d in range(cq.shape[0]) for t in range(1, cq.shape[1] - 1))


def test_monotonic_regularizer_matches_loop():
    rng = np.random.default_rng(1)
    cq = rng.normal(size=(3, 7)).astype(np.float32) * 2
    ref = _mono_loop(cq)
    np.testing.assert_allclose(ioc.monotonic_regularizer(jnp.asarray(cq)), ref, rtol=1e-5)
    np.testing.assert_allclose(jax.jit(ioc.monotonic_regularizer)(cq), ref, rtol=1e-5)
    # strictly decreasing by >= 1 per step: no penalty
    assert float(ioc.monotonic_regularizer(-2.0 * jnp.arange(7.0)[None])) == 0.0
    vm = jax.vmap(ioc.monotonic_regularizer)(jnp.stack([cq, cq]))
    np.testing.assert_allclose(vm, [ref, ref], rtol=1e-5)
    # another margin, by the same loop; a fall of >= margin per step is free
    for margin in (0.1, -0.5):
        np.testing.assert_allclose(ioc.monotonic_regularizer(jnp.asarray(cq), margin), _mono_loop(cq, margin),
                                   rtol=1e-5)
    assert float(ioc.monotonic_regularizer(-0.125 * jnp.arange(7.0)[None], 0.125)) == 0.0
    assert float(ioc.monotonic_regularizer(-0.125 * jnp.arange(7.0)[None])) > 0.0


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
    # one archive per condition: vmap equals separate appends
    two = jax.tree.map(lambda a: jnp.stack([a, a]), arc)
    new_u = jnp.stack([jnp.full((1, T, dU), 7.0), jnp.full((1, T, dU), 8.0)])
    out = jax.jit(jax.vmap(ioc.append))(two, new_u.repeat(2, -1), new_u, new_u.repeat(2, -1),
                                        jnp.array([[7.0], [8.0]]))
    single = append(arc, new_u[1].repeat(2, -1), new_u[1], new_u[1].repeat(2, -1), jnp.array([8.0]))
    np.testing.assert_array_equal(out.log_q[1], single.log_q)
    np.testing.assert_array_equal(out.log_q[0], [5, 7, 2, 3, 4])


def _toy_archives(seed, T, dO, dU, cap_d, cap_s, nd, ns):
    """Demos concentrated near 0, samples broad; log q exact for both; invalid slots NaN."""
    sd_demo, sd_samp = 0.1, 1.0
    demo_o = sd_demo * _randn(seed, (nd, T, dO))
    samp_o = sd_samp * _randn(seed + 1, (ns, T, dO))
    demo_u = 0.1 * _randn(seed + 2, (nd, T, dU))
    samp_u = 0.1 * _randn(seed + 3, (ns, T, dU))

    def gauss_logpdf(z, sd):
        return jnp.sum(-0.5 * (z / sd) ** 2 - jnp.log(sd) - 0.5 * np.log(2 * np.pi), axis=(1, 2))

    # q = 50/50 mixture of the two generating distributions (observations only; u cancels)
    def log_q(o):
        return jnp.logaddexp(gauss_logpdf(o, sd_demo), gauss_logpdf(o, sd_samp)) - np.log(2.0)

    @functools.partial(jax.jit, static_argnums=0)
    def make(cap, o, u):
        fill = jnp.nan
        arc = ioc.empty_archive(cap, o[0], u[0], o[0])
        arc = arc._replace(obs=jnp.full_like(arc.obs, fill), u=jnp.full_like(arc.u, fill),
                           x=jnp.full_like(arc.x, fill), log_q=jnp.full_like(arc.log_q, fill))
        return ioc.append(arc, o, u, o, log_q(o))

    return make(cap_d, demo_o, demo_u), make(cap_s, samp_o, samp_u)


def _valid_batch(arc):
    v = np.flatnonzero(np.asarray(arc.valid))
    return ioc.IOCBatch(arc.obs[v], arc.u[v], arc.log_q[v])


_T, _DO, _DU = 4, 2, 1
_MOD = C.CostNet(wu=(0.01,), hidden=(16, 16), feature_dim=8, init_std=0.3)
_FNS = C.make_cost_fns(_MOD)


def _toy_problem():
    demos, samples = _toy_archives(0, _T, _DO, _DU, 12, 40, 8, 30)
    params = jax.jit(_MOD.init)(jax.random.key(1), jnp.zeros(_DO), jnp.zeros(_DU))
    return demos, samples, params


@jax.jit
def _evaluate(params, d, s, mono_weight, mono_margin=1.0):
    """ioc_loss on full batches, plus the pieces an independent assembly needs."""
    tc = jax.vmap(_FNS.trajectory_cost, in_axes=(None, 0, 0))
    cq = jax.vmap(_FNS.quadratic_parts, in_axes=(None, 0))(params, d.obs)
    return (ioc.ioc_loss(params, _FNS, d, s, mono_weight, mono_margin), tc(params, d.obs, d.u),
            tc(params, s.obs, s.u), cq)


def test_ioc_update_decreases_loss_and_ignores_invalid_entries():
    demos, samples, params = _toy_problem()
    dv, sv = _valid_batch(demos), _valid_batch(samples)
    opt = ioc.default_optimizer(1e-2)
    before = float(_evaluate(params, dv, sv, 0.0)[0])
    run = jax.jit(functools.partial(ioc.ioc_update, optimizer=opt, cost_fns=_FNS, num_steps=150,
                                    demo_batch_size=5, sample_batch_size=5, mono_weight=0.0))
    new, _, metrics = run(params, opt.init(params), demos=demos, samples=samples,
                          key=jax.random.key(2))
    assert metrics["loss"].shape == (150,)
    assert metrics["ess"].shape == (150,) and bool(jnp.all((metrics["ess"] >= 1 - 1e-5) & (metrics["ess"] <= 10 + 1e-4)))
    assert bool(jnp.all((metrics["demo_share"] >= 0) & (metrics["demo_share"] <= 1 + 1e-6)))
    assert all(bool(jnp.all(jnp.isfinite(m))) for m in jax.tree.leaves(metrics))
    assert all(bool(jnp.all(jnp.isfinite(l))) for l in jax.tree.leaves(new))
    after, dcs, scs, cq = (np.asarray(a, np.float64) for a in _evaluate(new, dv, sv, 100.0))
    after0 = float(_evaluate(new, dv, sv, 0.0)[0])
    assert after0 < before - 0.5, (before, after0)
    # demos now cheaper than samples
    assert dcs.mean() < scs.mean()
    # ioc_loss equals its definition (independent NumPy assembly), mono term included
    a = -np.concatenate([dcs, scs]) - np.concatenate([dv.log_q, sv.log_q])
    nll = dcs.mean() + a.max() + np.log(np.mean(np.exp(a - a.max())))
    np.testing.assert_allclose(after, nll + 100.0 * _mono_loop(cq), rtol=1e-5)
    np.testing.assert_allclose(after0, nll, rtol=1e-5)
    # the margin reaches the loss
    after_m = float(_evaluate(new, dv, sv, 100.0, 0.1)[0])
    np.testing.assert_allclose(after_m, nll + 100.0 * _mono_loop(cq, 0.1), rtol=1e-5)


def test_ioc_update_vmaps_over_seeds():
    demos, samples, params = _toy_problem()
    opt = ioc.default_optimizer()
    one = functools.partial(ioc.ioc_update, optimizer=opt, cost_fns=_FNS, num_steps=3,
                            demo_batch_size=2, sample_batch_size=3)
    keys = jax.random.split(jax.random.key(4), 2)
    run = lambda k: one(params, opt.init(params), demos=demos, samples=samples, key=k)
    _, _, vm = jax.jit(jax.vmap(run))(keys)
    _, _, single = jax.jit(run)(keys[1])
    np.testing.assert_allclose(vm["loss"][1], single["loss"], rtol=1e-5)
    assert bool(jnp.all(jnp.isfinite(vm["loss"])))
    # ioc_update hands its margin to the regulariser: a margin no step's fall can meet is
    # always penalised, one every step meets never is
    step = jax.jit(lambda m: one(params, opt.init(params), demos=demos, samples=samples, key=keys[0],
                                 mono_margin=m)[2]["mono"])
    assert bool(jnp.all(step(1e3) > 0)) and bool(jnp.all(step(-1e6) == 0))


def test_sample_indices_never_draw_invalid():
    valid = jnp.zeros(50, bool).at[jnp.array([3, 17, 49])].set(True)
    idx = jax.jit(ioc.sample_indices, static_argnums=2)(jax.random.key(0), valid, 2000)
    assert set(np.unique(np.asarray(idx)).tolist()) == {3, 17, 49}


def test_sample_indices_uniform_over_valid_entries():
    # Random validity masks (including a wrapped ring buffer's all-valid one): every valid
    # entry is drawn with frequency 1 / n_valid within binomial error, invalid ones never.
    rng = np.random.default_rng(3)
    draw = jax.jit(ioc.sample_indices, static_argnums=2)
    for trial, p_valid in enumerate([0.1, 0.5, 1.0]):
        valid = rng.random(40) < p_valid
        valid[rng.integers(40)] = True
        n = 200 * 40
        idx = np.asarray(draw(jax.random.key(trial), jnp.asarray(valid), (n // 8, 8)))
        assert idx.shape == (n // 8, 8)
        freq = np.bincount(idx.ravel(), minlength=40) / n
        assert np.all(freq[~valid] == 0.0)
        p = 1.0 / valid.sum()
        np.testing.assert_array_less(np.abs(freq[valid] - p), 5 * np.sqrt(p * (1 - p) / n) + 1e-12)


def test_draw_minibatches_shapes_and_validity():
    dv = jnp.zeros(10, bool).at[:4].set(True)
    sv = jnp.zeros(30, bool).at[5:9].set(True)
    di, si = jax.jit(ioc.draw_minibatches, static_argnums=(3, 4, 5))(jax.random.key(1), dv, sv, 7, 3, 2)
    assert di.shape == (7, 3) and si.shape == (7, 2)
    assert np.all(np.asarray(dv)[np.asarray(di)]) and np.all(np.asarray(sv)[np.asarray(si)])


def test_refresh_log_q():
    T, dU, dX = 3, 2, 2
    props = _random_proposals(3, 2, T, dU, dX)
    x = _randn(4, (4, T, dX))
    u = _randn(5, (4, T, dU))
    counts = jnp.array([1.0, 3.0])

    @jax.jit
    def build():
        arc = ioc.empty_archive(6, x[0], u[0], x[0])
        arc = arc._replace(x=arc.x.at[4:].set(jnp.nan))
        arc = ioc.append(arc, x, u, x)
        return ioc.refresh_log_q(arc, props, counts)

    arc = build()
    np.testing.assert_allclose(arc.log_q[:4],
                               jax.jit(ioc.trajectory_log_density)(x, u, props, counts), atol=1e-5)
    np.testing.assert_array_equal(arc.log_q[4:], 0.0)


@functools.partial(jax.jit, static_argnames=("num_new", "block_size"))
def _update_and_refresh(arc, props, counts, new, num_new, block_size=None):
    return (ioc.update_log_q(arc, props, counts, new, num_new, block_size),
            ioc.refresh_log_q(arc, props, counts))


def test_update_log_q_equals_full_recomputation():
    """Incremental log q after several appends (random proposals and counts, padding proposal
    slots holding NaN, a ring buffer that wraps, never-written slots holding NaN) equals
    refresh_log_q's full recomputation; demos with invalid entries likewise."""
    T, dU, dX, Pcap, Mp, n, cap = 3, 2, 3, 9, 2, 4, 10
    rng = np.random.default_rng(7)
    real = _random_proposals(11, Pcap, T, dU, dX)
    nan = jnp.full_like
    props = LinearGaussianPolicy(nan(real.K, jnp.nan), nan(real.k, jnp.nan), nan(real.cov, jnp.nan))
    counts = jnp.zeros(Pcap)

    def add(props, counts, slots):
        sl = jnp.asarray(slots)
        props = jax.tree.map(lambda buf, src: buf.at[sl].set(src[sl]), props, real)
        return props, counts.at[sl].set(jnp.asarray(rng.uniform(0.5, 20.0, len(slots)), jnp.float32))

    props, counts = add(props, counts, [0, 1])  # the "demo" proposals
    x0, u0 = _randn(20, (T, dX)), _randn(21, (T, dU))
    arc = ioc.empty_archive(cap, x0, u0, x0)
    arc = arc._replace(x=jnp.full_like(arc.x, jnp.nan), u=jnp.full_like(arc.u, jnp.nan))
    nd = 6
    demos = ioc.append(ioc.empty_archive(nd, x0, u0, x0), _randn(22, (nd, T, dX)), _randn(23, (nd, T, dU)),
                       _randn(22, (nd, T, dX)))
    demos = demos._replace(valid=demos.valid.at[jnp.array([1, 4])].set(False),
                           x=demos.x.at[4].set(jnp.nan))
    demos = ioc.refresh_log_q(demos, props, counts)  # under the first mixture
    for it in range(4):  # 16 trajectories into 10 slots: wraps in the third append
        slots = [2 + Mp * it, 3 + Mp * it] if it < 3 else [8, 20]  # slot 20: out of range, ignored
        props, counts = add(props, counts, [s for s in slots if s < Pcap])
        xs, us = _randn(30 + it, (n, T, dX)), _randn(40 + it, (n, T, dU))
        arc = ioc.append(arc, xs, us, xs)
        new = jnp.asarray(slots, jnp.int32)
        got, want = _update_and_refresh(arc, props, counts, new, n)
        assert all_finite_leaves(got.log_q)
        v = np.asarray(arc.valid)
        np.testing.assert_allclose(got.log_q[v], want.log_q[v], rtol=1e-5, atol=1e-4)
        np.testing.assert_array_equal(np.asarray(got.log_q)[~v], 0.0)
        arc = got
        # demos: incremental (no new demos), full (num_new = capacity), and in blocks of 4
        dgot, dwant = _update_and_refresh(demos, props, counts, new, 0)
        dfull, _ = _update_and_refresh(demos, props, counts, new, nd, block_size=4)
        dv = np.asarray(demos.valid)
        for d in (dgot, dfull):
            assert all_finite_leaves(d.log_q)
            np.testing.assert_allclose(d.log_q[dv], dwant.log_q[dv], rtol=1e-5, atol=1e-4)
            np.testing.assert_array_equal(np.asarray(d.log_q)[~dv], 0.0)
        demos = dgot
    assert int(arc.count) == 16 and bool(arc.valid.all())


def all_finite_leaves(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree.leaves(tree))


def test_mixture_log_sum_blocks():
    """mixture_log_sum = trajectory_log_density + log(total), in one block or several (with a
    remainder); padding proposals ignored."""
    T, dU, dX, P, N = 3, 2, 3, 4, 7
    props = _random_proposals(50, P, T, dU, dX)
    props = props._replace(cov=props.cov.at[2].set(jnp.nan))
    counts = jnp.array([2.0, 5.0, 0.0, 1.5])
    x, u = _randn(51, (N, T, dX)), _randn(52, (N, T, dU))
    f = jax.jit(ioc.mixture_log_sum, static_argnames="block_size")
    ref = jax.jit(ioc.trajectory_log_density)(x, u, props, counts) + jnp.log(jnp.sum(counts))
    for b in (None, 1, 3, 7, 100):
        np.testing.assert_allclose(f(x, u, props, counts, block_size=b), ref, rtol=1e-6, atol=1e-5)


def _two_pass_terms(params, fns, d, s, mono_weight):
    """The former ioc._ioc_terms: trajectory_cost, then quadratic_parts on the same demos."""
    tc = jax.vmap(fns.trajectory_cost, in_axes=(None, 0, 0))
    demo_costs = tc(params, d.obs, d.u)
    sample_costs = tc(params, s.obs, s.u)
    nll = ioc.loss(demo_costs, jnp.concatenate([demo_costs, sample_costs]),
                   jnp.concatenate([d.log_q, s.log_q]))
    cq = jax.vmap(fns.quadratic_parts, in_axes=(None, 0))(params, d.obs)
    return nll + mono_weight * ioc.monotonic_regularizer(cq)


def test_one_pass_loss_and_gradient_equal_two_passes():
    demos, samples, params = _toy_problem()
    dv, sv = _valid_batch(demos), _valid_batch(samples)
    # the cost's per-step parts from one pass
    steps, quad = jax.jit(_FNS.trajectory_parts)(params, dv.obs[0], dv.u[0])
    np.testing.assert_allclose(steps, jax.jit(_FNS.step_costs)(params, dv.obs[0], dv.u[0]), rtol=1e-6)
    np.testing.assert_allclose(quad, jax.jit(_FNS.quadratic_parts)(params, dv.obs[0]), rtol=1e-6)
    one = jax.jit(jax.value_and_grad(functools.partial(ioc.ioc_loss, cost_fns=_FNS, mono_weight=100.0)))
    two = jax.jit(jax.value_and_grad(functools.partial(_two_pass_terms, fns=_FNS, mono_weight=100.0)))
    (v1, g1), (v2, g2) = one(params, demos=dv, samples=sv), two(params, d=dv, s=sv)
    assert float(v1) > float(jax.jit(ioc.ioc_loss, static_argnums=(1, 4))(params, _FNS, dv, sv, 0.0)) + 1.0
    np.testing.assert_allclose(v1, v2, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6 * float(np.max(np.abs(b))))
