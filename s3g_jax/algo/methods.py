"""The four methods of the paper's Table 1 behind one interface.

    result = methods.run("reacher_mass", "s3g", config, seed=0)
    result.policy       # the trained policy (NetworkPolicy or LG controllers)

- ``rl``: MDGPS with the true reward in the labeled MDPs (the RL policy, pi_RL);
- ``regression``: a reward network regressed onto the true per-step cost of labeled
  samples, frozen, then MDGPS with it in the unlabeled MDPs;
- ``s3g``: Algorithm 1: max-ent IRL with the RL policy's labeled samples as demos,
  interleaved with MDGPS in the unlabeled MDPs;
- ``oracle``: MDGPS with the true reward in the unlabeled MDPs.

The information barrier: ``regression`` and ``s3g`` are built from objects that hold no
function evaluating the true reward in an unlabeled MDP. Their only labeled inputs are
the RL run and rollouts in the labeled MDPs (``labeled()``), drawn here.

``build`` returns a ``Trainer`` (init / one compiled iteration / final policy) that the
outer loop in ``s3g_jax.train`` drives with checkpoints and logging; ``run`` is the
plain loop for use from code.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, List, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from s3g_jax import envs, rollout
from s3g_jax.algo import mdgps
from s3g_jax.algo import s3g as s3g_lib
from s3g_jax.policy import networks
from s3g_jax.reward import cost_net, regression

METHODS = ("rl", "regression", "s3g", "oracle")


class TrainingDiverged(RuntimeError):
    """A training step produced a non-finite quantity."""


class NoDemonstrations(RuntimeError):
    """Regression or S3G cannot start: none of the RL policy's rollouts in the labeled MDPs succeeded."""


@dataclasses.dataclass
class Trainer:
    """One method on one task: ``init(key) -> state``, ``step(state) -> (state, metrics)``."""

    method: str
    task: Any
    config: Any
    seed: int
    algo: Any  # mdgps.MDGPS or s3g_lib.S3G
    iterations: int
    init_fn: Callable
    rl: Optional["RunResult"] = None

    def init(self):
        return self.init_fn(jax.random.PRNGKey(self.seed))

    def step(self, state):
        return self.algo.iteration(state)

    def final_policy(self, state):
        return self.algo.final_policy(state)

    def policy_state(self, state) -> mdgps.MDGPSState:
        return state.policy if isinstance(state, s3g_lib.S3GState) else state


@dataclasses.dataclass
class RunResult:
    method: str
    task: Any
    seed: int
    trainer: Trainer
    state: Any
    history: List[dict]

    @property
    def policy(self):
        return self.trainer.final_policy(self.state)


def policy_in(result: RunResult, params, method: Optional[str] = None) -> RunResult:
    """``result``'s final policy placed in the MDPs ``params`` (leading axis M): a ``RunResult`` whose
    trainer samples those MDPs (with the true reward: a demonstrator, for ``build``'s
    ``demo_result``). Only network policies carry over (the LG controllers of trajectory-only
    mode belong to their own MDPs); ``method`` names the result (default: ``result``'s)."""
    algo = result.trainer.algo
    if not isinstance(algo, mdgps.MDGPS) or not algo.uses_net:
        raise ValueError(f"policy_in: needs a network policy trained by MDGPS (the {result.method} run on "
                         f"{result.task.name} has {'LG controllers' if isinstance(algo, mdgps.MDGPS) else 'an S3G state'}); "
                         "use an MDGPS run in mode 'mdgps'")
    result.task.check_params(params)
    method = method or result.method
    moved = mdgps.MDGPS(result.task, params, algo.config, labeled=True)
    trainer = Trainer(method, result.task, result.trainer.config, result.seed, moved, result.trainer.iterations,
                      moved.init, result.trainer.rl)
    return RunResult(method, result.task, result.seed, trainer, result.state, [])


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")


