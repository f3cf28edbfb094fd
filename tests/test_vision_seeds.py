"""The vision task's S3G with its seeds in one compiled program (train.train_seeds).

Its learned reward reads the frozen conv features of the seed's own RL network; they come from
the seed's frozen policy trunk in the stacked state, so two seeds with different RL networks can
share one program. Slow (4 to 9 minutes on 2 cores: the conv programs compile), so not in the
default run: ``python -m pytest -m slow tests/test_vision_seeds.py``.
"""

import dataclasses

import jax
import numpy as np
import pytest

from experiments import table1
from s3g_jax import train

from test_mdgps import assert_controllers_close, assert_dynamics_close, assert_trees_close

pytestmark = pytest.mark.slow


def tiny_vision():
    """The vision task's config at one iteration per method, two samples, a few S-step and IOC steps."""
    cfg = table1.task_config("reacher_vision", quick=True, backend="native")
    small = lambda c: dataclasses.replace(c, iterations=1, num_samples=2, dyn_max_samples=3, policy_iterations=3,
                                          policy_fc_iterations=2)
    return dataclasses.replace(cfg, rl=small(cfg.rl), s3g=small(cfg.s3g), regression=small(cfg.regression),
                               oracle=small(cfg.oracle), ioc=dataclasses.replace(cfg.ioc, iterations=3),
                               regression_fit=dataclasses.replace(cfg.regression_fit, iterations=3), num_demos=2,
                               eval_rollouts=1)


def actions(algo, policy, traj):
    """The network's actions at every state of ``traj`` with its sample's t = 0 image: [M, N, T, dU]."""
    one = lambda x, image: algo.apply_fn(policy, algo.task.observe_x(x, image))
    per_sample = lambda xs, image: jax.vmap(one, in_axes=(0, None))(xs, image)
    return jax.jit(jax.vmap(jax.vmap(per_sample)))(traj.x, traj.obs["image"])


def test_vision_s3g_seeds_batched_equal_separate_runs(tmp_path):
    cfg = tiny_vision()
    rls = train.train_seeds("reacher_vision", "rl", cfg, [0, 1], [str(tmp_path / f"rl{s}") for s in (0, 1)],
                            progress=False, evaluate=False)
    trunk = lambda r: r.trainer.policy_state(r.state).policy.net["params"]["trunk"]
    assert not np.allclose(*(np.asarray(trunk(r)["conv1"]["kernel"]) for r in rls))  # the seeds' RL features differ
    got = train.train_seeds("reacher_vision", "s3g", cfg, [0, 1], [str(tmp_path / f"b{s}") for s in (0, 1)],
                            progress=False, evaluate=False, rl_results=rls)
    alone = [train.train("reacher_vision", "s3g", cfg, r.seed, str(tmp_path / f"a{r.seed}"), progress=False,
                         evaluate=False, rl_result=rl) for r, rl in zip(got, rls)]
    for r, a, rl in zip(got, alone, rls):
        # the frozen trunk is the seed's RL trunk, bit for bit
        for x, y in zip(jax.tree.leaves(trunk(r)), jax.tree.leaves(trunk(rl))):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        # float32 rounding of the batched conv and C-step, far below the difference between the
        # seeds; the controllers and the networks by their actions on fresh samples of the
        # separate run's policy
        algo = r.trainer.algo.algo
        _, traj = jax.jit(algo.sample)(a.state.policy)
        assert_trees_close(r.state._replace(policy=None), a.state._replace(policy=None), rtol=0.05,
                           what=f"seed {r.seed} ", skip=(".proposals",))
        controllers = {".traj": lambda p: p.traj, ".prev.traj": lambda p: p.prev.traj,
                       ".prev.new_traj": lambda p: p.prev.new_traj}
        assert_trees_close(r.state.policy, a.state.policy, rtol=0.05, what=f"seed {r.seed} ",
                           skip=(".policy", ".opt_state", ".prev.lin", ".prev.dynamics") + tuple(controllers))
        for name, pick in controllers.items():
            assert_controllers_close(pick(r.state.policy), pick(a.state.policy), traj.x, rtol=0.05,
                                     what=f"seed {r.seed} {name} ")
        assert_dynamics_close(r.state.policy.prev.dynamics, a.state.policy.prev.dynamics, traj.x, traj.u,
                              rtol=0.05, what=f"seed {r.seed} .prev.dynamics ")
        act = lambda st: np.asarray(actions(algo, st.policy.policy, traj))
        want = act(a.state)
        np.testing.assert_allclose(act(r.state), want, rtol=0, atol=0.05 * np.abs(want).max())
    gains = lambda r: np.asarray(r.state.policy.traj.K)
    assert np.abs(gains(got[1]) - gains(alone[0])).max() > 0.05 * np.abs(gains(alone[0])).max()


def test_vision_s3g_fine_tunes_the_conv_features_end_to_end(tmp_path):
    """``ioc.train_conv``: the reward fine-tunes its own copy of the RL trunk by Eq. 3 and the
    policy's S-step trains its conv layers (paper 5.2's second variant): after one iteration
    both trunks have moved away from the RL trunk they started from, and the reward's archive
    keeps one image per trajectory."""
    cfg = tiny_vision()
    cfg = dataclasses.replace(cfg, ioc=dataclasses.replace(cfg.ioc, train_conv=True))
    rl = train.train("reacher_vision", "rl", cfg, 0, str(tmp_path / "rl"), progress=False, evaluate=False)
    got = train.train("reacher_vision", "s3g", cfg, 0, str(tmp_path / "s3g"), progress=False, evaluate=False,
                      rl_result=rl)
    rl_trunk = rl.trainer.policy_state(rl.state).policy.net["params"]["trunk"]
    pol_trunk = got.state.policy.policy.net["params"]["trunk"]
    cost_trunk = got.state.cost_params["params"]["trunk"]
    for name in ("conv1", "conv3"):
        a = np.asarray(rl_trunk[name]["kernel"])
        assert not np.array_equal(np.asarray(cost_trunk[name]["kernel"]), a), name
        assert not np.array_equal(np.asarray(pol_trunk[name]["kernel"]), a), name
        assert np.all(np.isfinite(np.asarray(cost_trunk[name]["kernel"])))
    samples = got.state.samples
    assert set(samples.obs) == {"state", "image"}
    assert samples.obs["image"].shape == (samples.valid.shape[0],) + tuple(got.task.image_shape) + (3,)
    assert samples.obs["state"].shape[:2] == (samples.valid.shape[0], got.task.T)
    # the checkpointed run loads again (its archive holds the images)
    again = train.load_run(str(tmp_path / "s3g"), rl_result=rl)
    np.testing.assert_array_equal(np.asarray(again.state.cost_params["params"]["trunk"]["conv1"]["kernel"]),
                                  np.asarray(cost_trunk["conv1"]["kernel"]))
