"""S3G: the compiled iteration vs its steps, the information barrier, the archives, the
reward update.

One S3G object (on a copy of reacher_mass whose true cost is poisoned) serves every test,
so its iteration compiles once. The configs match test_mdgps / test_methods.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import experiments
import s3g_jax.envs as envs
from s3g_jax.algo import s3g
from s3g_jax.reward import ioc

from test_mdgps import rl_run

EXP = experiments.get("reacher_mass")
S3G_CFG = dataclasses.replace(EXP.s3g, iterations=2, num_samples=3, policy_iterations=20)
IOC_CFG = dataclasses.replace(EXP.ioc, iterations=20)
NUM_DEMOS = 3
RL_ITERS = 3

POISON_CALLS = {"n": 0}


def poisoned_cost(x, u, t):
    """The true cost of the poisoned task: NaN, and it counts every call (traced or not)."""
    POISON_CALLS["n"] += 1
    return jnp.nan * (jnp.sum(x) + jnp.sum(u))


def rel_diff(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / (np.max(np.abs(b)) + 1e-9)) if b.size else 0.0


def assert_trees_close(got, want, rtol, what="", skip=()):
    g = jax.tree_util.tree_flatten_with_path(got)[0]
    w = jax.tree_util.tree_flatten_with_path(want)[0]
    assert [jax.tree_util.keystr(p) for p, _ in g] == [jax.tree_util.keystr(p) for p, _ in w], what
    for (p, a), (_, b) in zip(g, w):
        path = jax.tree_util.keystr(p)
        if any(path.startswith(s) for s in skip):
            continue
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape, f"{what}{path}"
        if not np.issubdtype(b.dtype, np.floating):
            np.testing.assert_array_equal(a, b, err_msg=f"{what}{path}")
        else:
            assert rel_diff(a, b) <= rtol, f"{what}{path}: relative difference {rel_diff(a, b):.2e}"


def all_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(a)))) for a in jax.tree.leaves(tree)
               if np.issubdtype(np.asarray(a).dtype, np.floating))


@pytest.fixture(scope="module")
def task():
    return envs.make("reacher_mass")


@pytest.fixture(scope="module")
def demos(task):
    """D_piRL from a short RL run in the labeled MDPs of the CLEAN task (test_mdgps's run)."""
    algo, states, _ = rl_run()
    assert algo.task is task and algo.labeled
    state = states[RL_ITERS]
    d, traj = s3g.make_demos(task, algo, state, jax.random.PRNGKey(1), NUM_DEMOS)
    assert traj.cost is not None and np.all(np.isfinite(np.asarray(traj.cost)))  # labeled: true cost
    assert int(np.sum(np.asarray(d.valid))) > 0, "the RL policy never succeeded: no demos"
    return d


@pytest.fixture(scope="module")
def poisoned(task):
    return dataclasses.replace(task, cost=poisoned_cost)


@pytest.fixture(scope="module")
def run(poisoned, demos):
    """S3G on the poisoned task: the algorithm, states[i] before iteration i, metrics[i]."""
    POISON_CALLS["n"] = 0
    algo = s3g.S3G(poisoned, S3G_CFG, IOC_CFG, demos)
    states, metrics = [algo.init(jax.random.PRNGKey(2))], []
    for _ in range(S3G_CFG.iterations):
        s, m = algo.iteration(states[-1])
        states.append(s)
        metrics.append(jax.device_get(m))
    calls = POISON_CALLS["n"]
    return algo, states, metrics, calls


@pytest.fixture(scope="module")
def steps(run):
    """The same iterations called step by step, each step compiled on its own:
    sample, archive append, reward update, policy update."""
    algo, states, _, _ = run
    pol = algo.algo
    M, N = pol.M, S3G_CFG.num_samples
    sample = jax.jit(pol.sample)
    update = jax.jit(pol.update)
    reward_update = jax.jit(algo.reward_update)

    @jax.jit
    def append(state, traj):
        props = s3g.sampling_proposals(pol, state.policy, traj)
        idx = state.num_proposals + jnp.arange(M)
        obs = s3g.trajectory_reward_obs(algo.task, traj.x, pol.context(traj, state.policy.policy))
        flat = lambda a: a.reshape((-1,) + a.shape[2:])
        return state._replace(
            samples=ioc.append(state.samples, flat(obs), flat(traj.u), flat(traj.x)),
            proposals=jax.tree.map(lambda buf, new: buf.at[idx].set(new), state.proposals, props),
            proposal_counts=state.proposal_counts.at[idx].set(float(N)),
            num_proposals=state.num_proposals + M)

    out = []
    for state in states[:-1]:
        pstate, traj = sample(state.policy)
        appended = append(state, traj)
        key, k_ioc = jax.random.split(pstate.key)
        rewarded, ioc_metrics = reward_update(appended, k_ioc)
        pstate, metrics = update(pstate._replace(key=key), traj, rewarded.cost_params, state.cost_params)
        out.append(dict(traj=traj, appended=appended, rewarded=rewarded, ioc_metrics=ioc_metrics,
                        state=rewarded._replace(policy=pstate), metrics=metrics))
    return out


def test_iteration_equals_its_steps(run, steps):
    _, states, metrics, _ = run
    for i, st in enumerate(steps):
        # everything but the learned network's raw weights to float32 rounding; the S-step's
        # Adam turns rounding noise on constant inputs into weight drift (see test_mdgps)
        assert_trees_close(st["state"], states[i + 1], rtol=1e-3, what=f"iteration {i} ",
                           skip=(".policy.policy", ".policy.opt_state", ".policy.prev.cost.c0"))
        assert_trees_close(st["state"].policy.prev.cost.c0, states[i + 1].policy.prev.cost.c0, rtol=1e-2)
        for k, v in st["ioc_metrics"].items():
            np.testing.assert_allclose(np.asarray(v), metrics[i]["ioc_" + k], rtol=1e-4)
        for k in ("cost", "kl", "eta", "step_mult", "s_step_loss"):
            np.testing.assert_allclose(np.asarray(st["metrics"][k]), metrics[i][k], rtol=1e-3, err_msg=k)
        # the network: same actions on the samples it was trained on
        algo = run[0].algo
        obs = st["traj"].obs.reshape(-1, st["traj"].obs.shape[-1])
        act = lambda s: jax.vmap(algo.apply_fn, in_axes=(None, 0))(s.policy.policy, obs)
        assert rel_diff(act(st["state"]), act(states[i + 1])) < 1e-3


def test_information_barrier(run, poisoned, demos):
    """S3G in unlabeled MDPs never evaluates the true cost: with the true cost poisoned to NaN
    nothing learned is NaN, and the poisoned function was never even traced."""
    algo, states, metrics, calls = run
    assert calls == 0, f"the true cost was called {calls} times by S3G"
    for i, (s, m) in enumerate(zip(states[1:], metrics)):
        assert all_finite(s.cost_params), f"iteration {i}: cost params"
        assert all_finite(s.policy.policy) and all_finite(s.policy.policy_var), f"iteration {i}: network"
        assert all_finite(s.policy.traj), f"iteration {i}: controllers"
        assert all_finite(s.samples) and all_finite(s.proposals), f"iteration {i}: archives"
        assert all_finite(m) and bool(m["finite"]), f"iteration {i}: metrics {m}"
        assert "true_cost" not in m  # unlabeled samples carry no reward
    assert POISON_CALLS["n"] == 0, "the step-by-step S3G called the true cost"
    # the poison is live: anything that did evaluate it would get NaN
    x = jnp.zeros(poisoned.dX)
    assert np.isnan(float(poisoned.true_cost(x, jnp.zeros(poisoned.dU), 0)))
    assert POISON_CALLS["n"] > calls


def test_information_barrier_regression(run, poisoned, demos):
    """The reward-regression baseline's policy stage: frozen learned cost, unlabeled MDPs,
    never the true cost."""
    _, states, _, _ = run
    frozen = states[1].cost_params
    POISON_CALLS["n"] = 0
    algo = s3g.S3G(poisoned, S3G_CFG, None, demos, cost_params_init=frozen)
    state = algo.init(jax.random.PRNGKey(3))
    for i in range(S3G_CFG.iterations):
        state, m = algo.iteration(state)
        m = jax.device_get(m)
        assert all_finite(state.policy.policy) and all_finite(state.policy.traj), f"iteration {i}"
        assert all_finite(m) and bool(m["finite"]), f"iteration {i}: {m}"
        assert not any(k.startswith("ioc_") for k in m)
    assert POISON_CALLS["n"] == 0, f"the true cost was called {POISON_CALLS['n']} times"
    # the cost stays frozen
    for a, b in zip(jax.tree.leaves(state.cost_params), jax.tree.leaves(frozen)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_archives_grow(run, steps, demos):
    algo, states, _, _ = run
    M, N = algo.algo.M, S3G_CFG.num_samples
    Kd = demos.proposals.K.shape[0]
    assert algo.sample_capacity == S3G_CFG.iterations * M * N
    assert states[0].samples.valid.shape == (algo.sample_capacity,)
    assert int(states[0].samples.count) == 0 and int(states[0].num_proposals) == Kd
    for i, s in enumerate(states[1:], start=1):
        assert int(s.samples.count) == i * M * N
        assert int(np.sum(np.asarray(s.samples.valid))) == i * M * N
        assert int(s.num_proposals) == Kd + i * M
        counts = np.asarray(s.proposal_counts)
        np.testing.assert_array_equal(counts[:Kd], np.asarray(demos.counts))
        np.testing.assert_array_equal(counts[Kd:Kd + i * M], float(N))
        np.testing.assert_array_equal(counts[Kd + i * M:], 0.0)
        # the demos archive never changes size
        assert int(s.demos.count) == demos.valid.shape[0]
    for i, st in enumerate(steps):
        # this iteration's samples, MDP-major, at the right place in the archive
        x = np.asarray(st["traj"].x).reshape(M * N, *st["traj"].x.shape[2:])
        sl = slice(i * M * N, (i + 1) * M * N)
        np.testing.assert_array_equal(np.asarray(states[i + 1].samples.x[sl]), x)
        np.testing.assert_array_equal(np.asarray(states[i + 1].samples.u[sl]),
                                      np.asarray(st["traj"].u).reshape(M * N, -1, st["traj"].u.shape[-1]))
    # the first samples came from the initial LG controllers: they are the first new proposals
    np.testing.assert_array_equal(np.asarray(states[1].proposals.K[Kd:Kd + M]), np.asarray(states[0].policy.traj.K))
    np.testing.assert_array_equal(np.asarray(states[1].proposals.cov[Kd:Kd + M]),
                                  np.asarray(states[0].policy.traj.cov))
    # the second ones from the network: its linearisation (variance = the network's)
    cov2 = np.asarray(states[2].proposals.cov[Kd + M:Kd + 2 * M])
    np.testing.assert_allclose(np.diagonal(cov2, axis1=-2, axis2=-1),
                               np.broadcast_to(np.asarray(states[1].policy.policy_var), cov2.shape[:-1]),
                               rtol=1e-5)


@functools.partial(jax.jit, static_argnums=0)
def _archive_terms(fns, params, state):
    d, s = state.demos, state.samples
    lq = lambda arc: ioc.trajectory_log_density(arc.x, arc.u, state.proposals, state.proposal_counts)
    traj_cost = jax.vmap(fns.trajectory_cost, in_axes=(None, 0, 0))
    quad = jax.vmap(fns.quadratic_parts, in_axes=(None, 0))(params, d.obs)
    return traj_cost(params, d.obs, d.u), traj_cost(params, s.obs, s.u), lq(d), lq(s), quad


def full_archive_loss(algo, params, state):
    """Eq. 3 on EVERY valid demo and sample (the minibatch loss's expectation, roughly):
    mean demo cost + log mean_j exp(-C_j - log q_j) over demos and samples, plus the monotonic
    penalty at the minibatch's weight. Computed in float64 from the per-trajectory terms."""
    c = IOC_CFG
    dv, sv = np.asarray(state.demos.valid), np.asarray(state.samples.valid)
    cd, cs, lqd, lqs, quad = (np.asarray(a, np.float64) for a in _archive_terms(algo.fns, params, state))
    cd, lqd, quad, cs, lqs = cd[dv], lqd[dv], quad[dv], cs[sv], lqs[sv]
    z = -np.concatenate([cd, cs]) - np.concatenate([lqd, lqs])
    log_part = np.log(np.mean(np.exp(z - z.max()))) + z.max()
    slope = quad[:, 2:] - quad[:, 1:-1]
    mono = np.mean(np.sum(0.5 * np.maximum(slope + 1.0, 0.0) ** 2, axis=1)) * c.demo_batch_size
    return np.mean(cd) + log_part + c.mono_weight * mono


def test_reward_update_lowers_the_ioc_loss(run, steps):
    algo = run[0]
    for i, st in enumerate(steps):
        before = full_archive_loss(algo, st["appended"].cost_params, st["rewarded"])
        after = full_archive_loss(algo, st["rewarded"].cost_params, st["rewarded"])
        assert np.isfinite(before) and np.isfinite(after)
        assert after < before, (i, before, after)
        # the (incrementally) updated log q of the archives is the mixture density of all
        # proposals so far: the full recomputation's values
        terms = _archive_terms(algo.fns, st["rewarded"].cost_params, st["rewarded"])
        for arc, lq in ((st["rewarded"].samples, terms[3]), (st["rewarded"].demos, terms[2])):
            valid = np.asarray(arc.valid)
            np.testing.assert_allclose(np.asarray(arc.log_q)[valid], np.asarray(lq)[valid], rtol=1e-5)
            np.testing.assert_array_equal(np.asarray(arc.log_q)[~valid], 0.0)


@pytest.mark.parametrize("weights", ["uniform", "original", "original_demos"])
def test_constant_importance_weights(run, steps, demos, poisoned, weights):
    """importance_weights="uniform": log q stays 0 for every trajectory (the partition function
    is an unweighted mean over demos and samples); "original": 0 for the policy samples and the
    demos out of the partition function (an unweighted mean over the samples alone);
    "original_demos": 0 for the policy samples, the demos their log q under the mixture of
    every proposal. In each the update lowers that loss."""
    algo = s3g.S3G(poisoned, S3G_CFG, dataclasses.replace(IOC_CFG, importance_weights=weights), demos)
    appended = steps[0]["appended"]
    rewarded, m = jax.jit(algo.reward_update)(appended, jax.random.PRNGKey(5))
    # the partition function's weight diagnostics (means over the update's steps)
    assert 1 - 1e-5 <= float(m["ess"]) <= IOC_CFG.demo_batch_size + IOC_CFG.sample_batch_size + 1e-4
    if weights == "original":
        assert float(m["demo_share"]) == 0.0
    else:
        assert 0.0 <= float(m["demo_share"]) <= 1.0
    np.testing.assert_array_equal(np.asarray(rewarded.samples.log_q), 0.0)
    demo_log_q = np.asarray(rewarded.demos.log_q)
    if weights == "original_demos":  # the valid demos: their mixture log q (a full recomputation)
        dv = np.asarray(rewarded.demos.valid)
        mixture = np.asarray(_archive_terms(algo.fns, rewarded.cost_params, rewarded)[2])
        np.testing.assert_allclose(demo_log_q[dv], mixture[dv], rtol=1e-5)
    else:
        np.testing.assert_array_equal(demo_log_q, np.float32(0.0 if weights == "uniform" else s3g.EXCLUDED_LOG_Q))

    def constant_weight_loss(params):
        dv, sv = np.asarray(appended.demos.valid), np.asarray(appended.samples.valid)
        cd, cs, lqd, _, quad = (np.asarray(a, np.float64) for a in _archive_terms(algo.fns, params, rewarded))
        z = {"uniform": lambda: -np.concatenate([cd[dv], cs[sv]]), "original": lambda: -cs[sv],
             "original_demos": lambda: -np.concatenate([cd[dv] + lqd[dv], cs[sv]])}[weights]()
        slope = quad[dv][:, 2:] - quad[dv][:, 1:-1]
        mono = np.mean(np.sum(0.5 * np.maximum(slope + 1.0, 0.0) ** 2, axis=1)) * IOC_CFG.demo_batch_size
        return np.mean(cd[dv]) + np.log(np.mean(np.exp(z - z.max()))) + z.max() + IOC_CFG.mono_weight * mono

    assert constant_weight_loss(rewarded.cost_params) < constant_weight_loss(appended.cost_params)
    assert np.all([np.all(np.isfinite(a)) for a in jax.tree.leaves(rewarded.cost_params)])
    with pytest.raises(ValueError, match="importance_weights"):
        dataclasses.replace(IOC_CFG, importance_weights="bogus").validate()
    with pytest.raises(ValueError, match="'mono_margin'"):
        dataclasses.replace(IOC_CFG, mono_margin=float("nan")).validate()


@pytest.mark.slow  # a program of its own (about 2 minutes to compile on 2 cores)
def test_reward_kept_after_update_iterations(run, demos, poisoned):
    """``update_iterations=1``: the first iteration's reward update as with the default, then the
    reward is kept (the original's ``ioc_maxent_iter``) while the policy keeps training."""
    algo_all, states, _, _ = run
    algo = s3g.S3G(poisoned, S3G_CFG, dataclasses.replace(IOC_CFG, update_iterations=1), demos)
    first, m1 = algo.iteration(states[0])
    second, m2 = algo.iteration(first)
    assert_trees_close(first.cost_params, states[1].cost_params, rtol=1e-4, what="first update ")
    for got, want in zip(jax.tree.leaves(second.cost_params), jax.tree.leaves(first.cost_params)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert max(rel_diff(a, b) for a, b in zip(jax.tree.leaves(states[2].cost_params),
                                              jax.tree.leaves(states[1].cost_params))) > 0  # the default: again
    assert float(m1["ioc_loss"]) != 0 and float(m2["ioc_loss"]) == 0 and float(m2["ioc_ess"]) == 0
    assert not np.allclose(np.asarray(second.policy.traj.k), np.asarray(first.policy.traj.k))
    with pytest.raises(ValueError, match="'update_iterations'"):
        dataclasses.replace(IOC_CFG, update_iterations=-2).validate()


def test_keep_best_refused_with_a_reward_update(demos, poisoned):
    cfg = dataclasses.replace(S3G_CFG, mode="traj_opt", keep_best=True)
    with pytest.raises(ValueError, match="'keep_best'"):
        s3g.S3G(poisoned, cfg, IOC_CFG, demos)
