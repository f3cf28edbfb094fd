"""The outer loop: compiled iterations, checkpoints, metrics, progress. The only module with I/O.

    result = train.train("reacher_mass", "s3g", out_dir="runs/reacher_s3g")

Layout of ``out_dir``:
  config.json        the experiment config of the run (checked on --resume)
  metrics.jsonl      one JSON line per iteration
  checkpoints/       orbax checkpoints of the whole training state (the last few)
  eval.json          success over the labeled / unlabeled / test MDPs after training
  learning_curve.png cost and success per iteration
  rl/                the RL run that S3G and regression start from (itself resumable)

Metrics leave the compiled step as a pytree and are copied to the host here, after
the step returns, never inside it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from typing import Optional

import jax
import numpy as np

from s3g_jax import evaluate as evaluate_lib
from s3g_jax.algo import methods


class CheckpointError(RuntimeError):
    pass


def config_to_dict(config) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def _jsonable(v):
    a = np.asarray(v)
    if a.dtype == bool:
        a = a.astype(float)
    return a.tolist() if a.ndim else a.item()


class Progress:
    """A one-line live progress display (stderr), updated after every iteration."""

    def __init__(self, label: str, total: int, enabled: bool = True, stream=None):
        self.label, self.total, self.enabled = label, total, enabled
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, i: int, row: dict) -> None:
        if not self.enabled:
            return
        done = i + 1
        width = 20
        bar = "#" * int(width * done / self.total) + "-" * (width - int(width * done / self.total))
        parts = [f"{self.label} [{bar}] {done}/{self.total}", f"samples {row['samples']}"]
        for key, name in (("success_train", "succ"), ("cost", "cost"), ("true_cost", "true cost"),
                          ("reward_corr", "corr")):
            if key in row and row[key] is not None:
                parts.append(f"{name} {row[key]:.3g}")
        parts.append(f"{row['seconds']:.2f}s/it")
        if row.get("compile_seconds"):
            parts.append(f"(compile {row['compile_seconds']:.1f}s)")
        line = "  ".join(parts)
        end = "" if self.tty and done < self.total else "\n"
        self.stream.write(("\r" if self.tty else "") + line + end)
        self.stream.flush()


def _summary_row(i: int, metrics: dict, samples: int, seconds: float, compile_seconds: float) -> dict:
    row = {"iteration": i, "samples": samples, "seconds": seconds, "compile_seconds": compile_seconds}
    for k in ("cost", "true_cost", "s_step_loss", "ioc_loss", "ioc_nll"):
        if k in metrics:
            row[k] = float(np.asarray(metrics[k]))
    row["success_train"] = float(np.mean(metrics["success"]))
    for k in ("kl", "kl_bound", "eta", "step_mult", "cstep_converged"):
        if k in metrics:
            row[k] = _jsonable(metrics[k])
    return row


class _Checkpoints:
    """The whole training state after every iteration, the last ``keep`` kept (orbax)."""

    def __init__(self, directory: str, keep: int = 3):
        import orbax.checkpoint as ocp

        self.ocp = ocp
        self.directory = os.path.abspath(directory)
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                                                 enable_async_checkpointing=False))

    def save(self, step: int, state) -> None:
        self.manager.save(step, args=self.ocp.args.StandardSave(state))
        self.manager.wait_until_finished()

    def steps(self):
        return sorted(self.manager.all_steps())

    def restore_latest(self, template):
        """(step, state) of the newest readable checkpoint; a corrupt one is reported and skipped."""
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no checkpoint in {self.directory}: run without --resume to start afresh")
        abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype)
                                if hasattr(a, "shape") else a, template)
        for step in reversed(steps):
            try:
                state = self.manager.restore(step, args=self.ocp.args.StandardRestore(abstract))
                return step, state
            except Exception as e:  # a partial or corrupt checkpoint: fall back to the previous one
                print(f"warning: checkpoint {step} in {self.directory} is unreadable ({type(e).__name__}: "
                      f"{str(e).splitlines()[0][:200]}); falling back to the previous one", file=sys.stderr)
        raise CheckpointError(f"no readable checkpoint in {self.directory} (tried steps {steps})")

    def close(self):
        self.manager.close()


def _check_config(out_dir: str, cfg_dict: dict, resume: bool) -> None:
    path = os.path.join(out_dir, "config.json")
    if resume and os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if old != cfg_dict:
            diff = sorted(k for k in set(old) | set(cfg_dict) if old.get(k) != cfg_dict.get(k))
            raise CheckpointError(
                f"the checkpoints in {out_dir} come from an incompatible config (differs in: {', '.join(diff)}); "
                f"resume with the same settings or use a new --out directory")
    with open(path, "w") as f:
        json.dump(cfg_dict, f, indent=1)


def train(task_name: str, method: str, config=None, seed: int = 0, out_dir: Optional[str] = None,
          resume: bool = False, progress: bool = True, tensorboard: bool = False, keep: int = 3,
          stop_after: Optional[int] = None, evaluate: bool = True, rl_result=None) -> methods.RunResult:
    """Train ``method`` on ``task_name``; with ``out_dir``, checkpoint, log and evaluate there.

    stop_after: stop after this many iterations (a resumable partial run).
    """
    methods._check_method(method)
    if config is None:
        import experiments

        config = experiments.get(task_name)
    config.validate()
    if out_dir is None:
        return methods.run(task_name, method, config, seed, rl_result)
    os.makedirs(out_dir, exist_ok=True)
    cfg_dict = {"task": task_name, "method": method, "seed": seed, "config": config_to_dict(config)}
    _check_config(out_dir, cfg_dict, resume)

    if method in ("s3g", "regression") or (method == "oracle" and config.init_from_rl):
        if rl_result is None:
            rl_result = train(task_name, "rl", config, seed, os.path.join(out_dir, "rl"), resume=resume,
                              progress=progress, keep=keep, evaluate=evaluate)
    trainer = methods.build(task_name, method, config, seed, rl_result)
    state = trainer.init()
    ckpt = _Checkpoints(os.path.join(out_dir, "checkpoints"), keep)
    metrics_path = os.path.join(out_dir, "metrics.jsonl")
    start = 0
    if resume and ckpt.steps():
        start, state = ckpt.restore_latest(state)
        _truncate_metrics(metrics_path, start)
    elif not resume and os.path.exists(metrics_path):
        os.remove(metrics_path)

    writer = _tensorboard(out_dir) if tensorboard else None
    bar = Progress(f"{task_name}/{method} seed {seed}", trainer.iterations, progress)
    history = _read_metrics(metrics_path)
    cfg = trainer.config.part(method)
    per_iter = trainer.algo.algo.M * cfg.num_samples if hasattr(trainer.algo, "algo") else \
        trainer.algo.M * cfg.num_samples
    end = trainer.iterations if stop_after is None else min(trainer.iterations, stop_after)
    try:
        for i in range(start, end):
            t0 = time.perf_counter()
            new_state, metrics = trainer.step(state)
            host = jax.device_get(metrics)
            elapsed = time.perf_counter() - t0
            compile_s = 0.0
            if i == start:  # the first call of this process compiles; time one more call
                compile_s = elapsed
            try:
                methods.check_finite(i, host)
            except methods.TrainingDiverged as e:
                raise methods.TrainingDiverged(
                    f"{task_name}/{method}: {e}; the last good checkpoint (iteration {i}) is kept in "
                    f"{ckpt.directory}") from None
            state = new_state
            ckpt.save(i + 1, state)
            row = _summary_row(i, host, (i + 1) * per_iter, elapsed, compile_s)
            with open(metrics_path, "a") as f:
                f.write(json.dumps(row) + "\n")
            history.append(row)
            if writer is not None:
                for k, v in row.items():
                    if isinstance(v, float):
                        writer.scalar(k, v, i)
            bar.update(i, row)
    finally:
        ckpt.close()
        if writer is not None:
            writer.close()
    result = methods.RunResult(method, trainer.task, seed, trainer, state, history)
    if evaluate and end == trainer.iterations:
        ev = evaluate_lib.evaluate(trainer.task, result.policy, jax.random.PRNGKey(10_000 + seed),
                                   config.eval_rollouts, backend=cfg.backend)
        with open(os.path.join(out_dir, "eval.json"), "w") as f:
            json.dump({k: _jsonable(v) for k, v in ev.items()}, f, indent=1)
        plot_learning_curve(history, os.path.join(out_dir, "learning_curve.png"), f"{task_name} / {method}")
    return result


def _read_metrics(path: str) -> list:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _truncate_metrics(path: str, iterations: int) -> None:
    rows = [r for r in _read_metrics(path) if r["iteration"] < iterations]
    with open(path, "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")


class _TBWriter:
    def __init__(self, logdir):
        from tensorboardX import SummaryWriter  # optional dependency

        self.w = SummaryWriter(logdir)

    def scalar(self, k, v, step):
        self.w.add_scalar(k, v, step)

    def close(self):
        self.w.close()


def _tensorboard(out_dir):
    try:
        return _TBWriter(os.path.join(out_dir, "tensorboard"))
    except ImportError:
        raise RuntimeError("TensorBoard logging needs the 'tensorboardX' package: pip install tensorboardX") from None


def plot_learning_curve(history: list, path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [r["iteration"] + 1 for r in history]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    key = "true_cost" if all("true_cost" in r for r in history) else "cost"
    ax[0].plot(it, [r[key] for r in history], "o-")
    ax[0].set_xlabel("iteration")
    ax[0].set_ylabel("true cost of the samples" if key == "true_cost" else "optimised cost of the samples")
    ax[0].set_yscale("symlog")
    ax[1].plot(it, [r["success_train"] for r in history], "o-")
    ax[1].set_xlabel("iteration")
    ax[1].set_ylabel("success of the training samples")
    ax[1].set_ylim(-0.05, 1.05)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
