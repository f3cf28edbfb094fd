"""experiments.seed_study: its variant syntax and per-variant figures (the training it drives is
train.train_seeds, tested in tests/test_train.py)."""

import numpy as np
import pytest

from experiments import seed_study


def test_variant_syntax():
    assert seed_study.parse_variant("base") == ("base", [])
    assert seed_study.parse_variant("v:rl.init_var=0.1, rl.kl_step=2.0") == ("v", ["rl.init_var=0.1", "rl.kl_step=2.0"])
    for bad in ("", ":rl.kl_step=1", "a/b:rl.kl_step=1", ".x"):
        with pytest.raises(ValueError, match="--variant"):
            seed_study.parse_variant(bad)


def test_summary_counts_the_seeds_that_reach_every_mdp_they_trained_in():
    rng = np.random.default_rng(0)
    evals = [{"labeled": rng.integers(0, 2, 4).astype(float), "unlabeled": rng.integers(0, 2, 6).astype(float),
              "test": rng.integers(0, 2, 24).astype(float)} for _ in range(9)]
    evals[0]["labeled"][:] = 1.0
    evals[1]["unlabeled"][:] = 1.0
    for method, split in (("rl", "labeled"), ("s3g", "unlabeled"), ("oracle", "unlabeled")):
        s = seed_study.summarize(method, evals)
        assert s["trained_in"] == split
        assert s["seeds_reaching_all"] == sum(bool(np.all(ev[split] == 1.0)) for ev in evals)
        test = [np.mean(ev["test"]) for ev in evals]
        np.testing.assert_allclose([s["test_mean"], s["test_std"], s["test_min"], s["test_max"]],
                                   [np.mean(test), np.std(test), np.min(test), np.max(test)])
        assert s["num_seeds"] == 9


def test_command_line_names_a_bad_task_or_seed_count(capsys):
    with pytest.raises(SystemExit):
        seed_study.main(["no_such_task"])
    assert "unknown task 'no_such_task'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        seed_study.main(["obstacle", "--seeds", "1"])
    assert "--seeds must be >= 2" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        seed_study.main(["obstacle", "--variant", "a", "--variant", "a"])
    assert "names must differ" in capsys.readouterr().err
