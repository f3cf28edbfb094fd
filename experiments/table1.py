"""The paper's Table 1 and Figure 3: every method on every task, several training seeds.

    python -m experiments.table1 [--tasks obstacle reacher_mass] [--seeds 3] [--quick]
    s3g table ...

For each task and seed the RL policy is trained once and shared by regression and S3G
(and by the oracle where it starts from the RL policy). Every final policy is evaluated
over the task's test sweep (a superset of the labeled and unlabeled MDPs, paper 5.2).
Writes docs/results/table1.md (our numbers beside the paper's), table1.json and
figure3_<task>.png (success against the varying parameter; mean and spread over seeds).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import numpy as np

import experiments
from s3g_jax import evaluate as evaluate_lib
from s3g_jax import train

METHODS = ("rl", "regression", "s3g", "oracle")
# Ablations run beside the four methods when asked for (--methods ... s3g_uniform): a method with
# config overrides, kept in its own run directory and its own (paper-less) table column.
VARIANTS = {"s3g_uniform": ("s3g", lambda c: dataclasses.replace(
    c, ioc=dataclasses.replace(c.ioc, importance_weights="uniform")))}
NAMES = {"rl": "RL policy", "regression": "reward regression", "s3g": "S3G", "oracle": "oracle",
         "s3g_uniform": "S3G, uniform weights"}


def _columns(present):
    """The table's methods: the paper's four, then any ablation that was run."""
    return list(METHODS) + [m for m in VARIANTS if m in present]


def _header(cols):
    cells = [f"{NAMES[m]} (ours) | paper" if m in METHODS else f"{NAMES[m]} (ours)" for m in cols]
    return ["| task | " + " | ".join(cells) + " |",
            "|---|" + "".join("---|---|" if m in METHODS else "---|" for m in cols)]


def seeds_of(result_of):
    """The RL policy's seeds of a task row (every other method builds on them)."""
    r = result_of("rl")
    return [] if r is None else list(range(len(r.get("per_seed", []))))


def _cells(task_name, cols, result_of):
    cells = []
    for m in cols:
        r = result_of(m)
        n = None if r is None else len(r.get("per_seed", []))
        note = "" if r is None or n == len(seeds_of(result_of)) else f" ({n} seed{'s' if n > 1 else ''})"
        cells.append("-" if r is None else f"{r['mean']:.0f} ± {r['std']:.0f}%{note}")
        if m in METHODS:
            cells.append(f"{PAPER[task_name][METHODS.index(m)]}%")
    return cells
# Paper Table 1 (success rates, %): RL / regression / S3G / oracle.
PAPER = {
    "obstacle": (65, 29, 79, 36),
    "reacher_mass": (75, 60, 98, 80),
    "reacher_vision": (69, 85, 92, 100),
    "cheetah_jump": (56, 73, 79, 86),
}
LABELS = {"obstacle": "2-D obstacle navigation", "reacher_mass": "2-link reacher (mass)",
          "reacher_vision": "2-link reacher with vision (target)", "cheetah_jump": "half-cheetah jump (wall height)"}


def quick_config(config):
    """Tiny budgets for a smoke run of the whole pipeline (not the paper's numbers)."""
    small = lambda c: dataclasses.replace(c, iterations=2, num_samples=min(c.num_samples, 3),
                                          policy_iterations=min(c.policy_iterations, 20),
                                          dyn_max_samples=max(3, min(c.num_samples, 3)))
    return dataclasses.replace(config, rl=small(config.rl), s3g=small(config.s3g), oracle=small(config.oracle),
                               regression=small(config.regression),
                               ioc=dataclasses.replace(config.ioc, iterations=20),
                               regression_fit=dataclasses.replace(config.regression_fit, iterations=20),
                               num_demos=3, eval_rollouts=2)


