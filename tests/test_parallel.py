"""s3g_jax.parallel: many seeds of one run in one program, sharded over devices.

Tiny reacher_mass problems (T = 10, 2 MDPs, 2 samples per MDP, short S-step, EM and reward
update): the vmapped iteration of 2 seeds against the 2 separate runs, for MDGPS (native
physics) and S3G (MJX); and,
in a subprocess with 4 CPU devices, the S3G run sharded over ("seed", "mdp") = (2, 2) against the
unsharded vmapped run of this process. Each iteration program compiles in about a minute on a
2-core CPU; the persistent compile cache of conftest.py (passed on to the subprocess) saves that
when a program's cache key repeats.
"""

import dataclasses
import functools
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import experiments
import s3g_jax.envs as envs
from s3g_jax import parallel
from s3g_jax.algo import mdgps
from s3g_jax.algo import s3g as s3g_lib
from s3g_jax.control import lqg

from test_mdgps import assert_controllers_close, assert_networks_close, assert_trees_close

T = 10
SEEDS = 2
ITERS = 2
EXP = experiments.get("reacher_mass")
_TINY = dict(iterations=ITERS, num_samples=2, dyn_max_samples=4, dyn_em_iters=3, policy_iterations=10,
             policy_batch_size=10)
MDGPS_CFG = dataclasses.replace(EXP.rl, **_TINY)
# The C-step's eta capped at 1.0 (the original's setting; the config leaves it free): against the
# learned cost the dual search then ends at the cap in every program. Free, it stops anywhere
# within 10 % of the KL bound, and where the KL lies near a bisection decision the rounding of
# two programs can pick eta one bracket apart: a separate seed's gains then differed from the
# batched run's by up to 3.9e-4 where the tolerance allows 2.9e-4 (10 of 640). These tests are
# about batching and sharding; the dual search has its own (tests/test_lqg.py).
S3G_CFG = dataclasses.replace(EXP.s3g, **_TINY, max_eta=1.0)
IOC_CFG = dataclasses.replace(EXP.ioc, iterations=10, demo_batch_size=2, sample_batch_size=2, hidden=(16, 16),
                              feature_dim=8)
NUM_DEMOS = 2
# vmapped or sharded against separate or unsharded runs: the programs sum in other orders, and
# the S-step's Adam turns that float32 rounding into weight drift (about 1e-2 relative on the
# weights of the observation's constant entries after one S-step) that reaches the actions and
# the next controllers at a few 1e-3 (measured up to 3.5e-3 here); a mix-up of seeds or
# conditions would be O(1)
RTOL = 1e-2
HERE = os.path.dirname(os.path.abspath(__file__))


@functools.lru_cache(maxsize=None)
def small_task():
    """reacher_mass with a horizon of T steps."""
    return dataclasses.replace(envs.make("reacher_mass"), T=T)


def two(split):
    return {k: v[:2] for k, v in split.items()}


@functools.lru_cache(maxsize=None)
def build_mdgps():
    """MDGPS in 2 labeled MDPs, native physics (see test_mdgps_seeds_equal_separate_runs)."""
    task = small_task()
    return mdgps.MDGPS(task, two(task.labeled()), dataclasses.replace(MDGPS_CFG, backend="native"))


@functools.lru_cache(maxsize=None)
def build_s3g():
    """S3G in 2 unlabeled MDPs; demos: rollouts of an (untrained) RL network in 2 labeled MDPs,
    all marked valid (their content does not matter here), sampled with the native backend
    (it compiles in seconds); S3G itself samples with MJX."""
    task = small_task()
    algo_rl = mdgps.MDGPS(task, two(task.labeled()), dataclasses.replace(MDGPS_CFG, backend="native"))
    rl_state = algo_rl.init(jax.random.PRNGKey(0))
    demos = jax.jit(lambda st, k: s3g_lib.make_demos(task, algo_rl, st, k, NUM_DEMOS)[0])(
        rl_state, jax.random.PRNGKey(1))
    demos = demos._replace(valid=jnp.ones_like(demos.valid), counts=jnp.full_like(demos.counts, float(NUM_DEMOS)))
    return s3g_lib.S3G(task, S3G_CFG, IOC_CFG, demos, params=two(task.unlabeled()))


