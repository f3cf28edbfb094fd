"""The four MDP families: parameters really change the dynamics; API contracts; errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import s3g_jax.envs as envs
from s3g_jax.envs.base import EnvState


def _rollout_const(task, params, u, steps):
    """Step every MDP of ``params`` with the constant action u for ``steps`` control steps."""
    M = params[next(iter(params))].shape[0]
    keys = jax.random.split(jax.random.PRNGKey(0), M)

    @jax.jit
    def run(params):
        s = jax.vmap(task.reset)(params, keys)

        def body(s, _):
            s = jax.vmap(task.step)(params, s, jnp.broadcast_to(u, (M, task.dU)))
            return s, jax.vmap(task.state_vector)(s)

        return jax.lax.scan(body, s, None, length=steps)[1]

    return np.asarray(run(params))  # [steps, M, dX]


def test_registry_and_dims():
    assert set(envs.names()) >= {"obstacle", "reacher_mass", "reacher_vision", "cheetah_jump"}
    dims = {n: (envs.make(n).dX, envs.make(n).dU) for n in envs.names()}
    assert dims["obstacle"] == (10, 2)
    assert dims["reacher_mass"] == (16, 2)
    assert dims["reacher_vision"] == (16, 2)
    assert dims["cheetah_jump"] == (18, 6)
    assert envs.make("reacher_vision").dO == 10  # robot state only, never the target


def test_unknown_task_lists_names():
    with pytest.raises(ValueError, match="unknown task 'nope'.*obstacle"):
        envs.make("nope")


@pytest.mark.parametrize("name", ["obstacle", "reacher_mass", "reacher_vision", "cheetah_jump"])
def test_splits_are_subsets_of_test_sweep(name):
    task = envs.make(name)
    for split in (task.labeled(), task.unlabeled(), task.test_sweep()):
        task.check_params(split)
    test = {k: {tuple(np.atleast_1d(r)) for r in np.asarray(v)} for k, v in task.test_sweep().items()}
    for split in (task.labeled(), task.unlabeled()):
        for k, v in split.items():
            rows = {tuple(np.atleast_1d(r)) for r in np.asarray(v)}
            assert rows <= test[k], f"{name}: {k} rows {rows - test[k]} not in the test sweep"


def test_heavier_arm_moves_less():
    task = envs.make("reacher_mass")
    params = {"density": jnp.array([1e-4, 1e6, 1e8])}
    xs = _rollout_const(task, params, jnp.array([1.0, 0.0]), steps=5)
    moved = np.abs(xs[-1, :, 0])  # shoulder angle after 5 steps
    assert moved[0] > moved[1] > moved[2] > 0


def test_obstacle_wall_blocks_and_height_matters():
    task = envs.make("obstacle")
    # Push straight right at y = 0: the wall (top surface at 2h - 0.1) blocks unless h is tiny.
    params = {"height": jnp.array([0.0, 0.2, 0.5])}
    xs = _rollout_const(task, params, jnp.array([20.0, 0.0]), steps=150)
    final_x = xs[-1, :, 0]
    assert final_x[0] > 1.0  # low wall: passes
    assert final_x[1] < 0.5 and final_x[2] < 0.5  # stopped at the wall (x = 0.5 - 0.1 - 0.05)
    # Pushing right and a little up clears the low wall at once; the tall one holds the particle
    # back (it must slide up along the wall first), so it passes x = 0.5 later or not at all.
    xs_up = _rollout_const(task, {"height": jnp.array([0.2, 0.5])}, jnp.array([12.0, 4.0]), steps=150)
    over = xs_up[:, :, 0] > 0.5
    passed = np.where(over.any(axis=0), over.argmax(axis=0), 10**6)
    assert passed[0] < passed[1]


def test_cheetah_falls_at_tenth_gravity():
    task = envs.make("cheetah_jump")
    params = task.labeled()
    xs = _rollout_const(task, params, jnp.zeros(6), steps=20)  # 1 s, no control
    z = xs[:, 0, 1]  # rootz offset from 0.7 m
    t = np.arange(1, 21) * task.dt
    # Free fall for the first steps: drop ~ 0.5 g t^2 with g = 1 m/s^2 (10x slower than earth)
    early = z[3] - (task.qpos0[1] + task.qvel0[1] * t[3])
    assert -0.5 * 1.0 * t[3] ** 2 * 1.3 < early < -0.5 * 1.0 * t[3] ** 2 * 0.7
    assert z.min() > -0.7  # never through the floor


def test_true_cost_twice_differentiable_and_success():
    for name in envs.names():
        task = envs.make(name)
        x = jnp.ones(task.dX) * 0.1
        u = jnp.ones(task.dU) * 0.1
        h = jax.hessian(task.true_cost, argnums=(0, 1))(x, u, jnp.int32(3))
        assert all(np.all(np.isfinite(np.asarray(b))) for row in h for b in row)
        s = task.success(jnp.zeros((task.T, task.dX)))
        assert s.shape == () and s.dtype == jnp.bool_


def test_bad_inputs_raise():
    task = envs.make("reacher_mass")
    state = jax.jit(task.reset)({"density": jnp.array(1.0)}, jax.random.PRNGKey(0))
    with pytest.raises(AssertionError):
        task.step({"density": jnp.array(1.0)}, state, jnp.zeros(3))  # wrong action shape
    with pytest.raises(ValueError, match="outside the family"):
        task.check_params({"density": jnp.array([1e12])})
    with pytest.raises(ValueError, match="keys"):
        task.check_params({"mass": jnp.array([1.0])})


@pytest.mark.slow
def test_vmap_equals_loop():
    task = envs.make("reacher_mass")
    params = task.labeled()
    u = jnp.array([0.3, -0.2])
    batched = _rollout_const(task, params, u, steps=3)
    step, reset = jax.jit(task.step), jax.jit(task.reset)
    for i in range(4):
        p = {"density": params["density"][i]}
        s = reset(p, jax.random.PRNGKey(0))
        for _ in range(3):
            s = step(p, s, u)
        np.testing.assert_allclose(np.asarray(task.state_vector(s)), batched[-1, i], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", ["obstacle", "reacher_mass", "reacher_vision", "cheetah_jump"])
def test_fixed_dims_stay_constant(name):
    """Task.fixed_dims (a fact the dynamics prior relies on): those state dimensions keep their
    reset value under random actions in every MDP of the test sweep (native MuJoCo, float64
    physics); every other dimension moves in some MDP."""
    from s3g_jax.envs.native import native_reset, native_step

    task = envs.make(name)
    params = task.test_sweep()
    m = params[next(iter(params))].shape[0]
    controls = jnp.asarray(np.random.default_rng(0).uniform(-1.0, 1.0, (30, m, task.dU)), jnp.float32)

    @jax.jit
    def run(params, controls):
        q, v, s = native_reset(task, params, nthread=2)
        x0 = jax.vmap(task.features)(q, v, s)

        def body(c, u):
            q, v, s = native_step(task, params, c[0], c[1], u, nthread=2)
            return (q, v), jax.vmap(task.features)(q, v, s)

        return x0, jax.lax.scan(body, (q, v), controls)[1]

    x0, xs = (np.asarray(a) for a in run(params, controls))  # [M, dX], [30, M, dX]
    fixed = list(task.fixed_dims)
    np.testing.assert_array_equal(xs[:, :, fixed], np.broadcast_to(x0[:, fixed], xs[:, :, fixed].shape))
    free = [i for i in range(task.dX) if i not in fixed]
    moved = np.max(np.abs(xs[:, :, free] - x0[None, :, free]), axis=(0, 1))
    assert np.all(moved > 1e-6), f"{name}: dims {np.asarray(free)[moved <= 1e-6]} never move: declare them fixed"


def test_named_split_and_unknown_split():
    task = envs.make("reacher_vision")
    demos = task.split("original_demos")["target"]
    task.check_params(task.split("original_demos"))
    assert demos.shape == (15, 2) and float(jnp.max(jnp.linalg.norm(demos, axis=1))) <= 0.2 + 1e-6
    # the labeled targets are among the original's demonstration MDPs
    labeled = {tuple(np.round(np.asarray(r), 4)) for r in task.labeled()["target"]}
    assert labeled <= {tuple(np.round(np.asarray(r), 4)) for r in demos}
    with pytest.raises(ValueError, match="no split 'nope'.*labeled, unlabeled, test"):
        task.split("nope")
