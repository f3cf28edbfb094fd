"""The native MuJoCo backend (s3g_jax.envs.native) against MJX on the reacher tasks."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s3g_jax.envs import native
from s3g_jax.envs.native import native_reset, native_step
from s3g_jax.envs.reacher import make_reacher_mass, make_reacher_vision

K = 10  # control steps
KEY = jax.random.PRNGKey(0)
# float32 MJX against float64 MuJoCo, through joint-limit hits at ~10 rad/s.
RTOL, ATOL = 1e-3, 1e-3


@functools.lru_cache(maxsize=None)
def _task(name):
    return {"reacher_mass": make_reacher_mass, "reacher_vision": make_reacher_vision}[name]()


def _controls(B, seed=0):
    return jnp.asarray(np.random.default_rng(seed).uniform(-1.0, 1.0, (K, B, 2)), jnp.float32)


def mjx_rollout(task, params, U):
    """MJX: jax.vmap(task.step) over K controls; per step qpos, qvel, sensordata and
    the task's state vector. Also the reset state vector."""

    @jax.jit
    def run(params, U):
        st = jax.vmap(task.reset, in_axes=(0, None))(params, KEY)
        x0 = jax.vmap(task.state_vector)(st)

        def body(st, u):
            st = jax.vmap(task.step)(params, st, u)
            x = jax.vmap(task.state_vector)(st)
            return st, (st.data.qpos, st.data.qvel, x, st.data.sensordata)

        return x0, jax.lax.scan(body, st, U)[1]

    return jax.tree_util.tree_map(np.asarray, run(params, U))


def native_rollout(task, params, U):
    @jax.jit
    def run(params, U):
        q, v, s0 = native_reset(task, params, nthread=2)

        def body(c, u):
            q, v, s = native_step(task, params, c[0], c[1], u, nthread=2)
            return (q, v), (q, v, jax.vmap(task.features)(q, v, s), s)

        return s0, jax.lax.scan(body, (q, v), U)[1]

    return jax.tree_util.tree_map(np.asarray, run(params, U))


@functools.lru_cache(maxsize=None)
def _pair(name):
    task = _task(name)
    params = task.labeled()
    U = _controls(params[next(iter(params))].shape[0])
    return mjx_rollout(task, params, U), native_rollout(task, params, U)


def _close(a, b, what):
    err = np.abs(a - b)
    assert np.all(err <= ATOL + RTOL * np.abs(b)), f"{what}: max abs diff {err.max():.3g}"
    return float(err.max())


@pytest.mark.parametrize("name", ["reacher_mass", "reacher_vision"])
def test_native_matches_mjx(name):
    """Same MDPs, same controls: jax.vmap(task.step) + task.state_vector against native."""
    (_, (mq, mv, mx, ms)), (_, (nq, nv, nx, ns)) = _pair(name)
    assert nq.shape == mq.shape and ns.shape == ms.shape and nx.shape == mx.shape
    diffs = [_close(mq, nq, "qpos"), _close(mv, nv, "qvel"), _close(ms, ns, "sensordata"),
             _close(mx, nx, "state vector")]
    print(f"{name}: max |MJX - native| qpos {diffs[0]:.2e} qvel {diffs[1]:.2e} "
          f"sensors {diffs[2]:.2e} x {diffs[3]:.2e}")
    # The arm really moved (and hit its joint limits): the comparison is not vacuous.
    assert np.abs(nq).max() > 2.5


@pytest.mark.parametrize("name", ["reacher_mass", "reacher_vision"])
def test_reset_matches_mjx(name):
    task = _task(name)
    (x_mjx, _), (s0, _) = _pair(name)
    B = x_mjx.shape[0]
    q0 = np.broadcast_to(task.qpos0, (B, task.mj_model.nq))
    v0 = np.broadcast_to(task.qvel0, (B, task.mj_model.nv))
    x_nat = np.asarray(jax.vmap(task.features)(q0, v0, s0))
    np.testing.assert_allclose(x_nat, x_mjx, atol=1e-6)


