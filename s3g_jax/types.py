"""The pytrees every part of s3g_jax speaks.

All containers are ``NamedTuple`` s (pytrees, positional construction) or flax
``struct`` dataclasses when they must hold a static function. Shapes use
``T`` (horizon), ``dX`` (state), ``dU`` (action); leading batch axes (MDPs
``M``, samples ``N``, proposals ``K``) are added by ``jax.vmap`` and never
assumed inside a function unless its docstring says so.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array
PyTree = Any


class LinearGaussianPolicy(NamedTuple):
    """Time-varying linear-Gaussian controller u_t ~ N(K_t x_t + k_t, cov_t).

    K: [T, dU, dX]; k: [T, dU]; cov: [T, dU, dU] (symmetric positive definite).
    """

    K: Array
    k: Array
    cov: Array


class LinearDynamics(NamedTuple):
    """Time-varying linear-Gaussian dynamics x_{t+1} ~ N(F_t [x_t; u_t] + f_t, cov_t).

    F: [T, dX, dX+dU]; f: [T, dX]; cov: [T, dX, dX]; x0_mean: [dX]; x0_cov: [dX, dX].
    The entries for the last step (t = T-1) are unused by the forward pass.
    """

    F: Array
    f: Array
    cov: Array
    x0_mean: Array
    x0_cov: Array


class QuadraticCost(NamedTuple):
    """Time-varying quadratic cost: cost_t(y) = 0.5 y^T C_t y + c_t^T y + c0_t, y = [x; u].

    C: [T, dX+dU, dX+dU]; c: [T, dX+dU]; c0: [T].
    """

    C: Array
    c: Array
    c0: Array


class Trajectories(NamedTuple):
    """A batch of sampled trajectories.

    x: [..., T, dX] states; u: [..., T, dU] actions (unclipped, as the cost sees
    them); obs: the policy's observations, [..., T, dO] for state-based tasks, or
    a dict for the vision task (see ``s3g_jax.envs.reacher_vision``); cost:
    [..., T] true per-step cost, only for samples drawn in labeled MDPs, else
    ``None`` (the information barrier: unlabeled samples carry no reward).
    """

    x: Array
    u: Array
    obs: PyTree
    cost: Optional[Array]


@struct.dataclass
class NetworkPolicy:
    """A neural-network policy u ~ N(apply_fn(params, obs), diag(var)).

    apply_fn(params, obs) -> mean, called on ONE observation (vmapped by callers);
    params: the network's parameters (a pytree); var: [dU] diagonal variance.
    """

    params: PyTree
    var: Array
    apply_fn: Callable = struct.field(pytree_node=False)

    def mean(self, obs: PyTree) -> Array:
        return self.apply_fn(self.params, obs)


def dims(policy: LinearGaussianPolicy) -> tuple[int, int, int]:
    """(T, dU, dX) of a linear-Gaussian policy without leading axes."""
    T, dU, dX = policy.K.shape[-3:]
    return T, dU, dX


def symmetrize(a: Array) -> Array:
    """0.5 (A + A^T) over the last two axes."""
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))
