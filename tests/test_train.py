"""The outer loop (s3g_jax.train): checkpoints, resume, corruption, config checks, divergence.

All runs are the RL method on the example task of examples/custom_task.py with two
iterations (test_registry.TINY), so they share one compiled iteration.
"""

import json
import os
import shutil

import jax
import numpy as np
import pytest

from s3g_jax import cli, registry, train
from s3g_jax.algo import methods

from test_parallel import assert_states_close
from test_registry import EXAMPLE, TINY, tiny_config

TASK = "point_damping"


def run_args(out, *extra):
    args = ["run", TASK, "--import", EXAMPLE, "--method", "rl", "--out", str(out), "--quiet", *extra]
    for s in TINY:
        args += ["--set", s]
    return args


def strip_timing(rows):
    return [{k: v for k, v in r.items() if k not in train.TIMING_KEYS} for r in rows]


def assert_same_state(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    assert len(la) == len(lb) > 0
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(x, y, equal_nan=True)


def read(path):
    with open(path) as f:
        return [json.loads(line) for line in f] if path.endswith(".jsonl") else json.load(f)


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """The uninterrupted two-iteration run."""
    out = tmp_path_factory.mktemp("full") / "run"
    result = train.train(TASK, "rl", tiny_config(), 0, str(out), progress=False)
    return out, result


def copy_run(full, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(full[0], out)
    return out


def test_run_directory_layout(full):
    out, result = full
    assert sorted(os.listdir(out / "checkpoints")) == ["1", "2"]
    assert os.path.exists(out / "checkpoints" / "2" / train.MANIFEST)
    rows = read(str(out / "metrics.jsonl"))
    assert [r["iteration"] for r in rows] == [0, 1] and rows[1]["samples"] == 2 * 2 * 5
    assert strip_timing(rows) == strip_timing(result.history)
    ev = read(str(out / "eval.json"))
    assert set(ev) == {"labeled", "unlabeled", "test", "test_values"}
    assert os.path.getsize(out / "learning_curve.png") > 0
    assert read(str(out / "config.json"))["config"] == train.config_to_dict(tiny_config())


def test_stop_and_resume_is_bit_identical(full, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(run_args(out, "--stop-after", "1")) == 0
    assert "stopped after 1 of 2 iterations" in capsys.readouterr().out
    assert sorted(os.listdir(out / "checkpoints")) == ["1"] and not os.path.exists(out / "eval.json")
    # eval of a partial run: the newest checkpoint, marked as such
    assert cli.main(["eval", str(out)]) == 0
    assert "(checkpoint after 1 of 2 iterations)" in capsys.readouterr().out
    train.clear_trainer_cache()  # as a new process would: rebuild and restore
    assert cli.main(run_args(out, "--resume")) == 0
    resumed = train.load_run(str(out))
    assert resumed.iterations_done == 2
    assert_same_state(resumed.state, full[1].state)
    assert strip_timing(read(str(out / "metrics.jsonl"))) == strip_timing(read(str(full[0] / "metrics.jsonl")))
    assert read(str(out / "eval.json")) == read(str(full[0] / "eval.json"))


def _data_file(step_dir):
    files = [os.path.join(r, n) for r, _, ns in os.walk(step_dir) for n in ns if n != train.MANIFEST]
    return max(files, key=os.path.getsize)


@pytest.mark.parametrize("damage", ["truncate", "delete", "no_manifest"])
def test_corrupt_newest_checkpoint_falls_back(full, tmp_path, capsys, damage):
    out = copy_run(full, tmp_path)
    step2 = out / "checkpoints" / "2"
    victim = _data_file(step2)
    if damage == "truncate":
        with open(victim, "r+b") as f:
            f.truncate(os.path.getsize(victim) // 2)
    elif damage == "delete":
        os.remove(victim)
    else:
        os.remove(step2 / train.MANIFEST)
    result = train.train(TASK, "rl", tiny_config(), 0, str(out), resume=True, progress=False, evaluate=False)
    err = capsys.readouterr().err
    assert f"warning: checkpoint 2 in {out / 'checkpoints'} is unreadable" in err
    assert "falling back to checkpoint 1" in err
    if damage == "no_manifest":
        assert "manifest is missing" in err
    else:
        assert os.path.relpath(victim, step2) in err
    # iteration 2 was redone from checkpoint 1: the same final state, a fresh checkpoint 2
    assert_same_state(result.state, full[1].state)
    assert sorted(os.listdir(out / "checkpoints")) == ["1", "2"]
    assert strip_timing(read(str(out / "metrics.jsonl"))) == strip_timing(read(str(full[0] / "metrics.jsonl")))


def test_no_readable_checkpoint(full, tmp_path, capsys):
    out = copy_run(full, tmp_path)
    for step in ("1", "2"):
        os.remove(out / "checkpoints" / step / train.MANIFEST)
    assert cli.main(run_args(out, "--resume")) == 2
    err = capsys.readouterr().err
    assert "s3g: error: no readable checkpoint in" in err and "tried steps 2, 1" in err


def test_incompatible_config_is_one_clear_error(full, tmp_path, capsys):
    out = copy_run(full, tmp_path)
    assert cli.main(run_args(out, "--resume", "--set", "rl.kl_step=0.5")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    errors = [ln for ln in err if ln.startswith("s3g: error:")]
    assert len(errors) == 1 and "Traceback" not in "\n".join(err)
    assert "incompatible config" in errors[0] and "rl.kl_step: 2.0 -> 0.5" in errors[0]
    assert sorted(os.listdir(out / "checkpoints")) == ["1", "2"]  # untouched
    # a different seed is incompatible too
    assert cli.main(run_args(out, "--resume", "--seed", "1")) == 2
    assert "seed: 0 -> 1" in capsys.readouterr().err


def test_earlier_run_needs_resume_or_overwrite(full, tmp_path, capsys):
    out = copy_run(full, tmp_path)
    assert cli.main(run_args(out)) == 2
    assert "holds an earlier run: pass --resume" in capsys.readouterr().err
    assert cli.main(run_args(out, "--overwrite", "--stop-after", "1")) == 0
    assert sorted(os.listdir(out / "checkpoints")) == ["1"] and len(read(str(out / "metrics.jsonl"))) == 1


@pytest.mark.parametrize("what", ["cost", "parameters"])
def test_divergence_stops_and_keeps_last_good_checkpoint(full, tmp_path, capsys, monkeypatch, what):
    real_step = methods.Trainer.step

    def step(self, state):  # the second iteration produces a non-finite quantity
        new, metrics = real_step(self, state)
        if int(state.itr) == 1:
            metrics = dict(metrics)
            if what == "cost":
                metrics["cost"] = metrics["cost"] * np.nan
            else:
                metrics["finite"] = np.asarray(False)
        return new, metrics

    monkeypatch.setattr(methods.Trainer, "step", step)
    out = tmp_path / "run"
    assert cli.main(run_args(out)) == 3
    err = capsys.readouterr().err
    named = "non-finite cost" if what == "cost" else "non-finite policy, controller or reward parameters"
    assert f"training diverged at iteration 2 of 2: {named}" in err
    assert "the last good checkpoint (after iteration 1) is kept" in err and "Traceback" not in err
    assert sorted(os.listdir(out / "checkpoints")) == ["1"]
    assert len(read(str(out / "metrics.jsonl"))) == 1 and not os.path.exists(out / "eval.json")
    # the kept checkpoint resumes (here to the uninterrupted result, the fault being gone)
    monkeypatch.setattr(methods.Trainer, "step", real_step)
    result = train.train(TASK, "rl", tiny_config(), 0, str(out), resume=True, progress=False, evaluate=False)
    assert_same_state(result.state, full[1].state)


def test_non_finite():
    assert train.non_finite({"cost": np.float32(1.0), "finite": np.asarray(True)}) == []
    assert train.non_finite({"cost": np.float32(np.inf), "kl": np.array([1.0, np.nan]),
                             "success": np.array([True])}) == ["cost", "kl"]
    assert train.non_finite({"cost": 1.0, "finite": False}) == ["policy, controller or reward parameters"]


def test_config_round_trip():
    import experiments

    registry.load(EXAMPLE)
    for name in list(experiments.TASKS) + [TASK]:
        cfg = cli.apply_overrides(registry.config(name), ["rl.hidden=16,16", "backend=native", "s3g.kl_step=2"])
        back = train.config_from_dict(registry.config(name), json.loads(json.dumps(train.config_to_dict(cfg))))
        assert back == cfg, name
    assert train.config_diff({"a": {"b": 1}, "c": 2}, {"a": {"b": 3}, "c": 2}) == ["a.b: 1 -> 3"]


def test_stop_after_zero_and_missing_checkpoint(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(run_args(out, "--stop-after", "0")) == 0
    assert cli.main(["eval", str(out)]) == 2
    assert "has no checkpoint yet" in capsys.readouterr().err
    assert cli.main(["eval", str(tmp_path / "nothing")]) == 2
    assert "is not a run directory" in capsys.readouterr().err


@pytest.mark.slow
def test_train_seeds_batched_equal_separate_runs_and_resume(full, tmp_path):
    """Two seeds in one compiled program: each seed's run directory holds what its own run writes
    (after one iteration up to the float32 rounding of the batched program; longer runs drift
    apart as any two summation orders do), loads back, and resumes bit for bit."""
    part = [str(tmp_path / "p" / f"seed{s}") for s in (0, 1)]
    first = train.train_seeds(TASK, "rl", tiny_config(), [0, 1], part, progress=False, stop_after=1)
    assert [r.seed for r in first] == [0, 1] and not os.path.exists(os.path.join(part[0], "eval.json"))
    for r, d in zip(first, part):
        alone = train.train(TASK, "rl", tiny_config(), r.seed, str(tmp_path / f"alone{r.seed}"), progress=False,
                            stop_after=1)
        assert_states_close(r.trainer.algo, r.state, alone.state, what=f"seed {r.seed} ")
        rows, ref = read(os.path.join(d, "metrics.jsonl")), alone.history
        assert [x["samples"] for x in rows] == [x["samples"] for x in ref] == [10]
        np.testing.assert_allclose(rows[0]["true_cost"], ref[0]["true_cost"], rtol=1e-4)
        assert read(os.path.join(d, "config.json"))["seed"] == r.seed
        assert_same_state(train.load_run(d).state, r.state)
    # the seeds really differ
    assert not np.allclose(np.asarray(first[0].state.traj.k), np.asarray(first[1].state.traj.k))
    # resumed, batched: the uninterrupted batched run, bit for bit, evaluated in each run directory
    resumed = train.train_seeds(TASK, "rl", tiny_config(), [0, 1], part, progress=False, resume=True)
    dirs = [str(tmp_path / "b" / f"seed{s}") for s in (0, 1)]
    whole = train.train_seeds(TASK, "rl", tiny_config(), [0, 1], dirs, progress=False)
    for r, ref, d, p in zip(resumed, whole, dirs, part):
        assert_same_state(r.state, ref.state)
        assert strip_timing(read(os.path.join(p, "metrics.jsonl"))) == strip_timing(ref.history)
        assert read(os.path.join(p, "eval.json")) == read(os.path.join(d, "eval.json"))
        assert set(read(os.path.join(d, "eval.json"))) == {"labeled", "unlabeled", "test", "test_values"}
    # seeds whose newest checkpoints differ cannot be resumed together
    odd = [str(tmp_path / "o" / f"seed{s}") for s in (0, 1)]
    train.train(TASK, "rl", tiny_config(), 0, odd[0], progress=False, stop_after=1)
    with pytest.raises(train.CheckpointError, match=r"after iterations \[1, 0\]"):
        train.train_seeds(TASK, "rl", tiny_config(), [0, 1], odd, progress=False, resume=True)
    with pytest.raises(ValueError, match="one out_dir per seed"):
        train.train_seeds(TASK, "rl", tiny_config(), [0, 1], dirs[:1])


def test_train_seeds_without_demonstrations_for_one_seed(full, tmp_path, monkeypatch):
    """A seed that cannot start (no demonstrations) is named; the others are trained."""
    real = train._trainer

    def trainer(task_name, method, config, seed, rl_result):
        if seed == 1:
            raise methods.NoDemonstrations(f"{task_name}: none of seed 1's rollouts succeeded")
        return real(task_name, method, config, seed, rl_result)

    monkeypatch.setattr(train, "_trainer", trainer)
    dirs = [str(tmp_path / f"seed{s}") for s in (0, 1)]
    with pytest.raises(methods.NoDemonstrations, match=r"seed 1's rollouts.*seeds \[0\] were trained"):
        train.train_seeds(TASK, "rl", tiny_config(), [0, 1], dirs, progress=False)
    assert read(os.path.join(dirs[0], "eval.json")) == read(str(full[0] / "eval.json"))
    assert not os.path.exists(os.path.join(dirs[1], "eval.json"))


@pytest.mark.slow
def test_trajectory_only_s3g_from_a_trajectory_only_rl_run(tmp_path):
    """RL and S3G with LG controllers only (``mode="traj_opt"``, as the obstacle and the cheetah
    run): S3G builds from the RL run (no network, so no image context) and trains."""
    config = cli.apply_overrides(tiny_config(), ["rl.mode=traj_opt", "s3g.mode=traj_opt"])
    rl = train.train(TASK, "rl", config, 0, str(tmp_path / "rl"), progress=False, evaluate=False)
    result = train.train(TASK, "s3g", config, 0, str(tmp_path / "s3g"), progress=False, rl_result=rl)
    assert result.trainer.algo.algo.context_fn is None
    assert len(result.history) == 2 and np.isfinite(result.history[-1]["cost"])
    assert set(read(str(tmp_path / "s3g" / "eval.json"))) == {"labeled", "unlabeled", "test", "test_values"}


def test_save_seeds_writes_every_seed_and_raises_a_failed_save(tmp_path):
    """The batched loop's checkpoint writes run side by side: every seed's checkpoint is its own
    slice of the stacked state, and one seed's failed save is raised after all have ended."""
    import concurrent.futures

    stacked = {"a": np.arange(12.0).reshape(3, 4), "b": np.arange(3)}
    runs = [{"ckpt": train._Checkpoints(str(tmp_path / f"s{k}"))} for k in range(3)]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        train._save_seeds(pool, runs, 4, stacked)
    abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype), stacked)
    for k, run in enumerate(runs):
        step, got = run["ckpt"].restore_latest(abstract)
        assert step == 5
        np.testing.assert_array_equal(got["a"], stacked["a"][k])
        assert int(got["b"]) == k
        run["ckpt"].close()

    class Broken:
        def __init__(self):
            self.saved = []

        def save(self, step, state):
            if int(state["b"]) == 1:
                raise OSError("disk full")
            self.saved.append(int(state["b"]))

    broken = Broken()
    with concurrent.futures.ThreadPoolExecutor(2) as pool, pytest.raises(OSError, match="disk full"):
        train._save_seeds(pool, [{"ckpt": broken} for _ in range(3)], 0, stacked)
    assert sorted(broken.saved) == [0, 2]