def seed_keys(n=SEEDS):
    return jax.random.split(jax.random.PRNGKey(42), n)


def separate_runs(algo, keys, iterations=ITERS):
    """The plain compiled iteration, seed by seed: final states."""
    out = []
    for k in keys:
        state = algo.init(k)
        for _ in range(iterations):
            state, _ = algo.iteration(state)
        out.append(state)
    return out


def assert_linearisations_close(got, want, rtol=RTOL, what=""):
    """The network's local linear-Gaussian fits (``PrevModel.lin`` [M, T, ...]) agree where the
    states go: their mean actions K_t x_t + k_t at the forward-mean states x_t of ``want``'s
    previous controller under its fitted dynamics, and their covariances.

    K and k are not compared entry by entry: the reacher's observation has constant entries (the
    target's position), whose K columns trade off against k along a direction the fit leaves
    almost free, so two programs that sum in another order move them apart (seen: 30 % on a few
    such entries on one CPU type) while K x + k stays put."""
    mean, _ = jax.vmap(lqg.forward)(want.dynamics, want.new_traj)  # [M, T, dX + dU]
    x = mean[:, None, :, :want.lin.K.shape[-1]]  # one "sample" per condition: [M, 1, T, dX]
    assert_controllers_close(got.lin, want.lin, x, rtol=rtol, what=f"{what}.prev.lin ")


def assert_proposals_close(got, want, rtol=RTOL, what=""):
    """S3G's proposal archive (network linearisations, [K_cap, T, ...]) compared by its mean
    actions K_t x_t + k_t at every archived sample's states of ``want`` (as the importance weights
    use them), for the reason of ``assert_linearisations_close``."""
    x = want.samples.x  # [Ns, T, dX]
    act = lambda p: np.asarray(jnp.einsum("ktux,ntx->kntu", p.K, x) + p.k[:, None])
    assert_trees_close(act(got.proposals), act(want.proposals), rtol=rtol, what=f"{what}.proposals K x + k")


def assert_states_close(algo, got, want, rtol=RTOL, what="", network_derived=True):
    """Two states of one seed agree: every leaf to float32 rounding, the network by its
    actions (its raw weights on constant observation entries drift, see test_mdgps).

    The network's previous linearisation is compared by its actions (``assert_linearisations_close``).
    network_derived=False skips the network's linearisations altogether (S3G's proposal archive, the
    previous reference controller): the weights on the observation's constant entries give them
    K columns that vary with that drift (a program that sums in another order, e.g. sharded)."""
    pol = parallel.policy_algo(algo)
    if isinstance(want, s3g_lib.S3GState):
        assert_trees_close(got._replace(policy=None), want._replace(policy=None), rtol=rtol, what=what,
                           skip=(".proposals.K", ".proposals.k"))
        if network_derived:
            assert_proposals_close(got, want, rtol=rtol, what=what)
        got, want = got.policy, want.policy
    skip = (".policy", ".opt_state", ".prev.lin")
    assert_trees_close(got, want, rtol=rtol, what=what, skip=skip)
    if network_derived:
        assert_linearisations_close(got.prev, want.prev, rtol=rtol, what=what)
    assert_networks_close(pol, got, want, rtol=rtol, what=what)
    np.testing.assert_array_equal(np.asarray(got.opt_state[0].count), np.asarray(want.opt_state[0].count))


def vmapped_run(algo, keys):
    """ITERS iterations of the seeds in ``keys`` by seeds_iteration: (final state, last metrics)."""
    state = parallel.init_seeds(algo, keys)
    assert parallel.num_seeds(state) == len(keys)
    step = parallel.seeds_iteration(algo)
    for _ in range(ITERS):
        state, metrics = step(state)
    return state, metrics


