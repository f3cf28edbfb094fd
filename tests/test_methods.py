"""methods.run end to end on a tiny reacher_mass config: rl and s3g, errors, seeds.

The parts' configs are test_mdgps's and test_s3g's, so the compiled iterations are shared
(persistent compile cache), and the seed-0 RL run can be checked against test_mdgps's.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import experiments
import s3g_jax.envs as envs
from s3g_jax import evaluate
from s3g_jax.algo import methods, s3g
from s3g_jax.types import NetworkPolicy
from test_mdgps import RL_CFG, rl_run
from test_s3g import IOC_CFG, NUM_DEMOS, S3G_CFG

BASE = experiments.get("reacher_mass")
EXP = dataclasses.replace(
    BASE,
    rl=dataclasses.replace(RL_CFG, iterations=3),
    s3g=S3G_CFG,
    ioc=IOC_CFG,
    num_demos=NUM_DEMOS,
)
TASK = "reacher_mass"


def leaves(tree):
    return [np.asarray(a) for a in jax.tree.leaves(tree)]


@pytest.fixture(scope="module")
def task():
    return envs.make(TASK)


@pytest.fixture(scope="module")
def rl0():
    return methods.run(TASK, "rl", EXP, seed=0)


@pytest.fixture(scope="module")
def s3g0(rl0):
    return methods.run(TASK, "s3g", EXP, seed=0, rl_result=rl0)


@pytest.fixture(scope="module")
def scorer(task):
    return jax.jit(lambda p, pol, k: evaluate.success_rate(task, p, pol, k, 2))


def test_rl_end_to_end(task, rl0, scorer):
    assert len(rl0.history) == EXP.rl.iterations
    assert all(bool(h["finite"]) for h in rl0.history)
    assert int(rl0.state.itr) == EXP.rl.iterations
    assert isinstance(rl0.policy, NetworkPolicy)
    rate = np.asarray(scorer(task.unlabeled(), rl0.policy, jax.random.PRNGKey(0)))
    M = task.unlabeled()["density"].shape[0]
    assert rate.shape == (M,) and np.all((rate >= 0) & (rate <= 1))
    # it learned something in its own (labeled) MDPs
    assert rl0.history[-1]["true_cost"] < rl0.history[0]["true_cost"]


def test_s3g_end_to_end(task, s3g0, scorer):
    assert isinstance(s3g0.trainer.algo, s3g.S3G)
    assert isinstance(s3g0.state, s3g.S3GState)
    assert len(s3g0.history) == EXP.s3g.iterations
    for h in s3g0.history:
        assert bool(h["finite"]) and "true_cost" not in h and "ioc_loss" in h
    M = task.unlabeled()["density"].shape[0]
    assert int(s3g0.state.samples.count) == EXP.s3g.iterations * M * EXP.s3g.num_samples
    assert isinstance(s3g0.policy, NetworkPolicy)
    rate = np.asarray(scorer(task.unlabeled(), s3g0.policy, jax.random.PRNGKey(0)))
    assert rate.shape == (M,) and np.all((rate >= 0) & (rate <= 1))
    assert s3g0.trainer.rl is not None and s3g0.trainer.rl.method == "rl"


def test_unknown_method_lists_the_methods():
    with pytest.raises(ValueError) as err:
        methods.run(TASK, "reinforce", EXP)
    msg = str(err.value)
    assert "reinforce" in msg
    for m in methods.METHODS:
        assert m in msg
    with pytest.raises(ValueError, match="reinforce"):
        methods.build(TASK, "reinforce", EXP)


def test_fine_tuned_conv_features_need_an_image_task():
    cfg = dataclasses.replace(EXP, ioc=dataclasses.replace(EXP.ioc, train_conv=True))
    with pytest.raises(ValueError, match="ioc.train_conv.*no camera"):
        methods.build(TASK, "s3g", cfg)  # before any RL run is trained


def test_seeds(rl0):
    """Same seed: identical runs; here the seed-0 run of methods.run against test_mdgps's
    MDGPS run built by hand with the same settings (seed 0, labeled MDPs, true cost). Another
    seed gives another run."""
    _, states, metrics = rl_run()
    n = EXP.rl.iterations
    for a, b in zip(leaves(rl0.state), leaves(states[n])):
        np.testing.assert_array_equal(a, b)
    for ha, hb in zip(rl0.history, metrics[:n]):
        np.testing.assert_array_equal(ha["true_cost"], hb["true_cost"])
    rl1 = methods.run(TASK, "rl", EXP, seed=1)
    assert not np.allclose(np.asarray(rl1.state.traj.k), np.asarray(rl0.state.traj.k))
    assert rl1.history[0]["true_cost"] != rl0.history[0]["true_cost"]
    p0, p1 = jax.tree.leaves(rl0.state.policy), jax.tree.leaves(rl1.state.policy)
    assert any(not np.allclose(np.asarray(a), np.asarray(b)) for a, b in zip(p0, p1))


def test_demonstrations_from_another_run(task, rl0):
    """``demo_result`` (the guided-cost-learning diagnostic, experiments/gcl_check.py): the
    demonstrations are that run's rollouts in that run's MDPs. Here the RL network run in the
    unlabeled MDPs stands in for an oracle run: its demos must be the rollouts of that policy in
    the six unlabeled arms, drawn with the key the default demos use, not those of the labeled arms."""
    stand_in = methods.policy_in(rl0, task.unlabeled(), "oracle")
    algo_u = stand_in.trainer.algo
    assert stand_in.method == "oracle" and algo_u.M == task.unlabeled()["density"].shape[0]
    np.testing.assert_array_equal(algo_u.params["density"], task.unlabeled()["density"])
    trainer = methods.build(TASK, "s3g", EXP, 0, rl_result=rl0, demo_result=stand_in)
    got = trainer.algo.demos
    M = task.unlabeled()["density"].shape[0]
    assert got.counts.shape == (M,) and got.x.shape[0] == M * EXP.num_demos
    k_demo = jax.random.split(jax.random.PRNGKey(0 + 1000))[0]
    want, _ = s3g.make_demos(task, algo_u, rl0.state, k_demo, EXP.num_demos)
    for a, b in zip(leaves(got), leaves(want)):
        np.testing.assert_array_equal(a, b)
    default = methods.build(TASK, "s3g", EXP, 0, rl_result=rl0).algo.demos
    assert default.counts.shape == (task.labeled()["density"].shape[0],)
    with pytest.raises(ValueError, match="demo_result.*regression"):
        methods.build(TASK, "regression", EXP, 0, rl_result=rl0, demo_result=stand_in)
    # the validation run: S3G in the labeled MDPs, with the default (labeled) demonstrations
    val = methods.build(TASK, "s3g", EXP, 0, rl_result=rl0, train_mdps="labeled").algo
    np.testing.assert_array_equal(val.algo.params["density"], task.labeled()["density"])
    assert default.counts.shape == val.demos.counts.shape
    with pytest.raises(ValueError, match="train_mdps.*'test'"):
        methods.build(TASK, "s3g", EXP, 0, rl_result=rl0, train_mdps="test")
    with pytest.raises(ValueError, match="train_mdps: only S3G and regression.*'rl'"):
        methods.build(TASK, "rl", EXP, 0, train_mdps="labeled")
    with pytest.raises(ValueError, match="demo_result.*'oracle'"):
        methods.build(TASK, "oracle", EXP, 0, demo_result=stand_in)
    with pytest.raises(ValueError, match="density"):
        methods.policy_in(rl0, {"density": jnp.array([-1.0])})


def test_gcl_check_refuses_bad_arguments(tmp_path):
    """The diagnostic's argument checks come before any run is read or trained."""
    from experiments import gcl_check

    with pytest.raises(ValueError, match="demonstrator: one of oracle, rl_original"):
        gcl_check.run_seed(TASK, str(tmp_path), 0, demonstrator="expert")
    with pytest.raises(ValueError, match="only with mdps 'unlabeled'"):
        gcl_check.run_seed(TASK, str(tmp_path), 0, mdps="labeled", demonstrator="rl_original")
    with pytest.raises(FileNotFoundError, match="no finished rl run.*--methods rl "):
        gcl_check.run_seed(TASK, str(tmp_path), 0, demonstrator="rl_original")
    with pytest.raises(ValueError, match="hold_out: only with mdps 'labeled'"):
        gcl_check.run_seed(TASK, str(tmp_path), 0, hold_out=[0])
