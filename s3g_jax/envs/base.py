"""The Task: a distribution of MDPs over one MJCF model, as pure functions.

A task is a frozen description (``Task``) plus pure functions of an explicit
parameter pytree. The parameters of ONE MDP are a dict of arrays (for example
``{"density": []}``); ``labeled()``, ``unlabeled()`` and ``test_sweep()`` return
the same dict with a leading MDP axis ``M``. Every function that takes
``params`` works on one MDP and is batched with ``jax.vmap``.

How parameters reach the physics: ``Task.param_fields(base, params)`` maps the
base model's fields (a dict of arrays, e.g. ``body_mass``) to the fields that
change, and the same function serves both backends: ``model(params)`` writes
them into an ``mjx.Model`` with ``.replace``; the native backend writes them into
``mujoco.batch.Batch`` per-simulation fields (see ``s3g_jax.envs.native``).

Environments know nothing of algorithms: they step physics, build the state
vector and observation, and evaluate the true cost and success.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Dict, NamedTuple, Optional, Sequence, Tuple

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

Array = jax.Array
Params = Dict[str, Array]


def num_mdps(params: Params) -> int:
    """The number of MDPs in a batch of parameters (the leading axis of its leaves)."""
    return int(jax.tree_util.tree_leaves(params)[0].shape[0])


class EnvState(NamedTuple):
    """State of ONE MDP during a rollout.

    data: the ``mjx.Data`` of the simulation; image: the camera image rendered at
    reset ([H, W, 3] uint8) for vision tasks, else a [0]-shaped placeholder.
    """

    data: Any
    image: Array


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """One family of MDPs.

    Attributes:
      name: registry name.
      xml: the MJCF text of the base model.
      T: horizon (control steps per episode).
      substeps: simulator steps per control step (each of ``timestep`` seconds).
      qpos0, qvel0: the (deterministic) initial state.
      splits: {"labeled", "unlabeled", "test"} -> parameter dicts with a leading M axis; a
        task may add named splits of its own (``split``), e.g. the MDPs a diagnostic uses.
      param_bounds: name -> (low, high) of the family; values outside raise.
      param_fields: (base fields dict, params of one MDP) -> dict of changed model
        fields. Base fields are ``jnp`` arrays of the base model.
      features: (qpos [nq], qvel [nv], sensordata [nsensordata]) -> x [dX].
      cost: (x [dX], u [dU], t) -> scalar, the true cost (twice differentiable).
      success_fn: x [T, dX] -> bool.
      varying: the parameter name shown on plots (e.g. "density").
      plot_value: params dict (with M axis) -> [M] x-axis values for Figure 3.
      image_shape: (H, W) of the camera image, or None for state-only tasks.
      obs_fn: (x [dX], image) -> observation; default: x itself.
      set_const: whether the native backend must call mj_setConst after writing
        the parameters (mass changes).
      exact_limits: step MJX with the exact solve of joint-limit-only constraint
        problems (``s3g_jax.envs.physics``) instead of MJX's iterative solver; only for
        models that qualify (``physics.reason``).
      planar_walls: collide capsules with boxes in MJX through the closed form of MJX's own
        capsule-box contact for capsules moving in a plane through an axis-aligned box
        (``s3g_jax.envs.collide``; same contacts to float32 rounding, cheaper); only for
        models that qualify (``collide.reason``).
      fixed_dims: indices of the state dimensions that stay constant within one MDP whatever
        the actions (a target's position, a planar body's height and its velocity): a fact
        of the model that a learner may use (the dynamics prior leaves them out of its
        mixture); a test checks it on rollouts in every split.
      dt: seconds per control step (timestep x substeps).
    """

    name: str
    xml: str
    T: int
    substeps: int
    qpos0: np.ndarray
    qvel0: np.ndarray
    splits: Dict[str, Params]
    param_bounds: Dict[str, Tuple[float, float]]
    param_fields: Callable[[Dict[str, Array], Params], Dict[str, Array]]
    features: Callable[[Array, Array, Array], Array]
    cost: Callable[[Array, Array, Array], Array]
    success_fn: Callable[[Array], Array]
    varying: str
    plot_value: Callable[[Params], np.ndarray]
    image_shape: Optional[Tuple[int, int]] = None
    obs_fn: Optional[Callable[[Array, Array], Any]] = None
    set_const: bool = False
    exact_limits: bool = False
    planar_walls: bool = False
    fixed_dims: Tuple[int, ...] = ()
    description: str = ""

    # ------------------------------------------------------------------ models
    @functools.cached_property
    def mj_model(self) -> mujoco.MjModel:
        return mujoco.MjModel.from_xml_string(self.xml)

    @functools.cached_property
    def mjx_model(self) -> mjx.Model:
        # Built eagerly even when first touched inside a trace, so it is a constant.
        with jax.ensure_compile_time_eval():
            return mjx.put_model(self.mj_model)

    @functools.cached_property
    def base_fields(self) -> Dict[str, np.ndarray]:
        """The base model's fields that ``param_fields`` may read (numpy copies)."""
        m = self.mj_model
        names = ("body_mass", "body_inertia", "body_pos", "geom_size", "geom_pos", "geom_rgba")
        out = {n: np.array(getattr(m, n)) for n in names}
        out["opt.gravity"] = np.array(m.opt.gravity)
        return out

    @functools.cached_property
    def mjx_step(self) -> Callable[[mjx.Model, Any], Any]:
        """One simulator step of the MJX backend (``mjx.step`` unless ``exact_limits`` or
        ``planar_walls``)."""
        from s3g_jax.envs import collide, physics

        return collide.step_fn(self.mj_model, self.planar_walls, physics.step_fn(self.mj_model, self.exact_limits))

    @property
    def dt(self) -> float:
        return float(self.mj_model.opt.timestep) * self.substeps

    @functools.cached_property
    def _dims(self) -> Tuple[int, int]:
        m = self.mj_model
        x = jax.eval_shape(
            self.features,
            jax.ShapeDtypeStruct((m.nq,), jnp.float32),
            jax.ShapeDtypeStruct((m.nv,), jnp.float32),
            jax.ShapeDtypeStruct((m.nsensordata,), jnp.float32),
        )
        return int(x.shape[0]), int(m.nu)

    @property
    def dX(self) -> int:
        return self._dims[0]

    @property
    def dU(self) -> int:
        return self._dims[1]

    @property
    def dO(self) -> int:
        """Size of the flat (non-image) part of the observation."""
        obs = jax.eval_shape(self.observe_x, jnp.zeros(self.dX), self._dummy_image())
        if isinstance(obs, dict):
            return int(obs["state"].shape[-1])
        return int(obs.shape[-1])

    def _dummy_image(self) -> Array:
        if self.image_shape is None:
            return jnp.zeros((0,), jnp.uint8)
        return jnp.zeros(self.image_shape + (3,), jnp.uint8)

    # ------------------------------------------------------------------ splits
    def labeled(self) -> Params:
        """Parameters of the labeled MDPs, leading axis M."""
        return self._split("labeled")

    def unlabeled(self) -> Params:
        """Parameters of the unlabeled MDPs, leading axis M."""
        return self._split("unlabeled")

    def test_sweep(self) -> Params:
        """Parameters of the evaluation sweep (a superset of labeled and unlabeled)."""
        return self._split("test")

    def split(self, which: str) -> Params:
        """Parameters of the named split, leading axis M (``labeled``, ``unlabeled``, ``test`` or one
        of the task's own). Raises ValueError naming the splits the task has."""
        if which not in self.splits:
            raise ValueError(f"task {self.name!r} has no split {which!r}; its splits: {', '.join(self.splits)}")
        return self._split(which)

    def _split(self, which: str) -> Params:
        return {k: jnp.asarray(v, jnp.float32) for k, v in self.splits[which].items()}

    def check_params(self, params: Params, batched: bool = True) -> None:
        """Raise ValueError if ``params`` is not a parameter pytree of this family.

        Only concrete values are range-checked (inside a trace only names and shapes are).
        """
        if not isinstance(params, dict) or set(params) != set(self.param_bounds):
            got = sorted(params) if isinstance(params, dict) else type(params).__name__
            raise ValueError(
                f"task {self.name!r}: parameters must be a dict with keys "
                f"{sorted(self.param_bounds)}, got {got}"
            )
        lead = None
        for k, v in params.items():
            if batched:
                if jnp.ndim(v) < 1:
                    raise ValueError(
                        f"task {self.name!r}: parameter {k!r} needs a leading MDP axis "
                        f"(shape [M, ...]); got a scalar. Use task.labeled() or add an axis."
                    )
                if lead is not None and jnp.shape(v)[0] != lead:
                    raise ValueError(f"task {self.name!r}: parameters disagree on the number of MDPs")
                lead = jnp.shape(v)[0]
            if isinstance(v, jax.core.Tracer):
                continue
            lo, hi = self.param_bounds[k]
            a = np.asarray(v)
            if not np.all(np.isfinite(a)) or a.min() < lo or a.max() > hi:
                raise ValueError(
                    f"task {self.name!r}: parameter {k!r} outside the family: values in "
                    f"[{a.min():.4g}, {a.max():.4g}], allowed [{lo:.4g}, {hi:.4g}]"
                )

    # ------------------------------------------------------------------ physics (ONE MDP)
    def model(self, params: Params) -> mjx.Model:
        """The ``mjx.Model`` of one MDP (its parameters written in)."""
        base = {k: jnp.asarray(v) for k, v in self.base_fields.items()}
        fields = dict(self.param_fields(base, params))
        m = self.mjx_model
        gravity = fields.pop("opt.gravity", None)
        if gravity is not None:
            m = m.replace(opt=m.opt.replace(gravity=gravity))
        return m.replace(**fields) if fields else m

    def reset(self, params: Params, key: Array) -> EnvState:
        """Initial state of one MDP (deterministic, as the original's x0var = 0).

        ``key`` is accepted for interface stability and unused.
        """
        del key
        m = self.model(params)
        d = mjx.make_data(m)
        d = d.replace(qpos=jnp.asarray(self.qpos0, d.qpos.dtype), qvel=jnp.asarray(self.qvel0, d.qvel.dtype))
        d = mjx.forward(m, d)
        return EnvState(d, self.render_initial(params, m, d))

    def render_initial(self, params: Params, m: mjx.Model, d: Any) -> Array:
        """The image the policy sees (t = 0 frame); a [0] placeholder without a camera."""
        del params
        if self.image_shape is None:
            return jnp.zeros((0,), jnp.uint8)
        from s3g_jax.envs import render

        return render.render(m, d, self.image_shape)

    def step(self, params: Params, state: EnvState, u: Array) -> EnvState:
        """Apply action u [dU] for ``substeps`` simulator steps."""
        chex.assert_shape(u, (self.dU,))
        m = self.model(params)
        d = state.data.replace(ctrl=u.astype(state.data.ctrl.dtype))

        sim_step = self.mjx_step

        def body(d, _):
            return sim_step(m, d), None

        d, _ = jax.lax.scan(body, d, None, length=self.substeps)
        return EnvState(refresh_sensors(m, d), state.image)

    def state_vector(self, state: EnvState) -> Array:
        """x [dX] of one MDP."""
        d = state.data
        return self.features(d.qpos, d.qvel, d.sensordata)

    def observe(self, state: EnvState) -> Any:
        """What the policy and the learned reward see."""
        return self.observe_x(self.state_vector(state), state.image)

    def observe_x(self, x: Array, image: Array) -> Any:
        return x if self.obs_fn is None else self.obs_fn(x, image)

    def true_cost(self, x: Array, u: Array, t: Array) -> Array:
        """The true per-step cost of the original RL config (for labeled MDPs)."""
        chex.assert_shape(x, (self.dX,))
        chex.assert_shape(u, (self.dU,))
        return self.cost(x, u, t)

    def success(self, x: Array) -> Array:
        """Whether a trajectory x [T, dX] succeeds (the paper's criterion)."""
        chex.assert_shape(x, (self.T, self.dX))
        return self.success_fn(x)


def refresh_sensors(m: mjx.Model, d: Any) -> Any:
    """Recompute position and velocity sensors at the current state.

    ``mjx.step`` evaluates sensors before integrating, so after a step they lag the
    state by one substep; the state vector must describe the state the policy acts in.
    Only kinematics and velocities are recomputed (no collision), and only for models
    with sensors.
    """
    if m.nsensordata == 0:
        return d
    d = mjx.kinematics(m, d)
    d = mjx.com_pos(m, d)
    d = mjx.com_vel(m, d)
    d = mjx.sensor_pos(m, d)
    return mjx.sensor_vel(m, d)


def geom_id(task_or_model, name: str) -> int:
    m = task_or_model.mj_model if isinstance(task_or_model, Task) else task_or_model
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    if i < 0:
        raise ValueError(f"no geom named {name!r}")
    return i


def body_id(task_or_model, name: str) -> int:
    m = task_or_model.mj_model if isinstance(task_or_model, Task) else task_or_model
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
    if i < 0:
        raise ValueError(f"no body named {name!r}")
    return i