def test_jit_deterministic_and_eager():
    task = _task("reacher_mass")
    params = task.labeled()
    U = _controls(4)
    _, (q1, v1, x1, s1) = _pair("reacher_mass")[1]
    _, (q2, v2, x2, s2) = native_rollout(task, params, U)  # new trace, same cached batch
    np.testing.assert_array_equal(x1, x2)
    # Eager (no jit), one step at a time. Not bit-identical: XLA may round the masses
    # computed by param_fields differently inside and outside jit.
    q, v, _ = native_reset(task, params)
    for k in range(3):
        q, v, s = native_step(task, params, q, v, U[k])
        np.testing.assert_allclose(np.asarray(q), q1[k], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(s), s1[k], rtol=1e-5, atol=1e-6)


def test_vmap_over_native_step():
    task = _task("reacher_mass")
    params = task.labeled()
    q, v, _ = native_reset(task, params)
    u = _controls(4)[0]
    ref = jax.jit(lambda u: native_step(task, params, q, v, u))(u)
    # Two copies of the batch with different controls, under vmap (extra leading axis).
    uu = jnp.stack([u, -u])
    out = jax.jit(jax.vmap(lambda u: native_step(task, params, q, v, u)))(uu)
    for a, b in zip(out, ref):
        assert a.shape == (2,) + b.shape
        np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b))
    assert not np.allclose(np.asarray(out[0][0]), np.asarray(out[0][1]))


def test_params_rewritten_when_changed():
    task = _task("reacher_mass")
    q = jnp.zeros((2, 2))
    u = jnp.full((2, 2), 0.5)
    light = {"density": jnp.asarray([1e3, 1e3])}
    heavy = {"density": jnp.asarray([1e7, 1e7])}
    a = np.asarray(native_step(task, light, q, q, u)[0])
    b = np.asarray(native_step(task, heavy, q, q, u)[0])
    c = np.asarray(native_step(task, light, q, q, u)[0])
    assert not np.allclose(a, b)
    np.testing.assert_array_equal(a, c)


def test_heavier_arm_moves_less():
    task = _task("reacher_mass")
    params = {"density": jnp.asarray([1e-4, 1e3, 1e6, 1e7, 1e8])}
    q, v, _ = native_reset(task, params)
    u = jnp.full((5, 2), 0.3)
    for _ in range(4):
        q, v, _ = native_step(task, params, q, v, u)
    moved = np.abs(np.asarray(q)).sum(axis=1)
    assert np.all(np.diff(moved) < 0), moved
    assert moved[-1] < 0.1 * moved[0]


def test_heavy_arms_at_joint_limits_match_mjx():
    """Heavy arms pushed into their joint limits: the limit constraints' softness depends on
    dof_invweight0, which mj_setConst recomputes for the native backend and the task's
    param_fields writes for MJX. Without it the two backends part by 0.6 rad here."""
    task = _task("reacher_mass")
    params = {"density": jnp.asarray([1e3, 1e7, 1e8, 10.0**8.3])}
    U = jnp.full((50, 4, 2), 0.5, jnp.float32)
    (_, (mq, _, _, _)), (_, (nq, _, _, _)) = mjx_rollout(task, params, U), native_rollout(task, params, U)
    assert np.abs(nq[-1]).max() > 3.0  # at the limits
    np.testing.assert_allclose(mq, nq, atol=5e-3)


def test_native_threads_from_the_environment(monkeypatch):
    monkeypatch.delenv(native.THREADS_ENV, raising=False)
    assert native.default_threads() == 0
    monkeypatch.setenv(native.THREADS_ENV, "3")
    assert native.default_threads() == 3
    monkeypatch.setenv(native.THREADS_ENV, "many")
    with pytest.raises(ValueError, match="S3G_NATIVE_THREADS='many'"):
        native.default_threads()


def test_precomputed_fields_give_the_same_step_and_bad_fields_raise():
    task = _task("reacher_mass")
    params = {"density": jnp.asarray([1e-4, 1e6, 1e8])}
    q, v, _ = native_reset(task, params)
    u = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, (3, 2)), jnp.float32)
    fields = native.model_fields(task, params)
    step = jax.jit(lambda p, q, v, u, f: native_step(task, p, q, v, u, fields=f))
    a = native_step(task, params, q, v, u)
    b = step(params, q, v, u, fields)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="model_fields"):
        native_step(task, params, q, v, u, fields={"body_mass": fields["body_mass"]})
