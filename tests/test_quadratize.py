"""Sample-averaged quadratic cost models: exact on quadratics, finite differences otherwise."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from s3g_jax.control import quadratize

N, T, dX, dU = 4, 5, 3, 2
D = dX + dU


def samples(seed, n=N):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, T, dX)), rng.normal(size=(n, T, dU))


def quadratic_params(seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(T, D, D))
    return dict(C=0.5 * (A + A.transpose(0, 2, 1)), c=rng.normal(size=(T, D)), c0=rng.normal(size=T))


def quadratic_cost(x, u, t, params):
    y = jnp.concatenate([x, u])
    return 0.5 * y @ params["C"][t] @ y + params["c"][t] @ y + params["c0"][t]


def smooth_cost_np(x, u, t):
    """A non-quadratic cost in NumPy (float64), for finite differences."""
    return (np.sum(np.sin(x)) * (1.0 + 0.1 * t) + 0.5 * np.sum(u ** 2 * np.exp(0.3 * x[:dU]))
            + np.log(1.0 + x @ x) + 0.1 * np.sum(u) ** 3)


def smooth_cost(x, u, t):
    return (jnp.sum(jnp.sin(x)) * (1.0 + 0.1 * t) + 0.5 * jnp.sum(u ** 2 * jnp.exp(0.3 * x[:dU]))
            + jnp.log(1.0 + x @ x) + 0.1 * jnp.sum(u) ** 3)


def fd_expansion(fn, y, t, h=1e-4):
    """Value, central-difference gradient and Hessian of fn([x; u]) at y (float64)."""
    f = lambda z: fn(z[:dX], z[dX:], t)
    eye = np.eye(D)
    grad = np.array([(f(y + h * e) - f(y - h * e)) / (2 * h) for e in eye])
    hess = np.zeros((D, D))
    for i in range(D):
        for k in range(D):
            hess[i, k] = (f(y + h * eye[i] + h * eye[k]) - f(y + h * eye[i] - h * eye[k])
                          - f(y - h * eye[i] + h * eye[k]) + f(y - h * eye[i] - h * eye[k])) / (4 * h * h)
    return f(y), grad, hess


_expand_q = jax.jit(functools.partial(quadratize.expand_with_values, quadratic_cost))
_expand_s = jax.jit(functools.partial(quadratize.expand_with_values, smooth_cost))


def test_exact_for_quadratic_cost():
    x, u = samples(0)
    params = quadratic_params(1)
    model, values = _expand_q(jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32),
                              jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params))
    np.testing.assert_allclose(model.C, params["C"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(model.c, params["c"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(model.c0, params["c0"], rtol=1e-4, atol=1e-4)
    y = np.concatenate([x, u], axis=2)
    expected = (0.5 * np.einsum("nti,tij,ntj->nt", y, params["C"], y) + np.einsum("nti,ti->nt", y, params["c"])
                + params["c0"])
    np.testing.assert_allclose(values, expected, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(quadratize.evaluate(model, jnp.asarray(x, jnp.float32),
                                                   jnp.asarray(u, jnp.float32)), expected, rtol=1e-4, atol=1e-4)


def test_matches_finite_differences_for_smooth_cost():
    x, u = samples(2)
    model, values = _expand_s(jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32))
    C = np.zeros((T, D, D))
    c = np.zeros((T, D))
    c0 = np.zeros(T)
    vals = np.zeros((N, T))
    for n in range(N):
        for t in range(T):
            y = np.concatenate([x[n, t], u[n, t]])
            l, g, H = fd_expansion(smooth_cost_np, y, t)
            vals[n, t] = l
            C[t] += H / N
            c[t] += (g - H @ y) / N
            c0[t] += (l - y @ g + 0.5 * y @ H @ y) / N
    np.testing.assert_allclose(values, vals, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(model.C, C, rtol=1e-3, atol=2e-3)
    np.testing.assert_allclose(model.c, c, rtol=1e-3, atol=2e-3)
    np.testing.assert_allclose(model.c0, c0, rtol=1e-3, atol=2e-3)
    np.testing.assert_array_equal(model.C, np.swapaxes(np.asarray(model.C), 1, 2))  # symmetric


def test_extra_arguments_equal_closure():
    x, u = (jnp.asarray(a, jnp.float32) for a in samples(3))
    params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), quadratic_params(4))
    # params are traced through jit (a learned cost can be updated without recompiling)
    with_args = jax.jit(lambda p: quadratize.expand(quadratic_cost, x, u, p))(params)
    closure = jax.jit(lambda: quadratize.expand(lambda xt, ut, t: quadratic_cost(xt, ut, t, params), x, u))()
    for a, b in zip(with_args, closure):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_vmap_over_conditions_equals_unbatched():
    xs, us = samples(5, 3 * N)
    xs = jnp.asarray(xs.reshape(3, N, T, dX), jnp.float32)
    us = jnp.asarray(us.reshape(3, N, T, dU), jnp.float32)
    model_b, values_b = jax.jit(jax.vmap(functools.partial(quadratize.expand_with_values, smooth_cost)))(xs, us)
    for i in range(3):
        model, values = _expand_s(xs[i], us[i])
        np.testing.assert_allclose(values, values_b[i], rtol=1e-5, atol=1e-5)
        for a, b in zip(model, model_b):
            np.testing.assert_allclose(a, b[i], rtol=1e-5, atol=1e-5)
