"""The Table 1 driver: its parallel mode (worker processes) gives the sequential run's results."""

import json
import os

import pytest

from experiments import table1


def _evals(runs, task, method):
    with open(os.path.join(runs, task, "seed0", method, "eval.json")) as f:
        return json.load(f)


@pytest.mark.slow
def test_parallel_jobs_match_the_sequential_run_and_name_failed_jobs(tmp_path, monkeypatch):
    seq, par = str(tmp_path / "seq"), str(tmp_path / "par")
    table1.main(["reacher_mass"], [0], os.path.join(seq, "out"), ("s3g",), quick=True,
                runs_dir=os.path.join(seq, "runs"), backend="native")
    # A run directory from another seed: the obstacle's RL job fails (and so has no dependents),
    # the reacher's jobs go on.
    bad = os.path.join(par, "runs", "obstacle", "seed0", "rl")
    os.makedirs(bad)
    with open(os.path.join(bad, "config.json"), "w") as f:
        json.dump({"task": "obstacle", "method": "rl", "seed": 5, "config": {}}, f)
    with pytest.raises(table1.JobsFailed) as err:
        table1.main(["reacher_mass", "obstacle"], [0], os.path.join(par, "out"), ("s3g",), quick=True,
                    runs_dir=os.path.join(par, "runs"), backend="native", jobs=2)
    assert len(err.value.failed) == 1
    assert err.value.failed[0].startswith("obstacle seed 0 rl: CheckpointError: cannot resume")
    for m in ("rl", "s3g"):  # same programs, same keys: the same numbers
        a, b = _evals(os.path.join(seq, "runs"), "reacher_mass", m), _evals(os.path.join(par, "runs"), "reacher_mass", m)
        assert a["test"] == b["test"] and a["unlabeled"] == b["unlabeled"], m
    with open(os.path.join(seq, "out", "table1.json")) as f:
        s = json.load(f)
    with open(os.path.join(par, "out", "table1.json")) as f:
        p = json.load(f)
    assert p["summary"]["reacher_mass"]["s3g"]["seeds"] == [0]
    assert p["summary"] == s["summary"] and p["jobs"] == 2 and s["jobs"] == 1 and not p["partial"]
    done = {(j["task"], j["method"]) for j in p["jobs_timeline"]}
    assert done == {("reacher_mass", "rl"), ("reacher_mass", "s3g")}  # the failed job is not in it
    rl, s3g = sorted(p["jobs_timeline"], key=lambda j: j["done_s"])
    assert rl["method"] == "rl" and s3g["queued_s"] >= rl["done_s"] - 1e-6
    assert "2 jobs at a time" in open(os.path.join(par, "out", "table1.md")).read()
    assert os.path.getsize(os.path.join(par, "out", "figure3_reacher_mass.png")) > 0

    # the finished runs evaluated again by the original's trial protocol, without training
    table1.reevaluate(os.path.join(seq, "runs"), os.path.join(seq, "trials"), num_trials=2, rollouts_per_trial=(1, 2))
    t1, t2 = (json.load(open(os.path.join(seq, "trials", f"table1_trials{n}.json"))) for n in (1, 2))
    for m in ("rl", "s3g"):
        d = json.load(open(os.path.join(seq, "runs", "reacher_mass", "seed0", m, table1.TRIALS_FILE)))
        assert d["num_trials"] == 2 and d["rollouts_per_trial"] == [1, 2]
        one, two = d["test"]["1"], d["test"]["2"]
        assert len(one) == len(_evals(os.path.join(seq, "runs"), "reacher_mass", m)["test"])
        assert all(v in (0.0, 0.5, 1.0) for v in one + two) and all(b >= a for a, b in zip(one, two))
        assert t1["summary"]["reacher_mass"][m]["per_seed"] == pytest.approx([100 * sum(one) / len(one)])
        assert t2["summary"]["reacher_mass"][m]["per_seed"] == pytest.approx([100 * sum(two) / len(two)])
    # the RL policy in its own labeled MDPs, by the same protocol (issue bar of the RL policy)
    d = json.load(open(os.path.join(seq, "runs", "reacher_mass", "seed0", "rl", table1.TRIALS_FILE)))
    lab, mean_lab = d["labeled"]["1"], _evals(os.path.join(seq, "runs"), "reacher_mass", "rl")["labeled"]
    assert len(lab) == len(mean_lab)
    assert t1["rl_labeled"]["reacher_mass"]["per_seed"] == pytest.approx([100 * sum(lab) / len(lab)])
    assert s["rl_labeled"]["reacher_mass"]["per_seed"] == pytest.approx([100 * sum(mean_lab) / len(mean_lab)])
    assert "in its own labeled MDPs" in open(os.path.join(seq, "trials", "table1_trials2.md")).read()
    assert "any of its 2 noisy rollouts" in open(os.path.join(seq, "trials", "table1_trials2.md")).read()
    assert os.path.getsize(os.path.join(seq, "trials", "figure3_trials2_reacher_mass.png")) > 0
    # a second call reads the stored evaluations (no run is loaded again)
    def no_load(*a, **k):
        raise AssertionError("load_run called although eval_trials.json matches")
    monkeypatch.setattr(table1.train, "load_run", no_load)
    table1.reevaluate(os.path.join(seq, "runs"), os.path.join(seq, "trials"), num_trials=2, rollouts_per_trial=(1, 2))
    # ... unless the run was trained again (its eval.json changed)
    with open(os.path.join(seq, "runs", "reacher_mass", "seed0", "s3g", "eval.json"), "a") as f:
        f.write("\n")
    with pytest.raises(AssertionError, match="load_run called"):
        table1.reevaluate(os.path.join(seq, "runs"), os.path.join(seq, "trials"), num_trials=2,
                          rollouts_per_trial=(1, 2))


