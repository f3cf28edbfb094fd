"""The S3G reward update alone at a task's S3G sizes: log q (full vs incremental) and the Adam steps.

    python -m benchmarks.reward_update [--task cheetah_jump] [--steps 2000] [--repeats 3]
        [--no-two-pass] [--out benchmarks/results/reward_update_<task>_cpu.json]

Archives at full capacity (the S3G config's iterations x M x N samples, Ml x num_demos demos,
Ml + iterations x M proposal slots, all used), filled with random trajectories and controllers
of the task's shapes (the work does not depend on the values). Each function jitted alone:

  refresh_log_q        ioc.refresh_log_q of both archives: every proposal slot against every
                       archive slot (what each reward update did before log q was incremental);
  update_log_q         what S3G.reward_update does now: ioc.update_log_q of the samples (the M
                       newest proposals against every archive slot, every proposal against the
                       M N newest samples) and of the demos (re-evaluated under every proposal);
                       its result is checked against refresh_log_q (max |difference| printed);
  ioc_update           ioc.ioc_update, --steps Adam steps (default: the IOC config's), one network
                       pass over the demo minibatch for the loss and the monotonic regulariser;
  ioc_update_two_pass  the same steps with the former loss, which evaluated the network on the
                       demo minibatch twice (trajectory costs, then the regulariser's quadratic
                       parts), for an A/B comparison under the same load. The two agree to
                       float32 rounding step by step; over many steps Adam amplifies rounding
                       differences in near-zero gradient components (a 1-ulp change of the
                       initial weights makes the old code diverge as much), so the weights after
                       all steps are not expected to match.

Timing as ``common.timed_jit`` (median of at least --repeats runs after a warm-up; a run over
20 s is timed twice only).
"""

from __future__ import annotations

import argparse
import os
from typing import Any, Dict

import jax
import jax.numpy as jnp
import numpy as np
import optax

import experiments
from benchmarks import common
from s3g_jax import envs
from s3g_jax.reward import cost_net, ioc
from s3g_jax.types import LinearGaussianPolicy


def _two_pass_terms(params, fns, d, s, mono_weight):
    """The former ``ioc._ioc_terms``: trajectory costs, then the quadratic parts of the same demos."""
    tc = jax.vmap(fns.trajectory_cost, in_axes=(None, 0, 0))
    demo_costs = tc(params, d.obs, d.u)
    sample_costs = tc(params, s.obs, s.u)
    nll = ioc.loss(demo_costs, jnp.concatenate([demo_costs, sample_costs]), jnp.concatenate([d.log_q, s.log_q]))
    mono = ioc.monotonic_regularizer(jax.vmap(fns.quadratic_parts, in_axes=(None, 0))(params, d.obs))
    total = nll + mono_weight * mono
    return total, {"loss": total}


def _two_pass_update(params, opt_state, optimizer, fns, demos, samples, key, num_steps, bd, bs, mono_weight):
    """``ioc.ioc_update`` with :func:`_two_pass_terms`."""
    grad_fn = jax.value_and_grad(_two_pass_terms, has_aux=True)

    def step(carry, idx):
        p, o = carry
        d, s = ioc._gather(demos, idx[0]), ioc._gather(samples, idx[1])
        (_, m), g = grad_fn(p, fns, d, s, mono_weight)
        upd, o = optimizer.update(g, o, p)
        return (optax.apply_updates(p, upd), o), m

    idx = ioc.draw_minibatches(key, demos.valid, samples.valid, num_steps, bd, bs)
    (params, opt_state), m = jax.lax.scan(step, (params, opt_state), idx)
    return params, opt_state, m


