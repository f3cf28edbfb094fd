"""Iteration time against the number of MDPs, and against the number of seeds batched with vmap (reacher_mass).

    python -m benchmarks.scaling [--algo mdgps|s3g] [--mdps 1 4 16 64] [--seeds 1 2 4]
        [--backend native|mjx] [--ioc-steps N] [--repeats 2] [--warmup 1] [--budget 480]
        [--out benchmarks/results/scaling_cpu.json] [--no-readme]

MDPs: one compiled iteration with M conditions (reacher_mass densities interpolated in log space over
the unlabeled range, ``common.mdp_params``), N samples each, the S3G config's policy settings
(N = 10, 1000 S-step updates). ``--algo mdgps``: MDGPS with the true cost (the oracle's update, no
reward learning); ``--algo s3g``: the full S3G iteration (the reward update's archives grow with M:
iterations x M x N samples, demos from the labeled MDPs; ``--ioc-steps`` overrides the reward steps).

Seeds: ``jax.jit(jax.vmap(iteration))`` over S training states (different keys) at the task's own
unlabeled MDPs (M = 6), against S = 1; S = 0 is the plain (not vmapped) iteration, to show what
vmap itself costs (a ``lax.cond`` on a batched predicate becomes a select that runs both branches).

The rollouts use the native backend by default: on a CPU the MJX rollout alone takes about a minute
to compile for every new batch shape and steps large batches about 10x slower than native MuJoCo
(``env_throughput``), which would hide the algorithm's own scaling; ``--backend mjx`` measures it
with MJX (the GPU setting, see ``benchmarks.gpu``).

Timing as in ``benchmarks.iteration``: ahead-of-time compile, ``--warmup`` iterations, then the
median of at least ``--repeats`` iterations from the same steady state. The seeds sweep runs first,
then the MDP sweep in the given order; a size not started within ``--budget`` seconds is skipped
(recorded). On a 2-core CPU the defaults take about 9 minutes, most of it compilation (each M and
S is a new program).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from typing import Any, Dict, List

import jax
import jax.numpy as jnp

import experiments
from benchmarks import common
from benchmarks.iteration import build_s3g, time_iteration
from s3g_jax import envs, rollout
from s3g_jax.algo import mdgps

TASK = "reacher_mass"
DEFAULT_OUT = os.path.join(common.RESULTS_DIR, "scaling_cpu.json")


def build(algo_name: str, M: int, backend: str, ioc_steps: int | None, task_name: str = TASK):
    """(algo, init_fn) for M interpolated MDPs (M = 0: the task's own unlabeled MDPs)."""
    task = envs.make(task_name)
    conf = dataclasses.replace(experiments.get(task_name), backend=backend)
    if ioc_steps:
        conf = dataclasses.replace(conf, ioc=dataclasses.replace(conf.ioc, iterations=ioc_steps))
    params = task.unlabeled() if M == 0 else common.mdp_params(task, M)
    if algo_name == "mdgps":
        algo = mdgps.MDGPS(task, params, conf.part("s3g"), labeled=True)
        return algo, algo.init, conf
    algo_rl = mdgps.MDGPS(task, task.labeled(), conf.part("rl"))
    rl_state = algo_rl.init(jax.random.PRNGKey(0))
    s3g_algo, _ = build_s3g(task_name, conf, algo_rl, rl_state, params=params)
    return s3g_algo, s3g_algo.init, conf


def stack_states(init_fn, n: int):
    states = [init_fn(jax.random.PRNGKey(100 + i)) for i in range(n)]
    return mdgps.commit(jax.tree.map(lambda *a: jnp.stack(a), *states))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algo", default="mdgps", choices=["mdgps", "s3g"])
    ap.add_argument("--mdps", nargs="*", type=int, default=[1, 4, 16, 64])
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2, 4],
                    help="seeds batched by vmap; 0: one seed without vmap")
    ap.add_argument("--backend", default="native", choices=rollout.BACKENDS,
                    help="physics of the rollouts (default native: on a CPU it compiles in seconds and steps "
                         "large batches about 10x faster than MJX)")
    ap.add_argument("--ioc-steps", type=int, default=None, help="S3G reward steps per iteration (default: config)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--budget", type=float, default=480.0,
                    help="seconds; sizes not started once it is spent are skipped (0: no limit)")
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--no-readme", action="store_true")
    args = ap.parse_args(argv)
    info = common.machine_info()
    print(f"# scaling on {common.describe(info)}; load average {info['loadavg_at_start']}", flush=True)
    budget = common.Budget(args.budget)
    t0 = time.perf_counter()
    results: List[Dict[str, Any]] = []
    skipped: List[str] = []
    for S in args.seeds:
        if budget.over():
            skipped.append(f"seeds={S}")
            continue
        algo, init_fn, conf = build(args.algo, 0, args.backend, args.ioc_steps)
        if S == 0:  # one seed, no vmap: the plain compiled iteration
            res = time_iteration(algo.iteration, init_fn(jax.random.PRNGKey(100)), args.repeats, args.warmup)
        else:
            step = jax.jit(jax.vmap(algo._iteration))
            res = time_iteration(step, stack_states(init_fn, S), args.repeats, args.warmup)
        t = res["timing"]
        inner = algo.algo if hasattr(algo, "algo") else algo
        results.append({"sweep": "seeds", "algo": args.algo, "M": inner.M, "N": inner.config.num_samples,
                        "seeds": S, "vmapped": S > 0, **t, "per_seed_s": t["run_s"] / max(S, 1)})
        print(f"  seeds S={S:<3} M={inner.M}  compile {t['compile_s']:6.1f} s  iteration {common.fmt_s(t['run_s']):>9}"
              f"  per seed {common.fmt_s(t['run_s'] / max(S, 1))}", flush=True)
    for M in args.mdps:
        if budget.over():
            skipped.append(f"M={M}")
            continue
        algo, init_fn, conf = build(args.algo, M, args.backend, args.ioc_steps)
        res = time_iteration(algo.iteration, init_fn(jax.random.PRNGKey(0)), args.repeats, args.warmup)
        t = res["timing"]
        N = (algo.algo if hasattr(algo, "algo") else algo).config.num_samples
        results.append({"sweep": "mdps", "algo": args.algo, "M": M, "N": N, "seeds": 1, **t,
                        "per_mdp_s": t["run_s"] / M})
        print(f"  mdps  M={M:<5} N={N}  compile {t['compile_s']:6.1f} s  iteration {common.fmt_s(t['run_s']):>9}"
              f"  per MDP {common.fmt_s(t['run_s'] / M)}", flush=True)
    common.finish("scaling", args, info, t0, markdown, title="Scaling", task=TASK,
                  units={"run_s": "median wall time of one (batched) iteration at the steady state",
                         "compile_s": "ahead-of-time lower + compile"},
                  results=results, skipped=skipped)


