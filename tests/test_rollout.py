"""Batched rollouts: shapes, determinism, LG controllers vs a direct loop, noise, barrier."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d

import s3g_jax.envs as envs
from s3g_jax.policy.networks import MLP
from s3g_jax.rollout import compiled_sample, sample, smooth
from s3g_jax.types import LinearGaussianPolicy, NetworkPolicy

TASK = "reacher_mass"


@pytest.fixture(scope="module")
def task():
    return envs.make(TASK)


@pytest.fixture(scope="module")
def lg(task):
    M = 4
    rng = np.random.default_rng(0)
    K = jnp.asarray(rng.normal(size=(M, task.T, task.dU, task.dX)) * 0.05, jnp.float32)
    k = jnp.asarray(rng.normal(size=(M, task.T, task.dU)) * 0.2, jnp.float32)
    cov = jnp.tile(jnp.eye(task.dU) * 0.05, (M, task.T, 1, 1))
    return LinearGaussianPolicy(K, k, cov)


@pytest.fixture(scope="module")
def sampler(task):
    """One compiled labeled sampler (3 samples per MDP); the noise scale is an argument so the
    zero-noise test reuses the same program."""
    run = jax.jit(lambda p, pol, key, scale: sample(task, p, pol, key, 3, labeled=True, noise_scale=scale))
    return lambda p, pol, key, scale=1.0: run(p, pol, key, jnp.float32(scale))


def test_shapes_and_determinism(task, lg, sampler):
    p = task.labeled()
    a = sampler(p, lg, jax.random.PRNGKey(0))
    b = sampler(p, lg, jax.random.PRNGKey(0))
    c = sampler(p, lg, jax.random.PRNGKey(1))
    assert a.x.shape == (4, 3, task.T, task.dX) and a.u.shape == (4, 3, task.T, task.dU)
    assert a.cost.shape == (4, 3, task.T)
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))
    assert not np.allclose(np.asarray(a.x), np.asarray(c.x))


def test_compiled_sample_is_built_once_per_setting_and_equals_sample(task, lg, sampler):
    """One jitted sampler per (task, settings), shared by every caller (no retrace per run),
    giving what ``sample`` gives."""
    run = compiled_sample(task, 3, labeled=True)
    assert compiled_sample(task, 3, labeled=True) is run
    assert compiled_sample(task, 3, labeled=False) is not run
    assert compiled_sample(envs.make("obstacle"), 3, labeled=True) is not run
    p, key = task.labeled(), jax.random.PRNGKey(5)
    a, b = run(p, lg, key), sampler(p, lg, key)
    for name in ("x", "u", "cost"):
        np.testing.assert_allclose(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), rtol=1e-6, atol=1e-6)


def test_actions_follow_controller(task, lg, sampler):
    """Zero noise: u_t = K_t x_t + k_t exactly, and the true cost matches task.true_cost."""
    p = task.labeled()
    tr = sampler(p, lg, jax.random.PRNGKey(0), 0.0)
    u_ref = np.einsum("mtux,mntx->mntu", np.asarray(lg.K), np.asarray(tr.x)) + np.asarray(lg.k)[:, None]
    np.testing.assert_allclose(np.asarray(tr.u), u_ref, rtol=1e-4, atol=1e-5)
    c = task.true_cost(tr.x[1, 0, 7], tr.u[1, 0, 7], 7)
    np.testing.assert_allclose(float(c), float(tr.cost[1, 0, 7]), rtol=1e-5)


def test_network_policy_and_unlabeled_samples_carry_no_cost(task):
    net = MLP(out_dim=task.dU)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros(task.dX))
    pol = NetworkPolicy(params=params, var=jnp.full((task.dU,), 0.1), apply_fn=net.apply)
    tr = jax.jit(lambda p, pol, key: sample(task, p, pol, key, 2, labeled=False))(
        task.labeled(), pol, jax.random.PRNGKey(0))
    assert tr.cost is None
    assert tr.x.shape == (4, 2, task.T, task.dX)
    assert np.all(np.isfinite(np.asarray(tr.x)))


def test_smooth_noise_matches_scipy():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(50, 3)).astype(np.float32)
    ref = gaussian_filter1d(n, 2.0, axis=0, mode="reflect", truncate=4.0)
    ref = ref / ref.std(axis=0)
    np.testing.assert_allclose(np.asarray(smooth(jnp.asarray(n), 2.0)), ref, rtol=1e-4, atol=1e-4)


def test_bad_policy_shape_raises(task, lg):
    bad = LinearGaussianPolicy(lg.K[:2], lg.k[:2], lg.cov[:2])  # 2 controllers for 4 MDPs
    with pytest.raises(AssertionError):
        sample(task, task.labeled(), bad, jax.random.PRNGKey(0), 1)
    with pytest.raises(ValueError, match="backend"):
        sample(task, task.labeled(), lg, jax.random.PRNGKey(0), 1, backend="gpu")
