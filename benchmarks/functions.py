"""Each pure function of an iteration alone, at each task's sizes, against the sequential NumPy original.

    python -m benchmarks.functions [--tasks reacher_mass cheetah_jump ...|all] [--repeats 3]
        [--ioc-steps 1000] [--no-numpy] [--sample-backend native|mjx]
        [--out benchmarks/results/functions_cpu.json] [--no-readme]

Cases (M conditions x N samples x T steps): every task at its RL config's sizes (the labeled
MDPs, ``experiments.get(task).rl``); reacher_mass also at its S3G sizes (6 unlabeled x 10). The
inputs are real: trajectories of the initial LG controllers (sampled with the native backend by
default, which compiles fast; the physics is the same), a dynamics prior whose buffer is already
full (the steady state), the task's true cost, and a policy network distilled from the initial
controllers (the timed S-step's output).

JAX functions, each ``jax.jit`` of a ``jax.vmap`` over the M conditions where MDGPS vmaps it:

  gmm          dynamics.update_prior (MDGPS.update_prior), warm start, full buffer (EM over all buffered points: the config's
               number of iterations, or at most that many with ``dyn_em_early_stop=True``, the
               reference's stopping rule);
  dynamics     dynamics.fit with that prior;
  quadratize   quadratize.expand_with_values of the true cost;
  linearize    the network's Jacobian linearisation (MDGPS.linearize; MDGPS mode only);
  cstep        lqg.solve_with_info (the eta dual search), reference = the linearisation (MDGPS) or the
               initial controller (trajectory-only mode);
  distill      MDGPS.s_step: the config's S-step updates (1000) on all M N T rows;
  ioc_update   ioc.ioc_update, --ioc-steps Adam steps on S3G-shaped archives (full capacity:
               iterations x M x N samples, the demos, batches of the task's IOC config);
  refresh_log_q  ioc.refresh_log_q of both archives under the full proposal archive (the full
               recomputation; the S3G reward update now updates log q incrementally, timed by
               ``benchmarks.reward_update``).

NumPy baselines (float64, ``benchmarks.numpy_reference``, a Python loop over conditions):

  gmm          DynamicsPriorGMM.update (EM from the previous mixture, the original's early stop,
               at most the same number of iterations; the same cluster count and buffer);
  dynamics     fit_dynamics with that prior;
  linearize    the original's policy linearisation: the network's forward pass (NumPy), a fresh
               policy-prior GMM on [x, pi(x)] (fit_policy_prior) and the per-step NIW fit
               (linearize_policy);
  cstep        solve_conditions (the original dual search, same bound, eta start, bracket).

"MDGPS NumPy parts" = gmm + dynamics + linearize + cstep medians summed (the parts of an MDGPS
iteration the original ran in NumPy); also "fused": the same four parts under one jit. Targets:
20x faster than NumPy, and reacher_mass 4 conditions < 30 ms, cheetah_jump < 170 ms.

Timing: ``compile_s`` is the ahead-of-time lower + compile of the jitted function; ``run_s`` the
median of at least --repeats calls of the compiled executable after an untimed warm-up (more until
they add up to 1 s, at most 20). NumPy: median of at least --repeats calls (at most 30 s of calls)
after an untimed first call, with single-threaded BLAS (OPENBLAS_NUM_THREADS=1 unless set). The defaults
take about 8 minutes on a 2-core CPU.
"""

from __future__ import annotations

import os

# The NumPy baseline runs single-threaded BLAS, as a sequential implementation of tiny matrices should:
# multi-threaded OpenBLAS on a loaded 2-core machine made these calls 10 to 25 times slower (set before
# NumPy is imported; an explicit OPENBLAS_NUM_THREADS in the environment wins).
for _v in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import copy
import dataclasses
import time
from typing import Any, Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

