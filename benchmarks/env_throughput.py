"""Environment throughput: MJX against the native MuJoCo backend and mujoco.rollout.

    python -m benchmarks.env_throughput [--tasks reacher_mass ...|all] [--sizes 1 64 1024 4096]
        [--steps 20] [--budget 0] [--chunk 256 ...] [--threads 1 2] [--repeats 3]
        [--out benchmarks/results/env_throughput_cpu.json] [--no-readme]

For each task and number of MDPs N (one MDP per simulation, the parameters of the
task's test sweep cycled to N), K control steps are timed for:

  mjx            jax.jit of a lax.scan over K control steps of jax.vmap(task.step) over
                 all N MDPs at once;
  mjx_chunkC     the same with the N MDPs split into chunks of C (lax.map over
                 chunks, each a vmap of C MDPs scanned over the K steps), for N > C;
  native_tT      jax.jit of a lax.scan over K calls of native_step (mujoco.batch on
                 T threads through jax.pure_callback);
  rollout_tT     mujoco.rollout.rollout of the base model (no per-MDP parameters),
                 open loop, K x substeps simulator steps, on T threads.

The mjx and native runs are closed loop: u = G x + noise_t with a fixed random gain
G and precomputed noise, computed in JAX at every control step from the task's
state vector x. Rates are given both as control steps per second (N K / time) and
as simulator steps per second (N K substeps / time). ``run_s`` is the median of
timed calls after the first (at least ``--repeats``, more until they add up to a
second); ``compile_s`` is the first call's time minus that median (tracing,
compilation and first-call setup).

K is the same for every N by default (--steps 20: one second of simulated time for
the reacher, long enough for the arm to reach its joint limits, so the constraint
solver does real work). A short K at large N would flatter MJX: its batched solver
does the most iterations any MDP of the batch needs. --budget B > 0 caps N K at B
(at least 2 steps) for quick runs. The defaults take about 6 minutes on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Dict, List

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from benchmarks.common import finish_info, machine_info, machine_line, timed, update_readme, write_json
from s3g_jax.envs.native import model_fields, native_reset, native_step

DEFAULT_OUT = os.path.join("benchmarks", "results", "env_throughput_cpu.json")


# ---------------------------------------------------------------------- tasks
def task_names() -> List[str]:
    try:
        from s3g_jax.envs import names

        return list(names())
    except ImportError:
        return ["reacher_mass", "reacher_vision"]


def make_task(name: str):
    """A registered task; ``NAME@untuned`` gives the model with MuJoCo's default solver settings
    (and, for obstacle and cheetah, all-pairs collision), for the before/after comparison of the
    MJX tuning: the registered factory called with ``tuned=False``; ``NAME@iterative`` the tuned
    model stepped with MJX's iterative constraint solver instead of the exact joint-limit solve
    (``exact_limits=False``; the reachers); ``NAME@convex`` the tuned model colliding capsules with
    boxes through MJX's general convex routine instead of its planar closed form
    (``planar_walls=False``; the cheetah); ``NAME@dense`` the tuned model with the dense constraint
    Jacobian instead of the sparse one (for an accelerator: the sparse one is the CPU's choice)."""
    import dataclasses

    from s3g_jax import envs

    base, _, variant = name.partition("@")
    if not variant:
        return envs.make(name)
    if variant == "iterative":
        return dataclasses.replace(envs.make(base), name=name, exact_limits=False)
    if variant == "convex":
        return dataclasses.replace(envs.make(base), name=name, planar_walls=False)
    if variant == "dense":
        task = envs.make(base)
        if 'jacobian="sparse"' not in task.xml:
            raise ValueError(f"task {name!r}: {base}'s model does not set jacobian=\"sparse\"")
        return dataclasses.replace(task, name=name, xml=task.xml.replace('jacobian="sparse"', 'jacobian="dense"'))
    if variant != "untuned":
        raise ValueError(f"task {name!r}: the variants are NAME@untuned, NAME@iterative, NAME@convex and NAME@dense")
    return dataclasses.replace(envs.factory(base)(tuned=False), name=name)


def cycled_params(task, n: int) -> Dict[str, jax.Array]:
    """n MDPs: the test sweep's parameters, cycled."""
    sweep = task.test_sweep()
    m = int(jax.tree_util.tree_leaves(sweep)[0].shape[0])
    idx = np.arange(n) % m
    return {k: jnp.asarray(np.asarray(v)[idx]) for k, v in sweep.items()}


def controller(task, key):
    """Fixed random gain G [dU, dX] of the closed-loop controller u = G x + noise."""
    return 0.01 * jax.random.normal(key, (task.dU, task.dX), jnp.float32)


def mjx_fn(task, chunk=None):
    """jit(params, state0, gain, noise [K, N, dU]) -> final x [N, dX]."""

    def scan(params, state, gain, noise):
        def body(st, e):
            x = jax.vmap(task.state_vector)(st)
            u = x @ gain.T + e
            return jax.vmap(task.step)(params, st, u), None

        st, _ = jax.lax.scan(body, state, noise)
        return jax.vmap(task.state_vector)(st)

    if chunk is None:
        return jax.jit(scan)

    def chunked(params, state, gain, noise):
        n = noise.shape[1]
        c = n // chunk
        split = lambda a: a.reshape((c, chunk) + a.shape[1:])
        xs = (jax.tree_util.tree_map(split, params), jax.tree_util.tree_map(split, state),
              jnp.swapaxes(noise.reshape(noise.shape[0], c, chunk, -1), 0, 1))
        out = jax.lax.map(lambda a: scan(a[0], a[1], gain, a[2]), xs)
        return out.reshape((n,) + out.shape[2:])

    return jax.jit(chunked)


def native_fn(task, nthread: int):
    """jit(params, (qpos, qvel, sensordata) at the reset, gain, noise [K, N, dU]) -> final x [N, dX];
    the reset is computed outside the timed call, as for MJX."""
    def run(params, state, gain, noise):
        fields = model_fields(task, params)  # as the samplers do: once per rollout

        def body(c, e):
            q, v, s = c
            x = jax.vmap(task.features)(q, v, s)
            u = x @ gain.T + e
            return native_step(task, params, q, v, u, nthread=nthread, fields=fields), None

        (q, v, s), _ = jax.lax.scan(body, state, noise)
        return jax.vmap(task.features)(q, v, s)

    return jax.jit(run)


def record(task, backend, variant, n, k, t, **extra):
    sub = task.substeps
    r = {
        "task": task.name, "backend": backend, "variant": variant, "N": n, "K": k,
        "substeps": sub, "control_steps": n * k, "sim_steps": n * k * sub,
        "compile_s": round(t["compile_s"], 4), "run_s": t["run_s"], "runs_s": t["runs_s"],
        "first_s": t["first_s"],
        "control_steps_per_s": n * k / t["run_s"], "sim_steps_per_s": n * k * sub / t["run_s"],
    }
    r.update(extra)
    return r


def bench_task(task, sizes, steps, budget, chunks, threads, repeats, skip, log) -> List[Dict]:
    from mujoco import rollout as mj_rollout

    out = []
    key = jax.random.PRNGKey(0)
    gain = controller(task, key)
    reset = jax.jit(jax.vmap(task.reset, in_axes=(0, None)))
    mjx_full = mjx_fn(task)
    mjx_chunk = {c: mjx_fn(task, c) for c in chunks}
    natives = {t: native_fn(task, t) for t in threads}
    m = task.mj_model
    for n in sizes:
        k = int(max(2, min(steps, budget // n))) if budget else int(steps)
        params = cycled_params(task, n)
        noise = jax.random.normal(jax.random.fold_in(key, n), (k, n, task.dU), jnp.float32)
        state0 = jax.block_until_ready(reset(params, key))

        def add(r):
            out.append(r)
            log(f"  {r['task']:<16} {r['variant']:<14} N={n:<5} K={k:<3} compile {r['compile_s']:7.2f} s  "
                f"run {r['run_s']:8.4f} s  {r['control_steps_per_s']:12.0f} ctrl/s  {r['sim_steps_per_s']:12.0f} sim/s")

        if "mjx" not in skip:
            t = timed(lambda: mjx_full(params, state0, gain, noise), repeats)
            add(record(task, "mjx", "mjx", n, k, t, chunk=None))
            for c in chunks:
                if n > c and n % c == 0:
                    t = timed(lambda: mjx_chunk[c](params, state0, gain, noise), repeats)
                    add(record(task, "mjx", f"mjx_chunk{c}", n, k, t, chunk=c))
        if "native" not in skip:
            for th in threads:
                f = natives[th]
                s0 = jax.block_until_ready(jax.jit(lambda p: native_reset(task, p, nthread=th))(params))
                t = timed(lambda: f(params, s0, gain, noise), repeats)
                add(record(task, "native", f"native_t{th}", n, k, t, nthread=th))
        if "rollout" not in skip:
            d = mujoco.MjData(m)
            d.qpos[:] = task.qpos0
            d.qvel[:] = task.qvel0
            mujoco.mj_forward(m, d)
            spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
            s0 = np.empty(mujoco.mj_stateSize(m, spec))
            mujoco.mj_getState(m, d, s0, spec)
            s0 = np.tile(s0, (n, 1))
            ctrl = np.repeat(np.asarray(noise, np.float64).transpose(1, 0, 2), task.substeps, axis=1)
            for th in threads:
                datas = [mujoco.MjData(m) for _ in range(th)]
                t = timed(lambda: mj_rollout.rollout(m, datas, s0, ctrl), repeats)
                add(record(task, "rollout", f"rollout_t{th}", n, k, t, nthread=th, open_loop=True))
    return out


# ---------------------------------------------------------------------- report
def markdown(results: List[Dict]) -> str:
    sizes = sorted({r["N"] for r in results})
    lines = []
    for task in dict.fromkeys(r["task"] for r in results):
        rs = [r for r in results if r["task"] == task]
        sub = rs[0]["substeps"]
        lines.append(f"\n### {task}: control steps / s (simulator steps / s = x {sub})\n")
        lines.append("| backend | " + " | ".join(f"N={n}" for n in sizes) + " | compile s (max) |")
        lines.append("|---|" + "---:|" * (len(sizes) + 1))
        def order(v):
            kind = next(p for p in ("mjx_", "mjx", "native", "rollout") if v.startswith(p))
            digits = "".join(ch for ch in v if ch.isdigit())
            return (["mjx", "mjx_", "native", "rollout"].index(kind), int(digits or 0))

        for variant in sorted(dict.fromkeys(r["variant"] for r in rs), key=order):
            row = {r["N"]: r for r in rs if r["variant"] == variant}
            cells = [f"{row[n]['control_steps_per_s']:,.0f}" if n in row else "" for n in sizes]
            comp = max(r["compile_s"] for r in row.values())
            lines.append(f"| {variant} | " + " | ".join(cells) + f" | {comp:.1f} |")
        ks = {n: r["K"] for r in rs for n in [r["N"]]}
        lines.append("\nK (control steps timed) per N: " + ", ".join(f"{n}: {ks[n]}" for n in sizes if n in ks))
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["reacher_mass"], help="task names, or 'all'")
    ap.add_argument("--sizes", nargs="+", type=int, default=[1, 64, 1024, 4096])
    ap.add_argument("--steps", type=int, default=20, help="control steps K per timed call")
    ap.add_argument("--budget", type=int, default=0, help="if > 0, cap on N x K per timed call")
    ap.add_argument("--chunk", nargs="+", type=int, default=[256],
                    help="MJX chunk sizes tried for N > chunk (0: none)")
    ap.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip", nargs="*", default=[], choices=["mjx", "native", "rollout"])
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--no-readme", action="store_true", help="do not update benchmarks/README.md")
    args = ap.parse_args(argv)

    names = task_names() if args.tasks == ["all"] else args.tasks
    info = machine_info()
    print(f"# env throughput on {info['cpu_model']} ({info['usable_cores']} usable cores), "
          f"jax {info['jax']} ({info['default_backend']}), mujoco {info['mujoco']}, mjx {info['mujoco_mjx']}")
    t_all = time.perf_counter()
    results = []
    for name in names:
        task = make_task(name)
        print(f"{name}: substeps {task.substeps}, timestep {task.mj_model.opt.timestep}", flush=True)
        results += bench_task(task, args.sizes, args.steps, args.budget, [c for c in args.chunk if c > 0],
                              args.threads, args.repeats, set(args.skip), lambda s: print(s, flush=True))
    total = time.perf_counter() - t_all
    finish_info(info)
    table = markdown(results)
    print(table)
    doc = {
        "machine": info,
        "settings": {k: v for k, v in vars(args).items() if k not in ("out", "no_readme")},
        "units": {
            "control_steps_per_s": "MDP control steps per second (N K / run_s)",
            "sim_steps_per_s": "simulator steps per second (N K substeps / run_s)",
            "run_s": "median wall time of one call after the first",
            "compile_s": "first call minus run_s (trace, compile, first-call setup)",
        },
        "notes": [
            "mjx and native are closed loop (u = G x + noise computed in JAX every control step);",
            "rollout is open loop on the base model (no per-MDP parameters).",
        ],
        "total_s": total,
        "results": results,
        "markdown": table,
    }
    write_json(args.out, doc)
    if not args.no_readme:
        update_readme("env_throughput", readme_section(doc), title="Environment throughput")
    print(f"\nwrote {args.out} ({total:.0f} s)")


def readme_section(doc: Dict) -> str:
    """The README text of a result document (its tables and the machine line)."""
    return doc["markdown"].strip() + "\n\n" + machine_line(doc["machine"])


if __name__ == "__main__":
    main()
