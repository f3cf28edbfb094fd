"""Many seeds of the reacher_mass S3G run sharded over all local devices, against the same on one device.

    python -m benchmarks.sharded [--mdps 1024] [--seeds 8] [--iterations 3] [--baseline-seeds B]
        [--capacity-iterations C] [--ioc-steps N] [--policy-iterations N] [--samples N] [--horizon T]
        [--seed-shards K] [--no-shard-mdps] [--host-devices D] [--tol 1e-2]
        [--out benchmarks/results/sharded_PLATFORM.json] [--no-readme]

    # on a CPU (D virtual devices; small sizes):
    python -m benchmarks.sharded --host-devices 4 --mdps 8 --seeds 2 --iterations 2 --ioc-steps 20 \\
        --policy-iterations 20 --horizon 10 --no-readme

The run: S3G (``s3g_jax.algo.s3g``, the reacher_mass S3G and IOC configs, MJX physics) in M
unlabeled MDPs (``--mdps``; densities interpolated in log space over the unlabeled range,
``common.mdp_params``), S seeds (``--seeds``) batched into one program by
``s3g_jax.parallel``: every seed's state stacked on a leading axis, one iteration of all of them
``jax.vmap(S3G._iteration)``. The demonstrations come from the RL network at initialisation in the
labeled MDPs, sampled with the native backend (it compiles in seconds), all marked valid: the
shapes and the work of the reward update are those of real demos, their content is not.

Two runs in the same process, from the same initial states:

  sharded     ``parallel.sharded_iteration`` over every local device: a ("seed", "mdp") mesh
              (``parallel.make_mesh``: seed axis gcd(devices, seeds), or ``--seed-shards``), the
              seed axis of the state over "seed", the condition axes over "mdp";
  one device  ``parallel.seeds_iteration`` (jit of the vmap) on the first device, for the first
              B seeds (``--baseline-seeds``, default all S; on an accelerator B is cut to what the
              estimated archive memory allows, see below).

Each: ``compile_s`` = ahead-of-time lower + compile; then ``--iterations`` k iterations one after
the other from the initial state, each timed to ``block_until_ready``; ``run_s`` is the median of
all but the first (``first_s``, the executable's first run; with k = 1 that one). Under vmap
every iteration runs the same program (the first-iteration branches are selects).
``per_seed_s`` = run_s / seeds. Agreement: after k iterations, for the baseline's seeds, the
maximum absolute (and relative: / max |value|) difference between the two runs of the network
parameters and the learned cost's parameters, of the network's mean actions and the learned
per-step cost at 512 sampled (x, u) points of the baseline's archive, of the LG controllers and of
the per-seed cost metric; ``agree`` when the relative differences of the actions, cost values,
controllers and cost metric are below ``--tol`` (the raw weights on the observation's constant
entries see only rounding noise, which Adam's normalised steps turn into drift that never reaches
the outputs). They are float32 programs that sum in different orders, and the runs go on from
their own samples, so small differences grow.

Archive capacity: S3G's sample archive holds ``iterations x M x N`` trajectories (the config's
iterations: here ``--capacity-iterations``, default k); the reward update's incremental log q
works in bounded blocks, so memory grows only with the archives themselves (about 1.1 GiB per
seed at 1024 MDPs and 15 iterations, plus the log q blocks: 0.1 GiB on CPU, 4 GiB on an
accelerator; ``common.s3g_state_bytes``). On an accelerator the capacity
is cut only if that estimate for the seeds one device of the sharded run holds exceeds half its
memory, and the baseline's seeds to what fits on one device; both are recorded.

``peak_bytes_so_far``: each device's peak memory since the process started (GPU only; the
one-device run's includes the sharded run's on that device).

Devices: ``jax.local_devices()``. ``--host-devices D`` sets
``XLA_FLAGS=--xla_force_host_platform_device_count=D`` before JAX starts (CPU only: D virtual
devices sharing the cores). Multi-host: see ``s3g_jax.parallel.maybe_initialize_distributed``
(this benchmark is single-process).
"""

