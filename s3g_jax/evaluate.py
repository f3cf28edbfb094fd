"""Success rates over a task's MDPs: the evaluation of every method (paper 5.2).

The evaluator, like the oracle, may look at any MDP: it runs the policy with its own
exploration noise (as the original's evaluation did) and applies the task's success
test to the states. It never feeds anything back into training.
"""

from __future__ import annotations

import functools
from typing import Union

import chex
import jax
import jax.numpy as jnp
import numpy as np

from s3g_jax import rollout
from s3g_jax.envs.base import Task, num_mdps
from s3g_jax.types import LinearGaussianPolicy, NetworkPolicy


def broadcast_controllers(policy: LinearGaussianPolicy, M: int) -> LinearGaussianPolicy:
    """LG controllers trained on fewer conditions, used in M MDPs.

    A single controller (trajectory-only mode: one condition) is applied in every MDP;
    with several, MDP i uses controller i mod K (no closer match is known without the
    parameters, which the policy does not observe).
    """
    K = policy.K.shape[0]
    if K == M:
        return policy
    idx = jnp.arange(M) % K
    return jax.tree.map(lambda a: a[idx], policy)


def rollout_success(task: Task, params, policy: Union[LinearGaussianPolicy, NetworkPolicy], key: jax.Array,
                    num_rollouts: int, backend: str = "mjx", smooth_noise: bool = True,
                    noise_scale: float = 1.0) -> jax.Array:
    """Success of each of ``num_rollouts`` rollouts in each MDP of ``params``: [M, num_rollouts] bool.

    noise_scale 1 runs the policy with its own exploration noise (the original's
    evaluation); 0 runs its mean (then every rollout of an MDP is the same: the initial
    states are deterministic).
    """
    M = num_mdps(params)
    if isinstance(policy, LinearGaussianPolicy):
        policy = broadcast_controllers(policy, M)
    traj = rollout.sample(task, params, policy, key, num_rollouts, labeled=False, smooth_noise=smooth_noise,
                          backend=backend, noise_scale=noise_scale)
    return jax.vmap(jax.vmap(task.success))(traj.x)


def success_rate(task: Task, params, policy: Union[LinearGaussianPolicy, NetworkPolicy], key: jax.Array,
                 num_rollouts: int, backend: str = "mjx", smooth_noise: bool = True,
                 noise_scale: float = 1.0) -> jax.Array:
    """Fraction of ``num_rollouts`` rollouts that succeed in each MDP of ``params``: [M].

    The mean over the rollouts of :func:`rollout_success` (same arguments).
    """
    ok = rollout_success(task, params, policy, key, num_rollouts, backend, smooth_noise, noise_scale)
    return jnp.mean(ok.astype(jnp.float32), axis=1)


def any_of_n(ok, n: int):
    """The original's trial protocol on per-rollout outcomes: [M, R] bool -> [M].

    The R rollouts of each MDP are cut, in order, into R // n trials of n rollouts; a trial
    succeeds if ANY of its n rollouts does, and the result is the fraction of successful
    trials (the original evaluation: 20 trials, a trial a success if any of its N noisy
    rollouts meets the criterion). n = 1 gives the fraction of successful rollouts. R must
    be a multiple of n.
    """
    ok = jnp.asarray(ok)
    chex.assert_rank(ok, 2)
    M, R = ok.shape
    if n < 1 or R % n:
        raise ValueError(f"any_of_n: {R} rollouts per MDP cannot be cut into trials of n={n} "
                         f"(n must be >= 1 and divide the number of rollouts)")
    trials = jnp.any(ok.reshape(M, R // n, n), axis=-1)
    return jnp.mean(trials.astype(jnp.float32), axis=1)


def trial_success(task: Task, params, policy: Union[LinearGaussianPolicy, NetworkPolicy], key: jax.Array,
                  num_trials: int = 20, rollouts_per_trial: tuple = (1, 5), backend: str = "mjx",
                  smooth_noise: bool = True) -> dict:
    """The original's evaluation protocol in each MDP of ``params``: {n: [M]} for every n of
    ``rollouts_per_trial``, the fraction of ``num_trials`` trials in which at least one of n
    noisy rollouts succeeds.

    ``num_trials`` x max(n) noisy rollouts per MDP are drawn once (:func:`rollout_success`);
    trial j holds rollouts j max(n) .. (j + 1) max(n) - 1, and for each n its first n decide
    (:func:`any_of_n`). So the values for different n share their rollouts and never fall as
    n grows. The original's N (a command-line flag of its evaluation script) is not
    recorded, hence several.
    """
    ns = tuple(int(n) for n in rollouts_per_trial)
    if num_trials < 1 or not ns or min(ns) < 1:
        raise ValueError(f"trial_success: num_trials ({num_trials}) and every rollouts_per_trial ({ns}) "
                         f"must be >= 1")
    n_max = max(ns)
    ok = rollout_success(task, params, policy, key, num_trials * n_max, backend, smooth_noise, 1.0)
    trials = ok.reshape(ok.shape[0], num_trials, n_max)
    return {n: any_of_n(trials[:, :, :n].reshape(ok.shape[0], num_trials * n), n) for n in ns}


@functools.lru_cache(maxsize=64)
def _compiled_success_rate(task: Task, num_rollouts: int, backend: str, smooth_noise: bool, noise_scale: float):
    """``jax.jit`` of :func:`success_rate` for one task and setting, built once: a fresh ``jit``
    per call would trace the rollout again for every run evaluated (seconds each; tasks compare
    by identity)."""
    return jax.jit(lambda p, pol, k: success_rate(task, p, pol, k, num_rollouts, backend, smooth_noise,
                                                  noise_scale))


def evaluate(task: Task, policy, key: jax.Array, num_rollouts: int, backend: str = "mjx",
             smooth_noise: bool = True, noise: bool = True) -> dict:
    """Success over the labeled, unlabeled and test-sweep MDPs (host numpy arrays).

    noise False evaluates the policy's mean (one rollout per MDP).
    """
    n = num_rollouts if noise else 1
    scale = 1.0 if noise else 0.0
    run = _compiled_success_rate(task, n, backend, smooth_noise, scale)
    out = {}
    for i, (name, params) in enumerate(
            (("labeled", task.labeled()), ("unlabeled", task.unlabeled()), ("test", task.test_sweep()))):
        out[name] = np.asarray(run(params, policy, jax.random.fold_in(key, i)))
    out["test_values"] = np.asarray(task.plot_value(task.test_sweep()))
    return out
