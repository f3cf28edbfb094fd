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
import hashlib
import json
import os
import time

import jax
import numpy as np

import experiments
from s3g_jax import envs
from s3g_jax import evaluate as evaluate_lib
from s3g_jax import train

METHODS = ("rl", "regression", "s3g", "oracle")


def _with_ioc(**fields):
    """A variant's config change: these fields of the IOC config replaced."""
    return lambda c: dataclasses.replace(c, ioc=dataclasses.replace(c.ioc, **fields))


# Ablations run beside the four methods when asked for (--methods ... s3g_uniform): a method with
# config overrides, kept in its own run directory and its own (paper-less) table column.
VARIANTS = {"s3g_uniform": ("s3g", _with_ioc(importance_weights="uniform")),
            # the original code's effective weights (reference 4.11.3): samples uniform, demos out of log Z
            "s3g_original": ("s3g", _with_ioc(importance_weights="original")),
            "s3g_original_demos": ("s3g", _with_ioc(importance_weights="original_demos")),
            # the vision task only: conv features fine-tuned end to end (paper 5.2's second variant)
            "s3g_finetune": ("s3g", _with_ioc(train_conv=True)),
            # the reward updated in the first 20 S3G iterations only (the original's ioc_maxent_iter)
            "s3g_reward20": ("s3g", _with_ioc(update_iterations=20)),
            # the reward updated in every S3G iteration (the original's default; the cheetah's
            # config keeps it after 20, docs/fidelity.md)
            "s3g_reward_every": ("s3g", _with_ioc(update_iterations=-1)),
            # the monotonic regulariser's margin cut from the original's 1 per step (supposed to
            # shrink the learned cost's scale; it did not, docs/results/README.md)
            "s3g_margin01": ("s3g", _with_ioc(mono_margin=0.1)),
            "s3g_margin001": ("s3g", _with_ioc(mono_margin=0.01)),
            "s3g_margin001_uniform": ("s3g", _with_ioc(mono_margin=0.01, importance_weights="uniform")),
            # the learned cost's features linear in the observation (no hidden layer: the cost a
            # quadratic form of [state, image features]), against the original's two ReLU layers of 42
            "s3g_linear_cost": ("s3g", _with_ioc(hidden=())),
            # the C-step's dual variable capped at the original's 1.0 (its mass-reacher S3G setting,
            # under which the learned cost of order 1e5 leaves the KL bound without effect)
            "s3g_eta_cap1": ("s3g", lambda c: dataclasses.replace(c, s3g=dataclasses.replace(c.s3g, max_eta=1.0)))}
NAMES = {"rl": "RL policy", "regression": "reward regression", "s3g": "S3G", "oracle": "oracle",
         "s3g_uniform": "S3G, uniform weights",
         "s3g_original": "S3G, the original's weights",
         "s3g_original_demos": "S3G, the original's weights, demos in Z", "s3g_finetune": "S3G, conv fine-tuned",
         "s3g_reward20": "S3G, reward kept after 20 iterations",
         "s3g_reward_every": "S3G, reward updated in every iteration",
         "s3g_margin01": "S3G, monotonic margin 0.1", "s3g_margin001": "S3G, monotonic margin 0.01",
         "s3g_margin001_uniform": "S3G, monotonic margin 0.01, uniform weights",
         "s3g_eta_cap1": "S3G, C-step eta <= 1 (the original's)",
         "s3g_linear_cost": "S3G, linear cost features"}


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


def task_config(task_name, quick=False, backend=None):
    """The experiment config of a task as Table 1 runs it."""
    config = experiments.get(task_name)
    if backend is not None:
        config = dataclasses.replace(config, backend=backend)
    return quick_config(config) if quick else config


