"""Local LG fit of a policy: exact recovery of linear policies, NIW posterior vs NumPy."""

import jax
import jax.numpy as jnp
import numpy as np

from s3g_jax.policy import linearize as L
from s3g_jax.policy import networks


def _randn(seed, shape):
    """Test data from NumPy (cheaper than compiling a JAX random op per call)."""
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)

T, dU, dX, N = 6, 2, 4, 12
lin = jax.jit(L.linearize, static_argnames="regularization")


def _linear_policy(seed):
    return _randn(seed, (T, dU, dX)), _randn(seed + 100, (T, dU))


def test_linearize_recovers_linear_policy():
    K, k = _linear_policy(0)
    x = _randn(1, (N, T, dX)) * 2 + 1
    u = jnp.einsum("tux,ntx->ntu", K, x) + k
    var = jnp.array([0.3, 0.7])
    fit = lin(x, u, var)
    np.testing.assert_allclose(fit.K, K, atol=2e-4)
    np.testing.assert_allclose(fit.k, k, atol=5e-4)
    np.testing.assert_allclose(fit.cov, jnp.broadcast_to(jnp.diag(var), (T, dU, dU)), atol=1e-4)
    # vmap (over conditions) equals per-condition calls
    fv = jax.jit(jax.vmap(L.linearize, in_axes=(0, 0, None)))(jnp.stack([x, x]),
                                                              jnp.stack([u, 2 * u]), var)
    np.testing.assert_allclose(fv.K[0], fit.K, atol=1e-5)
    np.testing.assert_allclose(fv.K[1], lin(x, 2 * u, var).K, atol=1e-5)


def test_linearize_noisy_matches_numpy_regression_and_niw_posterior():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(N, T, dX)).astype(np.float32)
    u = rng.normal(size=(N, T, dU)).astype(np.float32)
    var = np.array([0.1, 0.2], np.float32)
    D = dX + dU
    mu0 = rng.normal(size=(T, D)).astype(np.float32)
    B = rng.normal(size=(T, D, D)).astype(np.float32)
    Phi = (B @ B.transpose(0, 2, 1) + np.eye(D)).astype(np.float32)
    m = np.full((T,), 1.0, np.float32)
    n0 = np.full((T,), 2.0, np.float32)
    for prior in (None, L.NIWPrior(mu0, Phi, m, n0)):
        fit = lin(jnp.asarray(x), jnp.asarray(u), jnp.asarray(var), prior=prior,
                  regularization=0.0)
        for t in range(T):
            y = np.concatenate([x[:, t], u[:, t]], -1).astype(np.float64)
            mu = y.mean(0)
            E = (y - mu).T @ (y - mu) / N
            if prior is None:
                S = E
            else:
                d = (mu - mu0[t])[:, None]
                S = (N * E + Phi[t] + N * m[t] / (N + m[t]) * d @ d.T) / (N + n0[t])
            Kt = S[dX:, :dX] @ np.linalg.inv(S[:dX, :dX])
            kt = mu[dX:] - Kt @ mu[:dX]
            Ct = S[dX:, dX:] - Kt @ S[:dX, :dX] @ Kt.T + np.diag(var)
            np.testing.assert_allclose(fit.K[t], Kt, atol=1e-4)
            np.testing.assert_allclose(fit.k[t], kt, atol=1e-4)
            np.testing.assert_allclose(fit.cov[t], Ct, atol=1e-4)
    # a shared (time-invariant) prior broadcasts
    shared = lin(jnp.asarray(x), jnp.asarray(u), jnp.asarray(var),
                 prior=(mu0[0], Phi[0], 1.0, 2.0))
    per_t = lin(jnp.asarray(x), jnp.asarray(u), jnp.asarray(var),
                prior=(np.broadcast_to(mu0[0], (T, D)), np.broadcast_to(Phi[0], (T, D, D)), m, n0))
    np.testing.assert_allclose(shared.K, per_t.K, atol=1e-5)
    # with a prior, a fit from fewer samples than dimensions is still well defined
    few = lin(jnp.asarray(x[:2]), jnp.asarray(u[:2]), jnp.asarray(var),
              prior=L.NIWPrior(mu0, Phi, m, n0))
    assert bool(jnp.all(jnp.isfinite(few.K)))
    assert bool(jnp.all(jnp.linalg.eigvalsh(few.cov) > 0))