def run_task(task_name, seeds, methods, runs_dir, quick=False, progress=True, backend=None):
    config = experiments.get(task_name)
    if backend is not None:
        config = dataclasses.replace(config, backend=backend)
    if quick:
        config = quick_config(config)
    results = {m: [] for m in methods}
    times = {m: 0.0 for m in methods}
    for seed in seeds:
        base = os.path.join(runs_dir, task_name, f"seed{seed}")
        t0 = time.perf_counter()
        rl = train.train(task_name, "rl", config, seed, os.path.join(base, "rl"), resume=True, progress=progress)
        times.setdefault("rl", 0.0)
        times["rl"] = times.get("rl", 0.0) + time.perf_counter() - t0
        for m in methods:
            t0 = time.perf_counter()
            if m == "rl":
                res = rl
            elif m in VARIANTS:
                method, change = VARIANTS[m]
                res = train.train(task_name, method, change(config), seed, os.path.join(base, m), resume=True,
                                  progress=progress, rl_result=rl)
            else:
                res = train.train(task_name, m, config, seed, os.path.join(base, m), resume=True,
                                  progress=progress, rl_result=rl)
            if m != "rl":
                times[m] += time.perf_counter() - t0
            with open(os.path.join(base, m if m != "rl" else "rl", "eval.json")) as f:
                results[m].append(json.load(f))
    return config, results, times


def write_outputs(all_results, out_dir, seeds, wall):
    os.makedirs(out_dir, exist_ok=True)
    cols = _columns({m for _, results, _ in all_results.values() for m in results if results[m]})
    rows = _header(cols)
    summary = {}
    for task_name, (config, results, _) in all_results.items():
        summary[task_name] = {}
        for m in results:
            if not results[m]:
                continue
            per_seed = [100 * float(np.mean(r["test"])) for r in results[m]]
            summary[task_name][m] = {"mean": float(np.mean(per_seed)), "std": float(np.std(per_seed)),
                                     "per_seed": per_seed, "seeds": [r.get("seed") for r in results[m]]}
        rows.append(f"| {task_name} | " + " | ".join(_cells(task_name, cols, summary[task_name].get)) + " |")
        plot_figure3(task_name, config, results, os.path.join(out_dir, f"figure3_{task_name}.png"))
    text = [
        "# Table 1: success over each task's test sweep",
        "",
        f"Mean ± standard deviation over {len(seeds)} training seeds ({', '.join(map(str, seeds))}); each policy "
        "evaluated (its mean) in every MDP of the test sweep (a superset of the labeled and unlabeled "
        "MDPs, paper 5.2); sample budgets as the paper's Table 2. The paper's numbers are beside ours.",
        "",
        *rows,
        "",
        (f"Wall time of the whole run: {wall / 60:.1f} min on {_machine()}." if wall is not None
         else "Collected from finished run directories (`--collect`)."),
    ]
    with open(os.path.join(out_dir, "table1.md"), "w") as f:
        f.write("\n".join(text) + "\n")
    with open(os.path.join(out_dir, "table1.json"), "w") as f:
        json.dump({"seeds": list(seeds), "summary": summary, "wall_seconds": wall,
                   "machine": _machine() if wall is not None else None}, f,
                  indent=1)
    print("\n".join(text))


def _machine() -> str:
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    dev = jax.devices()[0]
    where = f"{os.cpu_count()} cores of {cpu}"
    if dev.platform != "cpu":
        where += f" with one {dev.device_kind}"
    return where