import experiments
from benchmarks import common
from benchmarks import numpy_reference as npref
from s3g_jax import envs, rollout
from s3g_jax.algo import mdgps
from s3g_jax.control import lqg, quadratize
from s3g_jax.policy import networks
from s3g_jax.reward import cost_net, ioc
from s3g_jax.types import LinearDynamics, LinearGaussianPolicy, QuadraticCost, Trajectories

DEFAULT_OUT = os.path.join(common.RESULTS_DIR, "functions_cpu.json")
DEFAULT_TASKS = ("reacher_mass", "cheetah_jump")
TARGETS = {  # (task, M, N): absolute target of the NumPy parts' JAX time, seconds
    ("reacher_mass", 4, 5): 0.030,
    ("cheetah_jump", 1, 20): 0.170,
}
TARGET_RATIO = 20.0
PARTS = ("gmm", "dynamics", "linearize", "cstep")


# ---------------------------------------------------------------------- cases
@dataclasses.dataclass
class Case:
    task: str
    part: str  # "rl" or "s3g": which config part sets M, N and the settings
    M: int
    N: int
    cfg: mdgps.MDGPSConfig
    params: Dict[str, jax.Array]
    ioc: bool  # also time the reward update at S3G sizes

    @property
    def label(self) -> str:
        return f"{self.M}x{self.N}"


def tile_params(params: Dict[str, jax.Array], m: int) -> Dict[str, jax.Array]:
    """m MDPs: the rows of ``params`` cycled."""
    n = int(jax.tree_util.tree_leaves(params)[0].shape[0])
    idx = np.arange(m) % n
    return {k: jnp.asarray(np.asarray(v)[idx]) for k, v in params.items()}


def cases_for(task_name: str) -> List[Case]:
    task = envs.make(task_name)
    conf = experiments.get(task_name)
    rl = Case(task_name, "rl", int(task.labeled()[task.varying].shape[0]), conf.rl.num_samples, conf.rl,
              task.labeled(), ioc=False)
    s3g = Case(task_name, "s3g", int(task.unlabeled()[task.varying].shape[0]), conf.s3g.num_samples, conf.s3g,
               task.unlabeled(), ioc=True)
    if (rl.M, rl.N) == (s3g.M, s3g.N):
        rl.ioc = True  # one case covers both sizes
        return [rl]
    return [rl, s3g]


# ---------------------------------------------------------------------- inputs
def f64(a) -> np.ndarray:
    return np.asarray(a, np.float64)


def np_policy_mean(policy: networks.PolicyParams, obs: np.ndarray) -> np.ndarray:
    """The MLP policy's mean in NumPy (normaliser, ReLU layers, linear output). obs [..., dO]."""
    net = jax.tree.map(f64, policy.net)["params"]
    h = obs * f64(policy.obs_norm.scale) + f64(policy.obs_norm.bias)
    i = 0
    while f"hidden_{i}" in net:
        h = np.maximum(h @ net[f"hidden_{i}"]["kernel"] + net[f"hidden_{i}"]["bias"], 0.0)
        i += 1
    return h @ net["out"]["kernel"] + net["out"]["bias"]


