"""The S-step: distil linear-Gaussian controllers into the network policy (reference 4.9).

Loss on a minibatch of B rows (o_i, mu_i, P_i):
  L = (1 / (2B)) sum_i (mu_i - pi(o_i))^T P_i (mu_i - pi(o_i)) + weight_decay * 0.5 ||w||^2,
where ||w||^2 sums over all trainable parameters (see ``networks.trainable_mask``).
Adam (lr 1e-3, b1 0.9), a fixed number of steps in ``lax.scan``. Minibatches follow
the original: one random permutation of the rows, consecutive batches taken from it,
wrapping around (no reshuffle per epoch).

The policy's diagonal variance comes from the target precisions
(:func:`policy_variance`).
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import chex
import jax
import jax.numpy as jnp

from s3g_jax import linalg
import optax

from s3g_jax.policy import networks
from s3g_jax.types import LinearGaussianPolicy, symmetrize

Array = jax.Array
PyTree = Any


def default_optimizer(learning_rate: float = 1e-3, b1: float = 0.9) -> optax.GradientTransformation:
    """Adam with the original's settings (lr 1e-3, beta1 0.9, beta2 0.999, eps 1e-8)."""
    return optax.adam(learning_rate, b1=b1, b2=0.999, eps=1e-8)


def lg_targets(policy: LinearGaussianPolicy, x: Array) -> tuple[Array, Array]:
    """S-step targets of one condition's LG controller on its samples' states.

    Args:
      policy: K [T, dU, dX], k [T, dU], cov [T, dU, dU].
      x: [N, T, dX].
    Returns:
      mean [N, T, dU] = K_t x_nt + k_t; prec [N, T, dU, dU] = cov_t^-1 (same for all n).
    """
    chex.assert_rank([policy.K, policy.k, policy.cov, x], [3, 2, 3, 3])
    T, dU, dX = policy.K.shape
    chex.assert_shape(x, (None, T, dX))
    N = x.shape[0]
    mean = jnp.einsum("tux,ntx->ntu", policy.K, x) + policy.k[None]
    prec = linalg.spd_inverse(policy.cov)
    return mean, jnp.broadcast_to(prec[None], (N, T, dU, dU))


def policy_variance(target_prec: Array) -> Array:
    """The policy's diagonal variance from the targets' precisions (original 4.9).

    A = mean over all rows of the precisions (the original divides the sum by the sum
    of the normalised sample weights, which are all 1), var = 1 / diag(A). This is the
    diagonal covariance minimising the average KL(pi || controller).

    Args:
      target_prec: [..., dU, dU] (any leading axes, e.g. [B] or [N, T]).
    Returns:
      var [dU].
    """
    dU = target_prec.shape[-1]
    chex.assert_shape(target_prec, (..., dU, dU))
    A = jnp.mean(jnp.reshape(target_prec, (-1, dU, dU)), axis=0)
    return 1.0 / jnp.diagonal(A)


def _masked_sq_norm(params: PyTree, mask: PyTree) -> Array:
    leaves = jax.tree.leaves(jax.tree.map(
        lambda p, m: jnp.where(m, jnp.sum(jnp.square(p)), 0.0), params, mask))
    return sum(leaves, jnp.zeros((), jnp.float32))


def distill_loss(params: PyTree, apply_fn: Callable, obs: PyTree, target_mean: Array,
                 target_prec: Array, weight_decay: float = 0.005,
                 trainable: Optional[PyTree] = None) -> tuple[Array, Array]:
    """(total loss, precision-weighted data term) on a batch.

    Args:
      params: policy parameters; apply_fn(params, obs_one) -> [dU].
      obs: pytree with leading axis B; target_mean: [B, dU]; target_prec: [B, dU, dU].
    """
    if trainable is None:
        trainable = networks.trainable_mask(params)
    pred = jax.vmap(apply_fn, in_axes=(None, 0))(params, obs)
    r = target_mean - pred
    data = 0.5 * jnp.mean(jnp.einsum("bi,bij,bj->b", r, target_prec, r))
    reg = 0.5 * weight_decay * _masked_sq_norm(params, trainable)
    return data + reg, data


def distill(params: PyTree, opt_state: PyTree, optimizer: optax.GradientTransformation,
            apply_fn: Callable, obs: PyTree, target_mean: Array, target_prec: Array,
            key: Array, num_steps: int, batch_size: int = 25, weight_decay: float = 0.005,
            trainable: Optional[PyTree] = None) -> tuple[PyTree, PyTree, dict]:
    """Run ``num_steps`` S-step updates.

    Args:
      params: policy parameters (e.g. ``networks.PolicyParams``); opt_state: optimizer
        state for them (``optimizer.init(params)``); optimizer: e.g. :func:`default_optimizer`.
      apply_fn: apply_fn(params, obs_one) -> mean [dU] (static).
      obs: pytree of observations, leading axis B (rows = samples x time steps).
      target_mean: [B, dU]; target_prec: [B, dU, dU].
      key: PRNG key for the permutation.
      num_steps, batch_size: static ints.
      weight_decay: coefficient of 0.5 ||w||^2 over the trainable parameters.
      trainable: bool pytree like params (default ``networks.trainable_mask(params)``:
        everything but the observation normaliser). Frozen leaves get no update.
    Returns:
      (params, opt_state, metrics) with metrics["loss"], metrics["data_loss"]: [num_steps]
      (minibatch values before each step).
    """
    B = target_mean.shape[0]
    dU = target_mean.shape[-1]
    chex.assert_shape(target_mean, (B, dU))
    chex.assert_shape(target_prec, (B, dU, dU))
    chex.assert_tree_shape_prefix(obs, (B,))
    if trainable is None:
        trainable = networks.trainable_mask(params)

    perm = jax.random.permutation(key, B)
    grad_fn = jax.value_and_grad(distill_loss, has_aux=True)

    def step(carry, i):
        params, opt_state = carry
        idx = perm[(i * batch_size + jnp.arange(batch_size)) % B]
        batch_obs = jax.tree.map(lambda a: a[idx], obs)
        (loss, data), grads = grad_fn(params, apply_fn, batch_obs, target_mean[idx],
                                      target_prec[idx], weight_decay, trainable)
        grads = jax.tree.map(lambda g, m: jnp.where(m, g, jnp.zeros_like(g)), grads, trainable)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        updates = jax.tree.map(lambda u, m: jnp.where(m, u, jnp.zeros_like(u)), updates, trainable)
        params = optax.apply_updates(params, updates)
        return (params, opt_state), (loss, data)

    (params, opt_state), (losses, datas) = jax.lax.scan(
        step, (params, opt_state), jnp.arange(num_steps))
    return params, opt_state, {"loss": losses, "data_loss": datas}
