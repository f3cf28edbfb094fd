"""Semi-supervised skill generalization (paper Algorithm 1): ONE compiled function per iteration.

    demos = s3g.make_demos(task, rl_policy, key, num_demos)          # D_piRL, labeled MDPs
    algo = s3g.S3G(task, config, demos)
    state = algo.init(key)
    state, metrics = algo.iteration(state)                            # lines 5 to 8

One iteration:
  5. run the current policy in the unlabeled MDPs (no reward is measured there);
  6. append the samples to D_samp (a fixed-capacity archive), and the controller that
     produced them (the LG controller, or the network's local linearisation) to the
     proposal archive, weighted by the number of samples it produced;
  7. update the learned reward by Eq. 3: bring every archived trajectory's log q up to
     date under the mixture of all proposals (the demonstrations' included; incrementally:
     only the new proposals and the new samples are evaluated), then a fixed number of
     Adam steps on the importance-sampled max-ent IRL loss;
  8. update the policy by MDGPS with the learned reward (Eq. 4).

The information barrier: nothing here receives the task's true cost. Samples in the
unlabeled MDPs are drawn with ``labeled=False`` (they carry no cost), and the cost
the optimiser sees is the learned one. The demonstrations come from the labeled MDPs.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import optax

from s3g_jax import rollout
from s3g_jax.algo import mdgps
from s3g_jax.envs.base import Task
from s3g_jax.linalg import full_precision
from s3g_jax.policy import networks
from s3g_jax.reward import cost_net, ioc
from s3g_jax.types import LinearGaussianPolicy, NetworkPolicy, Trajectories

Array = jax.Array


IMPORTANCE_WEIGHTS = ("mixture", "uniform", "original", "original_demos")

# log q given to the demonstrations under importance_weights="original": far above any cost, so
# that exp(-C - log q) is 0 and they leave the partition function (finite: no inf arithmetic).
EXCLUDED_LOG_Q = 1e30


@dataclasses.dataclass(frozen=True)
class IOCConfig:
    """The reward update (reference 4.11): network, minibatches, steps per iteration."""

    iterations: int = 1000  # Adam steps per S3G iteration
    demo_batch_size: int = 5
    sample_batch_size: int = 5
    learning_rate: float = 1e-3
    mono_weight: float = 100.0  # the original's monotonic regulariser (0 switches it off)
    # the fall per step it asks of the demos' cost (the original's 1; smaller margins did not
    # make the partition weights less unequal, docs/results/README.md)
    mono_margin: float = 1.0
    hidden: Tuple[int, ...] = (42, 42)
    feature_dim: int = 42
    wu: float = 1e-3  # fixed action weight of the learned cost
    seed: int = 1
    # How the partition function's importance weights are formed (docs/fidelity.md, reward):
    # "mixture": 1 / q(tau) under the count-weighted mixture of every proposal (the paper, Eq. 3);
    # "uniform": q constant (an unweighted mean of exp(-C) over D_samp, demos included);
    # "original": what the original code's weights effectively were from its third iteration on
    # (reference 4.11.3): every policy sample the same weight, and the demonstrations, whose
    # log q under the near-deterministic demo controller is hundreds of nats above the samples',
    # out of the partition function (log Z over the policy samples alone);
    # "original_demos": every policy sample the same weight (log q = 0) as in "original", but the
    # demonstrations keep their log q under the mixture, as the original's code kept them in
    # log Z with their own (large) log q, so they barely enter it, yet bound it. Long horizons make
    # the mixture weights degenerate (one trajectory carries nearly all the weight), see
    # docs/fidelity.md.
    importance_weights: str = "mixture"
    # Vision: the S3G reward fine-tunes its own copy of the RL policy's conv trunk end to end by
    # Eq. 3, and the policy's S-steps train its conv layers too (paper 5.2's second variant);
    # False: the features stay frozen in both (what the original ran). Reward regression keeps
    # frozen features either way.
    train_conv: bool = False
    # The reward is updated in the first `update_iterations` S3G iterations only and then kept
    # (the original's `ioc_maxent_iter`); -1: in every iteration (the original's default)
    update_iterations: int = -1

    def validate(self) -> "IOCConfig":
        for f in ("iterations", "demo_batch_size", "sample_batch_size"):
            if getattr(self, f) < 1:
                raise ValueError(f"config field {f!r}: must be >= 1 (got {getattr(self, f)!r})")
        if self.update_iterations < -1:
            raise ValueError(f"config field 'update_iterations': must be >= 0, or -1 for every iteration "
                             f"(got {self.update_iterations!r})")
        if self.learning_rate <= 0:
            raise ValueError(f"config field 'learning_rate': must be > 0 (got {self.learning_rate!r})")
        if self.mono_weight < 0 or self.wu < 0:
            raise ValueError("config fields 'mono_weight' and 'wu' must be >= 0")
        if not math.isfinite(self.mono_margin):
            raise ValueError(f"config field 'mono_margin': must be a finite number (got {self.mono_margin!r})")
        if self.importance_weights not in IMPORTANCE_WEIGHTS:
            raise ValueError(f"config field 'importance_weights': must be one of {IMPORTANCE_WEIGHTS} "
                             f"(got {self.importance_weights!r})")
        return self


def keep_best_refused(field: str) -> ValueError:
    """The error for ``MDGPSConfig.keep_best`` in S3G's policy config (named ``field``)."""
    return ValueError(f"config field {field!r}: S3G's reward changes every iteration, so the costs of "
                      "different iterations' samples cannot be compared; set it to False")