def build_inputs(case: Case, key, sample_backend: str, em_early_stop: Optional[bool] = None,
                 em_standardize: bool = False, em_conditions: Optional[str] = None,
                 em_all_dims: bool = False) -> Dict[str, Any]:
    """Trajectories, a full-buffer prior, the cost model, a distilled network: the steady-state inputs.
    em_early_stop: None keeps the task config's ``dyn_em_early_stop``, True / False set it;
    em_standardize: switch that EM option on (``MDGPSConfig.dyn_em_standardize``);
    em_conditions: None keeps the config's ``dyn_em_conditions``, else sets it;
    em_all_dims: the mixture over every dimension, the task's fixed ones included
    (``MDGPSConfig.dyn_drop_fixed_dims`` off)."""
    task = envs.make(case.task)
    cfg = dataclasses.replace(case.cfg, num_samples=case.N, backend=sample_backend,
                              dyn_em_early_stop=(case.cfg.dyn_em_early_stop if em_early_stop is None
                                                 else em_early_stop),
                              dyn_em_standardize=case.cfg.dyn_em_standardize or em_standardize,
                              dyn_em_conditions=em_conditions or case.cfg.dyn_em_conditions,
                              dyn_drop_fixed_dims=case.cfg.dyn_drop_fixed_dims and not em_all_dims)
    algo = mdgps.MDGPS(task, case.params, cfg)
    state = algo.init(key)
    cap = cfg.dyn_max_samples
    init_traj = state.traj
    sampler = jax.jit(lambda p, k: rollout.sample(task, case.params, p, k, cap + case.N, labeled=False,
                                                  smooth_noise=cfg.smooth_noise, noise_sigma=cfg.noise_sigma,
                                                  backend=sample_backend))
    t0 = time.perf_counter()
    traj_all = jax.block_until_ready(sampler(init_traj, jax.random.fold_in(key, 1)))
    t_sample = time.perf_counter() - t0
    sl = lambda a, s: jax.tree.map(lambda v: v[:, s], a)
    prev = Trajectories(sl(traj_all.x, slice(0, cap)), sl(traj_all.u, slice(0, cap)), None, None)
    new = Trajectories(traj_all.x[:, cap:], traj_all.u[:, cap:],
                       jax.tree.map(lambda v: v[:, cap:], traj_all.obs), None)
    K = algo.num_clusters
    keys = jax.random.split(jax.random.fold_in(key, 2), case.M)
    fresh = jax.jit(lambda k, x, u: algo.update_priors(None, k, x, u))
    prior0 = jax.block_until_ready(fresh(keys, prev.x, prev.u))
    return dict(task=task, cfg=cfg, algo=algo, state=state, init_traj=init_traj, prev=prev, new=new,
                prior0=prior0, keys=keys, K=K, cap=cap, sample_s=t_sample)


