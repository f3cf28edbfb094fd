"""Diagnostic: S3G's reward learning given demonstrations in the unlabeled MDPs themselves.

    python -m experiments.gcl_check reacher_vision --runs RUNS [--seeds 0 1 2] [--out DIR]

``RUNS`` is a Table 1 run directory (``RUNS/<task>/seed<S>/{rl,oracle}``, finished). For each
seed the oracle's final policy (trained with the true reward in the unlabeled MDPs) draws the
demonstrations in the unlabeled MDPs, and S3G runs as in Table 1 otherwise (the same config, the
RL run's start and reward features): this is guided cost learning (Finn et al., 2016) in the
MDPs the policy trains in. It breaks S3G's information barrier on purpose and is not a method of
Table 1. It separates two ways S3G can fail: if the reward learner cannot turn demonstrations of
the solved task into a reward that the policy optimiser follows, S3G fails here too; if it can,
what fails in S3G is the reward's transfer from the labeled MDPs.

Prints, per seed, the success (each policy's mean action) of the oracle (the demonstrator), of
this run and of the run's own noisy samples in the unlabeled MDPs (last iteration), and writes
``OUT/<task>_seed<S>.json`` with the per-iteration metrics.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from s3g_jax import evaluate as evaluate_lib
from s3g_jax import train
from s3g_jax.algo import methods


def run_seed(task_name: str, runs: str, seed: int) -> dict:
    base = os.path.join(runs, task_name, f"seed{seed}")
    for m in ("rl", "oracle"):
        if not os.path.exists(os.path.join(base, m, "eval.json")):
            raise FileNotFoundError(f"{os.path.join(base, m)}: no finished {m} run; run experiments.table1 "
                                    f"--tasks {task_name} --methods rl oracle --runs {runs} first")
    rl = train.load_run(os.path.join(base, "rl"))
    oracle = train.load_run(os.path.join(base, "oracle"), rl)
    config = rl.trainer.config
    trainer = methods.build(task_name, "s3g", config, seed, rl_result=rl, demo_result=oracle)
    cfg = config.part("s3g")
    state = trainer.init()
    history, t0 = [], time.perf_counter()
    for i in range(trainer.iterations):
        state, metrics = trainer.step(state)
        methods.check_finite(i, metrics)
        host = {k: np.asarray(v).tolist() for k, v in jax.device_get(metrics).items()}
        history.append(host)
        print(f"  seed {seed} iteration {i + 1}/{trainer.iterations}: learned cost {np.mean(host['cost']):.4g}, "
              f"samples' success {np.mean(host['success']):.2f}, "
              f"ESS {np.mean(host.get('ioc_ess', np.nan)):.2f}", flush=True)
    key = jax.random.PRNGKey(10_000 + seed)
    ev = lambda pol: evaluate_lib.evaluate(trainer.task, pol, key, config.eval_rollouts, backend=cfg.backend,
                                           smooth_noise=cfg.smooth_noise, noise=config.eval_noise)
    mine, demo = ev(trainer.final_policy(state)), ev(oracle.policy)
    return {"task": task_name, "seed": seed, "seconds": time.perf_counter() - t0,
            "num_demos": int(np.asarray(trainer.algo.demos.valid).sum()),
            "gcl": {k: np.asarray(v).tolist() for k, v in mine.items()},
            "oracle": {k: np.asarray(v).tolist() for k, v in demo.items()},
            "history": history}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("task")
    p.add_argument("--runs", required=True, help="a finished Table 1 run directory with the rl and oracle runs")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--out", default=None, help="directory for the per-seed JSON (default: RUNS/gcl_check)")
    args = p.parse_args(argv)
    from s3g_jax import cache

    cache.enable()
    out = args.out or os.path.join(args.runs, "gcl_check")
    os.makedirs(out, exist_ok=True)
    rows = []
    for s in args.seeds:
        r = run_seed(args.task, args.runs, s)
        with open(os.path.join(out, f"{args.task}_seed{s}.json"), "w") as f:
            json.dump(r, f)
        last = r["history"][-1]
        rows.append((s, 100 * np.mean(r["oracle"]["unlabeled"]), 100 * np.mean(r["gcl"]["unlabeled"]),
                     100 * np.mean(last["success"]), 100 * np.mean(r["gcl"]["test"]),
                     100 * np.mean(r["oracle"]["test"]), r["num_demos"], r["seconds"]))
    print(f"\n{args.task}: guided cost learning from the oracle's demonstrations in the unlabeled MDPs")
    print("seed | oracle, unlabeled | GCL, unlabeled | GCL samples (last iteration) | GCL test | oracle test | demos | s")
    for row in rows:
        print("%4d | %16.0f%% | %13.0f%% | %27.0f%% | %7.0f%% | %10.0f%% | %5d | %.0f" % row)


if __name__ == "__main__":
    main()