class Demos(NamedTuple):
    """D_piRL: the RL policy's samples in the labeled MDPs, filtered by success.

    obs: the learned reward's observations [Nd, T, dO] (a fine-tuned vision reward:
    {"state": [Nd, T, dS], "image": [Nd, H, W, 3]}); x [Nd, T, dX]; u [Nd, T, dU];
    valid [Nd] (succeeded); proposals: the LG controllers (or linearisations of the RL
    network) that produced them, one per labeled MDP [Ml, ...]; counts [Ml] (valid demos of each).
    """

    obs: Any
    x: Array
    u: Array
    valid: Array
    proposals: LinearGaussianPolicy
    counts: Array


class S3GState(NamedTuple):
    policy: mdgps.MDGPSState
    cost_params: Any
    cost_opt_state: Any
    samples: ioc.SampleArchive
    demos: ioc.SampleArchive
    proposals: LinearGaussianPolicy  # [K_cap, T, ...]
    proposal_counts: Array  # [K_cap]
    num_proposals: Array  # int32


def _is_image(context) -> bool:
    return jnp.ndim(context) == 3  # [H, W, 3]: the MDP's t = 0 frame (a fine-tuned vision reward)


def reward_obs(task: Task, x: Array, context: Array):
    """The learned reward's observation of ONE state: x itself, or for the vision task the
    robot state and the frozen image features (``context`` [F]) of that MDP, or, for a reward
    that fine-tunes its own conv trunk, the robot state and the MDP's image (``context``
    [H, W, 3]) as {"state": [dS], "image": [H, W, 3]}."""
    if task.image_shape is None:
        return x
    obs = task.observe_x(x, task._dummy_image())
    if _is_image(context):
        return {"state": obs["state"], "image": context}
    return jnp.concatenate([obs["state"], context], axis=-1)


def learned_cost(task: Task, fns: cost_net.CostFns):
    """The learned reward as the optimiser's cost ``cost(x, u, t, cost_params, context)``."""

    def cost(x, u, t, cost_params, context):
        del t
        return fns.step_cost(cost_params, reward_obs(task, x, context), u)

    return cost