# ---------------------------------------------------------------------- one case
def run_case(case: Case, args, log) -> Dict[str, Any]:
    key = jax.random.PRNGKey(0)
    inp = build_inputs(case, key, args.sample_backend, args.em_early_stop, args.em_standardize, args.em_conditions,
                       args.em_all_dims)
    task, cfg, algo, new = inp["task"], inp["cfg"], inp["algo"], inp["new"]
    K, cap, M, N, T = inp["K"], inp["cap"], case.M, case.N, task.T
    rows: List[Dict[str, Any]] = []
    tj = lambda f, *a: common.timed_jit(f, *a, repeats=args.repeats)
    tn = lambda f, setup=None: common.timed(f, repeats=args.repeats, min_total_s=1.0, max_runs=20,
                                            max_total_s=30.0, setup=setup)

    def add(name, jt, nt=None, **extra):
        r = {"task": case.task, "case": case.part, "M": M, "N": N, "T": T, "dX": task.dX, "dU": task.dU,
             "function": name, "jax": common.strip(jt) if jt else None, "numpy": nt}
        if jt and nt:
            r["numpy_over_jax"] = nt["run_s"] / jt["run_s"]
        r.update(extra)
        rows.append(r)
        ratio = f"  NumPy {common.fmt_s(nt['run_s']):>9}  x{r['numpy_over_jax']:.1f}" if jt and nt else ""
        jtxt = f"compile {jt['compile_s']:6.1f} s  run {common.fmt_s(jt['run_s']):>9}" if jt else "(no JAX)"
        log(f"  {case.task:<14} {case.part:<4} {case.label:<6} {name:<14} {jtxt}{ratio}")

    np_on = not args.no_numpy
    new_np_x, new_np_u = f64(new.x), f64(new.u)
    prev_np_x, prev_np_u = f64(inp["prev"].x), f64(inp["prev"].u)

    # -- gmm: warm EM on a full buffer
    gmm_fn = jax.jit(algo.update_priors)
    jt = tj(gmm_fn, inp["prior0"], inp["keys"], new.x, new.u)
    prior1 = jt["out"]
    nt, np_priors, em_iters_np = None, None, None
    if np_on:
        base = []
        for m in range(M):
            p = npref.DynamicsPriorGMM(max_samples=cap + 1, max_clusters=cfg.dyn_max_clusters,
                                       min_samples_per_cluster=cfg.dyn_min_samples_per_cluster,
                                       max_iters=cfg.dyn_em_iters, rng=np.random.default_rng(m))
            p.update(prev_np_x[m], prev_np_u[m], num_clusters_override=K)
            base.append(p)

        def np_gmm(priors):
            for m, p in enumerate(priors):
                p.update(new_np_x[m], new_np_u[m], num_clusters_override=K)
            return priors

        nt = tn(np_gmm, setup=lambda: copy.deepcopy(base))
        np_priors = np_gmm(copy.deepcopy(base))
        em_iters_np = []
        for m, p in enumerate(base):  # EM iterations the early stop let the original run
            q = copy.deepcopy(p)
            pts = np.concatenate([q.X, new_np_x[m]])[-cap:], np.concatenate([q.U, new_np_u[m]])[-cap:]
            P = np.concatenate([pts[0][:, :-1], pts[1][:, :-1], pts[0][:, 1:]], axis=2).reshape(-1, q.X.shape[2] * 2 + q.U.shape[2])
            em_iters_np.append(len(npref.gmm_update(P, q.gmm, cfg.dyn_em_iters)[1]))
    d_all = 2 * task.dX + task.dU
    add("gmm", jt, nt, clusters=K, buffer=cap, points=cap * (T - 1), dims=d_all - 2 * len(algo.fixed_dims),
        dims_all=d_all,
        em_iters_jax=(f"<= {cfg.dyn_em_iters}" if cfg.dyn_em_early_stop else cfg.dyn_em_iters),
        em_iters_numpy=em_iters_np)

    # -- dynamics fit
    dyn_fn = jax.jit(algo.fit_dynamics)
    jt = tj(dyn_fn, new.x, new.u, prior1)
    dynamics = jt["out"]
    nt = None
    if np_on:
        nt = tn(lambda: [npref.fit_dynamics(new_np_x[m], new_np_u[m], np_priors[m], cfg.dyn_regularization)
                         for m in range(M)])
    add("dynamics", jt, nt)

    # -- quadratize the true cost
    quad_fn = jax.jit(lambda traj: algo.quadratize(traj, None, algo.context(traj, None)))
    traj_new = Trajectories(new.x, new.u, new.obs, None)
    jt = tj(quad_fn, traj_new)
    quad = jt["out"][0]
    add("quadratize", jt, None)

    # -- S-step (distill the initial controllers; its output is the network linearised below)
    policy, policy_var = inp["state"].policy, inp["state"].policy_var
    lin = None
    if algo.uses_net:
        norm = networks.fit_obs_normalizer(jnp.reshape(new.obs if not isinstance(new.obs, dict) else new.obs["state"],
                                                       (-1, task.dO if task.image_shape is None else 10)))
        policy = policy._replace(obs_norm=norm)
        opt_state = algo.optimizer.init(policy)
        s_fn = jax.jit(lambda pol, opt, lg, traj, k: algo.s_step(pol, opt, lg, traj, k))
        jt = tj(s_fn, policy, opt_state, inp["init_traj"], traj_new, jax.random.PRNGKey(3))
        policy, _, policy_var, _ = jt["out"]
        add("distill", jt, None, steps=cfg.policy_iterations, rows=M * N * T, batch=cfg.policy_batch_size)

        # -- linearise the network
        lin_fn = jax.jit(lambda pol, var, traj: algo.linearize(pol, var, traj))
        jt = tj(lin_fn, policy, policy_var, traj_new)
        lin = jt["out"]
        nt = None
        if np_on and task.image_shape is None and task.obs_fn is None:
            pvar = f64(policy_var)
            obs_np = f64(new.obs)

            def np_lin():
                out = []
                for m in range(M):
                    mu = np_policy_mean(policy, obs_np[m])
                    g = npref.fit_policy_prior(new_np_x[m], mu, np.random.default_rng(m))
                    out.append(npref.linearize_policy(new_np_x[m], mu, pvar, g))
                return out

            nt = tn(np_lin)
        add("linearize", jt, nt, method=cfg.linearization,
            numpy_method="network forward + policy-prior GMM + per-step NIW fit")
    else:
        add("linearize", None, None, note="trajectory-only mode: no network, the KL reference is the previous controller")

    # -- C-step
    reference = lin if lin is not None else inp["init_traj"]
    bound = jnp.full((M,), task.T * cfg.kl_step, jnp.float32)
    eta0 = jnp.ones((M,), jnp.float32)
    c_fn = jax.jit(jax.vmap(lambda d, q, r, b, e: lqg.solve_with_info(d, q, r, b, e, cfg.entropy_weight,
                                                                      cfg.min_eta, cfg.max_eta)))
    jt = tj(c_fn, dynamics, quad, reference, bound, eta0)
    _, eta_j, kl_j, info_j = jt["out"]
    nt, np_info = None, None
    if np_on:
        dl = [tuple(f64(a[m]) for a in dynamics) for m in range(M)]
        cl = [tuple(f64(a[m]) for a in quad) for m in range(M)]
        rl = [tuple(f64(a[m]) for a in reference) for m in range(M)]

        def np_c():
            return npref.solve_conditions(dl, cl, rl, [task.T * cfg.kl_step] * M, [1.0] * M,
                                          cfg.entropy_weight, min_eta=cfg.min_eta, max_eta=cfg.max_eta)

        try:
            nt = tn(np_c)
            res = np_c()
            np_info = {"rounds": [r[3] for r in res], "eta": [float(r[1]) for r in res],
                       "kl": [float(r[2]) for r in res]}
        except npref.NotPositiveDefinite as e:
            np_info = {"error": str(e)}
    add("cstep", jt, nt, kl_bound=task.T * cfg.kl_step,
        jax_info={"rounds": np.asarray(info_j["rounds"]).tolist(), "eta": np.asarray(eta_j).tolist(),
                  "kl": np.asarray(kl_j).tolist(), "converged": np.asarray(info_j["converged"]).tolist()},
        numpy_info=np_info)

    # -- the NumPy parts, summed, and the same four parts under one jit
    by = {r["function"]: r for r in rows}
    present = [p for p in PARTS if by[p]["jax"] is not None]
    jax_sum = sum(by[p]["jax"]["run_s"] for p in present)
    np_sum = sum(by[p]["numpy"]["run_s"] for p in present) if np_on and all(by[p]["numpy"] for p in present) else None

    def fused(prior, keys, x, u, obs, pol, var, ref_init, quad_, bound_, eta_):
        pr = algo.update_priors(prior, keys, x, u)
        dyn = algo.fit_dynamics(x, u, pr)
        ref = algo.linearize(pol, var, Trajectories(x, u, obs, None)) if algo.uses_net else ref_init
        return jax.vmap(lambda d, q, r, b, e: lqg.solve_with_info(d, q, r, b, e, cfg.entropy_weight, cfg.min_eta,
                                                                  cfg.max_eta))(dyn, quad_, ref, bound_, eta_)

    jf = tj(jax.jit(fused), inp["prior0"], inp["keys"], new.x, new.u, new.obs, policy, policy_var,
            inp["init_traj"], quad, bound, eta0)
    target_s = TARGETS.get((case.task, M, N))
    parts = {
        "task": case.task, "case": case.part, "M": M, "N": N, "T": T, "parts": present,
        "jax_sum_s": jax_sum, "jax_fused": common.strip(jf), "numpy_sum_s": np_sum,
        "numpy_over_jax": (np_sum / jax_sum) if np_sum else None,
        "target_ratio": TARGET_RATIO, "target_s": target_s,
    }
    parts["ratio_met"] = None if np_sum is None else bool(parts["numpy_over_jax"] >= TARGET_RATIO)
    parts["abs_met"] = None if target_s is None else bool(jax_sum < target_s)
    log(f"  {case.task:<14} {case.part:<4} {case.label:<6} {'NumPy parts':<14} JAX sum {common.fmt_s(jax_sum)}"
        f" (fused {common.fmt_s(jf['run_s'])}, compile {jf['compile_s']:.1f} s)"
        + (f"  NumPy {common.fmt_s(np_sum)}  x{parts['numpy_over_jax']:.1f}" if np_sum else ""))

    # -- reward update at S3G sizes
    if case.ioc:
        rows += ioc_rows(case, inp, traj_new, args, log)
    return {"rows": rows, "parts": parts, "input_sampling_s": inp["sample_s"]}


