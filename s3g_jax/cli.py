"""The ``s3g`` command line.

    s3g demo [TASK]                            RL policy then S3G on one task; prints RL vs S3G
    s3g run TASK --method s3g --seed 0 --out DIR [--resume] [--set s3g.kl_step=0.5]
    s3g eval DIR                               success over the test sweep, as a table
    s3g table [--tasks ...] [--seeds 3]        Table 1 and Figure 3
    s3g render DIR [--mdp K] [--images]        a GIF/MP4 of policy rollouts (and the camera images)
    s3g envs                                   the task families, with a random-controller rollout
    s3g bench [NAME]                           the benchmarks in benchmarks/

Every command takes ``--import MODULE_OR_FILE`` to load your own task families
(``s3g_jax.registry.register_task``). Exit codes: 0 success, 2 bad arguments or settings
(or a run directory that cannot be resumed), 3 training diverged, 130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
import os
import sys
import types
import typing

METHOD_CHOICES = ("rl", "regression", "s3g", "oracle")
EXIT_USAGE, EXIT_DIVERGED, EXIT_INTERRUPTED = 2, 3, 130


class UsageError(ValueError):
    pass


# ---------------------------------------------------------------------- config overrides
def _field_type(dc, name):
    return typing.get_type_hints(type(dc))[name]


def _type_name(typ) -> str:
    if typing.get_origin(typ) in (tuple, typing.Tuple):
        args = typing.get_args(typ)
        inner = _type_name(args[0]) if args else "value"
        return f"comma-separated {inner}s, e.g. 40,40"
    return getattr(typ, "__name__", str(typ))


def _parse_value(text: str, typ, where: str):
    origin = typing.get_origin(typ)
    if origin is typing.Union or origin is getattr(types, "UnionType", None):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if text.lower() == "none":
            return None
        typ = args[0]
        origin = typing.get_origin(typ)
    if dataclasses.is_dataclass(typ):
        raise UsageError(f"--set {where}: is a group of settings; set one of its fields, e.g. {where}.<field>=...")
    bad = UsageError(f"--set {where}={text}: expected {_type_name(typ)}")
    if typ is bool:
        low = text.lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise UsageError(f"--set {where}={text}: expected true or false")
    if typ is int:
        try:
            return int(text)
        except ValueError:
            raise bad from None
    if typ is float:
        try:
            value = float(text)
        except ValueError:
            raise bad from None
        if not math.isfinite(value):
            raise UsageError(f"--set {where}={text}: expected a finite number")
        return value
    if typ is str:
        return text
    if origin in (tuple, typing.Tuple):
        args = typing.get_args(typ)
        inner = args[0] if args else str
        items = [t.strip() for t in text.strip().strip("()[]").split(",") if t.strip()]
        try:
            return tuple(_parse_value(t, inner, where) for t in items)
        except UsageError:
            raise bad from None
    raise UsageError(f"--set {where}: fields of type {_type_name(typ)} cannot be set from the command line")


def apply_overrides(config, overrides):
    """Apply ``key=value`` strings (dotted paths into the dataclass config), with type checks,
    then validate the result. Raises ``UsageError`` with one message."""
    for item in overrides or ():
        if "=" not in item:
            raise UsageError(f"--set {item!r}: expected key=value, e.g. --set s3g.kl_step=0.5")
        path, text = item.split("=", 1)
        path = path.strip()
        if not path:
            raise UsageError(f"--set {item!r}: expected key=value, e.g. --set s3g.kl_step=0.5")
        keys = path.split(".")
        if keys == ["task"]:
            raise UsageError("--set task=...: the task is the TASK argument, not a setting")
        config = _set(config, keys, text.strip(), path)
    return validate(config, overrides)


def validate(config, overrides=()):
    """``config.validate()``, its error naming the part of the config that is wrong."""
    if not dataclasses.is_dataclass(config):
        return config
    for f in dataclasses.fields(config):
        sub = getattr(config, f.name)
        if dataclasses.is_dataclass(sub) and hasattr(sub, "validate"):
            try:
                sub.validate()
            except ValueError as e:
                raise UsageError(f"invalid setting in {f.name!r}: {e}") from None
    try:
        return config.validate() if hasattr(config, "validate") else config
    except ValueError as e:
        raise UsageError(f"invalid setting: {e}") from None


def _set(dc, keys, text, where):
    names = [f.name for f in dataclasses.fields(dc)]
    if keys[0] not in names:
        close = [n for n in names if n.startswith(keys[0][:3])] if keys[0] else []
        hint = f" (did you mean {' or '.join(close[:3])}?)" if close else ""
        raise UsageError(f"--set {where}: unknown config field {keys[0]!r}{hint}; fields here: {', '.join(names)}")
    if len(keys) == 1:
        value = _parse_value(text, _field_type(dc, keys[0]), where)
        return dataclasses.replace(dc, **{keys[0]: value})
    sub = getattr(dc, keys[0])
    if not dataclasses.is_dataclass(sub):
        raise UsageError(f"--set {where}: {keys[0]!r} is a single value and has no fields")
    return dataclasses.replace(dc, **{keys[0]: _set(sub, keys[1:], text, where)})


# ---------------------------------------------------------------------- helpers
def _load_imports(args) -> None:
    from s3g_jax import registry

    try:
        registry.load_from_env()
        for spec in getattr(args, "imports", None) or ():
            registry.load(spec)
    except ValueError as e:
        raise UsageError(str(e)) from None


def _config(task: str, overrides):
    from s3g_jax import envs, registry

    if task not in envs.names():
        raise UsageError(f"unknown task {task!r}; known tasks: {', '.join(envs.names())} "
                         f"(your own: --import MODULE_OR_FILE that calls s3g_jax.registry.register_task)")
    try:
        config = registry.config(task)
    except ValueError as e:
        raise UsageError(str(e)) from None
    return apply_overrides(config, overrides)


def _check_positive(name, value):
    if value is not None and value < 1:
        raise UsageError(f"{name} must be >= 1, got {value}")


def format_eval(run_dir: str, ev: dict | None = None, note: str = "") -> str:
    if ev is None:
        with open(os.path.join(run_dir, "eval.json")) as f:
            ev = json.load(f)
    with open(os.path.join(run_dir, "config.json")) as f:
        meta = json.load(f)
    mean = lambda xs: 100 * sum(xs) / max(len(xs), 1)
    lines = [f"{meta['task']} / {meta['method']} (seed {meta['seed']}): success over the test sweep{note}",
             f"  {'MDP parameter':>14}  success"]
    for v, s in zip(ev["test_values"], ev["test"]):
        v = v if isinstance(v, (int, float)) else float("nan")
        lines.append(f"  {v:>14.4g}  {100 * s:6.1f}%")
    lines.append(f"  {'mean':>14}  {mean(ev['test']):6.1f}%   "
                 f"(labeled {mean(ev['labeled']):.0f}%, unlabeled {mean(ev['unlabeled']):.0f}%)")
    return "\n".join(lines)


# ---------------------------------------------------------------------- commands
def cmd_run(args):
    from s3g_jax import train

    config = _config(args.task, args.set)
    if args.stop_after is not None and args.stop_after < 0:
        raise UsageError(f"--stop-after must be >= 0, got {args.stop_after}")
    if args.resume and args.overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    out = args.out or os.path.join("runs", f"{args.task}_{args.method}_seed{args.seed}")
    rl_result = None
    if args.rl_from:
        rl_result = _rl_from(args.rl_from, args.task, args.method, config)
    result = train.train(args.task, args.method, config, args.seed, out, resume=args.resume,
                         progress=not args.quiet, tensorboard=args.tensorboard, stop_after=args.stop_after,
                         overwrite=args.overwrite, rl_result=rl_result)
    done = getattr(result, "iterations_done", result.trainer.iterations)
    if done < result.trainer.iterations:
        print(f"stopped after {done} of {result.trainer.iterations} iterations; continue with --resume")
    elif os.path.exists(os.path.join(out, "eval.json")):
        print(format_eval(out))
    print(f"run directory: {out}")
    return result


def _rl_from(run_dir, task, method, config):
    """The finished RL run in ``run_dir``, for a method that starts from the RL policy."""
    from s3g_jax import train

    if not train._needs_rl(method, config):
        raise UsageError(f"--rl-from: method {method!r} does not start from the RL policy")
    meta = train.read_run_meta(run_dir)
    if meta["method"] != "rl" or meta["task"] != task:
        raise UsageError(f"--rl-from {run_dir}: that is a {meta['task']}/{meta['method']} run, not {task}/rl")
    saved = train.complete_config(task, meta["config"])
    if saved["rl"] != train.config_to_dict(config)["rl"]:
        raise UsageError(f"--rl-from {run_dir}: its RL settings differ from this run's "
                         f"({'; '.join(train.config_diff(saved['rl'], train.config_to_dict(config)['rl'])[:4])})")
    result = train.load_run(run_dir)
    if result.iterations_done < result.trainer.iterations:
        raise UsageError(f"--rl-from {run_dir}: the RL run is not finished ({result.iterations_done} of "
                         f"{result.trainer.iterations} iterations); finish it with s3g run --resume")
    return result


def cmd_eval(args):
    from s3g_jax import train

    _check_positive("--rollouts", args.rollouts)
    result = train.load_run(args.dir)
    ev = train.evaluate_run(result, args.rollouts, args.seed)
    done, total = result.iterations_done, result.trainer.iterations
    note = f" (checkpoint after {done} of {total} iterations)" if done < total else ""
    if done == total and args.rollouts is None and args.seed is None:
        train.write_eval(args.dir, ev)
    print(format_eval(args.dir, {k: train._jsonable(v) for k, v in ev.items()}, note))


def cmd_table(args):
    try:
        from experiments import table1
    except ImportError as e:
        raise UsageError(f"the Table 1 driver (experiments/table1.py) is not available: {e}") from None
    _check_positive("--seeds", args.seeds)
    _check_positive("--jobs", args.jobs)
    table1.main(tasks=args.tasks, seeds=args.seeds, out_dir=args.out, methods=args.methods, quick=args.quick,
                jobs=args.jobs, backend=args.backend, batch_seeds=args.batch_seeds)


def cmd_render(args):
    from s3g_jax import envs, train, video

    _check_positive("--rollouts", args.rollouts)
    if args.mean and args.noise:
        raise UsageError("--mean and --noise exclude each other")
    if args.output:
        try:
            video.check_writer(args.output)
        except video.RenderError as e:
            raise UsageError(f"--output {e}") from None
    result = train.load_run(args.dir)
    task = result.task
    M = envs.num_mdps(task.split(args.split))
    if not 0 <= args.mdp < M:
        raise UsageError(f"--mdp {args.mdp}: the {args.split} split of {task.name} has {M} MDPs (0..{M - 1})")
    if args.images:
        if task.image_shape is None:
            raise UsageError(f"--images: task {task.name!r} has no camera observation")
        out_dir = os.path.join(args.dir, f"images_{args.split}")
        paths = video.save_observation_images(task, out_dir, split=args.split)
        print(f"wrote {len(paths)} camera images (t = 0, one per MDP) to {out_dir}")
    out = args.output or os.path.join(args.dir, f"rollout_{args.split}_mdp{args.mdp}.gif")
    noise = args.noise or (not args.mean and bool(getattr(result.trainer.config, "eval_noise", True)))
    try:
        info = video.render_rollouts(task, result.policy, out, split=args.split, mdp=args.mdp, seed=args.seed,
                                     num_rollouts=args.rollouts, noise=noise,
                                     width=args.width, height=args.height)
    except video.RenderError as e:
        raise UsageError(str(e)) from None
    ok = ", ".join("success" if s else "failure" for s in info["success"])
    print(f"wrote {out} ({info['frames']} frames; {ok})")


def cmd_envs(args):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from s3g_jax import envs, rollout
    from s3g_jax.types import LinearGaussianPolicy

    for name in envs.names():
        task = envs.make(name)
        print(f"{name}: {task.description}")
        print(f"  T={task.T} dX={task.dX} dU={task.dU} dO={task.dO} dt={task.dt:g}s")
        for split in task.splits:  # labeled, unlabeled, test, then any of the task's own
            p = task.split(split)
            k, v = next(iter(p.items()))
            print(f"  {split:9s} {k}: {np.asarray(v, np.float64).round(4).tolist()}")
        if args.rollout:
            p = task.labeled()
            M = envs.num_mdps(p)
            pol = LinearGaussianPolicy(jnp.zeros((M, task.T, task.dU, task.dX)), jnp.zeros((M, task.T, task.dU)),
                                       jnp.tile(jnp.eye(task.dU) * 0.1, (M, task.T, 1, 1)))
            tr = rollout.compiled_sample(task, 2, labeled=True)(p, pol, jax.random.PRNGKey(0))
            print(f"  random controller: mean true cost {float(tr.cost.sum(-1).mean()):.3g}, success "
                  f"{float(np.mean(jax.vmap(jax.vmap(task.success))(tr.x))):.2f}")


def cmd_demo(args):
    """The README's default job: the RL policy, then S3G, on one task; prints the comparison."""
    from s3g_jax import train

    config = _config(args.task, args.set)
    if args.resume and args.overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    out = args.out or os.path.join("runs", f"demo_{args.task}")
    train.train(args.task, "s3g", config, args.seed, out, resume=args.resume, progress=not args.quiet,
                overwrite=args.overwrite)
    rl_dir = os.path.join(out, "rl")
    with open(os.path.join(rl_dir, "eval.json")) as f:
        rl = json.load(f)
    with open(os.path.join(out, "eval.json")) as f:
        s3g = json.load(f)
    print()
    print(f"{args.task}: success over the test sweep ({len(rl['test'])} MDPs, "
          + (f"{config.eval_rollouts} noisy rollouts each)" if config.eval_noise else "the policy's mean action)"))
    print(f"  {'MDP parameter':>14}  {'RL policy':>9}  {'S3G':>6}")
    for v, a, b in zip(rl["test_values"], rl["test"], s3g["test"]):
        print(f"  {v:>14.4g}  {100 * a:8.0f}%  {100 * b:5.0f}%")
    mean = lambda xs: 100 * sum(xs) / len(xs)
    print(f"  {'mean':>14}  {mean(rl['test']):8.1f}%  {mean(s3g['test']):5.1f}%")
    print(f"run directory: {out} (learning curves: {rl_dir}/learning_curve.png, {out}/learning_curve.png)")