from __future__ import annotations

import os
import sys


def _early_host_devices(argv) -> None:
    """Apply --host-devices before jax initialises its backends."""
    for i, a in enumerate(argv):
        val = None
        if a == "--host-devices" and i + 1 < len(argv):
            val = argv[i + 1]
        elif a.startswith("--host-devices="):
            val = a.split("=", 1)[1]
        if val is not None and int(val) > 0:
            flags = os.environ.get("XLA_FLAGS", "")
            if "xla_force_host_platform_device_count" not in flags:
                os.environ["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={int(val)}").strip()


_early_host_devices(sys.argv[1:])

for _v in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from typing import Any, Dict, List, Optional  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import experiments  # noqa: E402
from benchmarks import common  # noqa: E402
from s3g_jax import envs, linalg, parallel  # noqa: E402
from s3g_jax.algo import mdgps, methods  # noqa: E402
from s3g_jax.algo import s3g as s3g_lib  # noqa: E402

TASK = "reacher_mass"


def default_out() -> str:
    return os.path.join(common.RESULTS_DIR, f"sharded_{jax.default_backend()}.json")


# ---------------------------------------------------------------------- building the run
def make_task(horizon: Optional[int]):
    task = envs.make(TASK)
    return task if not horizon else dataclasses.replace(task, T=int(horizon))


def make_conf(args, capacity_iterations: int):
    conf = experiments.get(TASK)
    over = {"backend": "mjx", "iterations": capacity_iterations}
    if args.samples:
        over["num_samples"] = args.samples
        over["dyn_max_samples"] = max(conf.s3g.dyn_max_samples, args.samples)
    if args.policy_iterations is not None:
        over["policy_iterations"] = args.policy_iterations
    if args.em_iters:
        over["dyn_em_iters"] = args.em_iters
    s3g_cfg = dataclasses.replace(conf.s3g, **over)
    ioc_cfg = conf.ioc if args.ioc_steps is None else dataclasses.replace(conf.ioc, iterations=args.ioc_steps)
    rl_over = {k: v for k, v in over.items() if k in ("policy_iterations", "dyn_em_iters")}
    rl_cfg = dataclasses.replace(conf.rl, backend="native", **rl_over)
    return dataclasses.replace(conf, s3g=s3g_cfg, ioc=ioc_cfg, rl=rl_cfg)


def make_demos(task, conf):
    """D_piRL of the RL network at initialisation in the labeled MDPs (native backend), all valid."""
    algo_rl = mdgps.MDGPS(task, task.labeled(), conf.rl)
    rl_state = algo_rl.init(jax.random.PRNGKey(0))
    demos = jax.jit(lambda st, k: s3g_lib.make_demos(task, algo_rl, st, k, conf.num_demos)[0])(
        rl_state, jax.random.PRNGKey(1000))
    return demos._replace(valid=jnp.ones_like(demos.valid), counts=jnp.full_like(demos.counts, float(conf.num_demos)))


def build(args, task, capacity_iterations: int, demos=None):
    conf = make_conf(args, capacity_iterations)
    demos = make_demos(task, conf) if demos is None else demos
    algo = s3g_lib.S3G(task, conf.s3g, conf.ioc, demos, params=common.mdp_params(task, args.mdps),
                       cost_module=methods._cost_module(task, conf))
    return algo, conf, demos


def device_memory(device) -> Optional[int]:
    try:
        stats = device.memory_stats() or {}
        return int(stats.get("bytes_limit") or 0) or None
    except Exception:  # noqa: BLE001 (CPU backends may not implement it)
        return None


def peak_memory(devices) -> Optional[List[Optional[int]]]:
    out = []
    for d in devices:
        try:
            stats = d.memory_stats() or {}
            out.append(int(stats["peak_bytes_in_use"]) if "peak_bytes_in_use" in stats else None)
        except Exception:  # noqa: BLE001
            out.append(None)
    return out if any(v is not None for v in out) else None