def ioc_rows(case: Case, inp, traj_new, args, log) -> List[Dict[str, Any]]:
    """ioc_update and refresh_log_q on S3G-shaped, full archives."""
    task, conf = inp["task"], experiments.get(case.task)
    s3g_cfg, ic = conf.s3g, conf.ioc
    Ml = int(task.labeled()[task.varying].shape[0])
    Mu = int(task.unlabeled()[task.varying].shape[0])
    Nd = Ml * conf.num_demos
    cap = s3g_cfg.iterations * Mu * s3g_cfg.num_samples
    P = Ml + s3g_cfg.iterations * Mu
    flat_x = traj_new.x.reshape((-1,) + traj_new.x.shape[2:])
    flat_u = traj_new.u.reshape((-1,) + traj_new.u.shape[2:])
    take = lambda a, n: jnp.asarray(np.resize(np.asarray(a), (n,) + a.shape[1:]))
    if task.image_shape is None:
        obs_of = lambda x: x
    else:  # reward observation: robot state + 30 image features
        obs_of = lambda x: jnp.concatenate([x[..., :10], jnp.zeros(x.shape[:-1] + (30,))], axis=-1)
    sx, su = take(flat_x, cap), take(flat_u, cap)
    dx, du = take(flat_x, Nd), take(flat_u, Nd)
    samples = ioc.SampleArchive(obs_of(sx), su, sx, jnp.zeros((cap,)), jnp.ones((cap,), bool),
                                jnp.asarray(cap, jnp.int32))
    demos = ioc.SampleArchive(obs_of(dx), du, dx, jnp.zeros((Nd,)), jnp.ones((Nd,), bool),
                              jnp.asarray(Nd, jnp.int32))
    props = jax.tree.map(lambda a: take(a, P), inp["init_traj"])
    counts = jnp.full((P,), float(s3g_cfg.num_samples))
    module = cost_net.CostNet(wu=(ic.wu,) * task.dU, hidden=tuple(ic.hidden), feature_dim=ic.feature_dim)
    fns = cost_net.make_cost_fns(module)
    params = cost_net.init_cost(module, jax.random.PRNGKey(ic.seed), samples.obs[0, 0], su[0, 0])
    import optax

    opt = optax.adam(ic.learning_rate)
    steps = args.ioc_steps
    rows = []
    base = {"task": case.task, "case": "s3g sizes", "M": Mu, "N": s3g_cfg.num_samples, "T": task.T,
            "dX": task.dX, "dU": task.dU, "numpy": None, "sample_capacity": cap, "demos": Nd, "proposals": P}

    refresh = jax.jit(lambda s, d, pr, c: (ioc.refresh_log_q(s, pr, c), ioc.refresh_log_q(d, pr, c)))
    jt = common.timed_jit(refresh, samples, demos, props, counts, repeats=args.repeats)
    samples, demos = jt["out"]
    rows.append({**base, "function": "refresh_log_q", "jax": common.strip(jt),
                 "gaussian_evals": P * (cap + Nd) * task.T})
    log(f"  {case.task:<14} s3g  {Mu}x{s3g_cfg.num_samples:<4} {'refresh_log_q':<14} compile {jt['compile_s']:6.1f} s  "
        f"run {common.fmt_s(jt['run_s']):>9}  ({P} proposals x {cap + Nd} trajectories)")

    upd = jax.jit(lambda p, o, d, s, k: ioc.ioc_update(p, o, opt, fns, d, s, k, steps, ic.demo_batch_size,
                                                       ic.sample_batch_size, ic.mono_weight, ic.mono_margin)[:2])
    jt = common.timed_jit(upd, params, opt.init(params), demos, samples, jax.random.PRNGKey(4), repeats=args.repeats)
    rows.append({**base, "function": "ioc_update", "jax": common.strip(jt), "steps": steps,
                 "config_steps": ic.iterations, "per_step_s": jt["run_s"] / steps,
                 "config_steps_s": jt["run_s"] / steps * ic.iterations,
                 "batch": [ic.demo_batch_size, ic.sample_batch_size]})
    log(f"  {case.task:<14} s3g  {Mu}x{s3g_cfg.num_samples:<4} {'ioc_update':<14} compile {jt['compile_s']:6.1f} s  "
        f"run {common.fmt_s(jt['run_s']):>9}  ({steps} steps; {ic.iterations} steps: "
        f"{common.fmt_s(jt['run_s'] / steps * ic.iterations)})")
    return rows