def _part(config, method: str, seed: int) -> mdgps.MDGPSConfig:
    return dataclasses.replace(config.part(method), policy_seed=seed)


def vision_context(task, algo_rl: mdgps.MDGPS):
    """Per-condition context of a vision task's learned reward, ``(trajectories, policy) -> [M, F]``:
    the conv features of each MDP's t = 0 image under the trunk of the network ``policy`` (the
    parameters of ``algo_rl``'s network). None for a task without images or a policy without a
    network (trajectory-only mode).

    The S3G and regression policies start from the RL network with the trunk frozen, so their
    own trunk IS the RL policy's (bit for bit): reading it from the state rather than closing over
    the RL run keeps the iteration free of seed-specific constants (the seeds share one program).
    """
    if task.image_shape is None or not algo_rl.uses_net:
        return None
    feats = networks.make_features_fn(algo_rl.module)

    def context_fn(traj, policy):
        return jax.vmap(lambda img: feats(policy, img))(traj.obs["image"][:, 0])

    return context_fn


def _init_from_rl(task, cfg: mdgps.MDGPSConfig, rl_result: "RunResult"):
    """Start a run from the RL policy (paper 5.1 for the cheetah): its LG controller, or its network."""
    rl_state = rl_result.trainer.policy_state(rl_result.state)

    def init(state: mdgps.MDGPSState) -> mdgps.MDGPSState:
        if cfg.mode == "traj_opt":
            traj = jax.tree.map(lambda a, b: jnp.broadcast_to(b[:1], a.shape), state.traj, rl_result.policy)
            return state._replace(traj=traj)
        return state._replace(policy=rl_state.policy, policy_var=rl_state.policy_var)

    return init