# ---------------------------------------------------------------------- one run
def time_run(step, state, iterations: int, log, name: str) -> Dict[str, Any]:
    """Compile ``step`` ahead of time on ``state``, then ``iterations`` iterations from it."""
    t0 = time.perf_counter()
    compiled = step.lower(state).compile()
    compile_s = time.perf_counter() - t0
    log(f"  {name:<11} compile {compile_s:6.1f} s")
    its, metrics = [], None
    for i in range(iterations):
        t0 = time.perf_counter()
        state, metrics = jax.block_until_ready(compiled(state))
        its.append(time.perf_counter() - t0)
        log(f"  {name:<11} iteration {i}: {common.fmt_s(its[-1])}")
    steady = its[1:] if len(its) > 1 else its
    return {"compile_s": compile_s, "iterations_s": its, "first_s": its[0], "run_s": statistics.median(steady),
            "min_s": min(steady), "max_s": max(steady), "state": state, "metrics": metrics}


def probe_points(state, n: int = 512):
    """States and actions to evaluate the networks and learned costs on: up to n (x, u) rows of
    seed 0's sample archive ([n, dX], [n, dU]), on the host."""
    x = np.asarray(jax.device_get(state.samples.x[0])).reshape(-1, state.samples.x.shape[-1])
    u = np.asarray(jax.device_get(state.samples.u[0])).reshape(-1, state.samples.u.shape[-1])
    idx = np.linspace(0, x.shape[0] - 1, min(n, x.shape[0])).astype(int)
    return jnp.asarray(x[idx]), jnp.asarray(u[idx])


def host_parts(algo, state, metrics, seeds: int, probe) -> Dict[str, List[np.ndarray]]:
    """The compared quantities of the first ``seeds`` seeds, on the host, as float64: the raw
    network and learned-cost parameters, the network's mean actions and the learned per-step cost
    at the probe points, the LG controllers and the cost metric."""
    first = lambda tree: jax.tree.map(lambda a: jnp.asarray(np.asarray(jax.device_get(a))[:seeds]), tree)
    as_np = lambda tree: [np.asarray(a, np.float64) for a in jax.tree.leaves(tree)]
    policy, cost_params = first(state.policy.policy), first(state.cost_params)
    x, u = probe
    pol, task = algo.algo, algo.task
    obs = jax.vmap(lambda xi: task.observe_x(xi, task._dummy_image()))(x)
    actions = jax.jit(jax.vmap(lambda p: jax.vmap(pol.apply_fn, in_axes=(None, 0))(p, obs)))(policy)
    cost = s3g_lib.learned_cost(task, algo.fns)
    ctx = jnp.zeros((0,), jnp.float32)
    costs = jax.jit(jax.vmap(lambda cp: jax.vmap(lambda xi, ui: cost(xi, ui, 0, cp, ctx))(x, u)))(cost_params)
    return {"network_actions": as_np(actions), "learned_cost_values": as_np(costs),
            "controllers": as_np(first(state.policy.traj)), "cost_metric": as_np(first(metrics["cost"])),
            "network_params": as_np(policy), "learned_cost_params": as_np(cost_params)}


# Compared for ``agree``; the raw parameters are reported only: the weights on the observation's
# constant entries (the target) see only rounding noise, which Adam's normalised steps turn into
# drift that never reaches the actions or the cost values (see tests/test_mdgps.py).
AGREE_ON = ("network_actions", "learned_cost_values", "controllers", "cost_metric")


def differences(a: Dict[str, List[np.ndarray]], b: Dict[str, List[np.ndarray]]) -> Dict[str, Dict[str, float]]:
    out = {}
    for k in a:
        abs_d = max(float(np.max(np.abs(x - y))) if x.size else 0.0 for x, y in zip(a[k], b[k]))
        scale = max(float(np.max(np.abs(y))) if y.size else 0.0 for y in b[k])
        out[k] = {"max_abs": abs_d, "max_rel": abs_d / scale if scale > 0 else abs_d}
    return out


