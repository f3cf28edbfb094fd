"""Policy networks (flax.linen): the 2x40 MLP and the conv + spatial-softmax net.

Every network maps ONE observation to the mean action; callers ``jax.vmap``.

Parameters of a policy are a :class:`PolicyParams` pytree: the flax variables
``net`` plus an observation normaliser ``obs_norm`` (:class:`ObsNormalizer`).
The normaliser is not trained: :func:`trainable_mask` marks it frozen, the
S-step (``s3g_jax.policy.distill``) neither updates nor weight-decays it, and
``apply_fn`` stops gradients through it. As in the original code it is computed
once, at the first S-step, with :func:`fit_obs_normalizer`
(scale = 1 / max(std, 1e-3), bias = -mean * scale) on the robot-state part; for the
image policy it also holds the mean of those first samples' images, which the conv trunk's
input has subtracted (:func:`center_image`; all zeros, the original's raw pixels, when not
fitted).

Initialisation follows the original: weights N(0, 0.01^2), biases 0, so a fresh
policy outputs nearly zero actions.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple, Optional, Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_derivatives import SymbolicZero

Array = jax.Array
PyTree = Any


def _normal(std: float):
    return nn.initializers.normal(stddev=std)


# ----------------------------------------------------------------------------------------
# Building blocks
# ----------------------------------------------------------------------------------------


class MLP(nn.Module):
    """ReLU hidden layers, linear output: [..., dIn] -> [..., out_dim].

    Attributes:
      out_dim: output size (dU for a policy).
      hidden: widths of the ReLU layers (paper: (40, 40) for the state-based tasks).
      init_std: std of the normal weight initialiser (original: 0.01); biases start at 0.
    """

    out_dim: int
    hidden: Sequence[int] = (40, 40)
    init_std: float = 0.01

    @nn.compact
    def __call__(self, x: Array) -> Array:
        h = jnp.asarray(x, jnp.float32)
        for i, width in enumerate(self.hidden):
            h = nn.Dense(width, kernel_init=_normal(self.init_std),
                         bias_init=nn.initializers.zeros, name=f"hidden_{i}")(h)
            h = nn.relu(h)
        return nn.Dense(self.out_dim, kernel_init=_normal(self.init_std),
                        bias_init=nn.initializers.zeros, name="out")(h)


def spatial_softmax(feature_map: Array) -> Array:
    """Spatial-softmax feature points (Levine et al. 2016), temperature 1.

    For each channel c, a softmax over the H*W positions gives a distribution whose
    expected image coordinates are returned:
      x_c = sum_ij p_c(i, j) (j - W/2) / W   (column, horizontal axis)
      y_c = sum_ij p_c(i, j) (i - H/2) / H   (row, vertical axis)
    both in [-0.5, 0.5).

    Args:
      feature_map: [H, W, C].
    Returns:
      [2C] ordered (x_1, y_1, x_2, y_2, ...).
    """
    chex.assert_rank(feature_map, 3)
    H, W, C = feature_map.shape
    logits = jnp.reshape(jnp.moveaxis(feature_map, -1, 0), (C, H * W))
    p = jax.nn.softmax(logits, axis=-1).reshape(C, H, W)
    col = (jnp.arange(W, dtype=jnp.float32) - W / 2.0) / W
    row = (jnp.arange(H, dtype=jnp.float32) - H / 2.0) / H
    ex = jnp.einsum("chw,w->c", p, col)
    ey = jnp.einsum("chw,h->c", p, row)
    return jnp.stack([ex, ey], axis=-1).reshape(2 * C)


def as_float_image(image: Array) -> Array:
    """uint8 images are scaled to [0, 1]; float images are passed through as float32."""
    if jnp.issubdtype(image.dtype, jnp.integer):
        return image.astype(jnp.float32) / 255.0
    return image.astype(jnp.float32)


def _same_padding(size: int, k: int, stride: int) -> tuple[int, int]:
    """lax's "SAME" padding of one spatial axis: output ceil(size / stride)."""
    out = -(-size // stride)
    total = max((out - 1) * stride + k - size, 0)
    return total // 2, total - total // 2


def _patches(x: Array, kh: int, kw: int, stride: int) -> Array:
    """im2col of a "SAME" conv: x [B, H, W, C] -> [B, Ho, Wo, kh * kw * C], entries ordered
    (i, j, c) to match a kernel [kh, kw, C, O] reshaped to [kh * kw * C, O]. Only pads,
    strided slices and a concatenation (cheap to differentiate anywhere)."""
    _, H, W, _ = x.shape
    (t, b), (l, r) = _same_padding(H, kh, stride), _same_padding(W, kw, stride)
    Ho, Wo = -(-H // stride), -(-W // stride)
    xp = jnp.pad(x, ((0, 0), (t, b), (l, r), (0, 0)))
    cols = [xp[:, i:i + (Ho - 1) * stride + 1:stride, j:j + (Wo - 1) * stride + 1:stride, :]
            for i in range(kh) for j in range(kw)]
    return jnp.concatenate(cols, axis=-1)


def _nhwc_conv(x: Array, kernel: Array, stride: int, padding, rhs_dilation: int = 1) -> Array:
    """``lax.conv_general_dilated`` with x NHWC, kernel HWIO, output NHWC (the layout XLA's CPU
    convolution handles fast)."""
    dn = lax.conv_dimension_numbers(x.shape, kernel.shape, ("NHWC", "HWIO", "NHWC"))
    return lax.conv_general_dilated(x, kernel, (stride, stride), padding, lhs_dilation=(1, 1),
                                    rhs_dilation=(rhs_dilation, rhs_dilation), dimension_numbers=dn,
                                    feature_group_count=1)


def _kernel_cotangent(x: Array, dy: Array, kh: int, kw: int, stride: int) -> Array:
    """The kernel gradient of ``conv2d_same(x, ., stride)`` at output cotangent dy [B, Ho, Wo, O]:
    dk[i, j, c, o] = sum_{b, h, w} xp[b, h * stride + i, w * stride + j, c] dy[b, h, w, o]
    (xp: x padded as "SAME"), written as one NHWC / HWIO convolution with the batch and channel
    axes swapped (images: the C input channels; kernel: dy, window Ho x Wo, dilation stride)."""
    _, H, W, _ = x.shape
    Ho, Wo = dy.shape[1:3]
    (t, b), (l, r) = _same_padding(H, kh, stride), _same_padding(W, kw, stride)
    xp = jnp.pad(x, ((0, 0), (t, b), (l, r), (0, 0)))[:, :(Ho - 1) * stride + kh, :(Wo - 1) * stride + kw]
    out = _nhwc_conv(jnp.transpose(xp, (3, 1, 2, 0)), jnp.transpose(dy, (1, 2, 0, 3)), 1, "VALID",
                     rhs_dilation=stride)  # [C, kh, kw, O]
    return jnp.transpose(out, (1, 2, 0, 3))


def _input_cotangent(dy: Array, kernel: Array) -> Array:
    """The input gradient of a stride-1 ``conv2d_same(., kernel, 1)`` at cotangent dy: the
    convolution of dy with the flipped kernel, input and output channels swapped, padding
    mirrored (one NHWC / HWIO convolution)."""
    kh, kw = kernel.shape[:2]
    H, W = dy.shape[1:3]
    (t, b), (l, r) = _same_padding(H, kh, 1), _same_padding(W, kw, 1)
    return _nhwc_conv(dy, jnp.swapaxes(jnp.flip(kernel, (0, 1)), 2, 3), 1,
                      ((kh - 1 - t, kh - 1 - b), (kw - 1 - l, kw - 1 - r)))


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def conv2d_same(x: Array, kernel: Array, stride: int) -> Array:
    """2-D "SAME" convolution, x [B, H, W, C] (NHWC), kernel [kh, kw, C, O] (HWIO).

    The value is ``lax.conv_general_dilated`` exactly as ``flax.linen.Conv`` calls it. The
    derivative is the same linear map, written so that reverse mode gets convolutions in the
    NHWC / HWIO layout XLA's CPU backend runs fast. lax's own transposes of a convolution are
    convolutions with permuted dimension numbers (the input gradient reads the kernel as HWOI,
    the kernel gradient swaps the input's batch and channel axes), which XLA on CPU runs as
    generic loops, 15 to 25x slower on the vision trunk's shapes. Here each tangent map is
    defined as the transpose (``jax.linear_transpose``) of the wanted cotangent map,
    :func:`_kernel_cotangent` and, for stride 1, :func:`_input_cotangent`, so transposing it
    back gives those NHWC / HWIO convolutions. A strided layer's input tangent is im2col patches
    times the kernel matrix (whose transpose is matrix products and pads). Forward and reverse
    mode give lax's derivative to float32 rounding.
    """
    return _nhwc_conv(x, kernel, stride, "SAME")


def _conv2d_same_jvp(stride, primals, tangents):
    x, kernel = primals
    dx, dk = tangents
    y = conv2d_same(x, kernel, stride)
    kh, kw, _, O = kernel.shape
    out = jax.ShapeDtypeStruct(y.shape, y.dtype)
    dy = jnp.zeros_like(y)
    if not isinstance(dx, SymbolicZero):
        if stride == 1:
            dy = dy + jax.linear_transpose(lambda c: _input_cotangent(c, kernel), out)(dx)[0]
        else:
            dy = dy + _patches(dx, kh, kw, stride) @ jnp.reshape(kernel, (-1, O))
    if not isinstance(dk, SymbolicZero):
        dy = dy + jax.linear_transpose(lambda c: _kernel_cotangent(x, c, kh, kw, stride), out)(dk)[0]
    return y, dy


conv2d_same.defjvp(_conv2d_same_jvp, symbolic_zeros=True)


class Conv2D(nn.Module):
    """``flax.linen.Conv(features, (k, k), strides=(s, s), padding="SAME")`` with the same
    parameters ("kernel" [k, k, C, features], "bias" [features]), the same initialisation
    and the same values, computed by :func:`conv2d_same` (its gradient is fast inside loops).
    Input [H, W, C] or [B, H, W, C]."""

    features: int
    kernel_size: int = 5
    stride: int = 1
    init_std: float = 0.01

    @nn.compact
    def __call__(self, x: Array) -> Array:
        k = self.kernel_size
        kernel = self.param("kernel", _normal(self.init_std), (k, k, x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        unbatched = x.ndim == 3
        h = x[None] if unbatched else x
        y = conv2d_same(h, kernel, self.stride)
        y = y + jnp.reshape(bias, (1, 1, 1, self.features))
        return y[0] if unbatched else y


class ConvTrunk(nn.Module):
    """Conv feature-point encoder: image [H, W, 3] -> [2 * num_filters[-1]] feature points.

    conv1 5x5 stride 2 SAME ReLU (64x80 -> 32x40), conv2 and conv3 5x5 stride 1 SAME
    ReLU, then :func:`spatial_softmax`. 15 filters each gives 30 feature points.
    Weights N(0, init_std^2), biases 0 (original). The image enters as
    ``input_scale * as_float_image(image)``: with the default 255 the conv stack sees raw pixel
    values, as the original's did (a policy's :class:`ObsNormalizer` first subtracts its mean
    image, :func:`center_image`, so a float image with negative values arrives here). The
    scale matters at initialisation: the three bias-free ReLU layers are linear in it, so with
    N(0, 0.01^2) weights on [0, 1] pixels the spatial softmax's logits are about 5e-4 and the
    feature points vary over the images by about 1e-6 (the network starts blind to the
    target), on raw pixels by about 255 times more. The layers are :class:`Conv2D`
    (``flax.linen.Conv``'s parameters and values, a gradient that is fast inside loops).
    """

    num_filters: Sequence[int] = (15, 15, 15)
    kernel_size: int = 5
    init_std: float = 0.01
    input_scale: float = 255.0

    @nn.compact
    def __call__(self, image: Array) -> Array:
        h = self.input_scale * as_float_image(image)
        for i, f in enumerate(self.num_filters):
            h = Conv2D(f, self.kernel_size, stride=2 if i == 0 else 1, init_std=self.init_std,
                       name=f"conv{i + 1}")(h)
            h = nn.relu(h)
        return spatial_softmax(h)


class ConvPolicy(nn.Module):
    """The image policy (reference section 5): conv trunk + fully connected head.

    Input: one observation {"image": [64, 80, 3] float in [0, 1] or uint8, "state": [10]}.
    mean = head([state, feature_points]) with head = ReLU layers ``hidden`` -> linear
    out_dim. The paper says 3 fully connected layers of 20 (the default); the original
    code had 2 ReLU layers of 20 and a linear output (``hidden=(20, 20)``).

    ``features(image) -> [30]`` exposes the trunk (call it with
    ``module.apply(variables, image, method=ConvPolicy.features)`` or via
    :func:`make_features_fn`), so the reward net and S3G can reuse the conv features.
    ``head_from_features(state, features) -> mean`` is the rest of the network
    (:func:`make_head_fn`); ``__call__`` is exactly their composition, so callers whose
    rows share a few images can run the trunk once per image and only the head per row.
    The trunk's parameters live under ``params["trunk"]``.
    """

    out_dim: int
    hidden: Sequence[int] = (20, 20, 20)
    num_filters: Sequence[int] = (15, 15, 15)
    init_std: float = 0.01
    input_scale: float = 255.0  # see ConvTrunk
    trunk_init_std: Optional[float] = None  # the conv layers' initial weight std (None: init_std)

    def setup(self):
        trunk_std = self.init_std if self.trunk_init_std is None else self.trunk_init_std
        self.trunk = ConvTrunk(num_filters=self.num_filters, init_std=trunk_std, input_scale=self.input_scale)
        self.head = MLP(self.out_dim, hidden=self.hidden, init_std=self.init_std)

    def features(self, image: Array) -> Array:
        return self.trunk(image)

    def head_from_features(self, state: Array, feats: Array) -> Array:
        state = jnp.asarray(state, jnp.float32)
        return self.head(jnp.concatenate([state, feats], axis=-1))

    def __call__(self, obs: dict) -> Array:
        return self.head_from_features(obs["state"], self.trunk(obs["image"]))


# ----------------------------------------------------------------------------------------
# Observation normaliser and parameter containers
# ----------------------------------------------------------------------------------------


class ObsNormalizer(NamedTuple):
    """obs_n = obs * scale + bias (elementwise) on the robot-state dims; an image policy's
    image enters its conv trunk as image - image_mean (:func:`center_image`).

    scale, bias: [dO] (robot-state dims); image_mean: [H, W, C] in [0, 1] pixel units (an
    image policy's), or None (no image).
    """

    scale: Array
    bias: Array
    image_mean: Optional[Array] = None


class PolicyParams(NamedTuple):
    """A policy's parameters: flax variables ``net`` and the (frozen) ``obs_norm``."""

    net: PyTree
    obs_norm: ObsNormalizer


def identity_normalizer(dim: int, image_shape: Optional[Sequence[int]] = None) -> ObsNormalizer:
    """The normaliser that changes nothing: scale 1, bias 0 on [dim] state dims and, with
    ``image_shape`` [H, W, C], an all-zero image mean."""
    image_mean = None if image_shape is None else jnp.zeros(tuple(image_shape), jnp.float32)
    return ObsNormalizer(jnp.ones((dim,), jnp.float32), jnp.zeros((dim,), jnp.float32), image_mean)


def fit_obs_normalizer(obs: Array, min_std: float = 1e-3, images: Optional[Array] = None) -> ObsNormalizer:
    """Normaliser from a batch of observations (original, computed once).

    Args:
      obs: [B, dO] flat observations (for the image policy: the "state" entries only).
      images: optional [K, H, W, C] images (uint8, or float in [0, 1]) of the image policy.
    Returns:
      ObsNormalizer with scale = 1 / max(std, min_std), bias = -mean * scale, each [dO], and
      image_mean = the mean image [H, W, C] in [0, 1] units (None without ``images``).
    """
    chex.assert_rank(obs, 2)
    obs = jnp.asarray(obs, jnp.float32)
    scale = 1.0 / jnp.maximum(jnp.std(obs, axis=0), min_std)
    bias = -jnp.mean(obs, axis=0) * scale
    image_mean = None
    if images is not None:
        chex.assert_rank(images, 4)
        image_mean = jnp.mean(as_float_image(images), axis=0)
    return ObsNormalizer(scale, bias, image_mean)


def center_image(norm: ObsNormalizer, image: Array) -> Array:
    """The conv trunk's input: ``image`` [..., H, W, C] minus ``norm.image_mean`` in [0, 1]
    pixel units (a float image), or ``image`` unchanged when the normaliser has no image mean.

    The images of one task differ only where the MDPs differ (the vision reacher: its target);
    with their mean subtracted the static scene is gone from the input, so the trunk's filters
    respond to what varies (docs/fidelity.md, "image input (vision policy)").
    """
    if norm.image_mean is None:
        return image
    return as_float_image(image) - jax.lax.stop_gradient(norm.image_mean)


def normalize_obs(norm: ObsNormalizer, obs: PyTree) -> PyTree:
    """Apply ``norm`` to a flat observation [dO], or to a dict observation's "state" and (with
    an image mean) its "image" (:func:`center_image`)."""
    norm = jax.lax.stop_gradient(norm)
    if isinstance(obs, dict):
        out = dict(obs)
        out["state"] = jnp.asarray(obs["state"], jnp.float32) * norm.scale + norm.bias
        if "image" in obs:
            out["image"] = center_image(norm, obs["image"])
        return out
    return jnp.asarray(obs, jnp.float32) * norm.scale + norm.bias


def _state_dim(example_obs: PyTree) -> int:
    if isinstance(example_obs, dict):
        return example_obs["state"].shape[-1]
    return example_obs.shape[-1]


def init_policy(module: nn.Module, key: Array, example_obs: PyTree,
                obs_norm: ObsNormalizer | None = None) -> PolicyParams:
    """Initialise a policy from ONE example observation (flat [dO] or an image dict)."""
    net = module.init(key, example_obs)
    if obs_norm is None:
        image_shape = jnp.shape(example_obs["image"]) if isinstance(example_obs, dict) else None
        obs_norm = identity_normalizer(_state_dim(example_obs), image_shape)
    return PolicyParams(net, obs_norm)


@dataclasses.dataclass(frozen=True)
class PolicyApply:
    """apply_fn(params: PolicyParams, obs) -> mean [dU], for ONE observation.

    A hashable callable (equal for equal modules), so it can be a static argument of
    ``jax.jit`` and the static ``apply_fn`` field of ``types.NetworkPolicy``.
    """

    module: nn.Module

    def __call__(self, params: PolicyParams, obs: PyTree) -> Array:
        return self.module.apply(params.net, normalize_obs(params.obs_norm, obs))


def make_policy_apply(module: nn.Module) -> Callable[[PolicyParams, PyTree], Array]:
    """The ``apply_fn(params, obs) -> mean`` of ``module`` (obs normalised first)."""
    return PolicyApply(module)


@dataclasses.dataclass(frozen=True)
class FeaturesApply:
    """features(params, image [H, W, 3]) -> [2 * filters] of a :class:`ConvPolicy`; with
    ``params`` a :class:`PolicyParams` the image is first centred by its normaliser
    (:func:`center_image`), as the policy itself sees it; raw flax variables take it as given."""

    module: nn.Module

    def __call__(self, params: PyTree, image: Array) -> Array:
        if isinstance(params, PolicyParams):  # the image as the policy sees it (center_image)
            image, net = center_image(params.obs_norm, image), params.net
        else:
            net = params
        return self.module.apply(net, image, method=type(self.module).features)


def make_features_fn(module: ConvPolicy) -> Callable[[PyTree, Array], Array]:
    """``features(params, image) -> [30]``; params: PolicyParams or raw flax variables."""
    return FeaturesApply(module)


@dataclasses.dataclass(frozen=True)
class HeadApply:
    """head(params: PolicyParams, features [2 * filters], state [dO]) -> mean [dU] of a
    :class:`ConvPolicy`, for ONE row; the state is normalised first, as in
    :class:`PolicyApply`, so ``head(p, features(p, image), state)`` equals
    ``PolicyApply(module)(p, {"image": image, "state": state})``."""

    module: nn.Module

    def __call__(self, params: PolicyParams, feats: Array, state: Array) -> Array:
        state = normalize_obs(params.obs_norm, state)
        return self.module.apply(params.net, state, feats, method=type(self.module).head_from_features)


def make_head_fn(module: ConvPolicy) -> Callable[[PolicyParams, Array, Array], Array]:
    """``head(params, features, state) -> mean``: the image policy after its conv trunk."""
    return HeadApply(module)


def trainable_mask(params: PyTree, frozen: Sequence[str] = ()) -> PyTree:
    """Bool pytree like ``params``: False for ObsNormalizer leaves and for every leaf
    under a flax submodule whose name is in ``frozen`` (e.g. ``("trunk",)`` for the
    original's FC-only S-step steps), True elsewhere."""
    frozen = tuple(frozen)

    def mark(path, node):
        if isinstance(node, ObsNormalizer):
            return jax.tree.map(lambda _: False, node)
        names = {getattr(p, "key", getattr(p, "name", None)) for p in path}
        return not any(n in names for n in frozen)

    return jax.tree_util.tree_map_with_path(
        mark, params, is_leaf=lambda n: isinstance(n, ObsNormalizer))