def trajectory_reward_obs(task: Task, x: Array, context: Array):
    """x [M, N, T, dX], context [M, dC] -> reward observations [M, N, T, dO]; with image contexts
    [M, H, W, 3]: {"state": [M, N, T, dS], "image": [M, N, H, W, 3]} (one image per trajectory,
    not per step: ``cost_net.CostFns.trajectory_parts`` runs the trunk once per trajectory)."""
    if task.image_shape is not None and _is_image(context[0]):
        state = jax.vmap(jax.vmap(jax.vmap(lambda xt: task.observe_x(xt, task._dummy_image())["state"])))(x)
        image = jnp.broadcast_to(context[:, None], (x.shape[0], x.shape[1]) + context.shape[1:])
        return {"state": state, "image": image}
    return jax.vmap(lambda xm, cm: jax.vmap(jax.vmap(lambda xt: reward_obs(task, xt, cm)))(xm))(x, context)


def image_context(traj: Trajectories, policy=None) -> Array:
    """Per-condition context of a vision reward that fine-tunes its own trunk: each MDP's t = 0
    image [M, H, W, 3] (the ``context_fn`` signature), centred as the network ``policy`` centres
    its input (``networks.center_image``: the reward's trunk is a copy of that policy's), or as
    given without a policy."""
    images = traj.obs["image"][:, 0]
    if isinstance(policy, networks.PolicyParams):
        images = networks.center_image(policy.obs_norm, images)
    return images


def _flat(tree):
    """Leading [M, N] axes of every leaf merged into one."""
    return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), tree)


def step_obs_example(traj_obs):
    """A zero observation of ONE step from one trajectory's observations (obs [T, dO], or
    {"state": [T, dS], "image": [H, W, 3]})."""
    if isinstance(traj_obs, dict):
        return {"state": jnp.zeros(traj_obs["state"].shape[1:], jnp.float32),
                "image": jnp.zeros_like(traj_obs["image"])}
    return jnp.zeros(traj_obs.shape[1:], jnp.float32)


def sampling_proposals(algo: mdgps.MDGPS, state: mdgps.MDGPSState, traj: Trajectories) -> LinearGaussianPolicy:
    """The LG densities that produced ``traj`` [M, ...]: the controllers when they sampled, or
    the network's local linear-Gaussian fit (with its variance) when it did."""
    if not algo.uses_net:
        return state.traj
    lin = algo.linearize(state.policy, state.policy_var, traj)
    use_net = jnp.logical_and(algo.config.sample_on_policy, state.itr > 0)
    return jax.tree.map(lambda a, b: jnp.where(use_net, a, b), lin, state.traj)


def make_demos(task: Task, algo_rl: mdgps.MDGPS, state_rl: mdgps.MDGPSState, key: Array, num_demos: int,
               context_fn=None) -> Tuple[Demos, Trajectories]:
    """Sample ``num_demos`` noisy rollouts of the RL policy in each labeled MDP and keep the
    successful ones (the original's filter, with the task's success test).

    Returns the demos and the raw labeled trajectories (with their true cost, which reward
    regression may use: they come from labeled MDPs).
    """
    policy = algo_rl.final_policy(state_rl)
    sample = rollout.compiled_sample(task, num_demos, labeled=True, smooth_noise=algo_rl.config.smooth_noise,
                                     noise_sigma=algo_rl.config.noise_sigma, backend=algo_rl.config.backend)
    traj = sample(algo_rl.params, policy, key)
    if algo_rl.uses_net:
        proposals = algo_rl.linearize(state_rl.policy, state_rl.policy_var, traj)
    else:
        proposals = policy  # the controllers that drew the demos
    context = jnp.zeros((algo_rl.M, 0)) if context_fn is None else context_fn(traj, state_rl.policy)
    ok = jax.vmap(jax.vmap(task.success))(traj.x)  # [Ml, Nd]
    obs = trajectory_reward_obs(task, traj.x, context)
    demos = Demos(obs=_flat(obs), x=_flat(traj.x), u=_flat(traj.u), valid=_flat(ok), proposals=proposals,
                  counts=jnp.sum(ok, axis=1).astype(jnp.float32))
    return demos, traj