# ---------------------------------------------------------------------- report
def markdown(doc: Dict[str, Any]) -> str:
    out = []
    rows = []
    for r in doc["results"]:
        j, n = r["jax"], r["numpy"]
        size = f"{r['M']} x {r['N']} x {r['T']}"
        extra = ""
        if r["function"] == "ioc_update":
            extra = f"{r['steps']} steps ({r['config_steps']} in config: {common.fmt_s(r['config_steps_s'])})"
        elif r["function"] == "refresh_log_q":
            extra = f"{r['proposals']} proposals x {r['sample_capacity'] + r['demos']} trajectories"
        elif r["function"] == "distill":
            extra = f"{r['steps']} steps"
        elif r["function"] == "gmm":
            dims = ""  # the mixture's dimension (files from before it was recorded have none)
            if r.get("dims") is not None:
                dims = f" of D={r['dims']}" + ("" if r["dims"] == r["dims_all"] else f" (NumPy: {r['dims_all']})")
            extra = f"K={r['clusters']}, {r['points']} points{dims}; EM iters JAX {r['em_iters_jax']}"
            if r.get("em_iters_numpy"):
                extra += f", NumPy {'/'.join(str(i) for i in r['em_iters_numpy'])}"
        elif r["function"] == "cstep" and r.get("jax_info"):
            extra = "rounds JAX " + "/".join(str(i) for i in r["jax_info"]["rounds"])
            if r.get("numpy_info") and "rounds" in r["numpy_info"]:
                extra += ", NumPy " + "/".join(str(i) for i in r["numpy_info"]["rounds"])
        elif j is None:
            extra = r.get("note", "")
        rows.append([r["task"], size, r["function"], f"{j['compile_s']:.1f} s" if j else "",
                     common.fmt_s(j["run_s"]) if j else "", common.fmt_s(n["run_s"]) if n else "",
                     common.fmt_x(r.get("numpy_over_jax")) if n and j else "", extra])
    out.append("Each function alone (M conditions x N samples x T steps; JAX float32, vmapped over conditions; "
               "NumPy float64, a loop over conditions):\n")
    out.append(common.md_table(["task", "M x N x T", "function", "JAX compile", "JAX run", "NumPy run",
                                "NumPy / JAX", "notes"], rows, "lllrrrrl"))
    prow = []
    for p in doc["parts"]:
        tgt = [f">= {p['target_ratio']:.0f}x NumPy: " + (
            "n/a" if p["ratio_met"] is None else ("met" if p["ratio_met"] else "missed"))]
        if p["target_s"] is not None:
            tgt.append(f"< {common.fmt_s(p['target_s'])}: " + ("met" if p["abs_met"] else "missed")
                       + f" ({p['jax_sum_s'] / p['target_s']:.2f} of it)")
        prow.append([p["task"], f"{p['M']} x {p['N']} x {p['T']}", " + ".join(p["parts"]),
                     common.fmt_s(p["jax_sum_s"]), common.fmt_s(p["jax_fused"]["run_s"]),
                     common.fmt_s(p["numpy_sum_s"]), common.fmt_x(p["numpy_over_jax"]), "; ".join(tgt)])
    out.append("\n\"MDGPS NumPy parts\" (the parts the original ran in NumPy; sum of the medians above; fused = the "
               "same parts under one jit):\n")
    out.append(common.md_table(["task", "M x N x T", "parts", "JAX sum", "JAX fused", "NumPy sum", "NumPy / JAX",
                                "targets"], prow, "llllrrrl"))
    out.append("\n" + common.machine_line(doc["machine"]))
    return "\n".join(out)