def build(task_name: str, method: str, config=None, seed: int = 0, rl_result: Optional["RunResult"] = None,
          progress: Optional[Callable[[int, dict], None]] = None,
          demo_result: Optional["RunResult"] = None, train_mdps: str = "unlabeled") -> Trainer:
    """A ``Trainer`` for ``method`` on ``task_name``.

    ``config``: an ``experiments.ExperimentConfig`` (default: the task's). ``regression`` and
    ``s3g`` need the RL policy: pass ``rl_result``, or it is trained first (same seed),
    reporting through ``progress``.

    ``demo_result`` (a diagnostic, ``s3g`` only): the run whose final policy draws the
    demonstrations, in that run's own MDPs, instead of the RL policy in the labeled MDPs. The
    oracle's run makes S3G plain guided cost learning in the unlabeled MDPs, with demonstrations
    of the task solved there (``experiments.gcl_check``): it breaks the information barrier on
    purpose, to tell a reward learner that cannot fit good demonstrations from a reward that does
    not carry over from the labeled MDPs. The reward's features stay those of the RL trunk.

    ``train_mdps`` (``s3g`` and ``regression``): the MDPs the policy trains in, "unlabeled" (the
    method) or "labeled", a validation run: there the demonstrations come from the MDPs the policy
    trains in, and its success can be measured, so S3G's settings can be chosen without looking
    at an unlabeled MDP.
    """
    _check_method(method)
    task = envs.make(task_name)
    if config is None:
        from s3g_jax import registry

        config = registry.config(task_name)
    config.validate()
    cfg = _part(config, method, seed)
    if train_mdps not in ("unlabeled", "labeled"):
        raise ValueError(f"train_mdps: must be 'unlabeled' or 'labeled' (got {train_mdps!r})")
    if demo_result is not None and method != "s3g":
        raise ValueError(f"demo_result: only S3G learns from demonstrations (got method {method!r}); leave it None")
    if train_mdps != "unlabeled" and method not in ("s3g", "regression"):
        raise ValueError(f"train_mdps: only S3G and regression train in the MDPs it names (method {method!r} trains in "
                         f"the {'labeled' if method == 'rl' else 'unlabeled'} MDPs); leave it 'unlabeled'")
    if method in ("rl", "oracle"):
        params = task.labeled() if method == "rl" else task.unlabeled()
        # The oracle alone may measure the true reward in the unlabeled MDPs.
        algo = mdgps.MDGPS(task, params, cfg, labeled=True)
        init_fn = algo.init
        if method == "oracle" and config.init_from_rl:
            rl_result = rl_result or run(task_name, "rl", config, seed, progress=progress)
            post = _init_from_rl(task, cfg, rl_result)
            init_fn = lambda key: post(algo.init(key))
        return Trainer(method, task, config, seed, algo, cfg.iterations, init_fn, rl_result)

    finetune = method == "s3g" and config.ioc.train_conv
    if finetune and (task.image_shape is None or cfg.mode != "mdgps"):
        raise ValueError(f"ioc.train_conv: fine-tuning conv features needs an image task with a network policy "
                         f"(task {task_name!r} has {'no camera' if task.image_shape is None else 'mode ' + cfg.mode}); "
                         f"leave it False")
    rl_result = rl_result or run(task_name, "rl", config, seed, progress=progress)
    algo_rl = rl_result.trainer.algo
    rl_state = rl_result.trainer.policy_state(rl_result.state)
    # the reward's context: the frozen features of the RL trunk, or (fine-tuned) each MDP's image
    context_fn = s3g_lib.image_context if finetune else vision_context(task, algo_rl)
    key = jax.random.PRNGKey(seed + 1000)
    k_demo, k_reg = jax.random.split(key)
    if demo_result is None:
        demos, demo_traj = s3g_lib.make_demos(task, algo_rl, rl_state, k_demo, config.num_demos, context_fn)
    else:
        rl_context = None if context_fn is None else (lambda traj, _policy: context_fn(traj, rl_state.policy))
        demos, demo_traj = s3g_lib.make_demos(task, demo_result.trainer.algo,
                                              demo_result.trainer.policy_state(demo_result.state), k_demo,
                                              config.num_demos, rl_context)
    if int(np.asarray(demos.valid).sum()) == 0:
        source = ("the RL policy's", "the labeled MDPs", "train the RL policy longer") if demo_result is None else (
            f"the {demo_result.method} policy's", "its MDPs", f"train the {demo_result.method} policy longer")
        raise NoDemonstrations(f"{task_name}: none of {source[0]} {demos.valid.shape[0]} rollouts in {source[1]} "
                               f"succeeded, so there are no demonstrations for {method}; {source[2]}")

    policy_init = _init_from_rl(task, cfg, rl_result) if config.init_from_rl else None
    if task.image_shape is not None and cfg.mode == "mdgps":
        # Vision: the policy starts from the RL network with its conv features frozen (paper 5.2's
        # "features frozen" variant, what the original ran), or fine-tuned by the S-steps.
        cfg = dataclasses.replace(cfg, freeze_conv=not finetune, refit_obs_norm=False)
        policy_init = _init_from_rl(task, cfg, rl_result)

    cost_params_init, ioc_cfg, module = None, config.ioc, _cost_module(task, config, finetune)
    if method == "regression":
        cost_params_init = fit_regression_cost(task, config, algo_rl, rl_state, demo_traj, context_fn, k_reg)
        ioc_cfg = None
    if finetune:  # the reward's conv trunk starts as a copy of the RL policy's
        example = s3g_lib.step_obs_example(jax.tree.map(lambda a: a[0], demos.obs))
        cost_params_init = cost_net.init_trunk_from_policy(
            cost_net.init_cost(module, jax.random.PRNGKey(config.ioc.seed), example, jnp.zeros(task.dU)),
            rl_state.policy)
    params = task.labeled() if train_mdps == "labeled" else task.unlabeled()
    algo = s3g_lib.S3G(task, cfg, ioc_cfg, demos, params=params, context_fn=context_fn, policy_init=policy_init,
                       cost_module=module, cost_params_init=cost_params_init)
    return Trainer(method, task, config, seed, algo, cfg.iterations, algo.init, rl_result)


