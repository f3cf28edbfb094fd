"""Reward regression: the loss formula, jit/vmap, and fitting a known cost function."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from s3g_jax.reward import cost_net as C
from s3g_jax.reward import ioc, regression


def _randn(seed, shape):
    """Test data from NumPy (cheaper than compiling a JAX random op per call)."""
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)

dO, dU, T = 3, 1, 5
WU = (0.1,)


def _data(seed, N):
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1.0, 1.0, size=(N, T, dO))
    u = 0.5 * rng.normal(size=(N, T, dU))
    target = np.array([1.0, -0.5, 0.25])
    labels = 2.0 * np.sum((obs - target) ** 2, -1) + np.sum(np.asarray(WU) * u ** 2, -1)
    return tuple(jnp.asarray(a, jnp.float32) for a in (obs, u, labels))


def test_regression_loss_matches_definition():
    mod = C.CostNet(wu=WU, hidden=(8, 8), feature_dim=6, init_std=0.3)
    params = jax.jit(mod.init)(jax.random.key(0), jnp.zeros(dO), jnp.zeros(dU))
    fns = C.make_cost_fns(mod)
    obs, u, labels = _data(1, 4)
    step = jax.jit(fns.step_cost)
    pred = np.array([[float(step(params, obs[b, t], u[b, t])) for t in range(T)]
                     for b in range(4)])
    ref = 0.5 * np.sum((pred - np.asarray(labels)) ** 2) / 4
    f = jax.jit(regression.regression_loss, static_argnums=1)
    np.testing.assert_allclose(f(params, fns, obs, u, labels), ref, rtol=1e-5)
    vm = jax.jit(jax.vmap(regression.regression_loss, in_axes=(None, None, 0, 0, 0)),
                 static_argnums=1)(params, fns, jnp.stack([obs, obs]), jnp.stack([u, u]),
                                   jnp.stack([labels, labels + 1]))
    np.testing.assert_allclose(vm[0], ref, rtol=1e-5)
    np.testing.assert_allclose(vm[1], f(params, fns, obs, u, labels + 1), rtol=1e-5)


def test_fit_regression_reduces_loss_toward_target():
    mod = C.CostNet(wu=WU, hidden=(32, 32), feature_dim=16, init_std=0.3)
    params = jax.jit(mod.init)(jax.random.key(2), jnp.zeros(dO), jnp.zeros(dU))
    fns = C.make_cost_fns(mod)
    obs, u, labels = _data(3, 60)
    opt = ioc.default_optimizer(3e-3)
    rl = jax.jit(regression.regression_loss, static_argnums=1)
    before = float(rl(params, fns, obs, u, labels))
    run = jax.jit(functools.partial(regression.fit_regression, optimizer=opt, cost_fns=fns,
                                    num_steps=600, batch_size=10))
    new, _, metrics = run(params, jax.jit(opt.init)(params), obs=obs, u=u, labels=labels,
                          key=jax.random.key(4))
    assert metrics["loss"].shape == (600,)
    after = float(rl(new, fns, obs, u, labels))
    assert after < 0.05 * before, (before, after)
    # generalises to held-out trajectories of the same function
    obs_t, u_t, labels_t = _data(5, 20)
    held = float(rl(new, fns, obs_t, u_t, labels_t))
    assert held < 0.1 * before, (before, held)