def seed_groups(task_name, seeds, batch_seeds):
    """How the seeds of one task are trained: all in one program (``batch_seeds``) or one by one.

    Image tasks are not batched on a CPU: under ``vmap`` over seeds every convolution has a
    batched kernel, which XLA's CPU backend runs as a grouped convolution, about 15 times slower
    per seed than the seeds one after the other (reacher_vision RL: 200 s against 13 s per
    iteration for 3 seeds on 2 cores). On a GPU they are batched as asked."""
    seeds = list(seeds)
    if batch_seeds and not (jax.default_backend() == "cpu" and envs.make(task_name).image_shape is not None):
        return [tuple(seeds)]
    return [(s,) for s in seeds]


def _seed_dir(runs_dir, task_name, seed):
    return os.path.join(runs_dir, task_name, f"seed{seed}")


def _train_rl(task_name, config, seeds, bases, progress):
    """Train (or resume) the RL runs of ``seeds`` in ``bases[i]``/rl: one seed alone, several
    batched in one compiled program (``train.train_seeds``)."""
    dirs = [os.path.join(b, "rl") for b in bases]
    if len(seeds) == 1:
        return [train.train(task_name, "rl", config, seeds[0], dirs[0], resume=True, progress=progress)]
    return train.train_seeds(task_name, "rl", config, seeds, dirs, resume=True, progress=progress)


def _eval_path(base, m):
    return os.path.join(base, m, "eval.json")


def _read_eval(base, m, seed):
    """The eval.json of method ``m`` in a seed's run directory ``base``, with its seed."""
    with open(_eval_path(base, m)) as f:
        return {**json.load(f), "seed": seed}


def _method_of(m):
    return VARIANTS[m][0] if m in VARIANTS else m


def _train_method(task_name, m, config, seeds, bases, rls, progress):
    """Train (or resume) method ``m`` of ``seeds`` on top of their RL runs ``rls``; their eval dicts."""
    if m != "rl":
        method, cfg = _method_of(m), (VARIANTS[m][1](config) if m in VARIANTS else config)
        dirs = [os.path.join(b, m) for b in bases]
        if len(seeds) == 1:
            train.train(task_name, method, cfg, seeds[0], dirs[0], resume=True, progress=progress,
                        rl_result=rls[0])
        else:
            train.train_seeds(task_name, method, cfg, seeds, dirs, resume=True, progress=progress, rl_results=rls)
    return [_read_eval(base, m, seed) for seed, base in zip(seeds, bases)]


def run_task(task_name, seeds, methods, runs_dir, quick=False, progress=True, backend=None, batch_seeds=False):
    """Every method of one task, the seeds one after the other, or with ``batch_seeds`` all seeds
    of a method in one compiled program (``train.train_seeds``)."""
    config = task_config(task_name, quick, backend)
    results = {m: [] for m in methods}
    times = {m: 0.0 for m in methods}
    for group in map(list, seed_groups(task_name, seeds, batch_seeds)):
        bases = [_seed_dir(runs_dir, task_name, s) for s in group]
        t0 = time.perf_counter()
        rls = _train_rl(task_name, config, group, bases, progress)
        times["rl"] = times.get("rl", 0.0) + time.perf_counter() - t0
        for m in methods:
            t0 = time.perf_counter()
            results[m] += _train_method(task_name, m, config, group, bases, rls, progress)
            if m != "rl":
                times[m] += time.perf_counter() - t0
    return config, results, times


# ---------------------------------------------------------------------- several processes
def _job(task_name, seeds, m, runs_dir, quick, backend, progress, cache_dir):
    """One (task, seeds, method) of ``run_parallel``, in a worker process: the RL runs are trained
    (method ``rl``) or loaded from their run directories (every other method). Several seeds
    are batched in one compiled program."""
    if cache_dir:
        from s3g_jax import cache

        cache.enable(cache_dir)
    t0 = time.perf_counter()
    config = task_config(task_name, quick, backend)
    bases = [_seed_dir(runs_dir, task_name, s) for s in seeds]
    if m == "rl":
        rls = _train_rl(task_name, config, seeds, bases, progress)
    else:
        rls = [train.load_run(os.path.join(b, "rl")) for b in bases]
    evs = _train_method(task_name, m, config, seeds, bases, rls, progress)
    return evs, time.perf_counter() - t0


