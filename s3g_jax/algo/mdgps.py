"""Mirror-descent guided policy search: ONE compiled function per iteration.

    algo = mdgps.MDGPS(task, task.labeled(), config, cost=mdgps.true_cost(task))
    state = algo.init(key)
    state, metrics = algo.iteration(state)          # jitted: sample, fit, C-step, S-step

One iteration (reference 4.1, MDGPS variant; paper Appendix A):
  1. sample N trajectories in each of the M MDPs (LG controllers in the first
     iteration or in trajectory-only mode, the network afterwards);
  2. (first iteration only) distill the initial controllers into the network;
  3. fit time-varying linear-Gaussian dynamics per condition with the GMM prior;
  4. quadratize the cost around the samples;
  5. linearize the network policy per condition (the C-step's KL reference);
  6. adapt the step size (from the second iteration on);
  7. the KL-constrained LQG C-step for every condition (vmapped dual search on eta);
  8. the S-step: distill the new controllers into the network.

Trajectory-only mode (``mode="traj_opt"``, the original's choice for obstacle and
cheetah) has no network: the LG controllers are the policy and the KL reference is
the previous controller (reference 4.1 AlgorithmTrajOpt; per-condition step sizes).

The iteration is split into ``sample`` and ``update`` so that S3G can insert its
reward update between them; ``iteration`` is their composition under one ``jit``.
The cost the optimiser sees is ``cost(x [dX], u [dU], t, cost_params, context)``:
``cost_params`` is shared (a learned reward's weights, or None) and ``context`` is
per condition (the vision task's image features, or an empty array).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple, Optional, Tuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax

from s3g_jax import rollout
from s3g_jax.control import dynamics as dyn_lib
from s3g_jax.control import lqg, quadratize, step_size
from s3g_jax.envs.base import Task, num_mdps
from s3g_jax.linalg import full_precision
from s3g_jax.policy import distill as distill_lib
from s3g_jax.policy import linearize as linearize_lib
from s3g_jax.policy import networks
from s3g_jax.types import LinearDynamics, LinearGaussianPolicy, NetworkPolicy, QuadraticCost, Trajectories

Array = jax.Array
CostFn = Callable[[Array, Array, Array, Any, Array], Array]

MODES = ("mdgps", "traj_opt")
INITS = ("lqr", "pd")
EM_CONDITIONS = ("auto", "vmap", "map")


@functools.lru_cache(maxsize=64)
def _compiled_initial_states(task):
    """``jax.jit`` of x_0 for a batch of MDPs of ``task`` ([M] params, [M, 2] keys -> [M, dX]), built
    once per task. Compiled, because op by op the MJX reset costs hundreds of small compilations;
    built once, because a fresh ``jit`` traces the reset again (seconds) for every trainer, seed
    and ``init`` (tasks compare by identity)."""
    return jax.jit(lambda p, k: jax.vmap(task.state_vector)(jax.vmap(task.reset)(p, k)))


@dataclasses.dataclass(frozen=True)
class MDGPSConfig:
    """Settings of one MDGPS (or trajectory-optimisation) run. Defaults: reference 1.4."""

    mode: str = "mdgps"
    iterations: int = 10
    num_samples: int = 5
    kl_step: float = 1.0
    min_step_mult: float = 0.2
    max_step_mult: float = 2.0
    entropy_weight: float = 0.001  # max_ent_traj
    min_eta: float = 1e-4
    max_eta: float = 1e16
    # initial controller (reference 4.10)
    init: str = "lqr"
    init_var: float = 1.0
    init_gains: float = 100.0
    init_acc: float = 0.0
    init_stiffness: float = 1.0
    init_stiffness_vel: float = 0.5
    init_final_weight: float = 1.0
    init_pos_gains: float = 1.0
    init_vel_gains_mult: float = 0.0
    # dynamics prior (reference 4.7)
    dyn_max_clusters: int = 20
    dyn_min_samples_per_cluster: int = 40
    dyn_max_samples: int = 20
    dyn_em_iters: int = 20  # at most this many EM iterations per update (exactly this many without early stop)
    dyn_em_early_stop: bool = False  # True: the reference's stop (likelihood fell, or changed by < 1e-5 relative)
    dyn_em_standardize: bool = False  # True: EM on per-dimension standardised points (gmm.fit; docs/fidelity.md)
    # how the conditions' EM fits run: "vmap" (one batched EM; with early stop every condition runs
    # until the slowest has stopped; the default, as every result here was run), "map" (one condition
    # after the other, lax.map: each stops on its own; faster on a CPU with dyn_em_early_stop, the same
    # EM up to float32 rounding), "auto" (map with early stop on a CPU, else vmap)
    dyn_em_conditions: str = "vmap"
    dyn_regularization: float = 1e-6
    # the GMM prior's mixture leaves out the task's fixed state dimensions (Task.fixed_dims) and
    # the fit puts back what exact EM gives them (dynamics module docstring; docs/fidelity.md);
    # False: EM over all dimensions, as every result before this option was run
    dyn_drop_fixed_dims: bool = True
    # network policy and S-step (reference 4.9)
    hidden: Tuple[int, ...] = (40, 40)
    policy_iterations: int = 1000
    policy_batch_size: int = 25
    policy_lr: float = 1e-3
    policy_weight_decay: float = 0.005
    policy_seed: int = 0
    sample_on_policy: bool = True
    linearization: str = "jacobian"
    freeze_conv: bool = False  # image policy: S-steps train the fully connected layers only
    conv_init_std: float = 0.01  # image policy: std of the conv layers' initial weights (the original's 0.01)
    # image policy: fully connected steps (conv trunk frozen, features computed once) before the
    # policy_iterations end-to-end steps of every S-step (the original: 5000; 0: none)
    policy_fc_iterations: int = 0
    refit_obs_norm: bool = True  # fit the observation normaliser on the first samples
    # image policy: the normaliser also takes the mean of those samples' images, which the conv
    # trunk's input has subtracted (networks.center_image; docs/fidelity.md); False: raw pixels
    center_images: bool = True
    # sampling
    smooth_noise: bool = True
    noise_sigma: float = 2.0
    backend: str = "mjx"
    # trajectory-only mode: the policy to evaluate is, per condition, the controller whose own
    # samples had the lowest mean cost over the run, not the last C-step's output (which no
    # sample has tried); for a fixed cost only (the RL policy, the oracle; docs/fidelity.md)
    keep_best: bool = False

    def validate(self) -> "MDGPSConfig":
        def need(ok, field, msg):
            if not ok:
                raise ValueError(f"config field {field!r}: {msg} (got {getattr(self, field)!r})")

        need(self.mode in MODES, "mode", f"must be one of {MODES}")
        need(self.init in INITS, "init", f"must be one of {INITS}")
        need(self.iterations >= 1, "iterations", "must be >= 1")
        need(self.num_samples >= 1, "num_samples", "must be >= 1")
        need(self.kl_step > 0, "kl_step", "must be > 0")
        need(0 < self.min_step_mult <= self.max_step_mult, "min_step_mult", "needs 0 < min <= max_step_mult")
        need(self.entropy_weight >= 0, "entropy_weight", "must be >= 0")
        need(0 < self.min_eta < self.max_eta, "min_eta", "needs 0 < min_eta < max_eta")
        need(self.init_var > 0, "init_var", "must be > 0")
        need(self.dyn_max_samples >= self.num_samples, "dyn_max_samples", "must be >= num_samples")
        need(self.policy_iterations >= 0, "policy_iterations", "must be >= 0")
        need(self.policy_fc_iterations >= 0, "policy_fc_iterations", "must be >= 0")
        need(self.policy_batch_size >= 1, "policy_batch_size", "must be >= 1")
        need(self.conv_init_std > 0, "conv_init_std", "must be > 0")
        need(self.linearization in ("jacobian", "regression"), "linearization",
             "must be 'jacobian' or 'regression'")
        need(self.backend in rollout.BACKENDS, "backend", f"must be one of {rollout.BACKENDS}")
        need(self.dyn_em_conditions in EM_CONDITIONS, "dyn_em_conditions", f"must be one of {EM_CONDITIONS}")
        need(not self.keep_best or self.mode == "traj_opt", "keep_best",
             "needs mode='traj_opt' (a network policy is distilled from every controller, not chosen among them)")
        return self


class PrevModel(NamedTuple):
    """What the step-size rule keeps from the previous iteration (per condition [M])."""

    dynamics: LinearDynamics
    cost: QuadraticCost
    traj: LinearGaussianPolicy  # the controller that generated the previous samples (traj_opt)
    new_traj: LinearGaussianPolicy  # the previous C-step's output
    lin: LinearGaussianPolicy  # the previous network linearisation (MDGPS)


class BestControllers(NamedTuple):
    """``MDGPSConfig.keep_best``: per condition, the controller with the lowest mean sample cost."""

    traj: LinearGaussianPolicy  # [M, T, ...]
    cost: Array  # [M]: the mean summed cost of its samples (inf before the first iteration)


class MDGPSState(NamedTuple):
    """The whole training state of one run (one pytree: checkpointable, vmappable over seeds)."""

    itr: Array  # int32 scalar: iterations done
    key: Array
    traj: LinearGaussianPolicy  # [M, T, ...] current LG controllers
    eta: Array  # [M]
    step_mult: Array  # [M]
    dyn_prior: dyn_lib.DynamicsPrior  # [M]
    policy: Any  # networks.PolicyParams (MDGPS) or None (traj_opt)
    opt_state: Any
    policy_var: Array  # [dU]
    prev: PrevModel
    best: Optional[BestControllers] = None  # keep_best only (None keeps older checkpoints' structure)


def true_cost(task: Task) -> CostFn:
    """The task's true cost in the optimiser's cost signature."""

    def cost(x, u, t, cost_params, context):
        del cost_params, context
        return task.cost(x, u, t)

    return cost


def commit(tree):
    """Place a state on the default device explicitly.

    The outputs of a jitted step are committed to a device; a freshly built state is not,
    and jit would compile the step a second time for the committed state of iteration 1.
    """
    return jax.device_put(tree, jax.devices()[0])


class MDGPS:
    """MDGPS on a fixed batch of MDPs (``params``, leading axis M = conditions).

    Args:
      task: the MDP family.
      params: the training MDPs' parameters.
      config: ``MDGPSConfig``.
      cost: the cost the optimiser minimises, ``cost(x, u, t, cost_params, context)``.
      labeled: whether the sampled MDPs are labeled (then samples carry the true cost;
        the algorithm itself only ever uses ``cost``).
      context_fn: optional ``(trajectories, policy) -> [M, ...]`` per-condition context for
        the cost, given the state's network parameters (``MDGPSState.policy``; the vision
        reward reads the frozen conv features of the policy's trunk); default: an empty array
        per condition. It reads everything seed-specific from its arguments, so the seeds of
        a run can share one compiled iteration.
    """

    def __init__(self, task: Task, params, config: MDGPSConfig, cost: Optional[CostFn] = None,
                 labeled: bool = True, context_fn: Optional[Callable[[Trajectories, Any], Array]] = None):
        self.task = task
        self.config = config.validate()
        task.check_params(params)
        self.params = params
        self.M = num_mdps(params)
        self.cost = true_cost(task) if cost is None else cost
        self.labeled = labeled
        self.context_fn = context_fn
        c = self.config
        self.num_clusters = dyn_lib.default_num_clusters(c.dyn_max_samples, task.T, c.dyn_min_samples_per_cluster,
                                                         c.dyn_max_clusters)
        self.fixed_dims = tuple(task.fixed_dims) if c.dyn_drop_fixed_dims else ()
        self.uses_net = c.mode == "mdgps"
        if self.uses_net:
            if task.image_shape is not None:
                self.module = networks.ConvPolicy(out_dim=task.dU, trunk_init_std=c.conv_init_std)
                # the conv trunk runs once per image, the head once per row
                self.features_fn = networks.make_features_fn(self.module)
                self.head_fn = networks.make_head_fn(self.module)
            else:
                self.module = networks.MLP(hidden=tuple(c.hidden), out_dim=task.dU)
            self.apply_fn = networks.make_policy_apply(self.module)
        self.optimizer = distill_lib.default_optimizer(c.policy_lr)
        self.iteration = jax.jit(self._iteration)

    # ------------------------------------------------------------------ init
    def update_prior(self, prior, key: Array, x: Array, u: Array, fresh=None) -> dyn_lib.DynamicsPrior:
        """``dynamics.update_prior`` of one condition with this config's GMM settings (clusters, EM
        iterations and options; a ``prior`` of None gets a buffer of ``dyn_max_samples``).
        x: [N, T, dX]; u: [N, T, dU]; fresh: as in ``dynamics.update_prior``."""
        c = self.config
        return dyn_lib.update_prior(prior, key, x, u, self.num_clusters, c.dyn_em_iters, c.dyn_max_samples,
                                    fresh=fresh, early_stop=c.dyn_em_early_stop, standardize=c.dyn_em_standardize,
                                    fixed_dims=self.fixed_dims)

    def update_priors(self, prior, keys: Array, x: Array, u: Array, fresh=None) -> dyn_lib.DynamicsPrior:
        """``update_prior`` for every condition: prior with a leading M axis (or None); keys: [M, 2];
        x: [M, N, T, dX]; u: [M, N, T, dU]; fresh: a scalar flag shared by the conditions (or None).
        The EM fits run batched or one after the other as ``dyn_em_conditions`` says (the same EM, to
        float32 rounding)."""
        chex.assert_rank([x, u], 4)
        chex.assert_equal_shape_prefix([keys, x, u], 1)
        c = self.config
        one = lambda p, k, xm, um: self.update_prior(p, k, xm, um, fresh=fresh)
        mode = c.dyn_em_conditions
        if mode == "auto":
            mode = "map" if c.dyn_em_early_stop and jax.default_backend() == "cpu" else "vmap"
        if mode == "vmap":
            return jax.vmap(one)(prior, keys, x, u)
        return jax.lax.map(lambda a: one(*a), (prior, keys, x, u))  # a None prior maps to None

    def fit_dynamics(self, x: Array, u: Array, prior: dyn_lib.DynamicsPrior) -> LinearDynamics:
        """``dynamics.fit`` of every condition with this config's settings: x: [M, N, T, dX];
        u: [M, N, T, dU]; prior with a leading M axis (``update_priors``). Returns M dynamics."""
        c = self.config
        return jax.vmap(lambda xm, um, p: dyn_lib.fit(xm, um, p, c.dyn_regularization,
                                                      fixed_dims=self.fixed_dims))(x, u, prior)

    def initial_state_vectors(self) -> Array:
        """x_0 of every condition, [M, dX]."""
        keys = jax.random.split(jax.random.PRNGKey(0), self.M)
        return _compiled_initial_states(self.task)(self.params, keys)

    def initial_controllers(self, x0: Array) -> LinearGaussianPolicy:
        c, task = self.config, self.task
        if c.init == "lqr":
            gains = jnp.full((task.dU,), c.init_gains, jnp.float32)
            acc = jnp.full((task.dU,), c.init_acc, jnp.float32)
            make = lambda x: step_size.init_lqr(x, task.dX, task.dU, task.T, task.dt, c.init_var, gains, acc,
                                                c.init_stiffness, c.init_stiffness_vel, c.init_final_weight)
        else:
            make = lambda x: step_size.init_pd(x, task.dU, task.T, c.init_var, c.init_pos_gains,
                                               c.init_vel_gains_mult)
        return jax.vmap(make)(x0)

    def init(self, key: Array) -> MDGPSState:
        """A fresh training state."""
        c, task, M = self.config, self.task, self.M
        traj = self.initial_controllers(self.initial_state_vectors())
        T, dX, dU = task.T, task.dX, task.dU
        x_spec = jax.ShapeDtypeStruct((c.num_samples, T, dX), jnp.float32)
        u_spec = jax.ShapeDtypeStruct((c.num_samples, T, dU), jnp.float32)
        prior_spec = jax.eval_shape(lambda k, x, u: self.update_prior(None, k, x, u),
                                    jax.random.PRNGKey(0), x_spec, u_spec)
        prior = jax.tree.map(lambda s: jnp.zeros((M,) + s.shape, s.dtype), prior_spec)
        dynamics = LinearDynamics(jnp.zeros((M, T, dX, dX + dU)), jnp.zeros((M, T, dX)),
                                  jnp.tile(jnp.eye(dX), (M, T, 1, 1)), jnp.zeros((M, dX)), jnp.tile(jnp.eye(dX), (M, 1, 1)))
        quad = QuadraticCost(jnp.zeros((M, T, dX + dU, dX + dU)), jnp.zeros((M, T, dX + dU)), jnp.zeros((M, T)))
        prev = PrevModel(dynamics, quad, traj, traj, traj)
        if self.uses_net:
            example = self.example_obs()
            policy = networks.init_policy(self.module, jax.random.PRNGKey(c.policy_seed), example)
            opt_state = self.optimizer.init(policy)
        else:
            policy, opt_state = None, None
        state = MDGPSState(
            itr=jnp.zeros((), jnp.int32), key=key, traj=traj, eta=jnp.ones((M,)), step_mult=jnp.ones((M,)),
            dyn_prior=prior, policy=policy, opt_state=opt_state,
            policy_var=jnp.full((dU,), 0.1, jnp.float32), prev=prev,
            best=BestControllers(traj, jnp.full((M,), jnp.inf)) if c.keep_best else None)
        return commit(state)

    def example_obs(self):
        task = self.task
        return task.observe_x(jnp.zeros(task.dX), task._dummy_image())

    def network_policy(self, state: MDGPSState) -> NetworkPolicy:
        return NetworkPolicy(params=state.policy, var=state.policy_var, apply_fn=self.apply_fn)

    def sampling_policy(self, state: MDGPSState):
        if not self.uses_net:
            return state.traj
        use_net = jnp.logical_and(self.config.sample_on_policy, state.itr > 0)
        return rollout.SwitchPolicy(state.traj, self.network_policy(state), use_net)

    def final_policy(self, state: MDGPSState):
        """The policy to evaluate: the network (MDGPS) or the LG controllers (traj_opt; with
        ``keep_best``, those with the lowest mean cost of their own samples)."""
        if self.uses_net:
            return self.network_policy(state)
        return state.traj if state.best is None else state.best.traj

    # ------------------------------------------------------------------ one iteration
    def sample(self, state: MDGPSState) -> Tuple[MDGPSState, Trajectories]:
        key, sub = jax.random.split(state.key)
        c = self.config
        traj = rollout.sample(self.task, self.params, self.sampling_policy(state), sub, c.num_samples,
                              labeled=self.labeled, smooth_noise=c.smooth_noise, noise_sigma=c.noise_sigma,
                              backend=c.backend)
        return state._replace(key=key), traj

    def context(self, traj: Trajectories, policy) -> Array:
        """The cost's per-condition context [M, ...] of ``traj`` under the network ``policy``."""
        if self.context_fn is None:
            return jnp.zeros((self.M, 0), jnp.float32)
        return self.context_fn(traj, policy)

    def quadratize(self, traj: Trajectories, cost_params, context) -> Tuple[QuadraticCost, Array]:
        """Per-condition quadratic cost model and per-sample costs [M, N, T]."""
        fn = lambda x, u, t, p, ctx: self.cost(x, u, t, p, ctx)
        return jax.vmap(lambda x, u, ctx: quadratize.expand_with_values(fn, x, u, cost_params, ctx))(
            traj.x, traj.u, context)

    def _condition_obs(self, traj: Trajectories):
        """Per-condition observation function x -> obs (vision: with that MDP's image)."""
        if self.task.image_shape is None:
            return jnp.zeros((self.M, 0), jnp.uint8)
        return traj.obs["image"][:, 0]

    def _condition_features(self, policy_params, traj: Trajectories) -> Array:
        """Vision: the conv features of each condition's t = 0 image, [M, F].

        The reset is deterministic (``Task.reset``), so all N samples of a condition see the
        same image (sample 0's stands for them): the trunk runs M times, not M N T times.
        """
        return distill_lib.image_features(policy_params, self.features_fn, self._condition_obs(traj))

    def linearize(self, policy_params, policy_var, traj: Trajectories) -> LinearGaussianPolicy:
        task = self.task
        if self.config.linearization == "regression":
            mean = self.policy_means(policy_params, traj)
            return jax.vmap(lambda x, m: linearize_lib.linearize(x, m, policy_var))(traj.x, mean)
        if task.image_shape is None:
            def one(x, image):
                return linearize_lib.linearize_jacobian(self.apply_fn, policy_params,
                                                        lambda s: task.observe_x(s, image), x, policy_var)
            return jax.vmap(one)(traj.x, self._condition_obs(traj))
        # Vision: the image does not depend on x, so d pi / dx flows through the head only; the
        # trunk runs once per condition and the Jacobians are the head's on those features (the
        # same fit as through the whole network on every row).
        head = lambda pf, state: self.head_fn(pf[0], pf[1], state)

        def one_vision(x, image, f):
            return linearize_lib.linearize_jacobian(
                head, (policy_params, f), lambda s: task.observe_x(s, image)["state"], x, policy_var)
        return jax.vmap(one_vision)(traj.x, self._condition_obs(traj), self._condition_features(policy_params, traj))

    def policy_means(self, policy_params, traj: Trajectories) -> Array:
        """The network's mean action on every sample's observations, [M, N, T, dU] (vision: the
        trunk once per condition, the head per row)."""
        if self.task.image_shape is None:
            flat_obs = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[3:]), self._rows_obs(traj))
            mean = jax.vmap(self.apply_fn, in_axes=(None, 0))(policy_params, flat_obs)
            return mean.reshape(traj.x.shape[:3] + (self.task.dU,))
        feats = self._condition_features(policy_params, traj)  # [M, F]
        head = lambda f, s: self.head_fn(policy_params, f, s)
        return jax.vmap(lambda f, st: jax.vmap(jax.vmap(lambda s: head(f, s)))(st))(feats, traj.obs["state"])

    def _rows_obs(self, traj: Trajectories):
        """Observations with axes [M, N, T, ...] (vision images repeated along T)."""
        if self.task.image_shape is None:
            return traj.obs
        T = self.task.T
        img = traj.obs["image"]
        img = jnp.broadcast_to(img[:, :, None], img.shape[:2] + (T,) + img.shape[2:])
        return {"state": traj.obs["state"], "image": img}

    def s_step(self, policy, opt_state, traj_lg: LinearGaussianPolicy, traj: Trajectories, key):
        """Distill per-condition LG controllers into the network on the samples' observations.

        Vision: the M N T rows share the M conditions' t = 0 images, so each Adam step runs
        the conv trunk on those M images only (``distill.distill_shared_images``; with
        ``freeze_conv``, once before the steps) and the head on the minibatch's rows. With
        ``policy_fc_iterations`` (and a trainable trunk) those many head-only steps on the
        trunk's current features come first, as the original's FC-only steps.
        """
        c = self.config
        mean, prec = jax.vmap(distill_lib.lg_targets)(traj_lg, traj.x)  # [M, N, T, dU], [..., dU, dU]
        rows = lambda a: a.reshape((-1,) + a.shape[3:])
        trainable = networks.trainable_mask(policy, frozen=("trunk",) if c.freeze_conv else ())
        if self.task.image_shape is None:
            policy, opt_state, m = distill_lib.distill(
                policy, opt_state, self.optimizer, self.apply_fn, rows(traj.obs), rows(mean), rows(prec), key,
                c.policy_iterations, c.policy_batch_size, c.policy_weight_decay, trainable)
        else:
            M, N, T = traj.x.shape[:3]
            image_index = jnp.repeat(jnp.arange(M, dtype=jnp.int32), N * T)  # rows are condition-major
            args = (self.features_fn, self.head_fn, self._condition_obs(traj), image_index,
                    rows(traj.obs["state"]), rows(mean), rows(prec))
            if c.policy_fc_iterations > 0 and not c.freeze_conv:
                key, k_fc = jax.random.split(key)
                head_only = networks.trainable_mask(policy, frozen=("trunk",))
                policy, opt_state, _ = distill_lib.distill_shared_images(
                    policy, opt_state, self.optimizer, *args, k_fc, c.policy_fc_iterations, c.policy_batch_size,
                    c.policy_weight_decay, head_only, freeze_features=True)
            policy, opt_state, m = distill_lib.distill_shared_images(
                policy, opt_state, self.optimizer, *args, key, c.policy_iterations,
                c.policy_batch_size, c.policy_weight_decay, trainable, freeze_features=c.freeze_conv)
        var = distill_lib.policy_variance(rows(prec))
        return policy, opt_state, var, m["data_loss"][-1] if c.policy_iterations > 0 else jnp.zeros(())

    def update(self, state: MDGPSState, traj: Trajectories, cost_params=None, prev_cost_params=None,
               ) -> Tuple[MDGPSState, dict]:
        """Steps 2-8 of the iteration, given this iteration's samples.

        cost_params: parameters of the cost being optimised; prev_cost_params: those of the
        previous iteration (S3G: the step-size rule must not count the reward update as
        improvement, reference 4.6); default: the same as cost_params.
        """
        c, task, M = self.config, self.task, self.M
        if prev_cost_params is None:
            prev_cost_params = cost_params
        first = state.itr == 0
        key, k_prior, k_s = jax.random.split(state.key, 3)
        policy, opt_state, policy_var = state.policy, state.opt_state, state.policy_var

        # 2. first iteration: fit the observation normaliser. The original also "copies" the
        # initial controllers into the network before the first C-step so that the KL
        # reference (the network's linearisation) is the initial controller; we use the
        # initial controller as the first reference directly (docs/fidelity.md).
        if self.uses_net and c.refit_obs_norm:
            flat_state_obs = (traj.obs["state"] if isinstance(traj.obs, dict) else traj.obs)
            flat_state_obs = flat_state_obs.reshape(-1, flat_state_obs.shape[-1])
            images = None  # [M N, H, W, C]: the image policy's mean image is fitted too
            if isinstance(traj.obs, dict) and c.center_images:
                images = traj.obs["image"].reshape((-1,) + traj.obs["image"].shape[2:])
            norm = networks.fit_obs_normalizer(flat_state_obs, images=images)
            if images is None:  # no image, or raw pixels: keep the policy's (None, or all zeros)
                norm = norm._replace(image_mean=policy.obs_norm.image_mean)
            norm = jax.tree.map(lambda new, old: jnp.where(first, new, old), norm, policy.obs_norm)
            policy = policy._replace(obs_norm=norm)

        # 3. dynamics per condition, with the GMM prior
        prior_keys = jax.random.split(k_prior, M)

        # (one code path with a traced "fresh" flag, not lax.cond: under vmap over seeds the flag is
        # batched and a cond would run both EM fits)
        dyn_prior = self.update_priors(state.dyn_prior, prior_keys, traj.x, traj.u, fresh=first)
        dynamics = self.fit_dynamics(traj.x, traj.u, dyn_prior)

        # 4. cost model; the previous cost on the current samples for the step-size rule
        context = self.context(traj, policy)
        quad, sample_costs = self.quadratize(traj, cost_params, context)
        quad_prevcost, _ = self.quadratize(traj, prev_cost_params, context)

        # 5. reference controller of the C-step
        if self.uses_net:
            lin = self.linearize(policy, policy_var, traj)
            reference = jax.tree.map(lambda a, b: jnp.where(first, a, b), state.traj, lin)
        else:
            lin = state.traj
            reference = state.traj

        # 6. step size
        prev = state.prev
        if self.uses_net:
            P, A = jax.vmap(step_size.mdgps_improvement)(prev.dynamics, prev.cost, prev.lin, prev.new_traj,
                                                         dynamics, quad_prevcost, lin)
            shared = step_size.update_multiplier(jnp.mean(P), jnp.mean(A), state.step_mult[0],
                                                 c.min_step_mult, c.max_step_mult)
            new_mult = jnp.full((M,), shared)
        else:
            P, A = jax.vmap(step_size.trajopt_improvement)(prev.dynamics, prev.cost, prev.traj, dynamics,
                                                           quad_prevcost, state.traj)
            new_mult = jax.vmap(lambda p, a, m: step_size.update_multiplier(p, a, m, c.min_step_mult,
                                                                            c.max_step_mult))(P, A, state.step_mult)
        step_mult = jnp.where(first, state.step_mult, new_mult)

        # 7. C-step for every condition
        kl_bound = task.T * c.kl_step * step_mult
        new_traj, eta, kl, info = jax.vmap(
            lambda d, q, r, b, e: lqg.solve_with_info(d, q, r, b, e, c.entropy_weight, c.min_eta, c.max_eta)
        )(dynamics, quad, reference, kl_bound, state.eta)

        # 8. S-step
        s_loss = jnp.zeros(())
        if self.uses_net:
            policy, opt_state, policy_var, s_loss = self.s_step(policy, opt_state, new_traj, traj, k_s)

        new_prev = PrevModel(dynamics, quad, state.traj, new_traj, lin)
        cost_per_condition = jnp.mean(jnp.sum(sample_costs, axis=-1), axis=1)  # [M]
        best = state.best
        if best is not None:  # the controller that drew this iteration's samples is state.traj
            better = cost_per_condition < best.cost
            best = BestControllers(
                jax.tree.map(lambda new, old: jnp.where(better.reshape((M,) + (1,) * (old.ndim - 1)), new, old),
                             state.traj, best.traj),
                jnp.where(better, cost_per_condition, best.cost))
        new_state = MDGPSState(
            itr=state.itr + 1, key=key, traj=new_traj, eta=eta, step_mult=step_mult, dyn_prior=dyn_prior,
            policy=policy, opt_state=opt_state, policy_var=policy_var, prev=new_prev, best=best)
        finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(
            (new_traj, policy, policy_var))]))
        metrics = {
            "cost": jnp.mean(jnp.sum(sample_costs, axis=-1)),
            "cost_per_condition": cost_per_condition,
            "kl": kl, "kl_bound": kl_bound, "eta": eta, "step_mult": step_mult,
            "cstep_converged": info["converged"], "cstep_pd": info["pd_ok"],
            "s_step_loss": s_loss, "finite": finite,
            "success": jax.vmap(jax.vmap(task.success))(traj.x),
        }
        if traj.cost is not None:
            metrics["true_cost"] = jnp.mean(jnp.sum(traj.cost, axis=-1))
        return new_state, metrics

    @full_precision
    def _iteration(self, state: MDGPSState, cost_params=None) -> Tuple[MDGPSState, dict]:
        state, traj = self.sample(state)
        return self.update(state, traj, cost_params)