@pytest.fixture(scope="module")
def s3g_vmapped():
    """S3G, SEEDS seeds batched by vmap on one device: (algo, final state, last metrics)."""
    algo = build_s3g()
    state, metrics = vmapped_run(algo, seed_keys())
    return algo, state, metrics


def check_seeds_equal_separate(algo, state, metrics):
    assert metrics["cost"].shape == (SEEDS,)
    assert bool(np.all(np.asarray(metrics["finite"])))
    for j, want in enumerate(separate_runs(algo, seed_keys())):
        assert_states_close(algo, parallel.select_seed(state, j), want, what=f"seed {j} ")
    # the seeds really differ
    pstate = state.policy if isinstance(state, s3g_lib.S3GState) else state
    assert not np.allclose(np.asarray(pstate.traj.k[0]), np.asarray(pstate.traj.k[1]))


def test_init_seeds_vmap_equals_stacked():
    for algo in (build_mdgps(), build_s3g()):
        keys = seed_keys()
        batched = parallel.init_seeds(algo, keys)
        stacked = parallel.init_seeds(algo, keys, vectorize=False)
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(stacked)):
            assert a.shape[0] == SEEDS
            np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-6, atol=1e-6)
        one = algo.init(keys[1])
        for a, b in zip(jax.tree.leaves(parallel.select_seed(batched, 1)), jax.tree.leaves(one)):
            np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match=r"\[S, 2\]"):
        parallel.init_seeds(build_mdgps(), jax.random.PRNGKey(0))


def test_mdgps_seeds_equal_separate_runs():
    """With the native backend (vmaps too, compiles in a fraction of MJX's time); S3G below and
    the sharded run use MJX."""
    algo = build_mdgps()
    check_seeds_equal_separate(algo, *vmapped_run(algo, seed_keys()))


@pytest.mark.slow
def test_s3g_seeds_equal_separate_runs(s3g_vmapped):
    check_seeds_equal_separate(*s3g_vmapped)


def test_native_backend_cannot_be_sharded():
    algo = build_mdgps()
    mesh = parallel.make_mesh()
    with pytest.raises(ValueError, match=r"config field 'backend'.*backend='mjx'"):
        parallel.sharded_iteration(algo, mesh, None)
    with pytest.raises(ValueError, match="'backend'"):
        parallel.run(algo, seed_keys(), 1, mesh=mesh)


def test_partition_specs_one_device():
    """On one device every leaf is on that device; the specs name the seed axis, and the
    condition axes where the 'mdp' axis has more than one device (not here)."""
    algo = build_s3g()
    state = parallel.init_seeds(algo, seed_keys())
    mesh = parallel.make_mesh(num_seeds=SEEDS, devices=jax.devices()[:1])
    assert dict(mesh.shape) == {"seed": 1, "mdp": 1}
    specs = parallel.partition_specs(state, mesh)
    assert all(s == jax.sharding.PartitionSpec("seed") for s in jax.tree.leaves(
        specs, is_leaf=lambda x: isinstance(x, jax.sharding.PartitionSpec)))
    placed = parallel.shard_state(state, mesh)
    assert parallel.device_count(placed) == 1
    with pytest.raises(ValueError, match="num_seed_shards"):
        parallel.make_mesh(num_seed_shards=2, devices=jax.devices()[:1])


