"""The ``s3g`` command line.

    s3g demo                                   RL policy then S3G on one task; prints RL vs S3G
    s3g run TASK --method s3g --seed 0 --out DIR [--resume] [--set s3g.kl_step=0.5]
    s3g eval DIR                               success over the test sweep, as a table
    s3g table [--tasks ...] [--seeds 3]        Table 1 and Figure 3
    s3g render DIR [--mdp K]                   a video of policy rollouts
    s3g envs                                   the task families, with a random-controller rollout
    s3g bench [NAME]                           the benchmarks in benchmarks/
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import typing

METHOD_CHOICES = ("rl", "regression", "s3g", "oracle")


class UsageError(ValueError):
    pass


# ---------------------------------------------------------------------- config overrides
def _field_type(dc, name):
    hints = typing.get_type_hints(type(dc))
    return hints[name]


def _parse_value(text: str, typ, where: str):
    origin = typing.get_origin(typ)
    if origin is typing.Union:
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if text.lower() == "none":
            return None
        typ = args[0]
        origin = typing.get_origin(typ)
    try:
        if typ is bool:
            low = text.lower()
            if low in ("true", "1", "yes"):
                return True
            if low in ("false", "0", "no"):
                return False
            raise ValueError
        if typ is int:
            return int(text)
        if typ is float:
            return float(text)
        if typ is str:
            return text
        if origin in (tuple, typing.Tuple):
            inner = typing.get_args(typ)[0]
            return tuple(_parse_value(t, inner, where) for t in text.strip("()[] ").split(",") if t.strip())
    except ValueError:
        pass
    else:
        if dataclasses.is_dataclass(typ):
            raise UsageError(f"--set {where}: is a group of settings; set one of its fields, e.g. {where}.<field>=...")
        return text
    tname = getattr(typ, "__name__", str(typ))
    raise UsageError(f"--set {where}={text}: expected a value of type {tname}")


def apply_overrides(config, overrides):
    """Apply ``key=value`` strings (dotted paths into the dataclass config), with type checks."""
    for item in overrides or ():
        if "=" not in item:
            raise UsageError(f"--set {item!r}: expected key=value, e.g. --set s3g.kl_step=0.5")
        path, text = item.split("=", 1)
        keys = path.strip().split(".")
        config = _set(config, keys, text.strip(), path)
    return config.validate() if hasattr(config, "validate") else config


def _set(dc, keys, text, where):
    names = [f.name for f in dataclasses.fields(dc)]
    if keys[0] not in names:
        raise UsageError(f"--set {where}: unknown config field {keys[0]!r}; fields: {', '.join(names)}")
    if len(keys) == 1:
        value = _parse_value(text, _field_type(dc, keys[0]), where)
        return dataclasses.replace(dc, **{keys[0]: value})
    sub = getattr(dc, keys[0])
    if not dataclasses.is_dataclass(sub):
        raise UsageError(f"--set {where}: {keys[0]!r} has no fields")
    return dataclasses.replace(dc, **{keys[0]: _set(sub, keys[1:], text, where)})


# ---------------------------------------------------------------------- commands
def _config(task: str, overrides):
    import experiments

    from s3g_jax import envs

    if task not in envs.names():
        raise UsageError(f"unknown task {task!r}; known tasks: {', '.join(envs.names())}")
    config = experiments.get(task) if task in experiments.TASKS else _registered_config(task)
    try:
        return apply_overrides(config, overrides)
    except ValueError as e:
        raise UsageError(str(e)) from None


def _registered_config(task):
    from s3g_jax import registry

    return registry.config(task)


def cmd_run(args):
    from s3g_jax import train

    config = _config(args.task, args.set)
    out = args.out or os.path.join("runs", f"{args.task}_{args.method}_seed{args.seed}")
    result = train.train(args.task, args.method, config, args.seed, out, resume=args.resume,
                         progress=not args.quiet, tensorboard=args.tensorboard, stop_after=args.stop_after)
    if os.path.exists(os.path.join(out, "eval.json")):
        print(format_eval(out))
    print(f"run directory: {out}")
    return result


def format_eval(run_dir: str) -> str:
    with open(os.path.join(run_dir, "eval.json")) as f:
        ev = json.load(f)
    with open(os.path.join(run_dir, "config.json")) as f:
        meta = json.load(f)
    lines = [f"{meta['task']} / {meta['method']} (seed {meta['seed']}): success over the test sweep",
             f"  {'MDP parameter':>14}  success"]
    for v, s in zip(ev["test_values"], ev["test"]):
        lines.append(f"  {v:>14.4g}  {100 * s:6.1f}%")
    lines.append(f"  {'mean':>14}  {100 * sum(ev['test']) / len(ev['test']):6.1f}%   "
                 f"(labeled {100 * sum(ev['labeled']) / len(ev['labeled']):.0f}%, "
                 f"unlabeled {100 * sum(ev['unlabeled']) / len(ev['unlabeled']):.0f}%)")
    return "\n".join(lines)


def cmd_eval(args):
    import jax

    from s3g_jax import evaluate, train

    path = os.path.join(args.dir, "config.json")
    if not os.path.exists(path):
        raise UsageError(f"{args.dir} is not a run directory (no config.json); pass the --out of an `s3g run`")
    with open(path) as f:
        meta = json.load(f)
    result = _restore(args.dir, meta)
    ev = evaluate.evaluate(result.task, result.policy, jax.random.PRNGKey(args.seed), args.rollouts)
    with open(os.path.join(args.dir, "eval.json"), "w") as f:
        json.dump({k: train._jsonable(v) for k, v in ev.items()}, f, indent=1)
    print(format_eval(args.dir))


def _restore(run_dir, meta):
    """The trained state of a run directory (its latest checkpoint)."""
    import experiments

    from s3g_jax import train

    config = _config_from_meta(meta)
    return train.train(meta["task"], meta["method"], config, meta["seed"], run_dir, resume=True,
                       progress=False, evaluate=False)


def _config_from_meta(meta):
    import experiments

    from s3g_jax.algo.mdgps import MDGPSConfig
    from s3g_jax.algo.s3g import IOCConfig

    base = experiments.get(meta["task"]) if meta["task"] in experiments.TASKS else _registered_config(meta["task"])
    cfg = meta["config"]

    def build(dc, values):
        kw = {}
        for f in dataclasses.fields(dc):
            v = values.get(f.name, getattr(dc, f.name))
            cur = getattr(dc, f.name)
            if dataclasses.is_dataclass(cur):
                v = build(cur, v)
            elif isinstance(cur, tuple):
                v = tuple(v)
            kw[f.name] = v
        return dataclasses.replace(dc, **kw)

    return build(base, cfg)


def cmd_table(args):
    from experiments import table1

    table1.main(tasks=args.tasks, seeds=args.seeds, out_dir=args.out, methods=args.methods, quick=args.quick)


def cmd_render(args):
    from s3g_jax import video

    path = os.path.join(args.dir, "config.json")
    if not os.path.exists(path):
        raise UsageError(f"{args.dir} is not a run directory (no config.json)")
    with open(path) as f:
        meta = json.load(f)
    result = _restore(args.dir, meta)
    out = args.output or os.path.join(args.dir, f"rollout_mdp{args.mdp}.gif")
    video.render_rollouts(result.task, result.policy, out, split=args.split, mdp=args.mdp, seed=args.seed)
    print(f"wrote {out}")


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
        for split in ("labeled", "unlabeled", "test"):
            p = task._split(split)
            k, v = next(iter(p.items()))
            print(f"  {split:9s} {k}: {np.asarray(v).round(4).tolist()}")
        if args.rollout:
            p = task.labeled()
            M = next(iter(p.values())).shape[0]
            pol = LinearGaussianPolicy(jnp.zeros((M, task.T, task.dU, task.dX)), jnp.zeros((M, task.T, task.dU)),
                                       jnp.tile(jnp.eye(task.dU) * 0.1, (M, task.T, 1, 1)))
            tr = rollout.sample(task, p, pol, jax.random.PRNGKey(0), 2, labeled=True)
            print(f"  random controller: mean true cost {float(tr.cost.sum(-1).mean()):.3g}, success "
                  f"{float(np.mean(jax.vmap(jax.vmap(task.success))(tr.x))):.2f}")


def cmd_demo(args):
    """The README's default job: the RL policy, then S3G, on one task; prints the comparison."""
    from s3g_jax import train

    config = _config(args.task, args.set)
    out = args.out or os.path.join("runs", f"demo_{args.task}")
    train.train(args.task, "s3g", config, args.seed, out, resume=args.resume, progress=not args.quiet)
    rl_dir = os.path.join(out, "rl")
    with open(os.path.join(rl_dir, "eval.json")) as f:
        rl = json.load(f)
    with open(os.path.join(out, "eval.json")) as f:
        s3g = json.load(f)
    print()
    print(f"{args.task}: success over the test sweep ({len(rl['test'])} MDPs, "
          f"{config.eval_rollouts} noisy rollouts each)")
    print(f"  {'MDP parameter':>14}  {'RL policy':>9}  {'S3G':>6}")
    for v, a, b in zip(rl["test_values"], rl["test"], s3g["test"]):
        print(f"  {v:>14.4g}  {100 * a:8.0f}%  {100 * b:5.0f}%")
    mean = lambda xs: 100 * sum(xs) / len(xs)
    print(f"  {'mean':>14}  {mean(rl['test']):8.1f}%  {mean(s3g['test']):5.1f}%")
    print(f"run directory: {out} (learning curves: {rl_dir}/learning_curve.png, {out}/learning_curve.png)")


