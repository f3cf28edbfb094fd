"""Quadratic cost model from samples (reference 4.2).

For every sample n and step t the cost is expanded to second order in y = [x; u] at the sample's
y_hat = [x_nt; u_nt] (value l, gradient g, Hessian H by automatic differentiation), the local expansion
is rewritten as a global quadratic in y

    0.5 y^T H y + (g - H y_hat)^T y + (l - y_hat^T g + 0.5 y_hat^T H y_hat),

and the three coefficients are averaged over the N samples. The same cost function (true or learned,
``cost_fn(x_t, u_t, t, *args)``) is thus the one the LQG step optimises.
"""

from __future__ import annotations

from typing import Callable

import chex
import jax
import jax.numpy as jnp

from s3g_jax.linalg import full_precision
from s3g_jax.types import QuadraticCost, symmetrize

Array = jax.Array


def _local(cost_fn: Callable, dx: int, x: Array, u: Array, t: Array, args: tuple):
    """Value, gradient [dX+dU] and Hessian [dX+dU, dX+dU] of the cost at one (x, u, t)."""

    def f(y):
        return cost_fn(y[:dx], y[dx:], t, *args)

    y = jnp.concatenate([x, u])
    value, grad = jax.value_and_grad(f)(y)
    hess = jax.hessian(f)(y)
    return value, grad, hess, y


@full_precision
def expand_with_values(cost_fn: Callable, x: Array, u: Array, *args) -> tuple[QuadraticCost, Array]:
    """Sample-averaged global quadratic model of ``cost_fn`` and the per-sample costs.

    cost_fn(x [dX], u [dU], t int32 scalar, *args) -> scalar; x: [N, T, dX]; u: [N, T, dU]; args: extra
    arguments passed unchanged (for example a learned cost's parameters).
    Returns (QuadraticCost with C [T, dX+dU, dX+dU] (symmetrised), c [T, dX+dU], c0 [T],
    costs [N, T]).
    """
    chex.assert_rank([x, u], 3)
    chex.assert_equal_shape_prefix([x, u], 2)
    _, t_len, dx = x.shape
    ts = jnp.arange(t_len, dtype=jnp.int32)

    def per_sample(xn, un):
        return jax.vmap(lambda xt, ut, t: _local(cost_fn, dx, xt, ut, t, args))(xn, un, ts)

    value, grad, hess, y = jax.vmap(per_sample)(x, u)  # [N, T], [N, T, D], [N, T, D, D], [N, T, D]
    hess = symmetrize(hess)
    hy = jnp.einsum("ntij,ntj->nti", hess, y)
    lin = grad - hy
    const = value - jnp.sum(y * grad, axis=-1) + 0.5 * jnp.sum(y * hy, axis=-1)
    cost = QuadraticCost(
        C=symmetrize(jnp.mean(hess, axis=0)),
        c=jnp.mean(lin, axis=0),
        c0=jnp.mean(const, axis=0),
    )
    return cost, value


@full_precision
def expand(cost_fn: Callable, x: Array, u: Array, *args) -> QuadraticCost:
    """Sample-averaged global quadratic model of ``cost_fn`` (see ``expand_with_values``)."""
    return expand_with_values(cost_fn, x, u, *args)[0]


def evaluate(cost: QuadraticCost, x: Array, u: Array) -> Array:
    """Per-step value of a quadratic cost model. x: [..., T, dX]; u: [..., T, dU] -> [..., T]."""
    chex.assert_equal_shape_prefix([x, u], x.ndim - 1)
    y = jnp.concatenate([x, u], axis=-1)
    return (0.5 * jnp.einsum("...ti,tij,...tj->...t", y, cost.C, y)
            + jnp.einsum("...ti,ti->...t", y, cost.c) + cost.c0)
