"""The loop-based linear algebra against NumPy/SciPy on random SPD matrices."""

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla

from s3g_jax import linalg


def _spd(rng, n, batch=()):
    a = rng.normal(size=batch + (n, n))
    return a @ np.swapaxes(a, -1, -2) + n * np.eye(n)


def test_cholesky_and_solves_match_scipy():
    rng = np.random.default_rng(0)
    for n in (1, 3, 8, 20):
        a = _spd(rng, n, (4,)).astype(np.float32)
        b = rng.normal(size=(4, n, 3)).astype(np.float32)
        L = np.asarray(jax.jit(linalg.cholesky)(a))
        np.testing.assert_allclose(L, np.linalg.cholesky(a), rtol=1e-4, atol=1e-4)
        x = np.asarray(jax.jit(linalg.cho_solve)(jnp.asarray(L), b))
        ref = np.stack([sla.cho_solve((np.linalg.cholesky(a[i]), True), b[i]) for i in range(4)])
        np.testing.assert_allclose(x, ref, rtol=2e-3, atol=2e-4)
        inv = np.asarray(linalg.spd_inverse(a))
        np.testing.assert_allclose(inv, np.linalg.inv(a), rtol=2e-3, atol=2e-4)
        np.testing.assert_allclose(np.asarray(linalg.logdet_from_cholesky(L)), np.linalg.slogdet(a)[1], rtol=1e-4)


def test_not_positive_definite_gives_nan():
    a = jnp.array([[1.0, 2.0], [2.0, 1.0]])
    assert np.isnan(np.asarray(linalg.cholesky(a))).any()


def test_vector_rhs_vmap_and_grad():
    rng = np.random.default_rng(1)
    a = jnp.asarray(_spd(rng, 5, (3,)), jnp.float32)
    b = jnp.asarray(rng.normal(size=(3, 5)), jnp.float32)
    x = jax.vmap(lambda a, b: linalg.cho_solve(linalg.cholesky(a), b))(a, b)
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(np.asarray(a), np.asarray(b)[..., None])[..., 0],
                               rtol=1e-3, atol=1e-4)
    # d/da of b^T a^-1 b = -(a^-1 b)(a^-1 b)^T
    f = lambda a0: b[0] @ linalg.cho_solve(linalg.cholesky(a0), b[0])
    g = np.asarray(jax.grad(f)(a[0]))
    y = np.linalg.solve(np.asarray(a[0]), np.asarray(b[0]))
    np.testing.assert_allclose(0.5 * (g + g.T), -np.outer(y, y), rtol=1e-3, atol=1e-4)


def _dot_precisions(lowered_text):
    """The precision attribute of every dot_general in a lowered program."""
    import re

    dots = [line for line in lowered_text.splitlines() if "dot_general" in line]
    return dots, [re.search(r"precision = \[(\w+), (\w+)\]", line) for line in dots]


def test_numerical_entry_points_trace_full_precision_products():
    """Accelerators default float32 products to TF32; the library's numerics must not
    (ill-conditioned Riccati / regression solves). Every dot of the lowered programs is
    HIGHEST, also when the caller's own code runs under a low-precision default."""
    from s3g_jax.control import dynamics, lqg
    from s3g_jax.reward import ioc
    from s3g_jax.types import LinearGaussianPolicy

    k = jax.random.split(jax.random.PRNGKey(3), 4)
    N, T, dX, dU = 4, 3, 3, 2
    x = jax.random.normal(k[0], (N, T, dX))
    u = jax.random.normal(k[1], (N, T, dU))
    props = LinearGaussianPolicy(K=jnp.zeros((2, T, dU, dX)), k=jnp.zeros((2, T, dU)),
                                 cov=jnp.broadcast_to(jnp.eye(dU), (2, T, dU, dU)))
    dyn = dynamics.fit(x, u)
    programs = {
        "dynamics.fit": jax.jit(dynamics.fit).lower(x, u),
        "lqg.forward": jax.jit(lqg.forward).lower(dyn, jax.tree.map(lambda a: a[0], props)),
        "ioc.trajectory_log_density": jax.jit(ioc.trajectory_log_density).lower(x, u, props, jnp.array([1.0, 3.0])),
    }
    with jax.default_matmul_precision("bfloat16"):
        programs["dynamics.fit under a bfloat16 default"] = jax.jit(dynamics.fit).lower(x + 1.0, u)
    for name, lowered in programs.items():
        dots, prec = _dot_precisions(lowered.as_text())
        assert dots, name
        assert all(m is not None and m.groups() == ("HIGHEST", "HIGHEST") for m in prec), (name, dots[:2])
