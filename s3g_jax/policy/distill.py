"""The S-step: distil linear-Gaussian controllers into the network policy (reference 4.9).

Loss on a minibatch of B rows (o_i, mu_i, P_i):
  L = (1 / (2B)) sum_i (mu_i - pi(o_i))^T P_i (mu_i - pi(o_i)) + weight_decay * 0.5 ||w||^2,
where ||w||^2 sums over all trainable parameters (see ``networks.trainable_mask``).
Adam (lr 1e-3, b1 0.9), a fixed number of steps in ``lax.scan``. Minibatches follow
the original: one random permutation of the rows, consecutive batches taken from it,
wrapping around (no reshuffle per epoch).

The policy's diagonal variance comes from the target precisions
(:func:`policy_variance`).

Image policies whose rows share a few images (the vision task: every row of a condition
sees its t = 0 image) use :func:`distill_shared_images`: the same updates, but each step
runs the conv trunk once per distinct image (or, with a frozen trunk, once before the
steps) and only the fully connected head per row.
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


def _adam_scan(params: PyTree, opt_state: PyTree, optimizer: optax.GradientTransformation,
               loss_fn: Callable, B: int, key: Array, num_steps: int, batch_size: int,
               trainable: PyTree) -> tuple[PyTree, PyTree, dict]:
    """``num_steps`` masked Adam steps on ``loss_fn(params, idx [batch_size]) -> (loss, data)``,
    minibatch rows ``idx`` from one permutation of range(B), wrapping around."""
    perm = jax.random.permutation(key, B)
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def step(carry, i):
        params, opt_state = carry
        idx = perm[(i * batch_size + jnp.arange(batch_size)) % B]
        (loss, data), grads = grad_fn(params, idx)
        grads = jax.tree.map(lambda g, m: jnp.where(m, g, jnp.zeros_like(g)), grads, trainable)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        updates = jax.tree.map(lambda u, m: jnp.where(m, u, jnp.zeros_like(u)), updates, trainable)
        params = optax.apply_updates(params, updates)
        return (params, opt_state), (loss, data)

    (params, opt_state), (losses, datas) = jax.lax.scan(
        step, (params, opt_state), jnp.arange(num_steps))
    return params, opt_state, {"loss": losses, "data_loss": datas}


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

    def loss_fn(params, idx):
        batch_obs = jax.tree.map(lambda a: a[idx], obs)
        return distill_loss(params, apply_fn, batch_obs, target_mean[idx], target_prec[idx],
                            weight_decay, trainable)

    return _adam_scan(params, opt_state, optimizer, loss_fn, B, key, num_steps, batch_size, trainable)


# ----------------------------------------------------------------------------------------
# Rows that share a few images (the vision policy)
# ----------------------------------------------------------------------------------------


def image_features(params: PyTree, features_fn: Callable, images: Array) -> Array:
    """features_fn(params, image) for each of the K images [K, H, W, C] -> [K, F]."""
    return jax.vmap(features_fn, in_axes=(None, 0))(params, images)


def shared_image_loss(params: PyTree, features_fn: Callable, head_fn: Callable, images: Array,
                      image_index: Array, state: Array, target_mean: Array, target_prec: Array,
                      weight_decay: float = 0.005, trainable: Optional[PyTree] = None,
                      features: Optional[Array] = None) -> tuple[Array, Array]:
    """:func:`distill_loss` of an image policy on rows that share a few images.

    Row b observes {"state": state[b], "image": images[image_index[b]]}; the conv trunk
    runs once per image (K times), not once per row, and the head once per row:
    pred_b = head_fn(params, features_fn(params, images)[image_index[b]], state[b]).

    Args:
      features_fn: features_fn(params, image) -> [F] (``networks.make_features_fn``).
      head_fn: head_fn(params, features [F], state [dO]) -> [dU] (``networks.make_head_fn``).
      images: [K, H, W, C]; image_index: [B] ints in [0, K); state: [B, dO];
      target_mean: [B, dU]; target_prec: [B, dU, dU].
      features: optional precomputed [K, F] (a frozen trunk): then ``images`` is unused and
        no gradient reaches the trunk through the data term.
    """
    if trainable is None:
        trainable = networks.trainable_mask(params)
    if features is None:
        features = image_features(params, features_fn, images)
    pred = jax.vmap(head_fn, in_axes=(None, 0, 0))(params, features[image_index], state)
    r = target_mean - pred
    data = 0.5 * jnp.mean(jnp.einsum("bi,bij,bj->b", r, target_prec, r))
    reg = 0.5 * weight_decay * _masked_sq_norm(params, trainable)
    return data + reg, data


def distill_shared_images(params: PyTree, opt_state: PyTree, optimizer: optax.GradientTransformation,
                          features_fn: Callable, head_fn: Callable, images: Array, image_index: Array,
                          state: Array, target_mean: Array, target_prec: Array, key: Array,
                          num_steps: int, batch_size: int = 25, weight_decay: float = 0.005,
                          trainable: Optional[PyTree] = None, freeze_features: bool = False,
                          ) -> tuple[PyTree, PyTree, dict]:
    """:func:`distill` for an image policy whose B rows share K << B images.

    The same updates as ``distill(params, ..., apply_fn, obs, ...)`` with
    obs = {"state": state, "image": images[image_index]} and apply_fn = head o trunk (same
    minibatches, same loss), but each step evaluates the conv trunk on the K images only
    (its gradient is the sum over the minibatch's rows of each image). With
    ``freeze_features`` (static; the trunk must then be frozen in ``trainable``, e.g.
    ``networks.trainable_mask(params, frozen=("trunk",))``) the features are computed once,
    before the steps.

    Args:
      features_fn, head_fn: as in :func:`shared_image_loss` (static).
      images: [K, H, W, C]; image_index: [B] ints in [0, K); state: [B, dO].
      Other arguments and the return value as in :func:`distill`.
    """
    B = target_mean.shape[0]
    dU = target_mean.shape[-1]
    chex.assert_shape(target_mean, (B, dU))
    chex.assert_shape(target_prec, (B, dU, dU))
    chex.assert_shape(image_index, (B,))
    chex.assert_shape(state, (B, None))
    if trainable is None:
        trainable = networks.trainable_mask(params)
    frozen = (jax.lax.stop_gradient(image_features(params, features_fn, images))
              if freeze_features else None)

    def loss_fn(params, idx):
        return shared_image_loss(params, features_fn, head_fn, images, image_index[idx], state[idx],
                                 target_mean[idx], target_prec[idx], weight_decay, trainable, frozen)

    return _adam_scan(params, opt_state, optimizer, loss_fn, B, key, num_steps, batch_size, trainable)