def test_bad_jobs_value():
    with pytest.raises(ValueError, match="jobs must be >= 1"):
        table1.main(["reacher_mass"], [0], jobs=0)


class _RecordingExecutor:
    """Runs no training: records the jobs submitted and completes each at once."""

    def __init__(self):
        self.jobs = []

    def submit(self, fn, task, seeds, method, *rest):
        import concurrent.futures as cf

        self.jobs.append((task, tuple(seeds), method))
        fut = cf.Future()
        fut.set_result(([{"test": [1.0], "test_values": [0.0], "seed": s} for s in seeds], 0.0))
        return fut


def test_batched_jobs_group_the_seeds(tmp_path, monkeypatch):
    # on a GPU every method's seeds are one job, the vision task's S3G and regression too (their
    # reward reads the RL features from each seed's own frozen policy trunk, part of the batched state)
    monkeypatch.setattr(table1.jax, "default_backend", lambda: "gpu")
    ex = _RecordingExecutor()
    out = table1.run_parallel(["reacher_vision", "obstacle"], [0, 1, 2], ("rl", "s3g", "regression", "oracle"),
                              str(tmp_path), 2, executor=ex, batch_seeds=True)
    jobs = set(ex.jobs)
    assert len(jobs) == len(ex.jobs)
    for t in ("obstacle", "reacher_vision"):
        assert {j for j in jobs if j[0] == t} == {(t, (0, 1, 2), m) for m in ("rl", "s3g", "regression", "oracle")}
    assert ex.jobs.index(("reacher_vision", (0, 1, 2), "rl")) < ex.jobs.index(("reacher_vision", (0, 1, 2), "s3g"))
    assert [r["seed"] for r in out["reacher_vision"][1]["s3g"]] == [0, 1, 2]
    # on a CPU the image task's seeds stay one per job (a batched convolution kernel is slow there)
    monkeypatch.setattr(table1.jax, "default_backend", lambda: "cpu")
    assert table1.seed_groups("reacher_vision", [0, 1, 2], True) == [(0,), (1,), (2,)]
    assert table1.seed_groups("obstacle", [0, 1, 2], True) == [(0, 1, 2)]
    ex = _RecordingExecutor()
    table1.run_parallel(["reacher_vision", "obstacle"], [0, 1], ("rl", "s3g"), str(tmp_path / "cpu"), 2,
                        executor=ex, batch_seeds=True)
    assert sorted(ex.jobs) == sorted([("reacher_vision", (s,), m) for s in (0, 1) for m in ("rl", "s3g")]
                                     + [("obstacle", (0, 1), m) for m in ("rl", "s3g")])
    # without batching, one job per seed as before
    ex = _RecordingExecutor()
    table1.run_parallel(["obstacle"], [0, 1], ("rl", "s3g"), str(tmp_path), 2, executor=ex)
    assert sorted(ex.jobs) == sorted(("obstacle", (s,), m) for s in (0, 1) for m in ("rl", "s3g"))