# Methods that build on an RL run, longest first where no durations are known (S3G's reward
# update is the most work); a variant follows the method it varies.
_ORDER = ("s3g", "oracle", "regression")


def _tie_order(m):
    base = _method_of(m)
    return (_ORDER.index(base) if base in _ORDER else len(_ORDER), m in VARIANTS, m)


def work_proxy(task_name, m, num_seeds, quick=False, backend=None):
    """A relative size of the job (task, m) for ``num_seeds`` seeds, from its config: simulated
    steps (iterations x samples x MDPs x T) plus, for S3G, the reward update's trajectory steps
    (reward updates x IOC steps x minibatch trajectories x T; the updates are every iteration, or
    the first ``ioc.update_iterations``). Only its order between jobs matters."""
    config = task_config(task_name, quick, backend)
    method = _method_of(m)
    part = config.part(method)
    task = envs.make(task_name)
    mdps = envs.num_mdps(task.labeled() if method == "rl" else task.unlabeled())
    work = part.iterations * part.num_samples * mdps * task.T
    if method == "s3g":
        ioc = config.ioc
        updates = part.iterations if ioc.update_iterations == -1 else min(part.iterations, ioc.update_iterations)
        work += updates * ioc.iterations * (ioc.demo_batch_size + ioc.sample_batch_size) * task.T
    return float(work * num_seeds)


def previous_durations(path):
    """{(task, method): seconds per seed} from the job timeline of an earlier table1.json at
    ``path`` (written by a parallel run), or {} when there is none."""
    try:
        with open(path) as f:
            timeline = json.load(f).get("jobs_timeline") or []
    except (OSError, ValueError):
        return {}
    out = {}
    for j in timeline:
        out[j["task"], j["method"]] = float(j["job_s"]) / max(1, len(j["seeds"]))
    return out


def job_estimates(tasks, groups, methods, durations, quick=False, backend=None):
    """{(task, group, method): estimated duration} of every job: from ``durations`` (seconds per
    seed, e.g. ``previous_durations``) where they cover every (task, method), else the
    ``work_proxy`` of each job (one unit for all, so the two are never mixed)."""
    keys = [(t, tuple(g), m) for t in tasks for g in groups[t] for m in methods]
    if all((t, m) in durations for t, _, m in keys):
        return {(t, g, m): durations[t, m] * len(g) for t, g, m in keys}
    proxy = {}
    for t, g, m in keys:
        if (t, len(g), m) not in proxy:
            proxy[t, len(g), m] = work_proxy(t, m, len(g), quick, backend)
    return {(t, g, m): proxy[t, len(g), m] for t, g, m in keys}


