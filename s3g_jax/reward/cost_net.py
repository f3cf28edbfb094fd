"""The learned cost (reference 4.11.2).

  phi(o)  = W3 relu(W2 relu(W1 o + b1) + b2) + b3        (42 units each, linear last layer)
  c(o, u) = ||A phi(o) + b||^2 + sum_j wu_j u_j^2        (wu fixed, not learned)
  C(tau)  = sum_t c(o_t, u_t)

ONE definition of the trajectory cost is used everywhere: the IOC loss, the reward
regression, and the per-step cost handed to the trajectory optimiser all use c as
written above, with no factor 0.5 (the original halved C in its IOC loss but not in
its iLQR cost value; see docs/fidelity.md).

Initialisation: W's N(0, 0.01^2), biases 0 (original); A = identity and b = 0, so a
fresh cost is ||phi(o)||^2 + action term (the reference does not pin A's
initialiser; identity keeps the quadratic form well conditioned from the start).

Observations are flat vectors [dO]. For the vision task the caller either passes
[robot state, 30 frozen conv feature points] to :class:`CostNet` (what the original
ran), or uses :class:`VisionCostNet`, which embeds the policy's conv trunk
(``networks.ConvTrunk``, parameters under ``params["trunk"]``), can be initialised from
a trained ConvPolicy (:func:`init_trunk_from_policy`) and fine-tunes it only when
``train_conv`` is True.

Functions over parameters come from :func:`make_cost_fns` (a hashable :class:`CostFns`):
``step_cost(params, o, u)``, ``quadratic_part(params, o)``, ``trajectory_cost(params, o, u)``,
``trajectory_parts(params, o, u)`` (per-step costs and quadratic parts from one pass),
``features(params, o)``; ``params`` are the module's flax variables.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from s3g_jax.policy.networks import ConvTrunk, PolicyParams

Array = jax.Array
PyTree = Any


class _Quadratic(nn.Module):
    """q(phi) = ||A phi + b||^2 with A initialised to identity and b to 0."""

    dim: int

    def setup(self):
        self.A = self.param("A", lambda key, shape: jnp.eye(shape[0], dtype=jnp.float32), (self.dim, self.dim))
        self.b = self.param("b", nn.initializers.zeros, (self.dim,))

    def __call__(self, phi: Array) -> Array:
        z = self.A @ phi + self.b
        return jnp.sum(jnp.square(z))

    def of_affine(self, h: Array, W: Array, c: Array) -> Array:
        """q(h W + c) for phi = h W + c (h [dH], W [dH, dim], c [dim]), with A folded in:
        A phi + b = h (W A^T) + (A c + b). Under vmap over h the [dH, dim] product W A^T is
        formed once, so each row costs one matrix-vector product less than q(phi)."""
        z = h @ (W @ self.A.T) + (self.A @ c + self.b)
        return jnp.sum(jnp.square(z), axis=-1)  # h [T, dH] (rows): [T]


# Hidden widths are padded with zero weights to a multiple of this inside the computation
# (the parameters keep their shapes): the padded units are exactly 0 and get no gradient,
# and the CPU's matrix products run faster on whole SIMD widths (42 -> 48 units: a bare
# 500-row forward and backward pass 0.21 -> 0.16 ms here, the whole reward update about 6 %
# faster, benchmarks/README.md).
_PAD_TO = 16


def _pad_amount(n: int) -> int:
    return -n % _PAD_TO


def _pad_matrix(W: Array, rows: int, cols: int) -> Array:
    return jnp.pad(W, ((0, rows), (0, cols))) if rows or cols else W


class _Dense(nn.Module):
    """y = x W + b with flax ``nn.Dense``'s parameters ("kernel" [d_in, features], "bias"),
    on an input whose last ``pad_in`` entries are zero padding (d_in = x.shape[-1] - pad_in),
    the output zero-padded by ``pad_out`` entries."""

    features: int
    init_std: float

    @nn.compact
    def __call__(self, x: Array, pad_in: int = 0, pad_out: int = 0) -> Array:
        W = self.param("kernel", nn.initializers.normal(self.init_std), (x.shape[-1] - pad_in, self.features))
        b = self.param("bias", nn.initializers.zeros, (self.features,))
        return x @ _pad_matrix(W, pad_in, pad_out) + jnp.pad(b, (0, pad_out))


class _FeatureMLP(nn.Module):
    hidden: Sequence[int]
    feature_dim: int
    init_std: float

    @nn.compact
    def __call__(self, o: Array, last_hidden: bool = False) -> Array:
        """phi(o) [feature_dim]; with ``last_hidden`` the last hidden layer's output,
        zero-padded to a multiple of ``_PAD_TO`` (hidden widths are padded inside the
        computation, see _PAD_TO; call without it first to create every parameter)."""
        h = jnp.asarray(o, jnp.float32)
        pad_in = 0
        for i, width in enumerate(self.hidden):
            pad_out = _pad_amount(width)
            h = nn.relu(_Dense(width, self.init_std, name=f"hidden_{i}")(h, pad_in, pad_out))
            pad_in = pad_out
        if last_hidden:
            return h
        return _Dense(self.feature_dim, self.init_std, name="feat")(h, pad_in)


def _quadratic_of_features(module: nn.Module, x: Array) -> Array:
    """||A phi(x) + b||^2 of ``module.phi`` (a _FeatureMLP) and ``module.quad`` (a _Quadratic),
    with A folded into phi's final layer (:meth:`_Quadratic.of_affine`): the same value as
    ``module.quad(module.phi(x))`` to float32 rounding, one [dH, dim] product cheaper per row."""
    if module.is_initializing():
        return module.quad(module.phi(x))
    feat = module.phi.variables["params"]["feat"]
    h = module.phi(x, last_hidden=True)  # [dH + padding]
    W = feat["kernel"]
    return module.quad.of_affine(h, _pad_matrix(W, h.shape[-1] - W.shape[0], 0), feat["bias"])


def _freeze_fields(module: nn.Module) -> None:
    # Store array/list fields as tuples so the module stays hashable (jit static args).
    wu = np.ravel(np.asarray(module.wu, np.float64))
    object.__setattr__(module, "wu", tuple(float(w) for w in wu))
    object.__setattr__(module, "hidden", tuple(int(h) for h in module.hidden))


def _action_cost(wu: Sequence[float], u: Array) -> Array:
    wu = jnp.asarray(wu, jnp.float32)
    chex.assert_shape(u, wu.shape)
    return jnp.sum(wu * jnp.square(u))


class CostNet(nn.Module):
    """Cost on ONE flat observation o [dO] and action u [dU].

    Attributes:
      wu: tuple of dU fixed action weights (pass as a keyword).
      hidden: ReLU widths of phi (original (42, 42)).
      feature_dim: size of phi and of the quadratic form (original 42).
      init_std: std of the weight initialiser (original 0.01).
    Methods (via ``module.apply(variables, ..., method=...)``): ``__call__(o, u)`` -> c,
    ``quadratic(o)`` -> ||A phi + b||^2, ``features(o)`` -> phi [feature_dim].
    """

    wu: Sequence[float]
    hidden: Sequence[int] = (42, 42)
    feature_dim: int = 42
    init_std: float = 0.01

    def __post_init__(self):
        _freeze_fields(self)
        super().__post_init__()

    def setup(self):
        self.phi = _FeatureMLP(tuple(self.hidden), self.feature_dim, self.init_std)
        self.quad = _Quadratic(self.feature_dim)

    def features(self, o: Array) -> Array:
        return self.phi(o)

    def quadratic(self, o: Array) -> Array:
        return _quadratic_of_features(self, o)

    def parts(self, o: Array, u: Array) -> tuple[Array, Array]:
        """(||A phi(o) + b||^2, sum_j wu_j u_j^2): c(o, u) is their sum."""
        return self.quadratic(o), _action_cost(self.wu, u)

    def __call__(self, o: Array, u: Array) -> Array:
        return self.quadratic(o) + _action_cost(self.wu, u)


class VisionCostNet(nn.Module):
    """Cost on ONE image observation {"image": [H, W, 3], "state": [dS]} and action u.

    phi is applied to [state, trunk(image)] (trunk = the ConvPolicy's conv layers +
    spatial softmax). With ``train_conv`` False the trunk's output is wrapped in
    ``stop_gradient``, so the conv parameters receive zero gradients (frozen features);
    with True the features are fine-tuned end-to-end by the IOC objective.
    """

    wu: Sequence[float]
    hidden: Sequence[int] = (42, 42)
    feature_dim: int = 42
    num_filters: Sequence[int] = (15, 15, 15)
    init_std: float = 0.01
    train_conv: bool = False

    def __post_init__(self):
        _freeze_fields(self)
        super().__post_init__()

    def setup(self):
        self.trunk = ConvTrunk(num_filters=tuple(self.num_filters), init_std=self.init_std)
        self.phi = _FeatureMLP(tuple(self.hidden), self.feature_dim, self.init_std)
        self.quad = _Quadratic(self.feature_dim)

    def _phi_input(self, o: dict) -> Array:
        img_feats = self.trunk(o["image"])
        if not self.train_conv:
            img_feats = jax.lax.stop_gradient(img_feats)
        state = jnp.asarray(o["state"], jnp.float32)
        return jnp.concatenate([state, img_feats], axis=-1)

    def features(self, o: dict) -> Array:
        return self.phi(self._phi_input(o))

    def quadratic(self, o: dict) -> Array:
        return _quadratic_of_features(self, self._phi_input(o))

    def parts(self, o: dict, u: Array) -> tuple[Array, Array]:
        """(||A phi(o) + b||^2, sum_j wu_j u_j^2): c(o, u) is their sum."""
        return self.quadratic(o), _action_cost(self.wu, u)

    def __call__(self, o: dict, u: Array) -> Array:
        return self.quadratic(o) + _action_cost(self.wu, u)

    def trajectory_parts(self, o: dict, u: Array) -> tuple[Array, Array]:
        """(per-step costs [T], quadratic parts [T]) of ONE trajectory whose image is the same at
        every step: o {"state": [T, dS], "image": [H, W, 3]} (the t = 0 frame), u [T, dU]. The
        trunk runs once; every step equals ``parts`` of {"state": state_t, "image": image}."""
        img_feats = self.trunk(o["image"])
        if not self.train_conv:
            img_feats = jax.lax.stop_gradient(img_feats)
        state = jnp.asarray(o["state"], jnp.float32)
        rows = jnp.concatenate([state, jnp.broadcast_to(img_feats, (state.shape[0],) + img_feats.shape)], axis=-1)
        q = _quadratic_of_features(self, rows)
        a = jax.vmap(lambda ut: _action_cost(self.wu, ut))(u)
        return q + a, q


def init_trunk_from_policy(cost_params: PyTree, policy_params: PyTree) -> PyTree:
    """Copy a trained ConvPolicy's conv trunk into VisionCostNet variables.

    Args:
      cost_params: VisionCostNet variables ({"params": {"trunk": ..., ...}}).
      policy_params: ConvPolicy ``PolicyParams`` or its raw flax variables.
    """
    net = policy_params.net if isinstance(policy_params, PolicyParams) else policy_params
    inner = dict(cost_params["params"])
    inner["trunk"] = net["params"]["trunk"]
    out = dict(cost_params)
    out["params"] = inner
    return out


def init_cost(module: nn.Module, key: Array, example_obs: PyTree, example_u: Array) -> PyTree:
    """Flax variables of a cost module from ONE example (o, u)."""
    return module.init(key, example_obs, example_u)


@dataclasses.dataclass(frozen=True)
class CostFns:
    """Pure functions of a cost module's parameters (hashable: a valid jit static arg)."""

    module: nn.Module

    def step_cost(self, params: PyTree, o: PyTree, u: Array) -> Array:
        """c(o, u) for ONE step: o [dO] (or an image dict), u [dU] -> scalar."""
        return self.module.apply(params, o, u)

    def quadratic_part(self, params: PyTree, o: PyTree) -> Array:
        """||A phi(o) + b||^2 for ONE step (the monotonic regulariser's quantity)."""
        return self.module.apply(params, o, method=type(self.module).quadratic)

    def features(self, params: PyTree, o: PyTree) -> Array:
        """phi(o) [feature_dim] for ONE step."""
        return self.module.apply(params, o, method=type(self.module).features)

    def step_costs(self, params: PyTree, o: PyTree, u: Array) -> Array:
        """Per-step costs of one trajectory: o [T, ...], u [T, dU] -> [T]."""
        return jax.vmap(self.step_cost, in_axes=(None, 0, 0))(params, o, u)

    def quadratic_parts(self, params: PyTree, o: PyTree) -> Array:
        """Per-step quadratic parts of one trajectory: o [T, ...] -> [T]."""
        return jax.vmap(self.quadratic_part, in_axes=(None, 0))(params, o)

    def trajectory_cost(self, params: PyTree, o: PyTree, u: Array) -> Array:
        """C(tau) = sum_t c(o_t, u_t) (no 0.5): o [T, ...], u [T, dU] -> scalar."""
        return jnp.sum(self.step_costs(params, o, u))

    def trajectory_parts(self, params: PyTree, o: PyTree, u: Array) -> tuple[Array, Array]:
        """(step_costs, quadratic_parts) of one trajectory, o [T, ...], u [T, dU] -> ([T], [T]),
        from ONE network pass per step where the module has a ``parts`` method (``CostNet``,
        ``VisionCostNet``: c = quadratic part + action term); two passes otherwise. A
        ``VisionCostNet`` trajectory may carry one image for all its steps (o {"state": [T, dS],
        "image": [H, W, 3]}): its trunk then runs once (``VisionCostNet.trajectory_parts``)."""
        if hasattr(type(self.module), "trajectory_parts") and isinstance(o, dict) and jnp.ndim(o["image"]) == 3:
            # one image for the whole trajectory (VisionCostNet): the trunk runs once
            return self.module.apply(params, o, u, method=type(self.module).trajectory_parts)
        if not hasattr(type(self.module), "parts"):
            return self.step_costs(params, o, u), self.quadratic_parts(params, o)
        step = lambda oo, uu: self.module.apply(params, oo, uu, method=type(self.module).parts)
        q, a = jax.vmap(step)(o, u)
        return q + a, q


def make_cost_fns(module: nn.Module) -> CostFns:
    return CostFns(module)