def build_parser() -> argparse.ArgumentParser:
    """The command line of this benchmark (also the defaults other scripts call ``run_case`` with)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap, DEFAULT_OUT, DEFAULT_TASKS)
    ap.add_argument("--ioc-steps", type=int, default=1000, help="Adam steps of the timed ioc_update")
    ap.add_argument("--no-numpy", action="store_true", help="skip the NumPy baselines")
    em = ap.add_mutually_exclusive_group()
    em.add_argument("--em-early-stop", dest="em_early_stop", action="store_const", const=True, default=None,
                    help="GMM EM with the reference's stopping rule on every task (MDGPSConfig.dyn_em_early_stop; "
                         "default: each task config's choice)")
    em.add_argument("--em-fixed", dest="em_early_stop", action="store_const", const=False,
                    help="GMM EM with exactly dyn_em_iters iterations on every task")
    ap.add_argument("--em-standardize", action="store_true",
                    help="GMM EM on standardised points (MDGPSConfig.dyn_em_standardize)")
    ap.add_argument("--em-all-dims", action="store_true",
                    help="the GMM prior over every dimension, the task's fixed ones included "
                         "(MDGPSConfig.dyn_drop_fixed_dims off: the mixture as before it)")
    ap.add_argument("--em-conditions", choices=mdgps.EM_CONDITIONS,
                    help="how the conditions' EM fits run (MDGPSConfig.dyn_em_conditions; default: each task config's)")
    ap.add_argument("--sample-backend", default="native", choices=rollout.BACKENDS,
                    help="backend that samples the input trajectories (not timed)")
    return ap


def main(argv=None):
    args = build_parser().parse_args(argv)
    info = common.machine_info()
    print(f"# functions on {common.describe(info)}; load average {info['loadavg_at_start']}", flush=True)
    t0 = time.perf_counter()
    results, parts, extra = [], [], []
    for name in common.resolve_tasks(args.tasks):
        for case in cases_for(name):
            r = run_case(case, args, lambda s: print(s, flush=True))
            results += r["rows"]
            parts.append(r["parts"])
    common.finish("functions", args, info, t0, markdown, title="Functions",
                  numpy_blas_threads=os.environ.get("OPENBLAS_NUM_THREADS"),
                  units={"compile_s": "ahead-of-time lower + compile of the jitted function",
                         "run_s": "median of the timed calls of the compiled executable (NumPy: of the calls after the first)",
                         "numpy_over_jax": "NumPy run_s / JAX run_s"},
                  results=results, parts=parts)


if __name__ == "__main__":
    main()