def markdown(doc: Dict[str, Any]) -> str:
    s = doc["settings"]
    out = []
    md = [r for r in doc["results"] if r["sweep"] == "mdps"]
    if md:
        base = md[0]
        rows = [[r["M"], r["N"], f"{r['compile_s']:.1f} s", common.fmt_s(r["run_s"]), common.fmt_s(r["per_mdp_s"]),
                 f"{(r['run_s'] / base['run_s']) / (r['M'] / base['M']):.2f}"] for r in md]
        out.append(f"{doc['task']} {s['algo']} iteration against the number of MDPs (backend {s['backend']}; "
                   "cost ratio = time ratio / MDP ratio against the first row, 1 = linear, < 1 = sublinear):\n")
        out.append(common.md_table(["M", "N", "compile", "iteration", "per MDP", "cost ratio"], md and rows))
    sd = [r for r in doc["results"] if r["sweep"] == "seeds"]
    if sd:
        base = next((r for r in sd if r["seeds"] >= 1), sd[0])
        rows = [["1, no vmap" if r["seeds"] == 0 else r["seeds"], r["M"], f"{r['compile_s']:.1f} s",
                 common.fmt_s(r["run_s"]), common.fmt_s(r["per_seed_s"]),
                 f"{(r['run_s'] / base['run_s']) / (max(r['seeds'], 1) / max(base['seeds'], 1)):.2f}"] for r in sd]
        out.append(f"\n{doc['task']} {s['algo']} iteration with S seeds batched by vmap (cost ratio against S = 1 "
                   "vmapped):\n")
        out.append(common.md_table(["seeds", "M", "compile", "iteration", "per seed", "cost ratio"], rows))
    if doc.get("skipped"):
        out.append("\nSkipped (time budget): " + ", ".join(doc["skipped"]))
    out.append("\n" + common.machine_line(doc["machine"]))
    return "\n".join(out)


if __name__ == "__main__":
    main()