def cmd_bench(args):
    import importlib
    import runpy

    names = ["env_throughput", "functions", "iteration", "table1", "scaling"]
    chosen = [args.name] if args.name else names
    for n in chosen:
        if n not in names:
            raise UsageError(f"unknown benchmark {n!r}; choose one of {', '.join(names)}")
        mod = f"benchmarks.{n}"
        try:
            importlib.import_module(mod)
        except ImportError as e:
            raise UsageError(f"benchmark {n!r} is not available: {e}") from None
        sys.argv = [mod] + list(args.extra or [])
        runpy.run_module(mod, run_name="__main__")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="s3g", description="Semi-supervised skill generalization (S3G) in JAX/MJX.")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp, task=True):
        if task:
            sp.add_argument("task", help="task name (s3g envs lists them)")
        sp.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
        sp.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config field, e.g. --set s3g.kl_step=0.5 --set num_demos=5")
        sp.add_argument("--quiet", action="store_true", help="no progress bar")

    sp = sub.add_parser("run", help="train one method on one task")
    common(sp)
    sp.add_argument("--method", choices=METHOD_CHOICES, default="s3g", help="which method (default s3g)")
    sp.add_argument("--out", help="run directory (default runs/TASK_METHOD_seedN)")
    sp.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
    sp.add_argument("--tensorboard", action="store_true", help="also write TensorBoard event files")
    sp.add_argument("--stop-after", type=int, help="stop after this many iterations (resume later)")
    sp.set_defaults(func=cmd_run)

    sp = sub.add_parser("demo", help="RL policy then S3G on one task; print RL vs S3G (the default job)")
    sp.add_argument("task", nargs="?", default="obstacle", help="task (default obstacle)")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config field")
    sp.add_argument("--out", help="run directory (default runs/demo_TASK)")
    sp.add_argument("--resume", action="store_true")
    sp.add_argument("--quiet", action="store_true")
    sp.set_defaults(func=cmd_demo)

    sp = sub.add_parser("eval", help="success of a trained run over its task's test sweep")
    sp.add_argument("dir", help="run directory")
    sp.add_argument("--rollouts", type=int, default=10, help="noisy rollouts per MDP (default 10)")
    sp.add_argument("--seed", type=int, default=12345)
    sp.set_defaults(func=cmd_eval)

    sp = sub.add_parser("table", help="Table 1 and Figure 3: every method on every task, several seeds")
    sp.add_argument("--tasks", nargs="*", default=None, help="tasks (default: the four of the paper)")
    sp.add_argument("--methods", nargs="*", default=None, choices=METHOD_CHOICES)
    sp.add_argument("--seeds", type=int, default=3, help="training seeds (default 3)")
    sp.add_argument("--out", default="docs/results", help="where table1.md and the figures go")
    sp.add_argument("--quick", action="store_true", help="tiny budgets (a smoke test, not the paper's numbers)")
    sp.set_defaults(func=cmd_table)

    sp = sub.add_parser("render", help="a GIF/MP4 of a trained policy's rollouts")
    sp.add_argument("dir", help="run directory")
    sp.add_argument("--mdp", type=int, default=0, help="index of the MDP in the split")
    sp.add_argument("--split", default="test", choices=("labeled", "unlabeled", "test"))
    sp.add_argument("--output", help="output file (.gif or .mp4)")
    sp.add_argument("--seed", type=int, default=0)
    sp.set_defaults(func=cmd_render)

    sp = sub.add_parser("envs", help="list the task families")
    sp.add_argument("--rollout", action="store_true", help="also roll out a random controller")
    sp.set_defaults(func=cmd_envs)

    sp = sub.add_parser("bench", help="run the benchmarks (JSON in benchmarks/results)")
    sp.add_argument("name", nargs="?", help="one benchmark (default: all)")
    sp.add_argument("extra", nargs=argparse.REMAINDER, help="arguments passed to the benchmark")
    sp.set_defaults(func=cmd_bench)
    return p


def main(argv=None) -> int:
    from s3g_jax import cache

    cache.enable()
    args = build_parser().parse_args(argv)
    from s3g_jax import train
    from s3g_jax.algo import methods

    try:
        args.func(args)
    except (UsageError, train.CheckpointError, methods.TrainingDiverged) as e:
        print(f"s3g: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # bad config values raise ValueError naming the field
        print(f"s3g: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("s3g: interrupted (resume with --resume)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
