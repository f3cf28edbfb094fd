"""The reward-regression baseline (reference 4.12): fit the cost net to reward labels.

  L = (1 / B) * 0.5 * sum_{b, t} (c(o_bt, u_bt) - label_bt)^2

on minibatches of B trajectories drawn with replacement. The original used the sum
without the 1 / B (a constant factor, B = 10); we divide by B so the loss is a
per-trajectory value independent of the batch size. c is the same per-step cost that
the trajectory optimiser then minimises (``cost_net``, no factor 0.5).
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import optax

from s3g_jax.reward.cost_net import CostFns

Array = jax.Array
PyTree = Any


def regression_loss(cost_params: PyTree, cost_fns: CostFns, obs: PyTree, u: Array,
                    labels: Array) -> Array:
    """0.5 sum_{b,t} (c(o_bt, u_bt) - labels_bt)^2 / B.

    Args:
      cost_params: cost variables; cost_fns: ``cost_net.make_cost_fns(module)``.
      obs: pytree, leaves [B, T, ...]; u: [B, T, dU]; labels: [B, T] true per-step costs.
    Returns:
      scalar.
    """
    chex.assert_rank([u, labels], [3, 2])
    B, T = labels.shape
    chex.assert_shape(u, (B, T, None))
    pred = jax.vmap(cost_fns.step_costs, in_axes=(None, 0, 0))(cost_params, obs, u)
    return 0.5 * jnp.sum(jnp.square(pred - labels)) / B


def fit_regression(cost_params: PyTree, opt_state: PyTree, optimizer: optax.GradientTransformation,
                   cost_fns: CostFns, obs: PyTree, u: Array, labels: Array, key: Array,
                   num_steps: int, batch_size: int = 10) -> tuple[PyTree, PyTree, dict]:
    """``num_steps`` optimizer steps on :func:`regression_loss` inside ``lax.scan``.

    Each step draws batch_size trajectories uniformly with replacement (original:
    demo_batch_size + sample_batch_size = 5 + 5 = 10).

    Args:
      obs: pytree, leaves [N, T, ...]; u: [N, T, dU]; labels: [N, T].
      optimizer, cost_fns, num_steps, batch_size: static.
    Returns:
      (cost_params, opt_state, metrics) with metrics["loss"]: [num_steps] (minibatch loss
      before each step).
    """
    chex.assert_rank([u, labels], [3, 2])
    N = labels.shape[0]
    chex.assert_tree_shape_prefix(obs, (N,))
    grad_fn = jax.value_and_grad(regression_loss)

    def step(carry, step_key):
        params, opt_state = carry
        idx = jax.random.randint(step_key, (batch_size,), 0, N)
        batch_obs = jax.tree.map(lambda a: a[idx], obs)
        value, grads = grad_fn(params, cost_fns, batch_obs, u[idx], labels[idx])
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), value

    (cost_params, opt_state), losses = jax.lax.scan(
        step, (cost_params, opt_state), jax.random.split(key, num_steps))
    return cost_params, opt_state, {"loss": losses}