def test_linearize_jacobian_linear_and_mlp():
    K, k = _linear_policy(2)
    x = _randn(3, (N, T, dX))
    # exactly linear "network" (time-invariant) -> exact recovery
    Kc, kc = K[0], k[0]
    apply = lambda p, o: p[0] @ o + p[1]
    linj = jax.jit(L.linearize_jacobian, static_argnums=(0, 2))
    fit = linj(apply, (Kc, kc), None, x, jnp.ones(dU))
    np.testing.assert_allclose(fit.K, jnp.broadcast_to(Kc, (T, dU, dX)), atol=1e-5)
    np.testing.assert_allclose(fit.k, jnp.broadcast_to(kc, (T, dU)), atol=1e-5)
    np.testing.assert_allclose(fit.cov, jnp.broadcast_to(jnp.eye(dU), (T, dU, dU)))
    # an observation map: obs = 2 x + 1
    fit2 = linj(apply, (Kc, kc), lambda s: 2 * s + 1, x, jnp.ones(dU))
    np.testing.assert_allclose(fit2.K[0], 2 * Kc, atol=1e-5)
    np.testing.assert_allclose(fit2.k[0], kc + Kc @ jnp.ones(dX), atol=1e-4)
    # an MLP: Jacobian-based K equals the mean of NumPy Jacobians
    mod = networks.MLP(dU, hidden=(8,), init_std=0.5)
    params = jax.jit(networks.init_policy, static_argnums=0)(mod, jax.random.key(4), jnp.zeros(dX))
    ap = networks.make_policy_apply(mod)
    fj = linj(ap, params, None, x, jnp.ones(dU))
    # independent NumPy Jacobian of relu(x W1 + b1) W2 + b2 (with the identity normaliser)
    P = params.net["params"]
    W1, b1 = np.asarray(P["hidden_0"]["kernel"], np.float64), np.asarray(P["hidden_0"]["bias"])
    W2 = np.asarray(P["out"]["kernel"], np.float64)
    Kfd = np.zeros((dU, dX))
    for n in range(N):
        active = (np.asarray(x[n, 0], np.float64) @ W1 + b1 > 0).astype(np.float64)
        Kfd += ((W1 * active[None, :]) @ W2).T / N
    np.testing.assert_allclose(fj.K[0], Kfd, atol=1e-5)


def test_linearize_jacobian_head_only_equals_per_row_conv():
    """Vision: with the image fixed, the Jacobian linearisation through the head on the
    image's features equals the per-row one through the whole conv policy."""
    mod = networks.ConvPolicy(out_dim=dU, hidden=(6,), num_filters=(3, 3), init_std=0.3)
    img = jnp.asarray(np.random.default_rng(7).uniform(size=(8, 10, 3)), jnp.float32)
    dS = 3  # the policy sees the first dS entries of the state
    params = jax.jit(networks.init_policy, static_argnums=0)(
        mod, jax.random.key(8), {"image": img, "state": jnp.zeros(dS)})
    params = params._replace(obs_norm=networks.ObsNormalizer(_randn(9, (dS,)) + 2, _randn(10, (dS,))))
    x = _randn(11, (3, 4, dX))
    var = jnp.array([0.2, 0.4])
    apply, feats, head = (networks.make_policy_apply(mod), networks.make_features_fn(mod),
                          networks.make_head_fn(mod))

    @jax.jit
    def both(p, x, img):
        old = L.linearize_jacobian(apply, p, lambda s: {"state": s[:dS], "image": img}, x, var)
        new = L.linearize_jacobian(lambda pf, st: head(pf[0], pf[1], st), (p, feats(p, img)),
                                   lambda s: s[:dS], x, var)
        return old, new

    old, new = both(params, x, img)
    assert float(jnp.abs(old.K).max()) > 1e-3
    np.testing.assert_allclose(new.K, old.K, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(new.k, old.k, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(new.cov, old.cov)
