"""How robust is a setting across training seeds? One method on one task, many seeds, per variant.

Each variant (a name and ``--set``-style overrides of the task's config) trains the seeds of one
method in ONE batched program (``train.train_seeds``: ``vmap`` over seeds), then reports per seed
the mean policy's success in the labeled, unlabeled and test-sweep MDPs, and per variant how
many seeds reached every MDP the method trained in (the labeled MDPs for ``rl``, the unlabeled
ones for the others) and the test sweep's mean and spread::

    python -m experiments.seed_study cheetah_jump --method rl --seeds 24 --backend native \\
        --variant base --variant "var01:rl.init_var=0.1" --runs runs/study --out runs/study/study.json

Seeds of one variant share a program, so they are draws of that program (a seed's run differs
between programs of different batch sizes by float32 rounding, ``train.train_seeds``); compare
variants over many seeds, not seed by seed. Methods that need the RL policy train it first in
each variant's directory (batched too) unless the variant's overrides leave the RL part alone
and ``--rl-runs DIR`` names an earlier study's variant directory to reuse.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from s3g_jax.algo.methods import METHODS


def parse_variant(text: str) -> tuple[str, list]:
    """``NAME`` or ``NAME:KEY=VALUE,KEY=VALUE`` -> (name, overrides)."""
    name, _, rest = text.partition(":")
    name = name.strip()
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"--variant {text!r}: expected NAME or NAME:KEY=VALUE,KEY=VALUE with a plain NAME")
    overrides = [item.strip() for item in rest.split(",") if item.strip()]
    return name, overrides


def summarize(method: str, evals: list) -> dict:
    """Per-variant figures from the seeds' evaluations (dicts of per-MDP success arrays)."""
    trained_in = "labeled" if method == "rl" else "unlabeled"
    reached = [bool(np.all(np.asarray(ev[trained_in]) > 0.5)) for ev in evals]
    test = np.array([float(np.mean(ev["test"])) for ev in evals])
    return {"trained_in": trained_in, "seeds_reaching_all": int(sum(reached)), "num_seeds": len(evals),
            "test_mean": float(test.mean()), "test_std": float(test.std()),
            "test_min": float(test.min()), "test_max": float(test.max())}


def run_variant(task: str, method: str, name: str, overrides: list, seeds: list, runs: str, backend,
                rl_runs) -> dict:
    from s3g_jax import cli, registry, train

    sets = list(overrides) + ([f"{part}.backend={backend}" for part in METHODS] if backend else [])
    config = cli.apply_overrides(registry.config(task), sets)
    out_dirs = [os.path.join(runs, name, f"seed{s}", method) for s in seeds]
    rl_results = None
    if rl_runs is not None and method != "rl":
        rl_results = [train.load_run(os.path.join(rl_runs, f"seed{s}", "rl")) for s in seeds]
    t0 = time.perf_counter()
    results = train.train_seeds(task, method, config, seeds, out_dirs, progress=True, rl_results=rl_results,
                                overwrite=True)
    wall = time.perf_counter() - t0
    evals = []
    for r in results:
        with open(os.path.join(r.run_dir, "eval.json")) as f:
            evals.append(json.load(f))
    rows = [{"seed": s, "labeled": float(np.mean(ev["labeled"])), "unlabeled": float(np.mean(ev["unlabeled"])),
             "test": float(np.mean(ev["test"]))} for s, ev in zip(seeds, evals)]
    return {"name": name, "overrides": overrides, "wall_seconds": wall, "seeds": rows, **summarize(method, evals)}


def format_report(task: str, method: str, variants: list) -> str:
    lines = [f"{task} / {method}: mean policy, success per seed (labeled / unlabeled / test sweep)", ""]
    lines.append("| variant | overrides | seeds reaching every MDP trained in | test sweep mean ± std (min, max) | wall |")
    lines.append("|---|---|---|---|---|")
    for v in variants:
        lines.append(f"| {v['name']} | {' '.join(v['overrides']) or '(the config)'} | "
                     f"{v['seeds_reaching_all']} of {v['num_seeds']} ({v['trained_in']}) | "
                     f"{100 * v['test_mean']:.0f} ± {100 * v['test_std']:.0f} % "
                     f"({100 * v['test_min']:.0f}, {100 * v['test_max']:.0f}) | {v['wall_seconds']:.0f} s |")
    for v in variants:
        lines.append("")
        lines.append(f"{v['name']}: " + ", ".join(
            f"{r['seed']}: {100 * r['labeled']:.0f}/{100 * r['unlabeled']:.0f}/{100 * r['test']:.0f}"
            for r in v["seeds"]))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("task")
    p.add_argument("--method", choices=METHODS, default="rl")
    p.add_argument("--seeds", type=int, default=12, help="number of training seeds (default 12)")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--variant", action="append", default=None,
                   help="NAME or NAME:KEY=VALUE,KEY=VALUE (config overrides as s3g run --set); repeat for more "
                        "(default: one variant 'base', the config as it is)")
    p.add_argument("--backend", choices=("mjx", "native"), help="physics backend of every part")
    p.add_argument("--runs", default="runs/seed_study", help="run directories (default runs/seed_study)")
    p.add_argument("--rl-runs", help="a variant directory of an earlier study whose seedS/rl runs to start from")
    p.add_argument("--out", help="JSON report (default RUNS/study.json)")
    a = p.parse_args(argv)
    if a.seeds < 2:
        p.error("--seeds must be >= 2 (one program for the seeds of a variant)")
    try:
        variants = [parse_variant(v) for v in (a.variant or ["base"])]
    except ValueError as e:
        p.error(str(e))
    names = [n for n, _ in variants]
    if len(set(names)) != len(names):
        p.error(f"--variant names must differ: {names}")
    from benchmarks import common
    from s3g_jax import cache, envs

    if a.task not in envs.names():
        p.error(f"unknown task {a.task!r}; known tasks: {', '.join(envs.names())}")

    cache.enable()
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    done = []
    out = a.out or os.path.join(a.runs, "study.json")
    for name, overrides in variants:
        done.append(run_variant(a.task, a.method, name, overrides, seeds, a.runs, a.backend, a.rl_runs))
        report = {"task": a.task, "method": a.method, "machine": common.machine_line(common.machine_info()),
                  "variants": done}
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        with open(out, "w") as f:
            json.dump(report, f, indent=1)
        print(format_report(a.task, a.method, done), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
