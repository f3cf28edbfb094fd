"""Success rates over a task's MDPs: the evaluation of every method (paper 5.2).

The evaluator, like the oracle, may look at any MDP: it runs the policy with its own
exploration noise (as the original's evaluation did) and applies the task's success
test to the states. It never feeds anything back into training.
"""

from __future__ import annotations

from typing import Union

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


def success_rate(task: Task, params, policy: Union[LinearGaussianPolicy, NetworkPolicy], key: jax.Array,
                 num_rollouts: int, backend: str = "mjx", smooth_noise: bool = True,
                 noise_scale: float = 1.0) -> jax.Array:
    """Fraction of ``num_rollouts`` rollouts that succeed in each MDP of ``params``: [M].

    noise_scale 1 runs the policy with its own exploration noise (the original's
    evaluation); 0 runs its mean (then one rollout per MDP says it all: the initial
    states are deterministic).
    """
    M = num_mdps(params)
    if isinstance(policy, LinearGaussianPolicy):
        policy = broadcast_controllers(policy, M)
    traj = rollout.sample(task, params, policy, key, num_rollouts, labeled=False, smooth_noise=smooth_noise,
                          backend=backend, noise_scale=noise_scale)
    ok = jax.vmap(jax.vmap(task.success))(traj.x)
    return jnp.mean(ok.astype(jnp.float32), axis=1)


def evaluate(task: Task, policy, key: jax.Array, num_rollouts: int, backend: str = "mjx",
             smooth_noise: bool = True, noise: bool = True) -> dict:
    """Success over the labeled, unlabeled and test-sweep MDPs (host numpy arrays).

    noise False evaluates the policy's mean (one rollout per MDP).
    """
    n = num_rollouts if noise else 1
    scale = 1.0 if noise else 0.0
    run = jax.jit(lambda p, pol, k: success_rate(task, p, pol, k, n, backend, smooth_noise, scale))
    out = {}
    for i, (name, params) in enumerate(
            (("labeled", task.labeled()), ("unlabeled", task.unlabeled()), ("test", task.test_sweep()))):
        out[name] = np.asarray(run(params, policy, jax.random.fold_in(key, i)))
    out["test_values"] = np.asarray(task.plot_value(task.test_sweep()))
    return out