def test_jobs_start_on_the_critical_path_first(tmp_path):
    """A free worker takes the ready job with the longest estimated chain ahead of it: the RL run
    whose dependents are longest first, then its longest dependent, before the shorter jobs that
    were ready earlier."""
    per_seed = {("obstacle", "rl"): 10.0, ("obstacle", "s3g"): 80.0, ("obstacle", "oracle"): 5.0,
                ("cheetah_jump", "rl"): 30.0, ("cheetah_jump", "s3g"): 300.0, ("cheetah_jump", "oracle"): 20.0}
    ex = _RecordingExecutor()
    table1.run_parallel(["obstacle", "cheetah_jump"], [0], ("rl", "s3g", "oracle"), str(tmp_path), 1,
                        executor=ex, durations=per_seed)
    assert [(t, m) for t, _, m in ex.jobs] == [
        ("cheetah_jump", "rl"), ("cheetah_jump", "s3g"), ("obstacle", "rl"), ("obstacle", "s3g"),
        ("cheetah_jump", "oracle"), ("obstacle", "oracle")]
    # without durations for every job the configs' work estimates order them: the cheetah's S3G
    # (T = 200, 2000 reward steps on 20 trajectories per iteration) is the longest job here too
    est = table1.job_estimates(["obstacle", "cheetah_jump", "reacher_mass"], {t: [(0, 1, 2)] for t in
                               ("obstacle", "cheetah_jump", "reacher_mass")}, ("rl", "s3g"), {})
    assert max(est, key=est.get) == ("cheetah_jump", (0, 1, 2), "s3g")
    assert est["reacher_mass", (0, 1, 2), "s3g"] > est["reacher_mass", (0, 1, 2), "rl"]
    # the previous run's timeline gives seconds per seed
    path = tmp_path / "table1.json"
    path.write_text(json.dumps({"jobs_timeline": [{"task": "obstacle", "seeds": [0, 1, 2], "method": "s3g",
                                                   "queued_s": 0.0, "done_s": 1.0, "job_s": 90.0}]}))
    assert table1.previous_durations(str(path)) == {("obstacle", "s3g"): 30.0}
    assert table1.previous_durations(str(tmp_path / "missing.json")) == {}
    # ties (no durations, equal estimates) keep the methods' order, a variant after its method
    ready = ["regression", "s3g_finetune", "oracle", "s3g", "s3g_uniform"]
    assert sorted(ready, key=table1._tie_order) == ["s3g", "s3g_finetune", "s3g_uniform", "oracle", "regression"]


@pytest.mark.slow
def test_batched_seeds_table(tmp_path):
    """The table with each method's seeds in one compiled program: every seed's run directory
    and eval, the table over both seeds."""
    runs, out = str(tmp_path / "runs"), str(tmp_path / "out")
    table1.main(["reacher_mass"], [0, 1], out, ("s3g",), quick=True, runs_dir=runs, backend="native",
                batch_seeds=True)
    with open(os.path.join(out, "table1.json")) as f:
        doc = json.load(f)
    for m in ("rl", "s3g"):
        assert doc["summary"]["reacher_mass"][m]["seeds"] == [0, 1]
        for s in (0, 1):
            with open(os.path.join(runs, "reacher_mass", f"seed{s}", m, "config.json")) as f:
                assert json.load(f)["seed"] == s
    # the S3G runs record the RL runs they started from
    with open(os.path.join(runs, "reacher_mass", "seed1", "s3g", "config.json")) as f:
        assert json.load(f)["rl_dir"] == os.path.join("..", "rl")


