"""MDGPS: the compiled iteration vs its steps, trajectory-only mode, vmap over seeds,
a real learning signal, config validation.

The reacher_mass runs share ONE config (the real RL config with a short S-step), so the
compiled iteration is shared by every test here and by test_s3g / test_methods (same
program, persistent compile cache).
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import experiments
import s3g_jax.envs as envs
from s3g_jax.algo import mdgps
from s3g_jax.policy import networks
from s3g_jax.control import dynamics, gmm, lqg

# The real RL config of reacher_mass with a short S-step (same values in test_s3g, test_methods).
RL_CFG = dataclasses.replace(experiments.get("reacher_mass").rl, policy_iterations=20)
OBSTACLE_CFG = dataclasses.replace(experiments.get("obstacle").rl, num_samples=3, dyn_em_iters=5)
LEARN_ITERS = 5


def leaf_paths(tree):
    return [(jax.tree_util.keystr(p), np.asarray(v)) for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]]


# Leaves that are differences of large cancelling terms get a looser relative tolerance: the
# quadratic model's constant (value - y.g + 0.5 y.Hy, summed over the state) and the fitted
# dynamics noise (Sigma_x'x' - F Sigma F^T).
ILL_CONDITIONED = (".prev.cost.c0", ".prev.dynamics.cov")


def assert_close_to_scale(got, want, rtol, msg=""):
    """|got - want| <= rtol * max|want| + 1e-6 elementwise (the scale 0 for an empty array)."""
    got, want = np.asarray(got), np.asarray(want)
    scale = float(np.max(np.abs(want))) if want.size else 0.0
    np.testing.assert_allclose(got, want, rtol=0, atol=rtol * scale + 1e-6, err_msg=msg)


def assert_trees_close(got, want, rtol=1e-4, what="", skip=()):
    """Every leaf equal up to float32 rounding: |got - want| <= rtol * max|want| (+ tiny),
    10x looser for ILL_CONDITIONED leaves; integer and boolean leaves exactly."""
    g, w = leaf_paths(got), leaf_paths(want)
    assert [p for p, _ in g] == [p for p, _ in w], what
    for (path, a), (_, b) in zip(g, w):
        if any(path.startswith(s) for s in skip):
            continue
        assert a.shape == b.shape, f"{what}{path}: shape {a.shape} vs {b.shape}"
        if not np.issubdtype(b.dtype, np.floating):
            np.testing.assert_array_equal(a, b, err_msg=f"{what}{path}")
            continue
        tol = rtol * (10.0 if path in ILL_CONDITIONED else 1.0)
        assert_close_to_scale(a, b, tol, f"{what}{path}")


def assert_controllers_close(got, want, x, rtol, what=""):
    """Two batches of linear-Gaussian controllers (leading M axis) give the same mean actions
    K_t x_t + k_t on the states x [M, N, T, dX], and the same covariances.

    The raw gains are not compared one by one: where the state is over-complete (the
    reachers' fingertip position is a function of the joint angles) the samples barely vary
    along some direction, the C-step's gain along it is ill-determined, and float32 rounding
    between two programs moves a few entries of K by far more than it moves any action."""
    mean = lambda c: np.einsum("mtux,mntx->mntu", np.asarray(c.K), np.asarray(x)) + np.asarray(c.k)[:, None]
    assert_close_to_scale(mean(got), mean(want), rtol, f"{what}actions")
    assert_close_to_scale(got.cov, want.cov, rtol, f"{what}covariances")


def assert_dynamics_close(got, want, x, u, rtol, what=""):
    """Two batches of fitted linear-Gaussian dynamics (leading M axis) give the same predictions
    F_t [x_t; u_t] + f_t on the samples x [M, N, T, dX], u [M, N, T, dU], and the same noise
    and initial-state distributions (the noise 10x looser, as an ILL_CONDITIONED leaf).

    As for the controllers, the raw coefficients along directions in which the samples barely
    vary (the over-complete state) are ill-determined, and rounding moves them freely."""
    xu = np.concatenate([np.asarray(x), np.asarray(u)], axis=-1)
    pred = lambda d: np.einsum("mtxy,mnty->mntx", np.asarray(d.F), xu) + np.asarray(d.f)[:, None]
    assert_close_to_scale(pred(got), pred(want), rtol, f"{what}predictions")
    assert_close_to_scale(got.cov, want.cov, 10 * rtol, f"{what}cov")
    assert_close_to_scale(got.x0_mean, want.x0_mean, rtol, f"{what}x0_mean")
    assert_close_to_scale(got.x0_cov, want.x0_cov, rtol, f"{what}x0_cov")


def assert_networks_close(algo, got, want, rtol, what=""):
    """The two states' networks give the same actions on the states they were trained on.

    The raw weights are not compared: the weights on the observation's constant entries (the
    target) see only rounding noise, which Adam's normalised steps turn into visible drift
    that never reaches the actions."""
    x = np.asarray(want.dyn_prior.buffer_x)[np.asarray(want.dyn_prior.buffer_weight) > 0]
    obs = jnp.asarray(x.reshape(-1, x.shape[-1]))
    act = lambda s: np.asarray(jax.vmap(algo.apply_fn, in_axes=(None, 0))(s.policy, obs))
    assert_close_to_scale(act(got), act(want), rtol, f"{what}actions")
    np.testing.assert_allclose(np.asarray(got.policy_var), np.asarray(want.policy_var), rtol=rtol)


def stack(*trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


@pytest.fixture(scope="module")
def task():
    return envs.make("reacher_mass")


@functools.lru_cache(maxsize=None)
def rl_run():
    """MDGPS with RL_CFG in the labeled MDPs of reacher_mass, seed 0: (algo, states, metrics),
    states[i] before iteration i, metrics[i] of it. Built once per session (test_s3g and
    test_methods use it too)."""
    task = envs.make("reacher_mass")
    algo = mdgps.MDGPS(task, task.labeled(), RL_CFG)
    states, metrics = [algo.init(jax.random.PRNGKey(0))], []
    for _ in range(LEARN_ITERS):
        s, m = algo.iteration(states[-1])
        states.append(s)
        metrics.append(jax.device_get(m))
    return algo, states, metrics


@pytest.fixture(scope="module")
def rl():
    return rl_run()


def test_iteration_equals_its_steps(rl):
    """iteration (one jit) == sample then update, each compiled on its own, from the same
    state: the first iteration (controllers sample, fresh prior) and the second (the network
    samples, warm prior, step-size rule)."""
    algo, states, metrics = rl
    sample, update = jax.jit(algo.sample), jax.jit(algo.update)
    for i in (0, 1):
        mid, traj = sample(states[i])
        assert traj.x.shape == (algo.M, RL_CFG.num_samples, algo.task.T, algo.task.dX)
        assert traj.cost is not None  # labeled MDPs
        new, m = update(mid, traj)
        what = f"iteration {i} state "
        assert_trees_close(new, states[i + 1], what=what, skip=(".policy", ".opt_state"))
        assert_networks_close(algo, new, states[i + 1], rtol=1e-4, what=what)
        np.testing.assert_array_equal(np.asarray(new.opt_state[0].count), np.asarray(states[i + 1].opt_state[0].count))
        assert_trees_close(m, metrics[i], what=f"iteration {i} metrics ")
        assert int(new.itr) == i + 1
        # the key moves on: the next iteration does not repeat this one's noise
        assert not np.array_equal(np.asarray(new.key), np.asarray(states[i].key))


def test_true_cost_decreases(rl):
    """A real learning signal: the network after 4 iterations is far cheaper than the
    initial controllers, and reaches the target more often."""
    _, states, metrics = rl
    costs = [float(m["true_cost"]) for m in metrics]
    assert all(np.isfinite(costs)) and all(bool(m["finite"]) for m in metrics)
    assert costs[4] < 0.6 * costs[0], costs
    assert np.mean(metrics[4]["success"]) > np.mean(metrics[0]["success"]), costs
    for m in metrics:
        assert np.all((m["step_mult"] >= RL_CFG.min_step_mult - 1e-6) & (m["step_mult"] <= RL_CFG.max_step_mult + 1e-6))


@pytest.mark.slow
def test_vmap_over_seeds_equals_separate_runs(rl):
    """The training state is one pytree: vmapping the iteration over two seeds gives the two runs."""
    algo, states, ms = rl
    other, other_m = [algo.init(jax.random.PRNGKey(1))], []
    for _ in range(2):
        s, m = algo.iteration(other[-1])
        other.append(s)
        other_m.append(m)
    batched = jax.jit(jax.vmap(algo.iteration))
    for i in (0, 1):
        out, m = batched(stack(states[i], other[i]))
        for j, want in enumerate((states[i + 1], other[i + 1])):
            got = jax.tree.map(lambda a: a[j], out)
            what = f"seed {j} iteration {i} "
            assert_trees_close(got, want, rtol=3e-3, what=what, skip=(".policy", ".opt_state"))
            assert_networks_close(algo, got, want, rtol=3e-3, what=what)
            np.testing.assert_array_equal(np.asarray(got.opt_state[0].count), np.asarray(want.opt_state[0].count))
            assert_trees_close(jax.tree.map(lambda a: a[j], m), ms[i] if j == 0 else other_m[i],
                               rtol=3e-3, what=what + "metrics ")
    # the two seeds really differ
    assert not np.allclose(np.asarray(states[2].traj.k), np.asarray(other[2].traj.k))


def test_traj_opt_mode_obstacle():
    """Trajectory-only mode: no network, the controllers are the policy, KL to the previous
    controller within 10% of the bound when the dual search converged, step multiplier
    within its limits."""
    task = envs.make("obstacle")
    cfg = OBSTACLE_CFG
    algo = mdgps.MDGPS(task, task.labeled(), cfg)
    assert not algo.uses_net
    state = first = algo.init(jax.random.PRNGKey(0))
    assert state.policy is None
    converged_any = False
    kl_of = jax.jit(jax.vmap(lambda dyn, pol, ref: lqg.kl(*lqg.forward(dyn, pol), pol, ref)))
    for i in range(3):
        new, m = algo.iteration(state)
        m = jax.device_get(m)
        assert bool(m["finite"]) and np.isfinite(m["true_cost"])
        mult = np.asarray(m["step_mult"])
        assert np.all((mult >= cfg.min_step_mult * (1 - 1e-6)) & (mult <= cfg.max_step_mult * (1 + 1e-6))), mult
        np.testing.assert_allclose(m["kl_bound"], task.T * cfg.kl_step * mult, rtol=1e-5)
        conv = np.asarray(m["cstep_converged"])
        kl, bound = np.asarray(m["kl"]), np.asarray(m["kl_bound"])
        assert np.all(np.abs(kl - bound)[conv] <= 0.1 * bound[conv] + 1e-6), (kl, bound, conv)
        # the dual search either met the bound or the bound was inactive (KL below it at min_eta)
        assert np.all(conv | (kl < bound)), (kl, bound, conv)
        converged_any |= bool(conv.any())
        # The KL recomputed from the state: new controller vs the previous one (the
        # reference in this mode) under the dynamics fitted this iteration.
        np.testing.assert_allclose(np.asarray(kl_of(new.prev.dynamics, new.traj, state.traj)), kl, rtol=1e-3)
        assert algo.final_policy(new) is new.traj
        assert new.traj.K.shape == (algo.M, task.T, task.dU, task.dX)
        state = new
    assert converged_any
    # the controllers changed
    assert not np.allclose(np.asarray(state.traj.k), np.asarray(first.traj.k))


@pytest.mark.slow  # two obstacle programs of their own (about 2.5 minutes to compile on 2 cores)
def test_keep_best_returns_the_lowest_cost_controller():
    """``keep_best``: the same training, and per condition the evaluated controller is the one
    whose own samples had the lowest mean cost over the iterations."""
    task = envs.make("obstacle")
    plain = mdgps.MDGPS(task, task.labeled(), OBSTACLE_CFG)
    algo = mdgps.MDGPS(task, task.labeled(), dataclasses.replace(OBSTACLE_CFG, keep_best=True))
    state, ref = algo.init(jax.random.PRNGKey(0)), plain.init(jax.random.PRNGKey(0))
    drew, costs = [], []
    for i in range(3):
        if i == 2:  # the last controller set back to the initial one: its samples cost more again
            worse = jax.tree.map(jnp.asarray, drew[0])
            state, ref = state._replace(traj=worse), ref._replace(traj=worse)
        drew.append(jax.device_get(state.traj))
        state, m = algo.iteration(state)
        # [M]: the mean summed cost of the samples this controller drew (the true cost here)
        costs.append(np.asarray(m["cost_per_condition"]))
        np.testing.assert_allclose(costs[-1].mean(), m["true_cost"], rtol=1e-5)
        ref, _ = plain.iteration(ref)
    assert_trees_close(state.traj, ref.traj, what="traj ")  # keep_best changes nothing but the choice
    best = np.argmin(np.stack(costs), axis=0)  # [M]
    assert np.all(best == 1), costs
    got = jax.device_get(algo.final_policy(state))
    for m, i in enumerate(best):
        for name, leaf, want in zip(got._fields, got, drew[i]):
            np.testing.assert_array_equal(np.asarray(leaf)[m], np.asarray(want)[m], err_msg=f"{name} of condition {m}")
    np.testing.assert_allclose(np.asarray(state.best.cost), np.stack(costs).min(0), rtol=1e-5)
    assert plain.final_policy(ref) is ref.traj and ref.best is None


def test_keep_best_is_refused_where_costs_are_not_comparable():
    with pytest.raises(ValueError, match="'keep_best'"):
        dataclasses.replace(RL_CFG, keep_best=True).validate()  # a network policy
    cfg = experiments.get("cheetah_jump")
    with pytest.raises(ValueError, match="'s3g.keep_best'"):
        dataclasses.replace(cfg, s3g=dataclasses.replace(cfg.s3g, keep_best=True)).validate()


@pytest.mark.parametrize("field, value", [("kl_step", -1.0), ("num_samples", 0), ("mode", "gps"),
                                          ("min_step_mult", 5.0), ("init", "zero"),
                                          ("dyn_em_conditions", "loop")])
def test_validate_names_the_field(task, field, value):
    bad = dataclasses.replace(RL_CFG, **{field: value})
    with pytest.raises(ValueError, match=f"'{field}'"):
        bad.validate()
    with pytest.raises(ValueError, match=f"'{field}'"):
        mdgps.MDGPS(task, task.labeled(), bad)


def test_validate_accepts_the_experiment_configs():
    for name in experiments.TASKS:
        cfg = experiments.get(name)
        assert cfg.validate() is cfg
    assert RL_CFG.validate() is RL_CFG


@pytest.mark.slow
def test_vision_iteration_runs_and_shares_the_conv():
    """reacher_vision (2 labeled MDPs, 2 samples, native physics, short S-step): the iteration
    runs with the network sampling; every sample of a condition sees the same t = 0 image; the
    linearisation (conv once per condition, head Jacobians) equals the per-row Jacobians through
    the whole network, and the S-step (conv once per image and step) equals distill() on the
    per-row observations."""
    from s3g_jax.policy import distill as distill_lib
    from s3g_jax.policy import linearize as linearize_lib

    task = envs.make("reacher_vision")
    params = jax.tree.map(lambda a: a[:2], task.labeled())
    cfg = dataclasses.replace(experiments.get("reacher_vision").rl, num_samples=2, dyn_max_samples=4,
                              policy_iterations=3, policy_fc_iterations=2, backend="native")
    algo = mdgps.MDGPS(task, params, cfg)
    state = algo.init(jax.random.PRNGKey(0))
    for _ in range(2):  # iteration 1 samples with the conv policy
        state, m = algo.iteration(state)
        m = jax.device_get(m)
        assert bool(m["finite"]) and np.isfinite(m["true_cost"]) and np.isfinite(m["s_step_loss"])
    _, traj = jax.jit(algo.sample)(state)
    img = np.asarray(traj.obs["image"])
    assert img.shape == (2, 2) + task.image_shape + (3,)
    np.testing.assert_array_equal(img, np.broadcast_to(img[:, :1], img.shape))
    assert not np.array_equal(img[0, 0], img[1, 0])  # the targets differ
    # the first update fitted the policy's mean image (center_images): the conditions' images
    np.testing.assert_allclose(state.policy.obs_norm.image_mean, img[:, 0].astype(np.float64).mean(0) / 255.0,
                               atol=1e-6)

    def per_row_linearize(policy, var, traj):
        one = lambda x, image: linearize_lib.linearize_jacobian(
            algo.apply_fn, policy, lambda s: task.observe_x(s, image), x, var)
        return jax.vmap(one)(traj.x, traj.obs["image"][:, 0])

    lin = jax.jit(algo.linearize)(state.policy, state.policy_var, traj)
    ref = jax.jit(per_row_linearize)(state.policy, state.policy_var, traj)
    assert float(jnp.abs(ref.K).max()) > 1e-4
    for a, b in zip(lin, ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(jnp.abs(b).max()))

    # the means the regression linearisation fits (head on the conditions' features) vs the
    # per-row network
    def per_row_means(policy, traj):
        obs = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[3:]), algo._rows_obs(traj))
        return jax.vmap(algo.apply_fn, in_axes=(None, 0))(policy, obs).reshape(traj.u.shape)

    means = jax.jit(algo.policy_means)(state.policy, traj)
    ref_means = jax.jit(per_row_means)(state.policy, traj)
    assert float(jnp.abs(ref_means).max()) > 1e-3
    np.testing.assert_allclose(means, ref_means, rtol=1e-5, atol=1e-6 * float(jnp.abs(ref_means).max()))

    def per_row_s_step(policy, opt_state, traj_lg, traj, key):
        # the head-only steps (trunk frozen), then the end-to-end steps, on per-row observations
        mean, prec = jax.vmap(distill_lib.lg_targets)(traj_lg, traj.x)
        rows = lambda a: a.reshape((-1,) + a.shape[3:])
        args = (algo.apply_fn, jax.tree.map(rows, algo._rows_obs(traj)), rows(mean), rows(prec))
        key, k_fc = jax.random.split(key)
        head_only = networks.trainable_mask(policy, frozen=("trunk",))
        policy, opt_state, _ = distill_lib.distill(policy, opt_state, algo.optimizer, *args, k_fc,
                                                   cfg.policy_fc_iterations, cfg.policy_batch_size,
                                                   cfg.policy_weight_decay, head_only)
        out = distill_lib.distill(policy, opt_state, algo.optimizer, *args, key,
                                  cfg.policy_iterations, cfg.policy_batch_size, cfg.policy_weight_decay)
        return out[0]

    key = jax.random.PRNGKey(3)
    got = jax.jit(algo.s_step)(state.policy, state.opt_state, state.traj, traj, key)[0]
    want = jax.jit(per_row_s_step)(state.policy, state.opt_state, state.traj, traj, key)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    # the head-only steps leave the trunk as it was
    fc_only = mdgps.MDGPS(task, params, dataclasses.replace(cfg, policy_iterations=0))
    after = jax.jit(fc_only.s_step)(state.policy, state.opt_state, state.traj, traj, key)[0]
    head = networks.trainable_mask(state.policy, frozen=("trunk",))
    changed = []
    for a, b, in_head in zip(jax.tree.leaves(after), jax.tree.leaves(state.policy), jax.tree.leaves(head)):
        if in_head:
            changed.append(not np.array_equal(a, b))
        else:
            np.testing.assert_array_equal(a, b)
    assert any(changed)


def test_em_conditions_map_equals_vmap(rl):
    """update_priors with the conditions one after the other (lax.map, each EM stopping on its own)
    gives the batched EM's priors: a warm start from a trained run's priors (early stop, the
    conditions stopping at different iterations) and a fresh one (prior None), under jit. In
    float64: in float32 a stop test decided by a relative log-likelihood change at the rounding
    level (here -2e-7) can go either way between the two programs' sums, one EM iteration apart."""
    algo, states, _ = rl
    assert algo.config.dyn_em_early_stop
    st = states[-1]
    x, u = st.dyn_prior.buffer_x[:, -RL_CFG.num_samples:], st.dyn_prior.buffer_u[:, -RL_CFG.num_samples:]
    x = x + 0.01 * jax.random.normal(jax.random.PRNGKey(3), x.shape)  # new samples near the buffered ones
    keys = jax.random.split(jax.random.PRNGKey(4), algo.M)
    by = {}
    with jax.enable_x64(True):
        f64 = lambda t: jax.tree.map(lambda a: jnp.asarray(a, jnp.float64)
                                     if jnp.issubdtype(a.dtype, jnp.floating) else a, t)
        prior64, x64, u64 = f64(st.dyn_prior), f64(x), f64(u)
        for mode in ("vmap", "map"):
            a = mdgps.MDGPS(algo.task, algo.params, dataclasses.replace(algo.config, dyn_em_conditions=mode))
            warm = jax.jit(a.update_priors)(prior64, keys, x64, u64)
            fresh = jax.jit(lambda k, xx, uu: a.update_priors(None, k, xx, uu))(keys, x64, u64)
            by[mode] = (warm, fresh)
    assert jax.tree.leaves(by["map"])[0].dtype == jnp.float64
    for got, want in zip(jax.tree.leaves(by["map"]), jax.tree.leaves(by["vmap"])):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12, atol=1e-12)
    # the warm EM of this state really stops at different iterations in different conditions,
    # which is what map saves
    pts = jax.vmap(lambda bx, bu, nx, nu: dynamics.transition_points(
        jnp.concatenate([bx, nx])[-bx.shape[0]:], jnp.concatenate([bu, nu])[-bu.shape[0]:]))(
        st.dyn_prior.buffer_x, st.dyn_prior.buffer_u, x, u)
    pts = pts.reshape(algo.M, -1, pts.shape[-1])
    keep = dynamics.fixed_point_dims(algo.task.dX, algo.task.dU, algo.fixed_dims)
    if keep is not None:  # the mixture leaves the task's fixed dimensions out
        pts = pts[..., keep]
    hist = jax.vmap(lambda p, g: gmm.fit(p, g, RL_CFG.dyn_em_iters, early_stop=True,
                                         const_dims=2 * len(algo.fixed_dims))[1])(pts, st.dyn_prior.gmm)
    ran = [int(np.sum(np.diff(np.asarray(h)) != 0)) + 1 for h in hist]
    assert len(set(ran)) > 1, ran


def test_em_conditions_auto_maps_on_cpu_with_early_stop(monkeypatch, task):
    calls = []
    real_map = jax.lax.map
    monkeypatch.setattr(mdgps.jax.lax, "map", lambda f, xs: calls.append(1) or real_map(f, xs))
    x = jnp.zeros((4, RL_CFG.num_samples, task.T, task.dX))
    u = jnp.zeros((4, RL_CFG.num_samples, task.T, task.dU))
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    for early, want in ((True, 1), (False, 0)):
        calls.clear()
        cfg = dataclasses.replace(RL_CFG, dyn_em_conditions="auto", dyn_em_early_stop=early)
        a = mdgps.MDGPS(task, task.labeled(), cfg)
        jax.eval_shape(lambda k, xx, uu: a.update_priors(None, k, xx, uu), keys, x, u)
        assert len(calls) == (want if jax.default_backend() == "cpu" else 0)