def per_mdp_differences(a: List[np.ndarray], b: List[np.ndarray], tol: float) -> Dict[str, float]:
    """How many (seed, MDP) controllers differ: for leaves [seeds, M, ...], the largest difference
    of each (seed, MDP) relative to the largest value of that controller, over all leaves."""
    rel = None
    for x, y in zip(a, b):
        if x.ndim < 3:
            continue
        d = np.abs(x - y).reshape(x.shape[0], x.shape[1], -1).max(-1)
        sc = np.abs(y).reshape(y.shape[0], y.shape[1], -1).max(-1)
        r = d / np.where(sc > 0, sc, 1.0)
        rel = r if rel is None else np.maximum(rel, r)
    if rel is None:
        return {}
    return {"count": int(rel.size), "over_tol": int(np.sum(rel > tol)), "median_rel": float(np.median(rel)),
            "p99_rel": float(np.quantile(rel, 0.99))}


# ---------------------------------------------------------------------- main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mdps", type=int, default=1024, help="unlabeled MDPs M")
    ap.add_argument("--seeds", type=int, default=8, help="seeds S batched in one program")
    ap.add_argument("--iterations", type=int, default=3, help="iterations k run (and timed) per variant")
    ap.add_argument("--baseline-seeds", type=int, default=None,
                    help="seeds of the one-device run (default: all, cut to the memory estimate on accelerators)")
    ap.add_argument("--capacity-iterations", type=int, default=None,
                    help="S3G archive capacity in iterations (default: --iterations, cut to the memory estimate)")
    ap.add_argument("--ioc-steps", type=int, default=None, help="reward steps per iteration (default: config, 5000)")
    ap.add_argument("--policy-iterations", type=int, default=None, help="S-step updates (default: config, 1000)")
    ap.add_argument("--samples", type=int, default=None, help="samples per MDP (default: config, 10)")
    ap.add_argument("--em-iters", type=int, default=None, help="dynamics-prior EM iterations (default: config, 20)")
    ap.add_argument("--horizon", type=int, default=None, help="episode length T (default: the task's, 50)")
    ap.add_argument("--seed-shards", type=int, default=None, help="size of the mesh's seed axis")
    ap.add_argument("--no-shard-mdps", action="store_true", help="replicate the condition axes over 'mdp'")
    ap.add_argument("--no-baseline", action="store_true", help="skip the one-device run")
    ap.add_argument("--host-devices", type=int, default=0,
                    help="CPU: this many virtual devices (sets XLA_FLAGS before JAX starts)")
    ap.add_argument("--tol", type=float, default=1e-2, help="relative difference below which the runs agree")
    ap.add_argument("--out", default=None)
    ap.add_argument("--no-readme", action="store_true")
    args = ap.parse_args(argv)
    args.out = args.out or default_out()
    log = lambda s: print(s, flush=True)

    info = common.machine_info()
    devices = jax.local_devices()
    D = len(devices)
    log(f"# sharded on {common.describe(info)}; {D} local devices; load average {info['loadavg_at_start']}")
    if args.host_devices and D < args.host_devices:
        log(f"  warning: asked for {args.host_devices} host devices, JAX has {D} (was it started before?)")
    t_start = time.perf_counter()
    task = make_task(args.horizon)
    S, M = args.seeds, args.mdps
    mesh = parallel.make_mesh(args.seed_shards, num_seeds=S, devices=devices)
    seeds_per_device = S // mesh.shape["seed"]

    # archive capacity and baseline seeds from the memory estimate (accelerators only)
    k = args.iterations
    mem = device_memory(devices[0]) if jax.default_backend() != "cpu" else None
    conf0 = make_conf(args, 1)
    est = lambda its: common.s3g_state_bytes(task, conf0, M, its)
    its = args.capacity_iterations or k
    if mem is not None and args.capacity_iterations is None:
        while its > 1 and est(its) * seeds_per_device > 0.5 * mem:
            its -= 1
    B = S if args.baseline_seeds is None else min(args.baseline_seeds, S)
    if mem is not None and args.baseline_seeds is None:
        while B > 1 and est(its) * B > 0.5 * mem:
            B -= 1
    algo, conf, _ = build(args, task, its)
    notes = []
    if its < k:
        notes.append(f"archive capacity cut to {its} of {k} iterations (memory estimate); later iterations "
                     "overwrite the oldest samples")
    if B < S:
        notes.append(f"one-device run with {B} of {S} seeds (archive memory estimate)")

    keys = jax.random.split(jax.random.PRNGKey(0), S)
    t0 = time.perf_counter()
    state0 = parallel.init_seeds(algo, keys)
    jax.block_until_ready(state0)
    init_s = time.perf_counter() - t0
    log(f"  S3G M={M} N={conf.s3g.num_samples} T={task.T}, {S} seeds; mesh {dict(mesh.shape)}; "
        f"archive {algo.sample_capacity} samples, {algo.proposal_capacity} proposals; init {init_s:.1f} s")

    results: Dict[str, Any] = {}
    errors: Dict[str, str] = {}
    final: Dict[str, Any] = {}
    try:
        sharded = parallel.shard_state(state0, mesh, shard_mdps=not args.no_shard_mdps)
        step = parallel.sharded_iteration(algo, mesh, sharded, shard_mdps=not args.no_shard_mdps)
        r = time_run(step, sharded, k, log, "sharded")
        specs = parallel.partition_specs(state0, mesh, shard_mdps=not args.no_shard_mdps)
        results["sharded"] = {"devices": D, "mesh": dict(mesh.shape), "seeds": S,
                              "controllers_spec": str(specs.policy.traj.K), "samples_spec": str(specs.samples.x),
                              "network_spec": str(jax.tree.leaves(specs.policy.policy)[0]),
                              "state_devices": parallel.device_count(r["state"]),
                              "peak_bytes_so_far": peak_memory(devices),
                              **{k_: v for k_, v in r.items() if k_ not in ("state", "metrics")}}
        final["sharded"] = (r["state"], r["metrics"])
        del r, sharded
    except Exception as e:  # noqa: BLE001 (record and go on: out of memory, compile failures)
        errors["sharded"] = f"{type(e).__name__}: {e}"[:2000]
        traceback.print_exc()
    if not args.no_baseline:
        try:
            one = mdgps.commit(jax.tree.map(lambda a: a[:B], state0))
            r = time_run(parallel.seeds_iteration(algo), one, k, log, "one device")
            results["one_device"] = {"devices": 1, "mesh": None, "seeds": B,
                                     "state_devices": parallel.device_count(r["state"]),
                                     "peak_bytes_so_far": peak_memory(devices[:1]),
                                     **{k_: v for k_, v in r.items() if k_ not in ("state", "metrics")}}
            final["one_device"] = (r["state"], r["metrics"])
            del r, one
        except Exception as e:  # noqa: BLE001
            errors["one_device"] = f"{type(e).__name__}: {e}"[:2000]
            traceback.print_exc()
    for r in results.values():
        r["per_seed_s"] = r["run_s"] / r["seeds"]
    agreement = None
    if "sharded" in final and "one_device" in final:
        probe = probe_points(final["one_device"][0])
        parts = {n: host_parts(algo, st, m, B, probe) for n, (st, m) in final.items()}
        d = differences(parts["sharded"], parts["one_device"])
        d["controllers"]["per_mdp"] = per_mdp_differences(parts["sharded"]["controllers"],
                                                          parts["one_device"]["controllers"], args.tol)
        agreement = {"seeds_compared": B, "after_iterations": k, "tol": args.tol, "agree_on": list(AGREE_ON),
                     "probe_points": int(probe[0].shape[0]), "differences": d,
                     "agree": bool(all(d[n]["max_rel"] <= args.tol for n in AGREE_ON))}
        log("  agreement after %d iterations (%d seeds): " % (k, B) + ", ".join(
            f"{n} max abs {v['max_abs']:.2e} (rel {v['max_rel']:.2e})" for n, v in d.items()))
        pm = d["controllers"]["per_mdp"]
        if pm:
            log(f"  controllers per (seed, MDP): {pm['over_tol']} of {pm['count']} differ by more than {args.tol} "
                f"relative (median {pm['median_rel']:.1e}, 99th percentile {pm['p99_rel']:.1e})")
    if "sharded" in results and "one_device" in results:
        a, b = results["sharded"], results["one_device"]
        results["speedup_per_seed"] = b["per_seed_s"] / a["per_seed_s"]
    common.finish("sharded", args, info, t_start, markdown, title="Sharded seeds", log=log, task=TASK,
                  matmul_precision=linalg.matmul_precision(),
                  sizes={"M": M, "N": conf.s3g.num_samples, "T": task.T, "seeds": S, "baseline_seeds": B,
                         "capacity_iterations": its, "sample_capacity": algo.sample_capacity,
                         "proposal_capacity": algo.proposal_capacity, "ioc_iterations": conf.ioc.iterations,
                         "policy_iterations": conf.s3g.policy_iterations, "em_iters": conf.s3g.dyn_em_iters,
                         "state_bytes_estimate_per_seed": est(its), "device_bytes_limit": mem},
                  units={"compile_s": "ahead-of-time lower + compile of the (sharded) vmapped iteration",
                         "run_s": "median wall time of one iteration of all the run's seeds",
                         "per_seed_s": "run_s / seeds", "speedup_per_seed": "one-device per_seed_s / sharded per_seed_s"},
                  init_s=init_s,
                  results=results,
                  agreement=agreement,
                  errors=errors,
                  notes=notes)
    return 0 if not errors else 1


