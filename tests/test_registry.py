"""User-registered MDP families (s3g_jax.registry) with the example examples/custom_task.py."""

import json
import os
import runpy
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from s3g_jax import cli, envs, registry
from s3g_jax.types import NetworkPolicy

EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "examples", "custom_task.py")
# The example's config with two iterations of every method (shared by the tests of every
# module, so the compiled iterations are shared too).
TINY = ["rl.iterations=2", "s3g.iterations=2", "regression.iterations=2", "oracle.iterations=2",
        "ioc.iterations=5", "regression_fit.iterations=20"]


def tiny_config():
    registry.load(EXAMPLE)
    return cli.apply_overrides(registry.config("point_damping"), TINY)


@pytest.fixture(scope="module")
def task():
    registry.load(EXAMPLE)
    return envs.make("point_damping")


def test_registered_with_config_and_source(task):
    assert "point_damping" in envs.names() and "point_damping" in registry.names()
    cfg = registry.config("point_damping")
    assert cfg.task == "point_damping" and cfg.rl.hidden == (32, 32)
    assert registry.source("point_damping") == os.path.abspath(EXAMPLE)
    assert registry.source("obstacle") is None
    assert registry.config("obstacle").task == "obstacle"  # built-in configs too


def test_register_errors(task):
    with pytest.raises(ValueError, match="built-in"):
        registry.register_task("obstacle", lambda: task)
    with pytest.raises(ValueError, match="already registered"):
        registry.register_task("point_damping", lambda: task)
    with pytest.raises(TypeError, match="ExperimentConfig"):
        registry.register_task("point_damping_x", lambda: task, config={"rl": 1})
    with pytest.raises(ValueError, match="unknown task"):
        registry.config("no_such_task")
    with pytest.raises(ValueError, match="unknown task 'no_such_task'"):
        envs.factory("no_such_task")


def test_factory_builds_the_untuned_models():
    """envs.factory gives the registered factory; the built-in ones take tuned=False (MuJoCo's
    default solver settings), which make() never builds."""
    for name in ("obstacle", "reacher_mass", "reacher_vision", "cheetah_jump"):
        tuned, untuned = envs.make(name), envs.factory(name)(tuned=False)
        assert untuned is not tuned and untuned.xml != tuned.xml and untuned.dX == tuned.dX
        assert "ls_iterations" in tuned.xml and "ls_iterations" not in untuned.xml


def test_default_config_for_a_task_without_one(task):
    registry.register_task("point_damping_defaults", lambda: task)
    try:
        cfg = registry.config("point_damping_defaults")
        assert cfg.task == "point_damping_defaults" and cfg.rl.mode == "mdgps"
        cfg.validate()
    finally:
        registry.unregister_task("point_damping_defaults")
    assert "point_damping_defaults" not in envs.names()


def test_task_pieces(task):
    lab, unl, test = task.labeled(), task.unlabeled(), task.test_sweep()
    assert lab["damping"].shape == (2,) and unl["damping"].shape == (1,) and test["damping"].shape == (5,)
    assert (task.dX, task.dU, task.T) == (4, 2, 20)
    # param_fields writes the MDP's damping into the model, for MJX ...
    m = task.model({"damping": jnp.asarray(3.0)})
    np.testing.assert_allclose(np.asarray(m.dof_damping), [3.0, 3.0])
    # ... and for native MuJoCo (the replay model of the videos)
    from s3g_jax import video

    np.testing.assert_allclose(video.mdp_model(task, {"damping": jnp.asarray(5.0)}).dof_damping, [5.0, 5.0])
    with pytest.raises(ValueError, match="outside the family"):
        task.check_params({"damping": jnp.asarray([30.0])})
    # true cost and success
    goal = jnp.asarray([0.6, 0.3, 0.0, 0.0])
    assert float(task.true_cost(goal, jnp.zeros(2), 0)) == pytest.approx(0.0)
    x = jnp.zeros((task.T, 4))
    assert not bool(task.success(x))
    assert bool(task.success(x.at[7].set(goal)))
    assert not bool(task.success(x.at[7].set(goal.at[0].add(0.15))))


def test_more_damping_slows_the_mass(task):
    """The parameter changes the physics: the same push moves a heavily damped mass less."""
    import mujoco

    from s3g_jax import video

    reached = []
    for damping in (0.5, 5.0):
        m = video.mdp_model(task, {"damping": jnp.asarray(damping)})
        d = mujoco.MjData(m)
        d.ctrl[:] = 1.0
        for _ in range(10):
            mujoco.mj_step(m, d)
        reached.append(d.qpos[0])
    assert reached[0] > 1.5 * reached[1] > 0


def test_cli_run_custom_task(tmp_path, capsys):
    out = str(tmp_path / "pd_rl")
    args = ["run", "point_damping", "--import", EXAMPLE, "--method", "rl", "--out", out]
    for s in TINY:
        args += ["--set", s]
    assert cli.main(args) == 0
    captured = capsys.readouterr()
    assert "point_damping / rl (seed 0): success over the test sweep" in captured.out
    assert "point_damping/rl seed 0 [####################] 2/2  samples 20" in captured.err  # progress
    with open(os.path.join(out, "config.json")) as f:
        meta = json.load(f)
    assert meta["source"] == os.path.abspath(EXAMPLE) and meta["config"]["rl"]["iterations"] == 2
    with open(os.path.join(out, "eval.json")) as f:
        ev = json.load(f)
    assert len(ev["test"]) == 5 and ev["test_values"] == [0.5, 1.0, 2.0, 3.0, 5.0]


def test_example_script_trains_with_methods_run(capsys, monkeypatch):
    """examples/custom_task.py as a script: registers the task, trains the RL policy for two
    iterations with methods.run and prints its success over the test sweep."""
    saved = (dict(envs._REGISTRY), dict(envs._CACHE), dict(registry._CONFIGS), dict(registry._SOURCES),
             dict(registry._FACTORY_IDS))
    monkeypatch.setattr(sys, "argv", [EXAMPLE, "--iterations", "2"])
    try:
        ns = runpy.run_path(EXAMPLE, run_name="__main__")
    finally:  # keep the task object (and so the compiled functions) of the other tests
        for d, old in zip((envs._REGISTRY, envs._CACHE, registry._CONFIGS, registry._SOURCES,
                           registry._FACTORY_IDS), saved):
            d.clear()
            d.update(old)
    result = ns["result"]
    assert result.method == "rl" and len(result.history) == 2
    assert isinstance(result.policy, NetworkPolicy)
    assert all(bool(h["finite"]) for h in result.history) and np.isfinite(float(result.history[-1]["cost"]))
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("damping")]
    assert len(lines) == 5 and all("success" in ln for ln in lines)