def run_parallel(tasks, seeds, methods, runs_dir, jobs, quick=False, progress=True, backend=None, executor=None,
                 on_update=None, timeline=None, batch_seeds=False, durations=None):
    """Every (task, seed, method) of the table as a job in a pool of ``jobs`` worker processes.

    Each (task, seed)'s methods other than RL become ready when its RL run is done (they load
    it from its run directory). At most ``jobs`` jobs are submitted at a time, and a free
    worker takes the ready job with the longest chain of estimated work ahead of it (an RL
    job: its own estimate plus that of its longest dependent; ``job_estimates`` from
    ``durations``, {(task, method): seconds per seed}, else from the configs): the critical
    path (the cheetah's RL run, then its S3G run) starts first instead of queueing behind
    shorter jobs. Each job is exactly the sequential
    run's training of that method and seed, so the results are the same (up to the float32
    reductions of a different machine load: none on one CPU). With ``batch_seeds`` a job is
    (task, method) with all seeds in one compiled program (``train.train_seeds``): a third of
    the compilations and processes for three seeds, the numbers of the batched run. The
    workers share the persistent compilation cache; on a GPU they allocate memory as they
    need it (``XLA_PYTHON_CLIENT_PREALLOCATE=false``) instead of 75 % of the card each, and the
    native backend's thread pools take each its share of the cores (``S3G_NATIVE_THREADS``).

    ``executor``: a ``concurrent.futures`` executor to use instead of the process pool.
    ``on_update(results)``: called with the results so far after every finished job.
    ``timeline``: a list to which every finished job appends {task, seeds, method, queued_s
    (when it was submitted), done_s (seconds since the start), job_s (its own wall time)}.
    Returns ``{task: (config, {method: [eval per seed]}, {method: seconds summed over jobs})}``;
    raises ``RuntimeError`` naming the failed jobs after the others have finished.
    """
    import concurrent.futures as cf
    import multiprocessing


    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    # The native backend's thread pools: each worker its share of the cores.
    os.environ.setdefault("S3G_NATIVE_THREADS", str(max(1, (os.cpu_count() or 1) // jobs)))
    cache_dir = jax.config.jax_compilation_cache_dir
    own = executor is None
    if own:
        executor = cf.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"))
    evals, times, failed, pending = {}, {t: {m: 0.0 for m in methods} for t in tasks}, [], {}
    t_start, started = time.perf_counter(), {}
    timeline = [] if timeline is None else timeline
    groups = {t: seed_groups(t, seeds, batch_seeds) for t in tasks}

    def collected():
        out = {}
        for t in tasks:
            results = {m: [evals[t, s, m] for s in seeds if (t, s, m) in evals] for m in methods}
            if any(results.values()):
                out[t] = (task_config(t, quick, backend), results, times[t])
        return out

    estimate = job_estimates(tasks, groups, methods, durations or {}, quick, backend)
    others = [m for m in methods if m != "rl"]

    def chain(t, group, m):  # estimated work from the start of this job to the end of its dependents
        after = max((estimate[t, tuple(group), m2] for m2 in others), default=0.0) if m == "rl" else 0.0
        return estimate[t, tuple(group), m] + after

    ready = [(t, tuple(group), "rl") for t in tasks for group in groups[t]]

    def submit_ready():  # ties keep the table's order (tasks, seeds, then _ORDER)
        while ready and len(pending) < jobs:
            t, group, m = ready.pop(max(range(len(ready)), key=lambda i: (chain(*ready[i]), -i)))
            fut = executor.submit(_job, t, list(group), m, runs_dir, quick, backend, progress, cache_dir)
            pending[fut] = (t, group, m)
            started[t, group, m] = time.perf_counter() - t_start

    def name(t, group, m):
        return f"{t} seed{'s' if len(group) > 1 else ''} {','.join(map(str, group))} {m}"

    try:
        submit_ready()
        while pending:
            done, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                t, group, m = pending.pop(fut)
                try:
                    evs, seconds = fut.result()
                except Exception as e:  # noqa: BLE001 - reported with the job's name below
                    failed.append(f"{name(t, group, m)}: {type(e).__name__}: {e}")
                    # seeds of a batched job that did finish (the others had no demonstrations, say)
                    for s in group if len(group) > 1 else ():
                        if os.path.exists(_eval_path(_seed_dir(runs_dir, t, s), m)):
                            evals[t, s, m] = _read_eval(_seed_dir(runs_dir, t, s), m, s)
                    continue
                for s, ev in zip(group, evs):
                    evals[t, s, m] = ev
                times[t][m] = times[t].get(m, 0.0) + seconds
                timeline.append({"task": t, "seeds": list(group), "method": m, "queued_s": started[t, group, m],
                                 "done_s": time.perf_counter() - t_start, "job_s": seconds})
                if m == "rl":
                    ready.extend((t, group, m2) for m2 in sorted(
                        others, key=_tie_order))
            submit_ready()
            if on_update is not None:
                on_update(collected())
    finally:
        if own:
            executor.shutdown(cancel_futures=True)
    if failed:
        raise JobsFailed(collected(), failed)
    return collected()


class JobsFailed(RuntimeError):
    """Some jobs of a parallel Table 1 run failed; ``results`` holds what the others produced."""

    def __init__(self, results, failed):
        super().__init__(f"{len(failed)} Table 1 job(s) failed:\n  " + "\n  ".join(failed))
        self.results, self.failed = results, failed


MEAN_METRIC = "each policy evaluated (its mean) in every MDP of the test sweep"


def _percent_per_seed(runs, key):
    """Success in percent of each run's ``key`` MDPs (its eval dict's per-MDP rates)."""
    return [100 * float(np.mean(r[key])) for r in runs]


def write_outputs(all_results, out_dir, seeds, wall, jobs=1, echo=True, timeline=None, partial=False, plot=None,
                  metric=MEAN_METRIC, stem="table1", figure_stem="figure3"):
    """``stem``.md, ``stem``.json and the Figure 3 plots of ``plot`` (a set of task names; None: every
    task), ``figure_stem``_<task>.png; ``metric`` says in the table's text how success was measured."""
    os.makedirs(out_dir, exist_ok=True)
    cols = _columns({m for _, results, _ in all_results.values() for m in results if results[m]})
    rows = _header(cols)
    summary, labeled = {}, {}
    for task_name, (config, results, _) in all_results.items():
        summary[task_name] = {}
        for m in results:
            if not results[m]:
                continue
            per_seed = _percent_per_seed(results[m], "test")
            summary[task_name][m] = {"mean": float(np.mean(per_seed)), "std": float(np.std(per_seed)),
                                     "per_seed": per_seed, "seeds": [r.get("seed") for r in results[m]]}
        rows.append(f"| {task_name} | " + " | ".join(_cells(task_name, cols, summary[task_name].get)) + " |")
        rl_runs = results.get("rl") or []
        if rl_runs and all("labeled" in r for r in rl_runs):  # issue bar of the RL policy: its labeled MDPs
            per_seed = _percent_per_seed(rl_runs, "labeled")
            labeled[task_name] = {"mean": float(np.mean(per_seed)), "per_seed": per_seed,
                                  "seeds": [r.get("seed") for r in rl_runs]}
        if plot is None or task_name in plot:
            plot_figure3(task_name, config, results, os.path.join(out_dir, f"{figure_stem}_{task_name}.png"))
    text = [
        "# Table 1: success over each task's test sweep",
        "",
        f"Mean ± standard deviation over {len(seeds)} training seeds ({', '.join(map(str, seeds))}); {metric} "
        "(a superset of the labeled and unlabeled MDPs, paper 5.2); sample budgets as the paper's Table 2. "
        "The paper's numbers are beside ours.",
        "",
        *rows,
        "",
        (f"{'Partial (the run goes on): wall time so far' if partial else 'Wall time of the whole run'}: "
         f"{wall / 60:.1f} min on {_machine()}"
         + (f", {jobs} jobs at a time." if jobs > 1 else ".") if wall is not None
         else "Built from finished run directories, without training (`--collect`, `--reevaluate`)."),
    ]
    text += _labeled_lines(labeled)
    with open(os.path.join(out_dir, f"{stem}.md"), "w") as f:
        f.write("\n".join(text) + "\n")
    with open(os.path.join(out_dir, f"{stem}.json"), "w") as f:
        doc = {"seeds": list(seeds), "summary": summary, "wall_seconds": wall, "jobs": jobs, "partial": partial,
               "machine": _machine() if wall is not None else None, "metric": metric, "rl_labeled": labeled}
        if timeline is not None:
            doc["jobs_timeline"] = list(timeline)
        json.dump(doc, f, indent=1)
    if echo:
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


def main(tasks=None, seeds=3, out_dir="docs/results", methods=None, quick=False, runs_dir=None, backend=None,
         jobs=1, batch_seeds=False):
    """Run the table. ``jobs`` > 1: that many worker processes (``run_parallel``; for a machine
    with cores and device memory to spare, e.g. a GPU host); 1: the tasks one after the other.
    ``batch_seeds``: the seeds of each method in one compiled program (``train.train_seeds``)."""
    tasks = tasks or list(experiments.TASKS)
    methods = tuple(methods or METHODS)
    if "rl" not in methods:
        methods = ("rl",) + methods
    seeds = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1 (got {jobs})")
    runs_dir = runs_dir or os.path.join("runs", "table1_quick" if quick else "table1")
    t0 = time.perf_counter()
    if jobs > 1:  # the outputs are rewritten after every finished job
        timeline = []
        plotted = {}
        # the job durations of the previous run in out_dir order the jobs (critical path first)
        durations = {} if quick else previous_durations(os.path.join(out_dir, "table1.json"))

        def write(r, final=False):  # only the figures of tasks with new results are drawn again
            done = {t: sum(len(v) for v in results.values()) for t, (_, results, _) in r.items()}
            changed = {t for t in done if done[t] != plotted.get(t)}
            plotted.update(done)
            write_outputs(r, out_dir, seeds, time.perf_counter() - t0, jobs, final, timeline, partial=not final,
                          plot=changed)

        try:
            all_results = run_parallel(tasks, seeds, methods, runs_dir, jobs, quick, backend=backend, on_update=write,
                                       timeline=timeline, batch_seeds=batch_seeds, durations=durations)
        except JobsFailed as e:
            write(e.results, True)
            raise
        write(all_results, True)
        return
    all_results = {}
    for t in tasks:  # the outputs are rewritten after every task, so a partial run leaves a partial table
        all_results[t] = run_task(t, seeds, methods, runs_dir, quick, backend=backend, batch_seeds=batch_seeds)
        write_outputs(all_results, out_dir, seeds, time.perf_counter() - t0)


def _finished_runs(runs_dir, tasks=None):
    """{task: {method: [(seed, run directory)]}} of the runs under ``runs_dir`` that hold an
    eval.json (``RUNS/TASK/seedN/METHOD/``)."""
    found = {}
    for task_name in tasks or experiments.TASKS:
        tdir = os.path.join(runs_dir, task_name)
        if not os.path.isdir(tdir):
            continue
        for sd in sorted(os.listdir(tdir), key=lambda d: (len(d), d)):
            if not sd.startswith("seed") or not sd[4:].isdigit():
                continue
            for m in _columns(set(VARIANTS)):
                if os.path.exists(_eval_path(os.path.join(tdir, sd), m)):
                    found.setdefault(task_name, {}).setdefault(m, []).append((int(sd[4:]), os.path.join(tdir, sd)))
    if not found:
        raise SystemExit(f"no finished runs under {runs_dir} (expected RUNS/TASK/seedN/METHOD/eval.json)")
    return found


def _seeds_found(found):
    """The seeds that ``_finished_runs`` found, sorted."""
    return sorted({seed for by_m in found.values() for runs in by_m.values() for seed, _ in runs})


def collect(runs_dir, out_dir, tasks=None):
    """The table and Figure 3 from finished run directories (``RUNS/TASK/seedN/METHOD/eval.json``),
    without training: every method with the seeds it has (a cell says when it has fewer seeds
    than the task's RL policy)."""
    found = _finished_runs(runs_dir, tasks)
    all_results = {t: (experiments.get(t), {m: [_read_eval(base, m, seed) for seed, base in runs]
                                            for m, runs in by_m.items()}, {})
                   for t, by_m in found.items()}
    seeds = _seeds_found(found)
    write_outputs(all_results, out_dir, seeds, None)


TRIALS_FILE = "eval_trials.json"


def _trial_eval(run_dir, num_trials, rollouts_per_trial):
    """The original's evaluation protocol (``evaluate.trial_success``) of a finished run's policy in
    its task's test sweep, cached in RUN/eval_trials.json (recomputed when the protocol differs, or
    when the run's eval.json does: the run was trained again)."""
    path = os.path.join(run_dir, TRIALS_FILE)
    with open(os.path.join(run_dir, "eval.json"), "rb") as f:  # a run trained again has a new one
        run_digest = hashlib.sha256(f.read()).hexdigest()
    want = {"num_trials": num_trials, "rollouts_per_trial": list(rollouts_per_trial), "eval_json_sha256": run_digest}
    if os.path.exists(path):
        with open(path) as f:
            doc = json.load(f)
        if {k: doc.get(k) for k in want} == want and "labeled" in doc:  # older files: no labeled rates
            return doc
    result = train.load_run(run_dir)
    if result.iterations_done < result.trainer.iterations:
        raise SystemExit(f"{run_dir}: not finished ({result.iterations_done} of {result.trainer.iterations} "
                         f"iterations); finish it first (s3g run --resume)")
    part = result.trainer.config.part(result.method)
    fn = jax.jit(lambda params, pol, k: evaluate_lib.trial_success(result.task, params, pol, k, num_trials,
                                                                   tuple(rollouts_per_trial), part.backend,
                                                                   part.smooth_noise))
    params = result.task.test_sweep()
    key = jax.random.PRNGKey(20_000 + result.seed)
    rates = fn(params, result.policy, key)
    labeled = fn(result.task.labeled(), result.policy, jax.random.fold_in(key, 1))
    doc = {**want, "test": {str(n): np.asarray(v).tolist() for n, v in rates.items()},
           "labeled": {str(n): np.asarray(v).tolist() for n, v in labeled.items()},
           "test_values": np.asarray(result.task.plot_value(params)).tolist()}
    with open(path, "w") as f:
        json.dump(doc, f, indent=1)
    return doc


def reevaluate(runs_dir, out_dir, tasks=None, num_trials=20, rollouts_per_trial=(1, 5)):
    """Every finished run under ``runs_dir`` evaluated again by the original's protocol: in each test
    MDP, ``num_trials`` trials, a trial a success if any of its N noisy rollouts succeeds, for each N
    of ``rollouts_per_trial``; one table (table1_trialsN.md/json) and Figure 3 set per N."""
    found = _finished_runs(runs_dir, tasks)
    docs = {t: {m: [(seed, _trial_eval(base_m, num_trials, rollouts_per_trial))
                    for seed, base_m in ((s, os.path.join(b, m)) for s, b in runs)]
                for m, runs in by_m.items()} for t, by_m in found.items()}
    seeds = _seeds_found(found)
    for n in rollouts_per_trial:
        all_results = {t: (experiments.get(t), {m: [{"test": d["test"][str(n)], "labeled": d["labeled"][str(n)],
                                                     "test_values": d["test_values"],
                                                     "seed": seed} for seed, d in runs]
                                                for m, runs in by_m.items()}, {})
                       for t, by_m in docs.items()}
        metric = (f"each policy evaluated by the original's protocol in every MDP of the test sweep: {num_trials} "
                  f"trials, a trial a success if any of its {n} noisy rollout{'s' if n > 1 else ''} "
                  f"succeed{'s' if n == 1 else ''}")
        write_outputs(all_results, out_dir, seeds, None, metric=metric, stem=f"table1_trials{n}",
                      figure_stem=f"figure3_trials{n}")


def _labeled_lines(labeled: dict) -> list:
    """The table of the RL policy's success in its own labeled MDPs (issue bar), as markdown lines."""
    if not labeled:
        return []
    return ["", "The RL policy in its own labeled MDPs, the same evaluation, per seed and mean:", "",
            "| task | per seed | mean |", "|---|---|---|",
            *(f"| {t} | {' / '.join(f'{v:.0f}' for v in d['per_seed'])} % | {d['mean']:.0f} % |"
              for t, d in labeled.items())]


def merge(paths, out_dir):
    """Join the table1.json files of separate runs (e.g. one task per machine call) into one table.

    A task's rows (and its RL policy's labeled-MDP success) come from the LAST file that has it.
    The wall time is the sum of the files' when their tasks are disjoint; when a later file
    replaces an earlier one's task, it is not known (None), and each file's tasks and wall time
    are listed instead."""
    summary, labeled, seeds, machine, sources = {}, {}, None, None, []
    for p in paths:
        with open(p) as f:
            d = json.load(f)
        summary.update(d["summary"])
        labeled.update(d.get("rl_labeled") or {})
        seeds, machine = d["seeds"], d["machine"]
        if d.get("sources"):  # a merged table: its own runs, in their order
            sources += [(sorted(r["tasks"]), r["wall_seconds"], r["machine"]) for r in d["sources"]]
        else:
            sources.append((sorted(d["summary"]), d.get("wall_seconds"), d.get("machine")))  # None: built by --collect
    walls = [w for _, w, _ in sources]
    disjoint = sum(len(t) for t, _, _ in sources) == len({x for t, _, _ in sources for x in t})
    wall = None if None in walls or not disjoint else float(sum(walls))
    cols = _columns({m for t in summary.values() for m in t})
    rows = _header(cols)
    for task_name in experiments.TASKS:
        if task_name not in summary:
            continue
        rows.append(f"| {task_name} | " + " | ".join(_cells(task_name, cols, summary[task_name].get)) + " |")
    if wall is not None:
        wall_text = [f"Wall time of the runs: {wall / 60:.1f} min on {machine}."]
    elif not disjoint:
        wall_text = ["Wall time of the runs: not known as one number (a later run replaced rows of an earlier one; "
                     "each task's rows are from the last run that has it). The runs, in order:", ""]
        wall_text += [f"- {', '.join(t)}: " + (f"{w / 60:.1f} min on {m}" if w is not None else "wall time not known")
                      for t, w, m in sources]
    else:
        wall_text = ["Wall time of the runs: not known (a merged table was collected from finished runs)."]
    text = ["# Table 1: success over each task's test sweep", "",
            f"Mean ± standard deviation over {len(seeds)} training seeds ({', '.join(map(str, seeds))}); each "
            "policy's mean evaluated in every MDP of the test sweep (a superset of the labeled and unlabeled MDPs, "
            "paper 5.2); sample budgets as the paper's Table 2. The paper's numbers are beside ours.", "", *rows, "",
            *wall_text, *_labeled_lines(labeled)]
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "table1.md"), "w") as f:
        f.write("\n".join(text) + "\n")
    with open(os.path.join(out_dir, "table1.json"), "w") as f:
        json.dump({"seeds": seeds, "summary": summary, "wall_seconds": wall, "machine": machine,
                   "rl_labeled": labeled,
                   "sources": [{"tasks": t, "wall_seconds": w, "machine": m} for t, w, m in sources]}, f, indent=1)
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
    p.add_argument("--jobs", type=int, default=1,
                   help="worker processes training (task, seed, method) jobs at once (default 1: one after the other)")
    p.add_argument("--batch-seeds", action="store_true",
                   help="train the seeds of each method in one compiled program (vmap over seeds; fewer "
                        "compilations and processes, for a GPU; image tasks on a CPU stay one seed after "
                        "the other, see seed_groups); default: one seed after the other")
    p.add_argument("--merge", nargs="*", help="join these table1.json files into --out instead of running")
    p.add_argument("--collect", metavar="RUNS", help="build the table from the finished runs in RUNS, no training")
    p.add_argument("--reevaluate", metavar="RUNS",
                   help="evaluate the finished runs in RUNS again by the original's protocol (--trials trials "
                        "per test MDP, a trial a success if any of its N noisy rollouts succeeds, N from "
                        "--rollouts-per-trial): table1_trialsN.md/json and figure3_trialsN_<task>.png in --out")
    p.add_argument("--trials", type=int, default=20, help="trials per test MDP of --reevaluate (default 20)")
    p.add_argument("--rollouts-per-trial", type=int, nargs="+", default=[1, 5],
                   help="the N of --reevaluate, one table each (default 1 5)")
    a = p.parse_args()
    if a.merge:
        merge(a.merge, a.out)
        raise SystemExit(0)
    if a.collect:
        collect(a.collect, a.out, a.tasks)
        raise SystemExit(0)
    from s3g_jax import cache

    cache.enable()
    if a.reevaluate:
        reevaluate(a.reevaluate, a.out, a.tasks, a.trials, tuple(a.rollouts_per_trial))
        raise SystemExit(0)
    # Through the imported module, so that worker processes find its functions by their module name.
    from experiments import table1 as _module

    _module.main(a.tasks, a.seeds, a.out, a.methods, a.quick, a.runs, a.backend, a.jobs, a.batch_seeds)
