"""The whole GPU measurement in one call, on a machine with one GPU, within a time budget.

    python -m benchmarks.gpu --out DIR [--budget 390] [--smoke] [--backend mjx] [--sections ...]
    python -m benchmarks.gpu --report DIR       # README table from a finished run's files

Items, in order (each one skipped once the total budget or its section's share is spent; every
result is written to DIR as soon as it exists, so a run stopped early keeps what it measured):

  env         MJX throughput, closed loop (``benchmarks.env_throughput``'s program), for reacher_mass
              and cheetah_jump at N = 65536, 1024, 8192 MDPs (in that order), K = 20 control steps:
              control steps/s and simulator steps/s;
  iteration   reacher_mass S3G iteration (S3G + IOC configs: 10 samples, 5000 reward steps, 1000
              S-step updates) with 1024 and with 16 unlabeled MDPs (densities interpolated in log
              space over the unlabeled range), archives at the full 15-iteration capacity (the
              incremental log q update works in bounded blocks; the capacity is cut only if the
              estimated archives, ``common.s3g_state_bytes``, exceed half the GPU's memory:
              recorded as ``capacity_iterations`` with the estimate);
  functions   the parts of ``benchmarks.functions`` (gmm, dynamics, quadratize, distill, linearize,
              cstep, fused parts) at 1024 reacher_mass MDPs x 10 samples (no NumPy baseline);
  stages      the S3G iteration's stages at 1024 MDPs (as ``benchmarks.iteration``), if time is left.

Files in DIR (at most 8): summary.json (machine, every item, what was skipped and why),
env_gpu.json, iteration_gpu.json, functions_gpu.json, stages_gpu.json. The summary is printed at
the end. ``--smoke`` runs every item at tiny sizes (4 MDPs for the environments, 4 and 2 for the
iterations, short loops) to check the script on any machine (with ``--backend native`` its
iterations compile in seconds on a CPU). A watchdog ends the process (writing what it has) at
budget + 75 s: the defaults end within about 7.5 minutes on one H100.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import dataclasses
import glob
import json
import sys
import threading
import time
import traceback
from typing import Any, Callable, Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

import experiments
from benchmarks import common

TASKS_ENV = ("reacher_mass", "cheetah_jump")
FULL = dict(env_sizes=[65536, 1024, 8192], env_steps=20, iter_mdps=[1024, 16], func_mdps=1024, ioc_steps=None,
            policy_iterations=None, repeats=3, warmup=1)
SMOKE = dict(env_sizes=[4], env_steps=2, iter_mdps=[4, 2], func_mdps=4, ioc_steps=20, policy_iterations=20,
             repeats=1, warmup=1)
# Shares of the budget (cumulative caps), sized from a run on one H100: env about 135 s (six MJX
# programs of 10 to 19 s compile each), iteration about 115 s, functions about 35 s, stages about 50 s.
SHARES = {"env": 0.38, "iteration": 0.32, "functions": 0.12, "stages": 0.18}
WATCHDOG_S = 75.0


class Run:
    """Results, skips and errors, written to ``out`` after every item."""

    def __init__(self, out: str, info: Dict[str, Any], settings: Dict[str, Any]):
        self.out = out
        self.doc = {"benchmark": "gpu", "machine": info, "settings": settings, "items": [], "skipped": [],
                    "errors": []}
        self.files: Dict[str, List[Dict[str, Any]]] = {}
        self.lock = threading.Lock()
        os.makedirs(out, exist_ok=True)

    def add(self, file: str, row: Dict[str, Any]) -> None:
        with self.lock:
            self.files.setdefault(file, []).append(row)
            self.doc["items"].append({"file": file, **{k: v for k, v in row.items() if k in SUMMARY_KEYS}})
            self.flush()

    def skip(self, what: str, why: str) -> None:
        print(f"  skip {what}: {why}", flush=True)
        with self.lock:
            self.doc["skipped"].append({"item": what, "why": why})
            self.flush()

    def error(self, what: str, exc: BaseException) -> None:
        msg = f"{type(exc).__name__}: {str(exc).splitlines()[0][:400] if str(exc) else ''}"
        print(f"  ERROR {what}: {msg}", flush=True)
        with self.lock:
            self.doc["errors"].append({"item": what, "error": msg,
                                       "trace": traceback.format_exc().splitlines()[-6:]})
            self.flush()

    def flush(self) -> None:
        self.doc["machine"]["loadavg_now"] = common.loadavg()
        for name, rows in self.files.items():
            common.write_json(os.path.join(self.out, f"{name}_gpu.json"),
                              {"machine": self.doc["machine"], "settings": self.doc["settings"], "results": rows})
        common.write_json(os.path.join(self.out, "summary.json"), self.doc)


SUMMARY_KEYS = ("section", "task", "algo", "function", "variant", "N", "M", "K", "compile_s", "run_s",
                "control_steps_per_s", "sim_steps_per_s", "capacity_iterations", "stage")


# ---------------------------------------------------------------------- helpers
def device_memory() -> Optional[int]:
    try:
        stats = jax.devices()[0].memory_stats() or {}
        return int(stats.get("bytes_limit") or 0) or None
    except Exception:  # noqa: BLE001 (CPU backends may not implement it)
        return None


def guarded(run: Run, name: str, budget: common.Budget, cap_s: float, need_s: float, fn: Callable[[], None]):
    """Run ``fn`` unless the total budget (or the section's cumulative cap) leaves less than ``need_s``."""
    left = min(budget.left(), cap_s - budget.elapsed())
    if left < need_s:
        run.skip(name, f"time budget: {left:.0f} s left, needs about {need_s:.0f} s")
        return False
    try:
        fn()
        return True
    except Exception as e:  # noqa: BLE001 (record and go on: OOM, compile failures)
        run.error(name, e)
        return False


# ---------------------------------------------------------------------- sections
def env_section(run: Run, p, budget, cap_s):
    from benchmarks import env_throughput as et

    for name in p.get("env_tasks", TASKS_ENV):
        task = et.make_task(name)  # a registered task or a variant (NAME@dense, NAME@convex, ...)
        key = jax.random.PRNGKey(0)
        gain = et.controller(task, key)
        reset = jax.jit(jax.vmap(task.reset, in_axes=(0, None)))
        fn = et.mjx_fn(task)
        for n in p["env_sizes"]:
            def one(n=n):
                k = p["env_steps"]
                params = et.cycled_params(task, n)
                noise = jax.random.normal(jax.random.fold_in(key, n), (k, n, task.dU), jnp.float32)
                state0 = jax.block_until_ready(reset(params, key))
                t = common.timed(lambda: fn(params, state0, gain, noise), p["repeats"], min_total_s=1.0, max_runs=10)
                r = et.record(task, "mjx", "mjx", n, k, t)
                r["section"] = "env"
                run.add("env", r)
                print(f"  env {name:<13} N={n:<6} K={k}  compile {r['compile_s']:6.1f} s  run {common.fmt_s(r['run_s'])}"
                      f"  {r['control_steps_per_s']:14,.0f} ctrl/s  {r['sim_steps_per_s']:14,.0f} sim/s", flush=True)

            guarded(run, f"env {name} N={n}", budget, cap_s, 20.0, one)


def _s3g_conf(p, smoke: bool, backend: str, iterations: Optional[int] = None):
    conf = dataclasses.replace(experiments.get("reacher_mass"), backend=backend)
    s3g_cfg = conf.s3g
    if iterations is not None:
        s3g_cfg = dataclasses.replace(s3g_cfg, iterations=iterations)
    if p["policy_iterations"] is not None:
        s3g_cfg = dataclasses.replace(s3g_cfg, policy_iterations=p["policy_iterations"])
    ioc_cfg = conf.ioc if p["ioc_steps"] is None else dataclasses.replace(conf.ioc, iterations=p["ioc_steps"])
    rl_cfg = conf.rl if p["policy_iterations"] is None else dataclasses.replace(conf.rl, policy_iterations=p["policy_iterations"])
    return dataclasses.replace(conf, s3g=s3g_cfg, ioc=ioc_cfg, rl=rl_cfg)


def build_s3g_at(M: int, p, smoke: bool, backend: str, mem: Optional[int]):
    """S3G in M interpolated reacher_mass MDPs; the archive capacity cut to fit ``mem``."""
    from benchmarks.iteration import build_s3g
    from s3g_jax import envs
    from s3g_jax.algo import mdgps

    task = envs.make("reacher_mass")
    conf = _s3g_conf(p, smoke, backend)
    it_full = conf.s3g.iterations
    est = lambda its: common.s3g_state_bytes(task, conf, M, its)
    its = it_full
    if mem is not None:
        while its > 1 and est(its) > 0.5 * mem:
            its -= 1
    conf = _s3g_conf(p, smoke, backend, its)
    algo_rl = mdgps.MDGPS(task, task.labeled(), conf.part("rl"))
    rl_state = algo_rl.init(jax.random.PRNGKey(0))
    algo, demo_info = build_s3g("reacher_mass", conf, algo_rl, rl_state, params=common.mdp_params(task, M))
    meta = {"capacity_iterations": its, "config_iterations": it_full, "state_bytes_estimate": est(its),
            "state_bytes_estimate_full_capacity": est(it_full), "device_bytes_limit": mem,
            "sample_capacity": algo.sample_capacity, "proposal_capacity": algo.proposal_capacity,
            "ioc_iterations": conf.ioc.iterations, "policy_iterations": conf.s3g.policy_iterations, **demo_info}
    return algo, meta


def iteration_section(run: Run, p, smoke, backend, budget, cap_s, keep: Dict[str, Any]):
    from benchmarks.iteration import time_iteration

    mem = device_memory()
    for M in p["iter_mdps"]:
        def one(M=M):
            algo, meta = build_s3g_at(M, p, smoke, backend, mem)
            res = time_iteration(algo.iteration, algo.init(jax.random.PRNGKey(1)), p["repeats"], p["warmup"])
            t = res["timing"]
            r = {"section": "iteration", "task": "reacher_mass", "algo": "s3g", "M": M, "N": algo.algo.config.num_samples,
                 "T": algo.task.T, **t, **meta}
            run.add("iteration", r)
            keep[M] = (algo, res["state"])
            print(f"  iteration s3g M={M:<5} compile {t['compile_s']:6.1f} s  iteration {common.fmt_s(t['run_s'])}"
                  f"  (capacity {meta['capacity_iterations']}/{meta['config_iterations']} iterations, "
                  f"{meta['sample_capacity']} samples, {meta['proposal_capacity']} proposals)", flush=True)

        guarded(run, f"iteration s3g M={M}", budget, cap_s, 60.0, one)


def functions_args(p) -> argparse.Namespace:
    """The options ``benchmarks.functions.run_case`` reads, as its command line would give them: that
    script's defaults (EM settings of each task config), no NumPy baselines, native sampling."""
    from benchmarks import functions as fb

    return fb.build_parser().parse_args(["--repeats", str(p["repeats"]), "--no-numpy", "--sample-backend", "native",
                                         "--ioc-steps", str(p["ioc_steps"] or 1000)])


def functions_section(run: Run, p, budget, cap_s):
    from benchmarks import functions as fb
    from s3g_jax import envs

    task = envs.make("reacher_mass")
    conf = experiments.get("reacher_mass")
    M = p["func_mdps"]
    cfg = conf.s3g if p["policy_iterations"] is None else dataclasses.replace(conf.s3g, policy_iterations=p["policy_iterations"])
    case = fb.Case("reacher_mass", "s3g", M, cfg.num_samples, cfg, common.mdp_params(task, M), ioc=False)
    args = functions_args(p)

    def one():
        res = fb.run_case(case, args, lambda s: print(s, flush=True))
        for r in res["rows"]:
            r = dict(r)
            r.update(section="functions", compile_s=r["jax"]["compile_s"] if r["jax"] else None,
                     run_s=r["jax"]["run_s"] if r["jax"] else None)
            run.add("functions", r)
        parts = dict(res["parts"], section="functions", function="NumPy parts (JAX sum)", run_s=res["parts"]["jax_sum_s"])
        run.add("functions", parts)

    guarded(run, f"functions M={M}", budget, cap_s, 40.0, one)


def stages_section(run: Run, p, budget, cap_s, keep):
    from benchmarks.iteration import mdgps_stages, stage

    if not keep:
        run.skip("stages", "no S3G iteration state to start from")
        return
    M = max(keep)  # the largest S3G run measured
    algo, st = keep[M]

    def one():
        def rec(name, t):
            row = {"section": "stages", "task": "reacher_mass", "algo": "s3g", "M": M, "stage": name,
                   **common.strip(t)}
            run.add("stages", row)
            print(f"  stage M={M} {name:<14} compile {t['compile_s']:6.1f} s  run {common.fmt_s(t['run_s'])}", flush=True)

        rec("reward_update", stage(lambda s, k: algo.reward_update(s, k)[0].cost_params, st, jax.random.PRNGKey(9),
                                   repeats=p["repeats"]))
        # (the reward update includes the incremental log q update; the full recomputation,
        # ioc.refresh_log_q, is not timed: at full capacity it would need about 880 GiB)
        prev = jax.tree.map(lambda a: a * 1.0, st.cost_params)
        for name, t in mdgps_stages(algo.algo, st.policy, st.cost_params, prev, p["repeats"], lambda s: None).items():
            row = {"section": "stages", "task": "reacher_mass", "algo": "s3g", "M": M, "stage": name, **t}
            run.add("stages", row)
            print(f"  stage M={M} {name:<14} compile {t['compile_s']:6.1f} s  run {common.fmt_s(t['run_s'])}", flush=True)

    guarded(run, f"stages M={M}", budget, cap_s, 60.0, one)


def table1_section(run: Run, tasks: List[str], seeds: int, out: str, quick: bool = False, jobs: int = 1,
                   backend: str = "mjx", batch_seeds: bool = False) -> None:
    """The paper's Table 1 for ``tasks`` (every method, ``seeds`` seeds, ``backend`` physics,
    the rest of every iteration on this device): wall time per task; the table, its JSON and
    Figure 3 go to ``out``/table1. Run directories (checkpoints) stay in a temporary folder.
    ``jobs`` > 1: all tasks in one run of that many worker processes
    (``experiments.table1.run_parallel``), timed as a whole. ``batch_seeds``: each method's
    seeds in one compiled program."""
    import tempfile

    import experiments.table1 as t1

    runs = tempfile.mkdtemp(prefix="s3g_table1_")
    if jobs > 1:
        t0 = time.perf_counter()
        try:
            t1.main(tasks, seeds, os.path.join(out, "table1"), runs_dir=runs, backend=backend, quick=quick, jobs=jobs,
                    batch_seeds=batch_seeds)
        except Exception as e:  # noqa: BLE001
            run.error("table1", e)
        with open(os.path.join(out, "table1", "table1.json")) as f:
            summary = json.load(f)["summary"]
        row = {"section": "table1", "tasks": tasks, "seeds": seeds, "jobs": jobs, "backend": backend,
               "batch_seeds": batch_seeds,
               "wall_s": time.perf_counter() - t0, "summary": summary}
        run.add("table1", row)
        print(f"  table1 {' '.join(tasks)}  {seeds} seeds, {jobs} jobs  {row['wall_s'] / 60:.1f} min", flush=True)
        return
    for task in tasks:
        t0 = time.perf_counter()
        try:
            t1.main([task], seeds, os.path.join(out, "table1", task), runs_dir=runs, backend=backend, quick=quick,
                    batch_seeds=batch_seeds)
        except Exception as e:  # noqa: BLE001
            run.error(f"table1 {task}", e)
            continue
        row = {"section": "table1", "task": task, "seeds": seeds, "backend": backend, "batch_seeds": batch_seeds,
               "wall_s": time.perf_counter() - t0}
        with open(os.path.join(out, "table1", task, "table1.json")) as f:
            row["summary"] = json.load(f)["summary"].get(task)
        run.add("table1", row)
        print(f"  table1 {task:<13} {seeds} seeds  {row['wall_s'] / 60:.1f} min", flush=True)


# ---------------------------------------------------------------------- report
def _gib(r: Dict[str, Any]) -> str:
    b = r.get("state_bytes_estimate_full_capacity")  # absent in runs of earlier versions
    return f"{b / 2**30:.1f} GiB" if b is not None else ""


def markdown(doc: Dict[str, Any], files: Dict[str, List[Dict[str, Any]]]) -> str:
    out = []
    env = files.get("env", [])
    if env:
        sizes = sorted({r["N"] for r in env})
        rows = []
        for task in dict.fromkeys(r["task"] for r in env):
            by = {r["N"]: r for r in env if r["task"] == task}
            rows.append([task, "control steps/s"] + [f"{by[n]['control_steps_per_s']:,.0f}" if n in by else "" for n in sizes]
                        + [f"{max(r['compile_s'] for r in by.values()):.1f} s"])
            rows.append([task, "simulator steps/s"] + [f"{by[n]['sim_steps_per_s']:,.0f}" if n in by else "" for n in sizes]
                        + [""])
        out.append(f"MJX closed-loop throughput (K = {env[0]['K']} control steps per call):\n")
        out.append(common.md_table(["task", "rate"] + [f"N={n}" for n in sizes] + ["compile (max)"], rows))
    it = sorted(files.get("iteration", []), key=lambda r: r["M"])
    if it:
        rows = [[r["M"], r["N"], f"{r['capacity_iterations']} of {r['config_iterations']}", r["sample_capacity"],
                 r["proposal_capacity"], f"{r['compile_s']:.1f} s", common.fmt_s(r["run_s"]),
                 _gib(r)] for r in it]
        out.append("\nreacher_mass S3G iteration (5000 reward steps, 1000 S-step updates, 10 samples per MDP):\n")
        out.append(common.md_table(["MDPs", "N", "archive capacity (iterations)", "samples", "proposals", "compile",
                                    "iteration", "memory at full capacity (est.: archives + log q blocks)"], rows))
    fn = files.get("functions", [])
    if fn:
        rows = [[r.get("function"), r.get("M"), f"{r['compile_s']:.1f} s" if r.get("compile_s") is not None else "",
                 common.fmt_s(r.get("run_s"))] for r in fn if r.get("run_s") is not None]
        out.append("\nFunctions at scale (reacher_mass, M MDPs x 10 samples):\n")
        out.append(common.md_table(["function", "M", "compile", "run"], rows))
    st = files.get("stages", [])
    if st:
        rows = [[r["stage"], r["M"], f"{r['compile_s']:.1f} s", common.fmt_s(r["run_s"])] for r in st]
        out.append("\nS3G iteration stages at scale (each jitted alone):\n")
        out.append(common.md_table(["stage", "M", "compile", "run"], rows))
    if doc.get("skipped"):
        out.append("\nSkipped: " + "; ".join(f"{s['item']} ({s['why']})" for s in doc["skipped"]))
    if doc.get("errors"):
        out.append("\nErrors: " + "; ".join(f"{e['item']}: {e['error'][:200]}" for e in doc["errors"]))
    out.append("\n" + common.machine_line(doc["machine"]))
    return "\n".join(out)


def load(out_dir: str):
    doc = json.load(open(os.path.join(out_dir, "summary.json")))
    files = {}
    for path in glob.glob(os.path.join(out_dir, "*_gpu.json")):
        files[os.path.basename(path)[: -len("_gpu.json")]] = json.load(open(path))["results"]
    return doc, files


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(common.RESULTS_DIR, "gpu"), help="output directory")
    ap.add_argument("--budget", type=float, default=390.0,
                    help="seconds for all items (plus start-up; the watchdog stops the process 75 s later)")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, to check the script")
    ap.add_argument("--backend", default="mjx", choices=["mjx", "native"], help="physics of the iterations")
    ap.add_argument("--sections", nargs="+", default=list(SHARES), choices=list(SHARES))
    ap.add_argument("--env-tasks", nargs="+",
                    help=f"tasks (or variants, NAME@dense ...) of the env section (default {' '.join(TASKS_ENV)})")
    ap.add_argument("--env-sizes", nargs="+", type=int, help="numbers of MDPs of the env section")
    ap.add_argument("--shares", nargs="+", type=float,
                    help="budget shares of env, iteration, functions, stages (default "
                         f"{' '.join(str(v) for v in SHARES.values())})")
    ap.add_argument("--table1", nargs="+", metavar="TASK", help="also run Table 1 for these tasks (after the sections)")
    ap.add_argument("--table1-seeds", type=int, default=3)
    ap.add_argument("--table1-jobs", type=int, default=1,
                    help="worker processes of --table1 (> 1: every task in one parallel run)")
    ap.add_argument("--table1-backend", choices=("mjx", "native"), default="mjx",
                    help="physics of --table1 (native: MuJoCo on the host's cores, the rest on the device)")
    ap.add_argument("--table1-batch-seeds", action="store_true",
                    help="--table1 with each method's seeds in one compiled program")
    ap.add_argument("--table1-budget", type=float, default=0.0,
                    help="extra seconds the watchdog allows for --table1")
    ap.add_argument("--report", metavar="DIR", help="only rebuild the README table from DIR's files")
    ap.add_argument("--no-readme", action="store_true")
    args = ap.parse_args(argv)
    if args.report:
        doc, files = load(args.report)
        text = markdown(doc, files)
        print(text)
        if not args.no_readme:
            common.update_readme("gpu", text, title="GPU")
        return

    p = dict(SMOKE if args.smoke else FULL)
    if args.env_tasks:
        p["env_tasks"] = list(args.env_tasks)
    if args.env_sizes:
        p["env_sizes"] = list(args.env_sizes)
    shares = dict(SHARES)
    if args.shares:
        if len(args.shares) != len(SHARES) or any(v < 0 for v in args.shares):
            ap.error(f"--shares takes {len(SHARES)} non-negative numbers ({', '.join(SHARES)})")
        shares = dict(zip(SHARES, args.shares))
    info = common.machine_info()
    run = Run(args.out, info, {"smoke": args.smoke, "budget_s": args.budget, "backend": args.backend, **p})
    print(f"# gpu benchmarks on {common.describe(info)}; device {info['device_kind']}; budget {args.budget:.0f} s",
          flush=True)
    budget = common.Budget(args.budget)

    def watchdog():
        print(f"\n# watchdog: {args.budget + args.table1_budget + WATCHDOG_S:.0f} s passed, stopping with what was measured", flush=True)
        run.doc["watchdog"] = True
        run.flush()
        os._exit(3)

    timer = threading.Timer(args.budget + args.table1_budget + WATCHDOG_S, watchdog)
    timer.daemon = True
    timer.start()
    caps, acc = {}, 0.0
    for s in shares:
        acc += shares[s]
        caps[s] = acc * args.budget
    keep: Dict[int, Any] = {}
    if "env" in args.sections:
        env_section(run, p, budget, caps["env"])
    if "iteration" in args.sections:
        iteration_section(run, p, args.smoke, args.backend, budget, caps["iteration"], keep)
    if "functions" in args.sections:
        functions_section(run, p, budget, caps["functions"])
    if "stages" in args.sections:
        stages_section(run, p, budget, caps["stages"], keep)
    if args.table1:
        from s3g_jax import cache

        cache.enable()
        table1_section(run, args.table1, args.table1_seeds, args.out, quick=args.smoke, jobs=args.table1_jobs,
                       backend=args.table1_backend, batch_seeds=args.table1_batch_seeds)
    timer.cancel()
    run.doc["machine"] = common.finish_info(run.doc["machine"])
    run.doc["total_s"] = budget.elapsed()
    run.doc["markdown"] = markdown(run.doc, run.files)
    run.flush()
    print("\n" + run.doc["markdown"])
    print(f"\nwrote {len(run.files) + 1} files to {args.out} ({budget.elapsed():.0f} s)")
    if not args.no_readme and not args.smoke:
        common.update_readme("gpu", run.doc["markdown"], title="GPU")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
