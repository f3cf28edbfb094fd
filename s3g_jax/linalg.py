"""Small dense linear algebra in plain JAX (no LAPACK custom calls).

The matrices of this library are small (at most dX + dU <= 46) and come in large
batches. On CPU, XLA lowers batched ``jnp.linalg.cholesky`` / triangular solves to
LAPACK kernels that split the batch over the intra-op thread pool; when several such
kernels run concurrently on a small machine (2 cores) they can wait on each other
forever (observed here inside one compiled MDGPS iteration). These loop-based
versions are ordinary XLA ops: they vectorise over any ``vmap`` batch, differentiate,
and never call out of the compiled program.

Conventions follow ``jnp.linalg`` / ``jax.scipy.linalg``: ``cholesky`` returns the lower
factor and NaN where the matrix is not positive definite.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp

Array = jax.Array


def matmul_precision() -> str:
    """The precision :func:`full_precision` traces with: ``$S3G_JAX_MATMUL_PRECISION`` or "highest"."""
    return os.environ.get("S3G_JAX_MATMUL_PRECISION", "highest")


def full_precision(fn):
    """``fn`` traced with float32 matrix products at full precision.

    On recent NVIDIA GPUs XLA's default for float32 ``dot``/``conv`` is TensorFloat-32
    (10-bit mantissa, relative error ~1e-3). The Riccati recursion, the dynamics
    regression and the KL dual search are ill-conditioned enough that such errors
    change the result at O(1) (measured on an H100: a vmapped and an unvmapped run of
    the same S3G iteration disagreed). Every numerical entry point of the library is
    wrapped with this, so it holds when the functions are embedded in other code too;
    it costs nothing on CPU, where float32 products are exact float32 already.

    The environment variable ``S3G_JAX_MATMUL_PRECISION`` (read when a function is
    traced) names another precision for experiments (``default``: XLA's own choice).
    """

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        precision = matmul_precision()
        if precision == "default":
            return fn(*args, **kwargs)
        with jax.default_matmul_precision(precision):
            return fn(*args, **kwargs)

    return wrapped


def cholesky(a: Array) -> Array:
    """Lower Cholesky factor of a symmetric positive-definite a [..., n, n]; NaN if not PD."""
    if a.ndim > 2:
        return jax.vmap(cholesky)(a)
    n = a.shape[-1]
    idx = jnp.arange(n)

    def column(j, L):
        row = L[j]  # L[j, k] for k < j, zeros elsewhere
        d = a[j, j] - jnp.dot(row, row)
        ljj = jnp.sqrt(d)
        col = (a[:, j] - L @ row) / ljj
        col = jnp.where(idx > j, col, 0.0)
        col = col.at[j].set(ljj)
        return L.at[:, j].set(col)

    return jax.lax.fori_loop(0, n, column, jnp.zeros_like(a))


def solve_lower(L: Array, b: Array) -> Array:
    """x with L x = b for lower-triangular L [..., n, n] and b [..., n] or [..., n, m]."""
    if L.ndim > 2:
        return jax.vmap(solve_lower)(L, b)
    vec = b.ndim == 1
    B = b[:, None] if vec else b
    n = L.shape[-1]

    def row(i, x):
        xi = (B[i] - L[i] @ x) / L[i, i]
        return x.at[i].set(xi)

    x = jax.lax.fori_loop(0, n, row, jnp.zeros_like(B))
    return x[:, 0] if vec else x


def solve_upper(U: Array, b: Array) -> Array:
    """x with U x = b for upper-triangular U [..., n, n] and b [..., n] or [..., n, m]."""
    if U.ndim > 2:
        return jax.vmap(solve_upper)(U, b)
    vec = b.ndim == 1
    B = b[:, None] if vec else b
    n = U.shape[-1]

    def row(k, x):
        i = n - 1 - k
        xi = (B[i] - U[i] @ x) / U[i, i]
        return x.at[i].set(xi)

    x = jax.lax.fori_loop(0, n, row, jnp.zeros_like(B))
    return x[:, 0] if vec else x


def cho_solve(L: Array, b: Array) -> Array:
    """x with (L L^T) x = b, given the lower Cholesky factor L."""
    return solve_upper(jnp.swapaxes(L, -1, -2), solve_lower(L, b))


def spd_inverse(a: Array) -> Array:
    """Inverse of a symmetric positive-definite matrix [..., n, n] (symmetrised)."""
    L = cholesky(a)
    eye = jnp.broadcast_to(jnp.eye(a.shape[-1], dtype=a.dtype), a.shape)
    inv = cho_solve(L, eye)
    return 0.5 * (inv + jnp.swapaxes(inv, -1, -2))


def logdet_from_cholesky(L: Array) -> Array:
    """log det(L L^T) [...] from the lower factor."""
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
