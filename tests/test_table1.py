"""The Table 1 driver: its parallel mode (worker processes) gives the sequential run's results."""

import json
import os

import pytest

from experiments import table1


def _evals(runs, task, method):
    with open(os.path.join(runs, task, "seed0", method, "eval.json")) as f:
        return json.load(f)


def test_parallel_jobs_match_the_sequential_run_and_name_failed_jobs(tmp_path):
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


def test_bad_jobs_value():
    with pytest.raises(ValueError, match="jobs must be >= 1"):
        table1.main(["reacher_mass"], [0], jobs=0)
