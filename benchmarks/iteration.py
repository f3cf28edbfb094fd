"""One compiled MDGPS iteration and one compiled S3G iteration per task, and the share of each stage.

    python -m benchmarks.iteration [--tasks reacher_mass cheetah_jump ...|all] [--algos mdgps s3g]
        [--backend mjx|native] [--repeats 3] [--stage-tasks reacher_mass ...|all|none] [--warmup 1]
        [--out benchmarks/results/iteration_cpu.json] [--no-readme]

MDGPS: ``MDGPS(task, task.labeled(), experiments.get(task).rl)``, the RL run of the task.
S3G: ``S3G(task, config.s3g, config.ioc, demos)`` in ``task.unlabeled()`` with the task's S3G
and IOC configs. The demos come from the MDGPS run just benchmarked (a short RL run: the
warm-up and timed iterations; sampled with the native backend, which compiles fast): the RL
policy's rollouts in the labeled MDPs, ``num_demos`` per MDP, with the linearisations as proposals.
A short run rarely succeeds, so every rollout is marked valid (the shapes and the work of the
reward update are those of real demos; ``demos_valid_by_success`` in the JSON says how many
passed the success test).

Timing: ``compile_s`` = ahead-of-time lower + compile of the jitted iteration; then ``--warmup``
iterations (untimed) bring the state to the steady state (the network samples, the dynamics
prior is warm, the archives hold samples; the reward update's cost does not depend on how full
they are), and ``run_s`` is the median of at least --repeats iterations from that same state (more
until they add up to 2 s, at most 10; no new one once they add up to 60 s; an iteration whose
warm-up took over 20 s is timed once).

Stages (for the tasks in --stage-tasks, default reacher_mass, the task with iteration targets), each
jitted alone on the inputs the iteration would give it at that state, timed the same way (for a
stage whose first run takes over 5 s, the median of that run and one more):

  sample         MDGPS.sample: N rollouts in each of the M MDPs;
  gmm            dynamics prior update (EM, warm start);
  dynamics       dynamics.fit with the prior;
  cost_model     quadratize of the cost twice (current and previous cost parameters, as update does);
  linearize      the network's Jacobian linearisation (MDGPS mode);
  cstep          the KL-constrained LQG dual search (vmapped over conditions);
  sstep          distillation, ``policy_iterations`` Adam steps;
  reward_update  S3G only: the incremental log q update (``ioc.update_log_q``) + ``ioc.iterations`` Adam steps;
  refresh_log_q  S3G only: the full recomputation of log q (``ioc.refresh_log_q``: every proposal slot
                 against every archive slot; what the reward update did before log q was incremental).

``other`` = iteration minus the sum of the stages (step size, archive writes, metrics, minus what
fusion saves). Targets: reacher_mass MDGPS iteration < 0.5 s, reacher_mass S3G iteration < 2 s,
every iteration compiles in < 60 s.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from typing import Any, Callable, Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

import experiments
from benchmarks import common
from s3g_jax import envs, rollout
from s3g_jax.algo import mdgps
from s3g_jax.algo import methods
from s3g_jax.algo import s3g as s3g_lib
from s3g_jax.control import lqg
from s3g_jax.reward import ioc

DEFAULT_TASKS = ("reacher_mass", "cheetah_jump")
TARGETS = {("reacher_mass", "mdgps"): 0.5, ("reacher_mass", "s3g"): 2.0}
COMPILE_TARGET = 60.0
STAGE_ORDER = ("sample", "gmm", "dynamics", "cost_model", "linearize", "cstep", "sstep", "reward_update")


def default_out(backend: str) -> str:
    suffix = "" if backend == "mjx" else f"_{backend}"
    return os.path.join(common.RESULTS_DIR, f"iteration_cpu{suffix}.json")


# ---------------------------------------------------------------------- timing helpers
def time_iteration(step: Callable, state, repeats: int, warmup: int) -> Dict[str, Any]:
    """Compile ``step`` (a jit function state -> (state, metrics)) ahead of time, run ``warmup``
    iterations, then time repeated iterations from the same state. Returns timings and the states."""
    t0 = time.perf_counter()
    compiled = step.lower(state).compile()
    compile_s = time.perf_counter() - t0
    warm = []
    metrics = None
    for _ in range(max(1, warmup)):
        t0 = time.perf_counter()
        state, metrics = jax.block_until_ready(compiled(state))
        warm.append(time.perf_counter() - t0)
    # an iteration over 20 s is timed once more (its warm-up ran from another state)
    slow = warm[-1] >= 20.0
    runs = common._repeat(lambda: compiled(state), 1 if slow else repeats, 2.0, 10, 30.0 if slow else 60.0)
    out = common.summary(runs)
    out.update(compile_s=compile_s, warmup_s=warm)
    return {"timing": out, "state": state, "compiled": compiled, "metrics": metrics}


def stage(fn: Callable, *args, repeats: int) -> Dict[str, Any]:
    return common.timed_jit(jax.jit(fn), *args, repeats=repeats, min_total_s=1.0, max_runs=10, max_total_s=30.0,
                            long_s=5.0)


def mdgps_stages(algo: mdgps.MDGPS, pstate: mdgps.MDGPSState, cost_params, prev_cost_params,
                 repeats: int, log) -> Dict[str, Dict[str, Any]]:
    """Each stage of MDGPS.sample + MDGPS.update jitted alone at ``pstate`` (steady state, itr >= 1)."""
    c, task, M = algo.config, algo.task, algo.M
    out: Dict[str, Dict[str, Any]] = {}

    def rec(name, t):
        out[name] = common.strip(t)
        log(f"      stage {name:<14} compile {t['compile_s']:6.1f} s  run {common.fmt_s(t['run_s']):>9}")
        return t["out"]

    _, traj = rec("sample", stage(algo.sample, pstate, repeats=repeats))
    keys = jax.random.split(jax.random.PRNGKey(7), M)
    prior = rec("gmm", stage(algo.update_priors,
                             pstate.dyn_prior, keys, traj.x, traj.u, repeats=repeats))
    dynamics = rec("dynamics", stage(algo.fit_dynamics,
                                     traj.x, traj.u, prior, repeats=repeats))

    def cost_model(traj, cp, pcp):
        ctx = algo.context(traj, pstate.policy)
        return algo.quadratize(traj, cp, ctx)[0], algo.quadratize(traj, pcp, ctx)[0]

    quad, _ = rec("cost_model", stage(cost_model, traj, cost_params, prev_cost_params, repeats=repeats))
    if algo.uses_net:
        reference = rec("linearize", stage(algo.linearize, pstate.policy, pstate.policy_var, traj, repeats=repeats))
    else:
        reference = pstate.traj
    bound = task.T * c.kl_step * pstate.step_mult
    new_traj = rec("cstep", stage(jax.vmap(lambda d, q, r, b, e: lqg.solve_with_info(
        d, q, r, b, e, c.entropy_weight, c.min_eta, c.max_eta)), dynamics, quad, reference, bound, pstate.eta,
        repeats=repeats))[0]
    if algo.uses_net:
        rec("sstep", stage(algo.s_step, pstate.policy, pstate.opt_state, new_traj, traj, jax.random.PRNGKey(8),
                           repeats=repeats))
    return out


# ---------------------------------------------------------------------- builders
def make_config(task_name: str, backend: str, em_conditions: Optional[str] = None):
    """The task's experiment config on ``backend``; em_conditions, when given, sets every part's
    ``dyn_em_conditions`` (how the conditions' EM fits run)."""
    conf = experiments.get(task_name)
    if em_conditions is not None:
        conf = dataclasses.replace(conf, **{m: dataclasses.replace(getattr(conf, m), dyn_em_conditions=em_conditions)
                                            for m in methods.METHODS})
    return dataclasses.replace(conf, backend=backend)


def build_s3g(task_name: str, conf, algo_rl: mdgps.MDGPS, rl_state: mdgps.MDGPSState, seed: int = 0,
              params=None):
    """S3G with demos from the given (short) RL run, as methods.build wires it (vision context,
    initial policy from RL where the config says so); ``params``: the unlabeled MDPs (default
    ``task.unlabeled()``)."""
    task = envs.make(task_name)
    cfg = dataclasses.replace(conf.part("s3g"), policy_seed=seed)
    trainer = methods.Trainer("rl", task, conf, seed, algo_rl, algo_rl.config.iterations, algo_rl.init)
    rl_result = methods.RunResult("rl", task, seed, trainer, rl_state, [])
    context_fn = methods.vision_context(task, algo_rl)
    # demos sampled with the native backend (same physics, compiles in about a second)
    rl_native = mdgps.MDGPS(task, task.labeled(), dataclasses.replace(algo_rl.config, backend="native"))
    make = jax.jit(lambda st, k: s3g_lib.make_demos(task, rl_native, st, k, conf.num_demos, context_fn)[0])
    demos = make(rl_state, jax.random.PRNGKey(seed + 1000))
    n_success = int(np.asarray(demos.valid).sum())
    demos = demos._replace(valid=jnp.ones_like(demos.valid),
                           counts=jnp.full_like(demos.counts, float(conf.num_demos)))
    policy_init = methods._init_from_rl(task, cfg, rl_result) if conf.init_from_rl else None
    if task.image_shape is not None and cfg.mode == "mdgps":
        cfg = dataclasses.replace(cfg, freeze_conv=True, refit_obs_norm=False)
        policy_init = methods._init_from_rl(task, cfg, rl_result)
    algo = s3g_lib.S3G(task, cfg, conf.ioc, demos, params=params, context_fn=context_fn, policy_init=policy_init,
                       cost_module=methods._cost_module(task, conf))
    return algo, {"demos": int(demos.valid.shape[0]), "demos_valid_by_success": n_success}


# ---------------------------------------------------------------------- one task
def sizes_of(algo: mdgps.MDGPS) -> Dict[str, Any]:
    c, t = algo.config, algo.task
    return {"M": algo.M, "N": c.num_samples, "T": t.T, "dX": t.dX, "dU": t.dU, "mode": c.mode,
            "policy_iterations": c.policy_iterations if algo.uses_net else 0, "em_iters": c.dyn_em_iters,
            "clusters": algo.num_clusters}


def run_task(task_name: str, args, log) -> List[Dict[str, Any]]:
    do_stages = "all" in args.stage_tasks or task_name in args.stage_tasks
    conf = make_config(task_name, args.backend, args.em_conditions)
    task = envs.make(task_name)
    rows = []
    key = jax.random.PRNGKey(0)
    # ---- MDGPS (RL config, labeled MDPs)
    algo_rl = mdgps.MDGPS(task, task.labeled(), conf.part("rl"))
    state = algo_rl.init(key)
    res = time_iteration(algo_rl.iteration, state, args.repeats, args.warmup)
    rl_state = res["state"]
    t = res["timing"]
    row = {"task": task_name, "algo": "mdgps", "backend": args.backend, **sizes_of(algo_rl), "iteration": t}
    log(f"  {task_name:<14} mdgps {algo_rl.M}x{algo_rl.config.num_samples}x{task.T}  compile {t['compile_s']:6.1f} s"
        f"  iteration {common.fmt_s(t['run_s'])}")
    if do_stages:
        row["stages"] = mdgps_stages(algo_rl, rl_state, None, None, args.repeats, log)
    finish_row(row)
    rows.append(row)

    if "s3g" in args.algos:
        algo, demo_info = build_s3g(task_name, conf, algo_rl, rl_state)
        s_state = algo.init(jax.random.PRNGKey(1))
        res = time_iteration(algo.iteration, s_state, args.repeats, args.warmup)
        t = res["timing"]
        st = res["state"]
        inner = algo.algo
        row = {"task": task_name, "algo": "s3g", "backend": args.backend, **sizes_of(inner), "iteration": t,
               "ioc_iterations": algo.ioc_config.iterations, "sample_capacity": algo.sample_capacity,
               "proposal_capacity": algo.proposal_capacity, **demo_info}
        log(f"  {task_name:<14} s3g   {inner.M}x{inner.config.num_samples}x{task.T}  compile {t['compile_s']:6.1f} s"
            f"  iteration {common.fmt_s(t['run_s'])}  (reward steps {algo.ioc_config.iterations}, archive "
            f"{algo.sample_capacity}, proposals {algo.proposal_capacity})")
        if do_stages:
            stages: Dict[str, Any] = {}

            def rec(name, tt):
                stages[name] = common.strip(tt)
                log(f"      stage {name:<14} compile {tt['compile_s']:6.1f} s  run {common.fmt_s(tt['run_s']):>9}")
                return tt["out"]

            # the reward update at the steady-state archive (what iteration does after appending)
            rec("reward_update", stage(lambda s, k: algo.reward_update(s, k)[0].cost_params, st,
                                       jax.random.PRNGKey(9), repeats=args.repeats))
            rec("refresh_log_q", stage(lambda s: (ioc.refresh_log_q(s.samples, s.proposals, s.proposal_counts).log_q,
                                                  ioc.refresh_log_q(s.demos, s.proposals, s.proposal_counts).log_q),
                                       st, repeats=args.repeats))
            prev = jax.tree.map(lambda a: a * 1.0, st.cost_params)
            stages.update(mdgps_stages(inner, st.policy, st.cost_params, prev, args.repeats, log))
            row["stages"] = stages
        finish_row(row)
        rows.append(row)
    return rows


def finish_row(row: Dict[str, Any]) -> None:
    it = row["iteration"]["run_s"]
    row["compile_met"] = bool(row["iteration"]["compile_s"] < COMPILE_TARGET)
    tgt = TARGETS.get((row["task"], row["algo"]))
    row["target_s"] = tgt
    row["target_met"] = None if tgt is None else bool(it < tgt)
    if row.get("stages"):
        st = row["stages"]
        total = sum(v["run_s"] for k, v in st.items() if k != "refresh_log_q")
        row["stage_sum_s"] = total
        row["other_s"] = it - total
        row["share"] = {k: v["run_s"] / it for k, v in st.items()}


# ---------------------------------------------------------------------- report
def markdown(doc: Dict[str, Any]) -> str:
    rows = []
    for r in doc["results"]:
        it = r["iteration"]
        tgt = ""
        if r["target_s"] is not None:
            tgt = (f"< {common.fmt_s(r['target_s'])}: " + ("met" if r["target_met"] else "missed")
                   + f" ({it['run_s'] / r['target_s']:.2f} of it)")
        comp = f"{it['compile_s']:.1f} s ({'met' if r['compile_met'] else 'missed'})"
        rows.append([r["task"], r["algo"], f"{r['M']} x {r['N']} x {r['T']}", comp, common.fmt_s(it["run_s"]), tgt])
    out = ["One compiled iteration (compile: ahead-of-time lower + compile, target < 60 s; iteration: median at the "
           f"steady state; backend {doc['settings']['backend']}):\n",
           common.md_table(["task", "algo", "M x N x T", "compile", "iteration", "target"], rows, "lllrrl")]
    staged = [r for r in doc["results"] if r.get("stages")]
    if staged:
        names = [s for s in STAGE_ORDER if any(s in r["stages"] for r in staged)]
        srows = []
        for r in staged:
            cells = []
            for s in names:
                v = r["stages"].get(s)
                cells.append("" if v is None else f"{common.fmt_s(v['run_s'])} ({100 * r['share'][s]:.0f}%)")
            srows.append([f"{r['task']} {r['algo']}", common.fmt_s(r["iteration"]["run_s"])] + cells
                         + [common.fmt_s(r["other_s"])])
        out.append("\nStages, each jitted alone on the same inputs (time, share of the iteration); other = iteration "
                   "minus the stages:\n")
        out.append(common.md_table(["run", "iteration"] + names + ["other"], srows))
        notes = []
        for r in staged:
            if "refresh_log_q" in r["stages"]:
                notes.append(f"{r['task']} s3g: the full log q recomputation (refresh_log_q, not part of the "
                             f"reward update, which updates log q incrementally) "
                             f"{common.fmt_s(r['stages']['refresh_log_q']['run_s'])} ({r['proposal_capacity']} "
                             f"proposal slots x {r['sample_capacity']} archive slots); "
                             f"{r['ioc_iterations']} reward steps.")
        if notes:
            out.append("\n" + "\n".join(f"- {n}" for n in notes))
    out.append("\n" + common.machine_line(doc["machine"]))
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap, None, DEFAULT_TASKS)
    ap.add_argument("--algos", nargs="+", default=["mdgps", "s3g"], choices=["mdgps", "s3g"])
    ap.add_argument("--backend", default="mjx", choices=rollout.BACKENDS)
    ap.add_argument("--warmup", type=int, default=1, help="untimed iterations before timing")
    ap.add_argument("--stage-tasks", nargs="*", default=["reacher_mass"],
                    help="tasks whose stages are timed too ('all', or none)")
    ap.add_argument("--em-conditions", choices=mdgps.EM_CONDITIONS,
                    help="MDGPSConfig.dyn_em_conditions for every part (default: each task config's)")
    args = ap.parse_args(argv)
    args.out = args.out or default_out(args.backend)
    info = common.machine_info()
    print(f"# iteration on {common.describe(info)}; load average {info['loadavg_at_start']}", flush=True)
    t0 = time.perf_counter()
    results = []
    for name in common.resolve_tasks(args.tasks):
        results += run_task(name, args, lambda s: print(s, flush=True))
    common.finish("iteration", args, info, t0, markdown,
                  section="iteration" if args.backend == "mjx" else f"iteration-{args.backend}",
                  title=f"Iteration ({args.backend})",
                  units={"compile_s": "ahead-of-time lower + compile of the jitted iteration",
                         "run_s": "median wall time of one iteration at the steady state",
                         "share": "stage run_s / iteration run_s"},
                  results=results)


if __name__ == "__main__":
    main()