CHILD = textwrap.dedent("""
    import json, sys
    sys.path[:0] = [{here!r}, {root!r}]
    import jax
    import numpy as np
    from jax.sharding import PartitionSpec as P
    assert jax.device_count() == 4, jax.devices()
    import test_parallel as tp
    from s3g_jax import parallel

    mesh_all = parallel.make_mesh()
    assert dict(mesh_all.shape) == {{"seed": 4, "mdp": 1}}, mesh_all.shape
    assert dict(parallel.make_mesh(num_seeds=8).shape) == {{"seed": 4, "mdp": 1}}
    assert dict(parallel.make_mesh(num_seed_shards=1).shape) == {{"seed": 1, "mdp": 4}}

    algo = tp.build_s3g()
    state0 = parallel.init_seeds(algo, tp.seed_keys())
    mesh = parallel.make_mesh(num_seeds=tp.SEEDS)
    assert dict(mesh.shape) == {{"seed": 2, "mdp": 2}}, mesh.shape
    state = parallel.shard_state(state0, mesh)
    step = parallel.sharded_iteration(algo, mesh, state)
    for _ in range(tp.ITERS):
        state, metrics = step(state)

    # really sharded: the state spans the 4 devices, per-condition leaves over both mesh axes
    K = state.policy.traj.K
    assert len(K.sharding.device_set) == 4, K.sharding
    assert K.sharding.spec == P("seed", "mdp"), K.sharding.spec
    assert K.addressable_shards[0].data.shape == (1, 1) + K.shape[2:], K.addressable_shards[0].data.shape
    w = jax.tree.leaves(state.cost_params)[0]
    assert w.sharding.spec == P("seed") and len(w.sharding.device_set) == 4, w.sharding
    assert state.samples.x.sharding.spec == P("seed", "mdp"), state.samples.x.sharding
    assert parallel.device_count(state) == 4 and parallel.device_count(metrics) == 4

    # the unsharded run (the parent's, on one device)
    ref = np.load({ref!r})
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(state)[0]]
    assert paths == json.loads(str(ref["paths"])), "state structure"
    ref_state = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(state),
                                             [ref[f"leaf{{i}}"] for i in range(len(paths))])
    diffs = {{}}
    for p, a, b in zip(paths, jax.tree.leaves(state), jax.tree.leaves(ref_state)):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        if a.size:
            diffs[p] = float(np.max(np.abs(a - b)) / (np.max(np.abs(b)) + 1e-12))
    worst = sorted(diffs.items(), key=lambda kv: -kv[1])[:25]
    print(json.dumps({{"largest_relative_differences": worst}}))
    for j in range(tp.SEEDS):
        tp.assert_states_close(algo, parallel.select_seed(state, j), parallel.select_seed(ref_state, j),
                               rtol=tp.RTOL, what=f"seed {{j}} ", network_derived=False)
    np.testing.assert_allclose(np.asarray(metrics["cost"]), ref["cost"], rtol=tp.RTOL)
    print(json.dumps({{"ok": True}}))
""")


@pytest.mark.slow
def test_sharded_over_four_cpu_devices(tmp_path, s3g_vmapped):
    """S3G over 4 CPU devices (seed axis 2 x mdp axis 2), in a subprocess (the device count must
    be set before jax starts), against the unsharded vmapped run of this process (one device,
    the same seeds): really sharded, and the same values up to float32 rounding."""
    _, ref_state, ref_metrics = s3g_vmapped
    flat = jax.tree_util.tree_flatten_with_path(ref_state)[0]
    ref = tmp_path / "unsharded.npz"
    np.savez(ref, paths=json.dumps([jax.tree_util.keystr(p) for p, _ in flat]), cost=np.asarray(ref_metrics["cost"]),
             **{f"leaf{i}": np.asarray(v) for i, (_, v) in enumerate(flat)})
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env["JAX_PLATFORMS"] = "cpu"
    env["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir or ""
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
    code = CHILD.format(here=HERE, root=os.path.dirname(HERE), ref=str(ref))
    p = subprocess.run([sys.executable, "-c", code], env=env, cwd=str(tmp_path), capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0, f"child failed:\nstdout:\n{p.stdout[-3000:]}\nstderr:\n{p.stderr[-3000:]}"
    assert json.loads(p.stdout.strip().splitlines()[-1])["ok"]