def build(task_name: str):
    conf = experiments.get(task_name)
    task = envs.make(task_name)
    if task.image_shape is not None:
        raise SystemExit("vision tasks are not supported here (reward observations with image features)")
    s3g_cfg, ic = conf.s3g, conf.ioc
    Ml = int(task.labeled()[task.varying].shape[0])
    M = int(task.unlabeled()[task.varying].shape[0])
    N, T, dX, dU = s3g_cfg.num_samples, task.T, task.dX, task.dU
    Nd, cap, P = Ml * conf.num_demos, s3g_cfg.iterations * M * N, Ml + s3g_cfg.iterations * M
    rng = np.random.default_rng(0)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    A = rng.normal(size=(P, T, dU, dU)) * 0.3
    props = LinearGaussianPolicy(f32(0.1 * rng.normal(size=(P, T, dU, dX))), f32(rng.normal(size=(P, T, dU))),
                                 f32(A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(dU)))
    counts = jnp.asarray(np.r_[np.full(Ml, float(conf.num_demos)), np.full(P - Ml, float(N))], jnp.float32)

    def archive(n):
        x, u = f32(rng.normal(size=(n, T, dX))), f32(rng.normal(size=(n, T, dU)))
        return ioc.SampleArchive(x, u, x, jnp.zeros((n,)), jnp.ones((n,), bool), jnp.asarray(n, jnp.int32))

    sizes = dict(task=task_name, M=M, N=N, T=T, dX=dX, dU=dU, labeled=Ml, demos=Nd, sample_capacity=cap,
                 proposals=P, ioc_steps=ic.iterations, batch=[ic.demo_batch_size, ic.sample_batch_size])
    return conf, task, archive(cap), archive(Nd), props, counts, sizes


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="cheetah_jump")
    ap.add_argument("--steps", type=int, default=None, help="Adam steps (default: the IOC config's)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-two-pass", action="store_true", help="skip the former two-pass loss")
    ap.add_argument("--out", default=None, help="default: benchmarks/results/reward_update_<task>_cpu.json")
    args = ap.parse_args(argv)
    args.out = args.out or os.path.join(common.RESULTS_DIR, f"reward_update_{args.task}_cpu.json")
    info = common.machine_info()
    conf, task, samples, demos, props, counts, sizes = build(args.task)
    ic = conf.ioc
    M, N, P = sizes["M"], sizes["N"], sizes["proposals"]
    steps = args.steps or ic.iterations
    print(common.describe(info), flush=True)
    print(f"{args.task}: {sizes}", flush=True)
    res: Dict[str, Any] = {}

    def rec(name, t, extra=""):
        res[name] = common.strip(t)
        print(f"  {name:<20} compile {t['compile_s']:6.1f} s  run {common.fmt_s(t['run_s']):>9}  {extra}", flush=True)
        return t["out"]

    # log q: the full recomputation, and the incremental update from the previous iteration's values
    new = jnp.arange(P - M, P, dtype=jnp.int32)
    refresh = jax.jit(lambda s, d, pr, c: (ioc.refresh_log_q(s, pr, c).log_q, ioc.refresh_log_q(d, pr, c).log_q))
    prev_s, prev_d = jax.jit(refresh)(samples, demos, props, counts.at[new].set(0.0))
    samples_prev, demos_prev = samples._replace(log_q=prev_s), demos._replace(log_q=prev_d)
    full = rec("refresh_log_q", common.timed_jit(refresh, samples, demos, props, counts, repeats=args.repeats,
                                                 long_s=20.0),
               f"({P} proposals x {sizes['sample_capacity'] + sizes['demos']} trajectories)")
    update = jax.jit(lambda s, d, pr, c, nw: (ioc.update_log_q(s, pr, c, nw, M * N).log_q,
                                              ioc.update_log_q(d, pr, c, nw, d.valid.shape[0]).log_q))
    inc = rec("update_log_q", common.timed_jit(update, samples_prev, demos_prev, props, counts, new,
                                               repeats=args.repeats, long_s=20.0),
              f"({M} new proposals, {M * N} new samples, {sizes['demos']} demos)")
    diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(inc, full))
    scale = max(float(jnp.max(jnp.abs(b))) for b in full)
    res["update_vs_refresh_max_abs_diff"] = diff
    res["log_q_max_abs"] = scale
    print(f"  update_log_q vs refresh_log_q: max |difference| {diff:.3g} (max |log q| {scale:.3g})", flush=True)

    # the Adam steps, on the refreshed archives
    samples, demos = samples._replace(log_q=full[0]), demos._replace(log_q=full[1])
    module = cost_net.CostNet(wu=(ic.wu,) * task.dU, hidden=tuple(ic.hidden), feature_dim=ic.feature_dim)
    fns = cost_net.make_cost_fns(module)
    params = cost_net.init_cost(module, jax.random.PRNGKey(ic.seed), samples.obs[0, 0], samples.u[0, 0])
    opt = optax.adam(ic.learning_rate)
    batch = (ic.demo_batch_size, ic.sample_batch_size, ic.mono_weight)
    variants = [("ioc_update", ioc.ioc_update)] + ([] if args.no_two_pass else [("ioc_update_two_pass",
                                                                                  _two_pass_update)])
    outs = {}
    for name, fn in variants:
        upd = jax.jit(lambda p, o, d, s, k, fn=fn: (lambda r: (r[0], r[2]["loss"]))(
            fn(p, o, opt, fns, d, s, k, steps, *batch)))
        outs[name] = rec(name, common.timed_jit(upd, params, opt.init(params), demos, samples, jax.random.PRNGKey(4),
                                                repeats=args.repeats, long_s=20.0), f"({steps} steps)")
        res[name]["per_step_s"] = res[name]["run_s"] / steps
    if len(outs) == 2:
        (p1, l1), (p2, l2) = outs["ioc_update"], outs["ioc_update_two_pass"]
        l1, l2 = np.asarray(l1, np.float64), np.asarray(l2, np.float64)
        first = float(abs(l1[0] - l2[0]) / abs(l2[0]))
        rel = max(float(jnp.max(jnp.abs(x - y)) / (jnp.max(jnp.abs(y)) + 1e-12))
                  for x, y in zip(jax.tree.leaves(p1), jax.tree.leaves(p2)))
        res["one_vs_two_pass"] = {"first_loss_rel_diff": first, "loss_max_rel_diff": float(np.max(np.abs(l1 - l2) / np.abs(l2))),
                                  "final_params_max_rel_diff": rel}
        # Adam turns float32 rounding differences in near-zero gradient components into
        # weight differences that grow with the steps (a 1-ulp change of the initial weights
        # does the same): only the first loss is a like-for-like comparison.
        print(f"  one pass vs two passes: first loss relative difference {first:.2g}; over {steps} steps "
              f"losses {res['one_vs_two_pass']['loss_max_rel_diff']:.2g}, final weights {rel:.2g} "
              "(Adam amplifies rounding)", flush=True)
    doc = {"settings": {**vars(args), "steps": steps}, "sizes": sizes, "results": res,
           "machine": common.finish_info(info)}
    print("wrote", common.write_json(args.out, doc))
    return doc


if __name__ == "__main__":
    main()