def test_merge_joins_tables_later_rows_win_and_wall_times_add_only_for_disjoint_tasks(tmp_path):
    row = lambda *per_seed: {"mean": sum(per_seed) / len(per_seed), "std": 0.0, "per_seed": list(per_seed)}
    a = {"seeds": [0, 1], "summary": {"obstacle": {"rl": row(50.0, 50.0)}, "reacher_mass": {"rl": row(80.0, 90.0)}},
         "wall_seconds": 120.0, "machine": "m"}
    b = {"seeds": [0, 1], "summary": {"obstacle": {"rl": row(100.0, 100.0)}}, "wall_seconds": 60.0, "machine": "m"}
    a["rl_labeled"] = {"obstacle": {"mean": 50.0, "per_seed": [0.0, 100.0]},
                       "reacher_mass": {"mean": 100.0, "per_seed": [100.0, 100.0]}}
    b["rl_labeled"] = {"obstacle": {"mean": 100.0, "per_seed": [100.0, 100.0]}}
    c = {"seeds": [0, 1], "summary": {"cheetah_jump": {"rl": row(10.0, 30.0)}}, "wall_seconds": 30.0, "machine": "m"}
    paths = []
    for name, d in (("a", a), ("b", b), ("c", c)):
        paths.append(str(tmp_path / f"{name}.json"))
        with open(paths[-1], "w") as f:
            json.dump(d, f)
    # disjoint tasks: the wall times add up
    table1.merge([paths[0], paths[2]], str(tmp_path / "out0"))
    assert json.load(open(tmp_path / "out0" / "table1.json"))["wall_seconds"] == 150.0
    assert "2.5 min on m" in open(tmp_path / "out0" / "table1.md").read()
    # b replaces a's obstacle rows and its RL policy's labeled success; the wall time is per run
    table1.merge(paths[:2], str(tmp_path / "out"))
    merged = json.load(open(tmp_path / "out" / "table1.json"))
    assert merged["summary"]["obstacle"]["rl"]["per_seed"] == [100.0, 100.0]  # the later file's row wins
    assert merged["summary"]["reacher_mass"]["rl"]["mean"] == 85.0
    assert merged["rl_labeled"]["obstacle"]["per_seed"] == [100.0, 100.0]
    assert merged["rl_labeled"]["reacher_mass"]["mean"] == 100.0
    assert merged["wall_seconds"] is None
    assert [s["tasks"] for s in merged["sources"]] == [["obstacle", "reacher_mass"], ["obstacle"]]
    text = open(tmp_path / "out" / "table1.md").read()
    assert "| obstacle | 100 ± 0% | 65% |" in text
    assert "- obstacle, reacher_mass: 2.0 min on m" in text and "- obstacle: 1.0 min on m" in text
    assert "| obstacle | 100 / 100 % | 100 % |" in text and "| reacher_mass | 100 / 100 % | 100 % |" in text
    # a merged table merged again keeps its own runs, then the new file's
    table1.merge([str(tmp_path / "out" / "table1.json"), paths[2]], str(tmp_path / "out3"))
    again = json.load(open(tmp_path / "out3" / "table1.json"))
    assert [s["tasks"] for s in again["sources"]] == [["obstacle", "reacher_mass"], ["obstacle"], ["cheetah_jump"]]
    assert [s["wall_seconds"] for s in again["sources"]] == [120.0, 60.0, 30.0] and again["wall_seconds"] is None
    text = open(tmp_path / "out3" / "table1.md").read()
    assert "- obstacle: 1.0 min on m" in text and "- cheetah_jump: 0.5 min on m" in text
    a["wall_seconds"] = None  # a table built by --collect has no wall time
    with open(paths[0], "w") as f:
        json.dump(a, f)
    table1.merge([paths[0], paths[2]], str(tmp_path / "out2"))
    assert json.load(open(tmp_path / "out2" / "table1.json"))["wall_seconds"] is None
    assert "not known" in open(tmp_path / "out2" / "table1.md").read()