def _cost_module(task, config, fine_tune_conv=False):
    """The learned cost of the IOC config: a ``CostNet`` on [state, frozen features], or with
    ``fine_tune_conv`` a ``VisionCostNet`` that trains its own conv trunk."""
    kw = dict(wu=(config.ioc.wu,) * task.dU, hidden=tuple(config.ioc.hidden), feature_dim=config.ioc.feature_dim)
    return cost_net.VisionCostNet(**kw, train_conv=True) if fine_tune_conv else cost_net.CostNet(**kw)


def fit_regression_cost(task, config, algo_rl, rl_state, demo_traj, context_fn, key):
    """Reward regression (reference 4.12): the cost network regressed onto the true per-step
    cost of labeled samples (the RL policy's rollouts and exploratory rollouts of the initial
    controllers, all in the labeled MDPs), then frozen."""
    rc = config.regression_fit
    k_init, k_fit, k_net = jax.random.split(key, 3)
    sample = rollout.compiled_sample(task, config.num_demos, labeled=True, smooth_noise=algo_rl.config.smooth_noise,
                                     backend=algo_rl.config.backend)
    init_traj = sample(algo_rl.params, algo_rl.initial_controllers(algo_rl.initial_state_vectors()), k_init)
    xs = jnp.concatenate([demo_traj.x, init_traj.x], axis=1)
    us = jnp.concatenate([demo_traj.u, init_traj.u], axis=1)
    labels = jnp.concatenate([demo_traj.cost, init_traj.cost], axis=1) * rc.label_scale
    context = jnp.zeros((algo_rl.M, 0)) if context_fn is None else context_fn(demo_traj, rl_state.policy)
    obs = s3g_lib.trajectory_reward_obs(task, xs, context)
    flat = lambda a: a.reshape((-1,) + a.shape[2:])
    module = _cost_module(task, config)
    fns = cost_net.make_cost_fns(module)
    params = cost_net.init_cost(module, jax.random.PRNGKey(config.ioc.seed), obs[0, 0, 0], us[0, 0, 0])
    opt = optax.adam(rc.learning_rate)
    fit = jax.jit(lambda p, o, k: regression.fit_regression(p, o, opt, fns, flat(obs), flat(us), flat(labels), k,
                                                            rc.iterations, rc.batch_size))
    params, _, _ = fit(params, opt.init(params), k_fit)
    return params


def check_finite(i: int, metrics: dict) -> None:
    """Raise ``TrainingDiverged`` naming the first non-finite quantity of an iteration's metrics."""
    host = jax.device_get(metrics)
    if bool(np.all(host.get("finite", True))):
        bad = [k for k, v in host.items() if np.issubdtype(np.asarray(v).dtype, np.floating)
               and not np.all(np.isfinite(v))]
        if not bad:
            return
    else:
        bad = [k for k, v in host.items() if np.issubdtype(np.asarray(v).dtype, np.floating)
               and not np.all(np.isfinite(v))] or ["policy or controller parameters"]
    raise TrainingDiverged(f"iteration {i}: non-finite {', '.join(bad)}")


def run(task_name: str, method: str, config=None, seed: int = 0, rl_result: Optional[RunResult] = None,
        progress: Optional[Callable[[int, dict], None]] = None, demo_result: Optional[RunResult] = None,
        train_mdps: str = "unlabeled") -> RunResult:
    """Train ``method`` on ``task_name`` for its configured number of iterations (``demo_result``
    and ``train_mdps``: the diagnostics of ``build``)."""
    trainer = build(task_name, method, config, seed, rl_result, progress, demo_result, train_mdps)
    state = trainer.init()
    history = []
    for i in range(trainer.iterations):
        state, metrics = trainer.step(state)
        check_finite(i, metrics)
        host = jax.device_get(metrics)
        history.append(host)
        if progress is not None:
            progress(i, {"method": method, **host})
    return RunResult(method, trainer.task, seed, trainer, state, history)
