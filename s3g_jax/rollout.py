"""Batched rollouts: N trajectories in each of M MDPs, in one compiled call.

    traj = sample(task, task.labeled(), policy, key, num_samples=5, labeled=True)
    traj.x  # [M, N, T, dX]

``policy`` is either a ``LinearGaussianPolicy`` with a leading M axis (one
controller per MDP) or a ``NetworkPolicy`` shared by all MDPs. Exploration noise
is the original's (reference 1.3): standard normal per action dimension, and, when
``smooth_noise`` is on, filtered along time with a Gaussian of ``noise_sigma`` steps
and renormalised to unit empirical variance.

Time is a ``lax.scan``; samples and MDPs are one flat batch of B = M N simulations
stepped by ``jax.vmap`` of the task's step (MJX backend) or by one call of the
native MuJoCo batch per control step through ``jax.pure_callback`` (native
backend). The algorithm code cannot tell the backends apart.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Union

import chex
import jax
import jax.numpy as jnp

from s3g_jax import linalg
from s3g_jax.envs.base import Task
from s3g_jax.types import LinearGaussianPolicy, NetworkPolicy, Trajectories

BACKENDS = ("mjx", "native")


class SwitchPolicy(NamedTuple):
    """Either per-MDP LG controllers or a network, chosen by a traced flag.

    MDGPS samples from its LG controllers in the first iteration and from the network
    afterwards; with this one compiled rollout serves both (no recompilation).
    lg: LinearGaussianPolicy [M, ...]; net: NetworkPolicy; use_net: bool scalar.
    """

    lg: LinearGaussianPolicy
    net: NetworkPolicy
    use_net: jax.Array


Policy = Union[LinearGaussianPolicy, NetworkPolicy, SwitchPolicy]


def smooth(noise: jax.Array, sigma: float) -> jax.Array:
    """Gaussian-filter noise [T, dU] along time and renormalise each dimension to unit variance.

    Mirrors scipy.ndimage.gaussian_filter1d (mode 'reflect', truncate 4) followed by
    division by the empirical standard deviation, as the original does.
    """
    if sigma <= 0:
        return noise
    radius = int(4.0 * sigma + 0.5)
    offsets = jnp.arange(-radius, radius + 1, dtype=noise.dtype)
    kernel = jnp.exp(-0.5 * (offsets / sigma) ** 2)
    kernel = kernel / kernel.sum()
    T = noise.shape[0]
    padded = jnp.pad(noise, ((radius, radius), (0, 0)), mode="symmetric") if T > radius else noise
    if T <= radius:  # too short to reflect: no smoothing
        return noise
    windows = jax.vmap(lambda i: jax.lax.dynamic_slice_in_dim(padded, i, 2 * radius + 1, 0))(jnp.arange(T))
    out = jnp.einsum("twd,w->td", windows, kernel)
    std = jnp.std(out, axis=0, keepdims=True)
    return out / jnp.maximum(std, 1e-6)


def draw_noise(key: jax.Array, shape, smooth_noise: bool, sigma: float) -> jax.Array:
    """Standard-normal exploration noise [..., T, dU], optionally smoothed along T."""
    *lead, T, dU = shape
    noise = jax.random.normal(key, (*lead, T, dU))
    if not smooth_noise:
        return noise
    flat = noise.reshape((-1, T, dU))
    flat = jax.vmap(lambda n: smooth(n, sigma))(flat)
    return flat.reshape(noise.shape)


def _check_policy(task: Task, policy: Policy, M: int) -> None:
    if isinstance(policy, SwitchPolicy):
        _check_policy(task, policy.lg, M)
        _check_policy(task, policy.net, M)
    elif isinstance(policy, LinearGaussianPolicy):
        chex.assert_shape(policy.K, (M, task.T, task.dU, task.dX))
        chex.assert_shape(policy.k, (M, task.T, task.dU))
        chex.assert_shape(policy.cov, (M, task.T, task.dU, task.dU))
    elif isinstance(policy, NetworkPolicy):
        chex.assert_shape(policy.var, (task.dU,))
    else:
        raise TypeError(
            f"policy must be a LinearGaussianPolicy (leading MDP axis) or a NetworkPolicy, "
            f"got {type(policy).__name__}"
        )


def _num_mdps(params) -> int:
    return int(jax.tree_util.tree_leaves(params)[0].shape[0])


def sample(
    task: Task,
    params,
    policy: Policy,
    key: jax.Array,
    num_samples: int,
    *,
    labeled: bool = False,
    smooth_noise: bool = True,
    noise_sigma: float = 2.0,
    noise_scale: float = 1.0,
    backend: str = "mjx",
    nthread: int = 0,
) -> Trajectories:
    """Sample ``num_samples`` noisy trajectories in each MDP of ``params``.

    Args:
      task: the MDP family.
      params: parameter dict with a leading MDP axis M.
      policy: ``LinearGaussianPolicy`` [M, T, ...] or a ``NetworkPolicy``.
      key: PRNG key; the result is a deterministic function of it.
      num_samples: N, trajectories per MDP.
      labeled: if True the true per-step cost is returned (only for labeled MDPs:
        callers outside the oracle and the evaluator must not pass unlabeled MDPs).
      smooth_noise, noise_sigma: temporally smoothed noise (reference 1.3).
      noise_scale: multiplies the noise (0 gives the mean behaviour).
      backend: "mjx" or "native".
      nthread: threads of the native backend (0: all cores).

    Returns:
      Trajectories with x [M, N, T, dX], u [M, N, T, dU], obs [M, N, T, dO] (vision: a
      dict with "state" [M, N, T, 10] and "image" [M, N, H, W, 3], the t = 0 frame) and
      cost [M, N, T] or None.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    task.check_params(params)
    M = _num_mdps(params)
    _check_policy(task, policy, M)
    return _sample(task, params, policy, key, num_samples, labeled, smooth_noise, noise_sigma,
                   noise_scale, backend, nthread)