def plot_figure3(task_name, config, results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for m in _columns(results):
        if m not in results or not results[m]:
            continue
        x = np.asarray(results[m][0]["test_values"])
        order = np.argsort(x)
        s = np.asarray([r["test"] for r in results[m]]) * 100
        mean, lo, hi = s.mean(0), s.min(0), s.max(0)
        ax.plot(x[order], mean[order], "o-", label=NAMES[m], ms=3)
        ax.fill_between(x[order], lo[order], hi[order], alpha=0.2)
    xlabel = {"obstacle": "obstacle height", "reacher_mass": "log10(density) - 4",
              "reacher_vision": "target bearing (rad)", "cheetah_jump": "wall height"}.get(task_name, task_name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success (%)")
    ax.set_ylim(-5, 105)
    ax.set_title(LABELS.get(task_name, task_name))
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(tasks=None, seeds=3, out_dir="docs/results", methods=None, quick=False, runs_dir=None, backend=None):
    tasks = tasks or list(experiments.TASKS)
    methods = tuple(methods or METHODS)
    seeds = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    runs_dir = runs_dir or os.path.join("runs", "table1_quick" if quick else "table1")
    t0 = time.perf_counter()
    all_results = {}
    for t in tasks:  # the outputs are rewritten after every task, so a partial run leaves a partial table
        all_results[t] = run_task(t, seeds, methods, runs_dir, quick, backend=backend)
        write_outputs(all_results, out_dir, seeds, time.perf_counter() - t0)


def collect(runs_dir, out_dir, tasks=None):
    """The table and Figure 3 from finished run directories (``RUNS/TASK/seedN/METHOD/eval.json``),
    without training: every method with the seeds it has (a cell says when it has fewer seeds
    than the task's RL policy)."""
    all_results, seeds_seen = {}, set()
    for task_name in tasks or experiments.TASKS:
        tdir = os.path.join(runs_dir, task_name)
        if not os.path.isdir(tdir):
            continue
        results = {}
        for sd in sorted(os.listdir(tdir)):
            if not sd.startswith("seed"):
                continue
            for m in _columns(set(VARIANTS)):
                f = os.path.join(tdir, sd, m, "eval.json")
                if os.path.exists(f):
                    with open(f) as fh:
                        results.setdefault(m, []).append(json.load(fh))
                    seeds_seen.add(int(sd[4:]))
        if results:
            all_results[task_name] = (experiments.get(task_name), results, {})
    if not all_results:
        raise SystemExit(f"no finished runs under {runs_dir}")
    write_outputs(all_results, out_dir, sorted(seeds_seen), None)


def merge(paths, out_dir):
    """Join the table1.json files of separate runs (e.g. one task per machine call) into one table."""
    summary, seeds, wall, machine = {}, None, 0.0, None
    for p in paths:
        with open(p) as f:
            d = json.load(f)
        summary.update(d["summary"])
        seeds, machine = d["seeds"], d["machine"]
        wall += d["wall_seconds"]
    cols = _columns({m for t in summary.values() for m in t})
    rows = _header(cols)
    for task_name in experiments.TASKS:
        if task_name not in summary:
            continue
        rows.append(f"| {task_name} | " + " | ".join(_cells(task_name, cols, summary[task_name].get)) + " |")
    text = ["# Table 1: success over each task's test sweep", "",
            f"Mean ± standard deviation over {len(seeds)} training seeds ({', '.join(map(str, seeds))}); each "
            "policy's mean evaluated in every MDP of the test sweep (a superset of the labeled and unlabeled MDPs, "
            "paper 5.2); sample budgets as the paper's Table 2. The paper's numbers are beside ours.", "", *rows, "",
            f"Wall time of the runs: {wall / 60:.1f} min on {machine}."]
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "table1.md"), "w") as f:
        f.write("\n".join(text) + "\n")
    with open(os.path.join(out_dir, "table1.json"), "w") as f:
        json.dump({"seeds": seeds, "summary": summary, "wall_seconds": wall, "machine": machine}, f, indent=1)
    print("\n".join(text))


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="*")
    p.add_argument("--methods", nargs="*", choices=METHODS + tuple(VARIANTS))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--out", default="docs/results")
    p.add_argument("--runs", default=None, help="run directories (default runs/table1)")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--backend", choices=("mjx", "native"), help="physics backend of every run")
    p.add_argument("--merge", nargs="*", help="join these table1.json files into --out instead of running")
    p.add_argument("--collect", metavar="RUNS", help="build the table from the finished runs in RUNS, no training")
    a = p.parse_args()
    if a.merge:
        merge(a.merge, a.out)
        raise SystemExit(0)
    if a.collect:
        collect(a.collect, a.out, a.tasks)
        raise SystemExit(0)
    from s3g_jax import cache

    cache.enable()
    main(a.tasks, a.seeds, a.out, a.methods, a.quick, a.runs, a.backend)
