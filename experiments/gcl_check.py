"""Diagnostic: S3G's reward learning given demonstrations in the MDPs the policy trains in.

    python -m experiments.gcl_check reacher_vision --runs RUNS [--seeds 0 1 2] [--out DIR]
        [--mdps unlabeled|labeled] [--set KEY=VALUE ...] [--tag NAME]

``RUNS`` is a Table 1 run directory (``RUNS/<task>/seed<S>/{rl,oracle}``, finished). For each
seed the oracle's final policy (trained with the true reward in the unlabeled MDPs) draws the
demonstrations in the unlabeled MDPs, and S3G runs as in Table 1 otherwise (the same config, the
RL run's start and reward features): this is guided cost learning (Finn et al., 2016) in the
MDPs the policy trains in. It breaks S3G's information barrier on purpose and is not a method of
Table 1. It separates two ways S3G can fail: if the reward learner cannot turn demonstrations of
the solved task into a reward that the policy optimiser follows, S3G fails here too; if it can,
what fails in S3G is the reward's transfer from the labeled MDPs.

``--demonstrator rl_original`` keeps S3G's policy in the unlabeled MDPs but draws the
demonstrations as the original's code did on the vision reacher (reference 2.3): the RL policy's
successful rollouts in the task's ``original_demos`` split, the 5 labeled MDPs and 10 more, whose
success (the true reward) it measures. It needs only the RL run. It tells how much of a result
owes to demonstrations from beyond the labeled MDPs.

``--mdps labeled --hold-out I`` validates the reward's transfer without an unlabeled MDP: the
demonstrations come from the labeled MDPs except the I-th (``I`` may be repeated), the policy
trains in all of them, and the held-out MDPs' success tells whether the learned reward carries
over to an MDP it saw no demonstration in, as S3G's must.

``--mdps labeled`` is the same loop in the labeled MDPs, with the RL policy's demonstrations
(D_piRL, as S3G draws them) and the policy trained there: a validation run that looks at no
unlabeled MDP (it needs only the RL run), in which S3G's settings (``--set``, as ``s3g run``
takes them) can be compared by their success, measurable there.

Prints, per seed, the success (each policy's mean action) of the demonstrator, of this run and
of the run's own noisy samples (last iteration) in the MDPs it trained in, and writes
``OUT/<task>_<mdps>[_<tag>]_seed<S>.json`` with the per-iteration metrics.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from s3g_jax import envs, train
from s3g_jax.algo import methods
from s3g_jax.cli import apply_overrides


DEMONSTRATORS = ("oracle", "rl_original")


def run_seed(task_name: str, runs: str, seed: int, mdps: str = "unlabeled", overrides=(),
             demonstrator: str = "oracle", hold_out=()) -> dict:
    if demonstrator not in DEMONSTRATORS:
        raise ValueError(f"demonstrator: one of {', '.join(DEMONSTRATORS)} (got {demonstrator!r})")
    if mdps != "unlabeled" and demonstrator != "oracle":
        raise ValueError(f"demonstrator {demonstrator!r}: only with mdps 'unlabeled' (with 'labeled' the "
                         "demonstrations are always the RL policy's in the labeled MDPs)")
    hold_out = sorted({int(i) for i in hold_out})
    if hold_out and mdps != "labeled":
        raise ValueError("hold_out: only with mdps 'labeled' (the held-out labeled MDPs stand in for unlabeled ones)")
    base = os.path.join(runs, task_name, f"seed{seed}")
    needed = ("rl", "oracle") if mdps == "unlabeled" and demonstrator == "oracle" else ("rl",)
    for m in needed:
        if not os.path.exists(os.path.join(base, m, "eval.json")):
            raise FileNotFoundError(f"{os.path.join(base, m)}: no finished {m} run; run experiments.table1 "
                                    f"--tasks {task_name} --methods {' '.join(needed)} --runs {runs} first")
    rl = train.load_run(os.path.join(base, "rl"))
    if demonstrator == "rl_original":
        demo_run = methods.policy_in(rl, rl.task.split("original_demos"), "rl")
    elif hold_out:
        labeled = rl.task.labeled()
        m = envs.num_mdps(labeled)
        if hold_out[0] < 0 or hold_out[-1] >= m or len(hold_out) == m:
            raise ValueError(f"hold_out {hold_out}: indices of {task_name}'s {m} labeled MDPs (0..{m - 1}), "
                             "at least one kept for the demonstrations")
        keep = np.array([i for i in range(m) if i not in hold_out])
        demo_run = methods.policy_in(rl, {k: v[keep] for k, v in labeled.items()}, "rl")
    else:
        demo_run = train.load_run(os.path.join(base, "oracle"), rl) if mdps == "unlabeled" else rl
    config = apply_overrides(rl.trainer.config, overrides)

    def progress(i, m):
        print(f"  seed {seed} iteration {i + 1}: learned cost {np.mean(m['cost']):.4g}, samples' success "
              f"{np.mean(m['success']):.2f}, ESS {np.mean(m.get('ioc_ess', np.nan)):.2f}", flush=True)

    t0 = time.perf_counter()
    result = methods.run(task_name, "s3g", config, seed, rl_result=rl, progress=progress,
                         demo_result=demo_run if mdps == "unlabeled" or hold_out else None, train_mdps=mdps)
    seconds = time.perf_counter() - t0
    lists = lambda d: {k: np.asarray(v).tolist() for k, v in d.items() if k != "method"}
    return {"task": task_name, "seed": seed, "mdps": mdps, "overrides": list(overrides),
            "demonstrator": demonstrator if mdps == "unlabeled" else "rl", "hold_out": hold_out, "seconds": seconds,
            "num_demos": int(np.asarray(result.trainer.algo.demos.valid).sum()),
            "demo_mdps": int(np.asarray(result.trainer.algo.demos.counts).shape[0]),
            "gcl": lists(train.evaluate_run(result)), "demonstrator_eval": lists(train.evaluate_run(demo_run)),
            "history": [lists(h) for h in result.history]}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("task")
    p.add_argument("--runs", required=True, help="a finished Table 1 run directory with the rl (and oracle) runs")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--mdps", choices=("unlabeled", "labeled"), default="unlabeled",
                   help="unlabeled: the oracle's demonstrations there; labeled: the RL policy's (a validation run)")
    p.add_argument("--demonstrator", choices=DEMONSTRATORS, default="oracle",
                   help="with --mdps unlabeled: the oracle's demonstrations there (default), or rl_original: the RL "
                        "policy's in the task's original_demos split, as the original drew them")
    p.add_argument("--hold-out", type=int, action="append", default=[], metavar="I",
                   help="with --mdps labeled: no demonstrations in the I-th labeled MDP (repeatable); its success "
                        "measures the reward's transfer")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override, as for s3g run")
    p.add_argument("--tag", default="", help="a name for this setting in the output files")
    p.add_argument("--out", default=None, help="directory for the per-seed JSON (default: RUNS/gcl_check)")
    args = p.parse_args(argv)
    from s3g_jax import cache

    cache.enable()
    out = args.out or os.path.join(args.runs, "gcl_check")
    os.makedirs(out, exist_ok=True)
    rows = []
    for s in args.seeds:
        r = run_seed(args.task, args.runs, s, args.mdps, args.set, args.demonstrator, args.hold_out)
        source = [] if args.demonstrator == "oracle" else [args.demonstrator]
        source += [f"holdout{'-'.join(str(i) for i in r['hold_out'])}"] if r["hold_out"] else []
        name = "_".join([args.task, args.mdps] + source + ([args.tag] if args.tag else []) + [f"seed{s}"])
        with open(os.path.join(out, name + ".json"), "w") as f:
            json.dump(r, f)
        last = r["history"][-1]
        held = r["hold_out"]
        rows.append((s, 100 * np.mean(r["demonstrator_eval"][args.mdps]), 100 * np.mean(r["gcl"][args.mdps]),
                     100 * np.mean(np.asarray(r["gcl"][args.mdps])[held]) if held else float("nan"),
                     100 * np.mean(last["success"]), 100 * np.mean(r["gcl"]["test"]),
                     100 * np.mean(r["demonstrator_eval"]["test"]), r["num_demos"], r["seconds"]))
    who = {"oracle": "the oracle's demonstrations there",
           "rl_original": "the RL policy's demonstrations in the original's demonstration MDPs"}[args.demonstrator]
    if args.mdps == "labeled":
        who = "the RL policy's demonstrations there" + (
            f", none in the held-out MDPs {sorted(set(args.hold_out))}" if args.hold_out else "")
    print(f"\n{args.task}: guided cost learning in the {args.mdps} MDPs from {who}"
          + (f" ({', '.join(args.set)})" if args.set else ""))
    print(f"seed | demonstrator, {args.mdps} | GCL, {args.mdps} | GCL, held out | GCL samples (last iteration) | "
          "GCL test | demonstrator test | demos | s")
    for row in rows:
        print("%4d | %20.0f%% | %13.0f%% | %12.0f%% | %27.0f%% | %7.0f%% | %16.0f%% | %5d | %.0f" % row)


if __name__ == "__main__":
    main()