@functools.lru_cache(maxsize=64)
def compiled_sample(task: Task, num_samples: int, *, labeled: bool = False, smooth_noise: bool = True,
                    noise_sigma: float = 2.0, noise_scale: float = 1.0, backend: str = "mjx"):
    """``jax.jit`` of :func:`sample` with its settings fixed: ``f(params, policy, key) -> Trajectories``.

    Built once per task and settings (tasks compare by identity) and shared: a fresh ``jit`` per
    call traces the rollout again (seconds with MJX: its reset alone is hundreds of operations),
    once for every run, seed or evaluation that samples."""
    return jax.jit(lambda params, policy, key: sample(
        task, params, policy, key, num_samples, labeled=labeled, smooth_noise=smooth_noise,
        noise_sigma=noise_sigma, noise_scale=noise_scale, backend=backend))


def _sample(task, params, policy, key, N, labeled, smooth_noise, noise_sigma, noise_scale, backend, nthread):
    M, T, dU = _num_mdps(params), task.T, task.dU
    B = M * N
    noise = noise_scale * draw_noise(key, (M, N, T, dU), smooth_noise, noise_sigma)
    rep = lambda a: jnp.repeat(a, N, axis=0)  # [M, ...] -> [B, ...], MDP-major
    flat_params = jax.tree_util.tree_map(rep, params)
    noise_bt = jnp.swapaxes(noise.reshape(B, T, dU), 0, 1)  # [T, B, dU]
    keys = jax.random.split(jax.random.fold_in(key, 1), B)

    def lg_actor(lg):
        chol = linalg.cholesky(lg.cov)  # [M, T, dU, dU]
        K, k, L = (jnp.swapaxes(rep(a), 0, 1) for a in (lg.K, lg.k, chol))  # [T, B, ...]

        def act(t, x, obs, eps):
            del obs
            return jnp.einsum("bux,bx->bu", K[t], x) + k[t] + jnp.einsum("buv,bv->bu", L[t], eps)

        return act

    def net_actor(net):
        std = jnp.sqrt(net.var)

        def act(t, x, obs, eps):
            del t, x
            return jax.vmap(net.mean)(obs) + std * eps

        return act

    if isinstance(policy, SwitchPolicy):
        act_lg, act_net = lg_actor(policy.lg), net_actor(policy.net)

        def act(t, x, obs, eps):
            return jnp.where(policy.use_net, act_net(t, x, obs, eps), act_lg(t, x, obs, eps))
    elif isinstance(policy, LinearGaussianPolicy):
        act = lg_actor(policy)
    else:
        act = net_actor(policy)

    if backend == "mjx":
        state0 = jax.vmap(task.reset)(flat_params, keys)
        image = state0.image

        def observe_step(state):
            x = jax.vmap(task.state_vector)(state)
            return x, jax.vmap(task.observe_x)(x, image)

        def advance(state, u):
            return jax.vmap(task.step)(flat_params, state, u)
    else:
        from s3g_jax.envs import native

        if task.image_shape is not None:
            image = jax.vmap(lambda p, k_: task.reset(p, k_).image)(flat_params, keys)
        else:
            image = jnp.zeros((B, 0), jnp.uint8)
        state0 = native.native_reset(task, flat_params)
        fields = native.model_fields(task, flat_params)  # once, not at every control step

        def observe_step(state):
            qpos, qvel, sens = state
            x = jax.vmap(task.features)(qpos, qvel, sens)
            return x, jax.vmap(task.observe_x)(x, image)

        def advance(state, u):
            qpos, qvel, _ = state
            return native.native_step(task, flat_params, qpos, qvel, u, nthread=nthread, fields=fields)

    def body(state, inputs):
        t, eps = inputs
        x, obs = observe_step(state)
        u = act(t, x, obs, eps)
        obs_rec = obs["state"] if isinstance(obs, dict) else obs
        return advance(state, u), (x, u, obs_rec)

    # The last action is recorded (the cost sees it) but its successor state is not used.
    _, (xs, us, obs_seq) = jax.lax.scan(body, state0, (jnp.arange(T), noise_bt))
    unflat = lambda a: jnp.swapaxes(a, 0, 1).reshape((M, N, T) + a.shape[2:])
    x, u, obs_flat = unflat(xs), unflat(us), unflat(obs_seq)
    if task.image_shape is not None:
        obs = {"state": obs_flat, "image": image.reshape((M, N) + image.shape[1:])}
    else:
        obs = obs_flat
    cost = None
    if labeled:
        ts = jnp.arange(T)
        cost = jax.vmap(jax.vmap(jax.vmap(task.cost, in_axes=(0, 0, 0)), in_axes=(0, 0, None)),
                        in_axes=(0, 0, None))(x, u, ts)
    return Trajectories(x=x, u=u, obs=obs, cost=cost)


def make_sampler(task: Task, num_samples: int, *, labeled: bool = False, smooth_noise: bool = True,
                 noise_sigma: float = 2.0, backend: str = "mjx", nthread: int = 0):
    """A jitted ``(params, policy, key) -> Trajectories`` for fixed settings."""

    @jax.jit
    def run(params, policy, key):
        return sample(task, params, policy, key, num_samples, labeled=labeled, smooth_noise=smooth_noise,
                      noise_sigma=noise_sigma, backend=backend, nthread=nthread)

    return run