def benchmark_names() -> list:
    """The runnable modules of the ``benchmarks`` package (those with a ``__main__`` block)."""
    import importlib.util
    import pkgutil

    spec = importlib.util.find_spec("benchmarks")
    if spec is None or not spec.submodule_search_locations:
        return []
    names = []
    for info in pkgutil.iter_modules(spec.submodule_search_locations):
        if info.name.startswith("_"):
            continue
        path = os.path.join(info.module_finder.path, info.name + ".py")
        try:
            with open(path) as f:
                if "__main__" in f.read():
                    names.append(info.name)
        except OSError:
            continue
    return sorted(names)


def cmd_bench(args):
    import runpy

    names = benchmark_names()
    if not names:
        raise UsageError("no benchmarks found (the benchmarks package is not installed)")
    chosen = [args.name] if args.name else names
    for n in chosen:
        if n not in names:
            raise UsageError(f"unknown benchmark {n!r}; choose one of {', '.join(names)}")
    for n in chosen:
        mod = f"benchmarks.{n}"
        saved = sys.argv
        sys.argv = [mod] + list(args.extra or [])
        try:
            runpy.run_module(mod, run_name="__main__", alter_sys=True)
        finally:
            sys.argv = saved


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="s3g", description="Semi-supervised skill generalization (S3G) in JAX/MJX.",
                                epilog="s3g COMMAND --help shows each command's options.")
    imports = argparse.ArgumentParser(add_help=False)
    imports.add_argument("--import", dest="imports", action="append", metavar="MODULE_OR_FILE",
                         help="a module or Python file that registers your own tasks (repeatable; also "
                              "$S3G_JAX_IMPORT, comma-separated)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def settings(sp):
        sp.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config field, e.g. --set s3g.kl_step=0.5 --set num_demos=5 "
                             "(repeatable; dotted paths into the task's ExperimentConfig)")

    sp = sub.add_parser("run", parents=[imports], help="train one method on one task",
                        description="Train one method on one task, with checkpoints after every iteration.")
    sp.add_argument("task", help="task name (s3g envs lists them)")
    sp.add_argument("--method", choices=METHOD_CHOICES, default="s3g", help="which method (default s3g)")
    sp.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    settings(sp)
    sp.add_argument("--out", help="run directory (default runs/TASK_METHOD_seedN)")
    sp.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
    sp.add_argument("--overwrite", action="store_true", help="start afresh, deleting an earlier run in --out")
    sp.add_argument("--stop-after", type=int, metavar="K", help="stop after K iterations (continue with --resume)")
    sp.add_argument("--rl-from", metavar="DIR", help="regression, s3g (and an oracle started from RL): start from "
                                                 "the finished RL run in DIR instead of training one in OUT/rl")
    sp.add_argument("--tensorboard", action="store_true", help="also write TensorBoard event files (OUT/tensorboard)")
    sp.add_argument("--quiet", action="store_true", help="no progress line")
    sp.set_defaults(func=cmd_run)

    sp = sub.add_parser("demo", parents=[imports], help="RL policy then S3G on one task; print RL vs S3G",
                        description="Train the RL policy, then S3G from it, and print their success side by side.")
    sp.add_argument("task", nargs="?", default="reacher_mass", help="task (default reacher_mass)")
    sp.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    settings(sp)
    sp.add_argument("--out", help="run directory (default runs/demo_TASK)")
    sp.add_argument("--resume", action="store_true", help="continue an interrupted demo")
    sp.add_argument("--overwrite", action="store_true", help="start afresh, deleting an earlier demo in --out")
    sp.add_argument("--quiet", action="store_true", help="no progress line")
    sp.set_defaults(func=cmd_demo)

    sp = sub.add_parser("eval", parents=[imports], help="success of a trained run over its task's test sweep",
                        description="Evaluate the newest checkpoint of a run directory over the labeled, "
                                    "unlabeled and test MDPs and print the success table.")
    sp.add_argument("dir", help="run directory (the --out of s3g run)")
    sp.add_argument("--rollouts", type=int, help="noisy rollouts per MDP (default: the config's eval_rollouts)")
    sp.add_argument("--seed", type=int, help="evaluation seed (default: the one used at the end of training)")
    sp.set_defaults(func=cmd_eval)

    sp = sub.add_parser("table", help="Table 1 and Figure 3: every method on every task, several seeds",
                        description="Every method on every task for several seeds: docs/results/table1.md "
                                    "and figure3_<task>.png.")
    sp.add_argument("--tasks", nargs="*", default=None, help="tasks (default: the four of the paper)")
    sp.add_argument("--methods", nargs="*", default=None, choices=METHOD_CHOICES)
    sp.add_argument("--seeds", type=int, default=3, help="training seeds (default 3)")
    sp.add_argument("--out", default="docs/results", help="where table1.md and the figures go")
    sp.add_argument("--quick", action="store_true", help="tiny budgets (a smoke test, not the paper's numbers)")
    sp.add_argument("--jobs", type=int, default=1,
                    help="worker processes training (task, seed, method) jobs at once (default 1; more where "
                         "cores and device memory are to spare, e.g. a GPU host)")
    sp.add_argument("--batch-seeds", action="store_true",
                    help="train each method's seeds in one compiled program (vmap over seeds: fewer compilations "
                         "and processes, for a GPU; image tasks on a CPU stay one seed after the other); "
                         "default: one seed after the other")
    sp.add_argument("--backend", choices=("mjx", "native"), default=None,
                    help="physics of every run (default: each task's config; native is the fast one on a CPU)")
    sp.set_defaults(func=cmd_table)

    sp = sub.add_parser("render", parents=[imports], help="a GIF/MP4 of a trained policy's rollouts",
                        description="Roll the trained policy out in one MDP and render it with MuJoCo's "
                                    "offscreen renderer (headless: MUJOCO_GL=egl or osmesa).")
    sp.add_argument("dir", help="run directory")
    sp.add_argument("--split", default="test", choices=("labeled", "unlabeled", "test"),
                    help="which MDPs (default test)")
    sp.add_argument("--mdp", type=int, default=0, help="index of the MDP in the split (default 0)")
    sp.add_argument("--rollouts", type=int, default=1, help="rollouts, one after the other (default 1)")
    sp.add_argument("--mean", action="store_true", help="the policy's mean actions, no exploration noise "
                                                        "(default as the evaluation: the config's eval_noise)")
    sp.add_argument("--noise", action="store_true", help="with the policy's exploration noise")
    sp.add_argument("--output", help="output file, .gif or .mp4 (default DIR/rollout_SPLIT_mdpK.gif)")
    sp.add_argument("--width", type=int, default=320, help="frame width in pixels (default 320)")
    sp.add_argument("--height", type=int, default=240, help="frame height in pixels (default 240)")
    sp.add_argument("--images", action="store_true",
                    help="vision tasks: also save each MDP's t = 0 camera image as PNG (DIR/images_SPLIT/)")
    sp.add_argument("--seed", type=int, default=0, help="rollout noise seed (default 0)")
    sp.set_defaults(func=cmd_render)

    sp = sub.add_parser("envs", parents=[imports], help="list the task families",
                        description="List every registered task family with its dimensions and MDP splits.")
    sp.add_argument("--rollout", action="store_true", help="also roll out a random controller")
    sp.set_defaults(func=cmd_envs)

    sp = sub.add_parser("bench", help="run the benchmarks (JSON in benchmarks/results)",
                        description="Run one benchmark module of benchmarks/ (default: all of them).")
    sp.add_argument("name", nargs="?", help="one benchmark (default: all)")
    sp.add_argument("extra", nargs=argparse.REMAINDER, help="arguments passed to the benchmark")
    sp.set_defaults(func=cmd_bench)
    return p