def markdown(doc: Dict[str, Any]) -> str:
    z = doc["sizes"]
    rows = []
    for name, label in (("sharded", "sharded"), ("one_device", "one device")):
        r = doc["results"].get(name)
        if r is None:
            err = doc["errors"].get(name)
            if err:
                rows.append([label, "", "", "", "", f"failed: {err.splitlines()[0][:80]}", "", ""])
            continue
        mesh = "" if not r["mesh"] else f"{r['mesh']['seed']} x {r['mesh']['mdp']}"
        speed = common.fmt_x(doc["results"]["speedup_per_seed"]) if (
            name == "sharded" and "speedup_per_seed" in doc["results"]) else ""
        rows.append([label, r["devices"], mesh, r["seeds"], f"{r['compile_s']:.1f} s", common.fmt_s(r["run_s"]),
                     common.fmt_s(r["per_seed_s"]), speed])
    out = [f"{doc['task']} S3G, {z['M']} unlabeled MDPs x {z['N']} samples x T = {z['T']}, "
           f"{z['ioc_iterations']} reward steps, {z['policy_iterations']} S-step updates, "
           f"archive {z['capacity_iterations']} iteration(s); "
           f"{doc['settings']['iterations']} iterations of all seeds, median of all but the first:\n",
           common.md_table(["run", "devices", "mesh (seed x mdp)", "seeds", "compile", "iteration", "per seed",
                            "speed-up per seed"], rows)]
    ag = doc.get("agreement")
    if ag:
        d = ag["differences"]
        out.append(f"\nAgreement after {ag['after_iterations']} iterations ({ag['seeds_compared']} seeds), max abs "
                   "(relative) difference: " + ", ".join(
                       f"{k.replace('_', ' ')} {v['max_abs']:.1e} ({v['max_rel']:.1e})" for k, v in d.items())
                   + f"; {'agree' if ag['agree'] else 'DIFFER'} at relative tolerance {ag['tol']:g}.")
    for n in doc.get("notes", []):
        out.append(f"\n- {n}")
    out.append("\n" + common.machine_line(doc["machine"]))
    return "\n".join(out)


if __name__ == "__main__":
    if main():
        sys.exit(1)