class S3G:
    """S3G in the unlabeled MDPs of ``task``.

    Args:
      task: the MDP family.
      config: MDGPS settings of the policy update in the unlabeled MDPs.
      ioc_config: the reward update.
      demos: D_piRL (``make_demos``).
      params: the unlabeled MDPs (default ``task.unlabeled()``).
      context_fn: per-condition context of the learned reward, ``(trajectories, policy) -> [M, ...]``
        (vision: the frozen conv features of the policy's trunk, ``methods.vision_context``).
      policy_init: optional initial policy: an ``MDGPSState`` field override function
        ``(state) -> state`` (e.g. start from the RL controller, as the paper does for the cheetah).
      cost_module: optional pre-built cost network (default ``CostNet``).
      cost_params_init: optional initial cost parameters (reward regression passes its fit
        and sets ``ioc_config=None``: the cost is then frozen).
    """

    def __init__(self, task: Task, config: mdgps.MDGPSConfig, ioc_config: Optional[IOCConfig], demos: Demos,
                 params=None, context_fn=None, policy_init=None, cost_module=None, cost_params_init=None):
        self.task = task
        self.ioc_config = None if ioc_config is None else ioc_config.validate()
        if config.keep_best and self.ioc_config is not None:
            raise keep_best_refused("keep_best")
        self.demos = demos
        params = task.unlabeled() if params is None else params
        self.traj_obs_example = jax.tree.map(lambda a: jnp.zeros_like(a[0]), demos.obs)  # ONE trajectory
        wu = (self.ioc_config.wu if self.ioc_config is not None else 1e-3,) * task.dU
        self.module = cost_module or cost_net.CostNet(wu=wu, hidden=tuple(
            (self.ioc_config or IOCConfig()).hidden), feature_dim=(self.ioc_config or IOCConfig()).feature_dim)
        self.fns = cost_net.make_cost_fns(self.module)
        self.algo = mdgps.MDGPS(task, params, config, cost=learned_cost(task, self.fns), labeled=False,
                                context_fn=context_fn)
        self.policy_init = policy_init
        self.cost_params_init = cost_params_init
        self.optimizer = optax.adam((self.ioc_config or IOCConfig()).learning_rate)
        M, N = self.algo.M, config.num_samples
        self.sample_capacity = config.iterations * M * N
        self.proposal_capacity = demos.proposals.K.shape[0] + config.iterations * M
        self.iteration = jax.jit(self._iteration)

    def init(self, key: Array) -> S3GState:
        task, algo = self.task, self.algo
        k_pol, k_cost = jax.random.split(key)
        pstate = algo.init(k_pol)
        if self.policy_init is not None:
            pstate = self.policy_init(pstate)
        if self.cost_params_init is not None:
            cost_params = self.cost_params_init
        else:
            seed = (self.ioc_config or IOCConfig()).seed
            cost_params = cost_net.init_cost(self.module, jax.random.PRNGKey(seed),
                                             step_obs_example(self.traj_obs_example), jnp.zeros(task.dU))
        T = task.T
        samples = ioc.empty_archive(self.sample_capacity, self.traj_obs_example, jnp.zeros((T, task.dU)),
                                    jnp.zeros((T, task.dX)))
        d = self.demos
        demos = ioc.SampleArchive(d.obs, d.u, d.x, jnp.zeros(d.valid.shape), d.valid,
                                  jnp.asarray(d.valid.shape[0], jnp.int32))
        Kcap, Kd = self.proposal_capacity, d.proposals.K.shape[0]
        pad = lambda a: jnp.concatenate([a, jnp.broadcast_to(a[:1], (Kcap - Kd,) + a.shape[1:])], axis=0)
        proposals = jax.tree.map(pad, d.proposals)
        counts = jnp.zeros((Kcap,)).at[:Kd].set(d.counts)
        return mdgps.commit(S3GState(pstate, cost_params, self.optimizer.init(cost_params), samples, demos,
                                     proposals, counts, jnp.asarray(Kd, jnp.int32)))

    def reward_update(self, state: S3GState, key: Array) -> Tuple[S3GState, dict]:
        """Eq. 3: bring log q of every archived trajectory up to date, then the Adam steps.

        Expects ``state`` right after one iteration's append (the M newest proposal slots and
        the M N newest samples are new since the last call, as in ``iteration``): log q is
        updated incrementally (``ioc.update_log_q``; equal to ``ioc.refresh_log_q`` to float32
        rounding), the few demos are re-evaluated under every proposal.
        """
        c = self.ioc_config
        M, N = self.algo.M, self.algo.config.num_samples
        new = state.num_proposals - M + jnp.arange(M, dtype=jnp.int32)
        mixture_log_q = lambda arc, n: ioc.update_log_q(arc, state.proposals, state.proposal_counts, new, n)
        # the policy samples: their log q under the mixture, else 0 (one weight for all)
        samples = mixture_log_q(state.samples, M * N) if c.importance_weights == "mixture" else state.samples
        if c.importance_weights in ("mixture", "original_demos"):  # the demos' log q under the mixture
            demos = mixture_log_q(state.demos, state.demos.valid.shape[0])
        elif c.importance_weights == "uniform":  # log q = 0 for every trajectory
            demos = state.demos
        else:  # "original": the demos out of log Z
            demos = state.demos._replace(log_q=jnp.full_like(state.demos.log_q, EXCLUDED_LOG_Q))
        params, opt_state, m = ioc.ioc_update(
            state.cost_params, state.cost_opt_state, self.optimizer, self.fns, demos, samples, key,
            c.iterations, c.demo_batch_size, c.sample_batch_size, c.mono_weight, c.mono_margin)
        # the loss terms of the last step; the partition function's weight diagnostics averaged
        # over the update's steps (one minibatch's are noisy)
        metrics = {k: (jnp.mean(v) if k in ("ess", "demo_share") else v[-1]) for k, v in m.items()}
        return state._replace(cost_params=params, cost_opt_state=opt_state, samples=samples, demos=demos), metrics

    @full_precision
    def _iteration(self, state: S3GState) -> Tuple[S3GState, dict]:
        algo = self.algo
        # 5. run the policy in the unlabeled MDPs (no reward)
        pstate, traj = algo.sample(state.policy)
        assert traj.cost is None, "unlabeled samples must carry no cost"
        # 6. append to D_samp, and the proposals that produced them
        M, N = algo.M, algo.config.num_samples
        proposals_now = sampling_proposals(algo, state.policy, traj)
        idx = state.num_proposals + jnp.arange(M)
        proposals = jax.tree.map(lambda buf, new: buf.at[idx].set(new), state.proposals, proposals_now)
        counts = state.proposal_counts.at[idx].set(float(N))
        context = algo.context(traj, state.policy.policy)
        obs = trajectory_reward_obs(self.task, traj.x, context)
        samples = ioc.append(state.samples, _flat(obs), _flat(traj.u), _flat(traj.x))
        state = state._replace(samples=samples, proposals=proposals, proposal_counts=counts,
                               num_proposals=state.num_proposals + M)
        prev_cost_params = state.cost_params
        key, k_ioc = jax.random.split(pstate.key)
        pstate = pstate._replace(key=key)
        # 7. reward update (Eq. 3); reward regression keeps its cost frozen
        ioc_metrics = {}
        if self.ioc_config is not None and self.ioc_config.update_iterations == -1:
            state, ioc_metrics = self.reward_update(state, k_ioc)
        elif self.ioc_config is not None:  # after update_iterations the reward is kept (metrics 0)
            def keep(s, k):
                shapes = jax.eval_shape(self.reward_update, s, k)[1]
                return s, jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)

            state, ioc_metrics = jax.lax.cond(state.policy.itr < self.ioc_config.update_iterations,
                                              self.reward_update, keep, state, k_ioc)
        # 8. policy update with the learned reward (Eq. 4)
        pstate, metrics = algo.update(pstate, traj, state.cost_params, prev_cost_params)
        metrics.update({"ioc_" + k: v for k, v in ioc_metrics.items()})
        finite = jnp.logical_and(metrics["finite"], jnp.all(jnp.array(
            [jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(state.cost_params)])))
        metrics["finite"] = finite
        return state._replace(policy=pstate), metrics

    def final_policy(self, state: S3GState):
        return self.algo.final_policy(state.policy)