def _headless_gl() -> None:
    """Pick a headless OpenGL backend for mujoco before it is first imported."""
    if sys.platform.startswith("linux") and "MUJOCO_GL" not in os.environ and "mujoco" not in sys.modules \
            and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    _headless_gl()
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # mjx reports its optional GPU backend on stdout
            import mujoco.mjx  # noqa: F401
    except Exception as e:  # e.g. MUJOCO_GL names a backend whose system library is missing
        print(f"s3g: error: importing mujoco failed (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}): "
              f"{type(e).__name__}: {e}; unset MUJOCO_GL or install its library (docs/usage.md, s3g render)",
              file=sys.stderr)
        return EXIT_USAGE

    import jax

    from s3g_jax import cache, train
    from s3g_jax.algo import methods

    if not jax.config.jax_compilation_cache_dir:  # keep a cache the caller configured
        cache.enable()
    try:
        _load_imports(args)
        args.func(args)
    except (UsageError, train.CheckpointError) as e:
        print(f"s3g: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except methods.TrainingDiverged as e:
        print(f"s3g: error: {e}", file=sys.stderr)
        return EXIT_DIVERGED
    except train.NoDemonstrations as e:  # the RL policy never succeeded: nothing to learn from
        print(f"s3g: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("s3g: interrupted (continue with --resume)", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


if __name__ == "__main__":
    sys.exit(main())
