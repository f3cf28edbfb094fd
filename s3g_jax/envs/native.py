"""The native MuJoCo backend: many MDPs of one task stepped by ``mujoco.batch.Batch``.

``native_step`` and ``native_reset`` are JAX functions (``jax.pure_callback``): they
work inside ``jax.jit`` and ``lax.scan`` (closed loop: the policy runs in JAX, the
physics in MuJoCo's C engine on a thread pool), and under ``jax.vmap`` (extra leading
axes are flattened into more simulations). They are not differentiable.

One MDP per simulation: ``params`` has a leading axis B like the state. Each MDP's
model fields come from ``task.param_fields`` evaluated in JAX on the base fields,
exactly as ``Task.model(params)`` does for MJX (same function, same dtype), and are
written into the batch's per-simulation fields (``Batch.expand``). When
``task.set_const`` is true, ``Batch.set_const()`` then recomputes the constants
derived from them (``body_subtreemass``, ``dof_invweight0``, ...), which
``Task.model`` leaves at the base model's values. The fields are rewritten (and
``set_const`` rerun) only when the parameters change between calls.

State convention: a call takes (qpos, qvel) and returns (qpos, qvel, sensordata)
with the sensors evaluated at the returned state (``mjSTAGE_VEL``: position and
velocity sensors; acceleration sensors are not current; a model without sensors skips
that second evaluation, which costs about one substep). Controls are held for
``task.substeps`` simulator steps and clamped to ``ctrlrange`` by MuJoCo. Values
cross the boundary as float32; the simulation itself runs in float64.
"""

from __future__ import annotations

import os
import threading
from typing import Dict, Tuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mujoco import batch as mjbatch

Array = jax.Array

_BATCHES: Dict[Tuple[int, int, int], "_Sim"] = {}
_LOCK = threading.Lock()


class _Sim:
    """A cached Batch of one task with the last parameters written into it."""

    def __init__(self, task, nsim: int, nthread: int):
        m = task.mj_model
        if m.na:
            raise ValueError(f"task {task.name!r}: the native backend carries qpos and qvel only, and this model has "
                             f"actuator activations (na = {m.na}); use backend='mjx'")
        self.task = task  # keeps the task alive, so its id is not reused
        self.batch = mjbatch.Batch(m, nsim=nsim, nthread=nthread)
        b = self.batch
        self.qpos, self.qvel, self.ctrl = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl")
        self.sensordata = b.bind("sensordata")
        self.warmstart = b.bind("qacc_warmstart")
        self.written = None  # copies of the fields last written
        self.lock = threading.Lock()

    def write_fields(self, fields: Dict[str, np.ndarray]) -> None:
        last = self.written
        if (last is not None and last.keys() == fields.keys()
                and all(np.array_equal(last[k], fields[k]) for k in fields)):
            return  # a comparison of the last copies costs a tenth of hashing the fields
        for name, value in fields.items():
            target = self.batch.expand(name)
            target[...] = np.asarray(value, np.float64).reshape(target.shape)
        if self.task.set_const:
            self.batch.set_const()
        self.written = {k: np.array(v, copy=True) for k, v in fields.items()}


THREADS_ENV = "S3G_NATIVE_THREADS"


def default_threads() -> int:
    """Threads of a batch called with ``nthread=0``: the ``S3G_NATIVE_THREADS`` environment
    variable if set (several training processes sharing the cores set it to their share), else
    0 (MuJoCo's choice: every core)."""
    value = os.environ.get(THREADS_ENV, "")
    if not value:
        return 0
    try:
        n = int(value)
    except ValueError:
        n = -1
    if n < 0:
        raise ValueError(f"environment variable {THREADS_ENV}={value!r}: must be a whole number >= 0 "
                         f"(0: every core); unset it or fix it")
    return n


def _sim(task, nsim: int, nthread: int) -> _Sim:
    nthread = nthread or default_threads()
    key = (id(task), nsim, nthread)
    with _LOCK:
        sim = _BATCHES.get(key)
        if sim is None or sim.task is not task:
            sim = _Sim(task, nsim, nthread)
            _BATCHES[key] = sim
        return sim


def clear_cache() -> None:
    """Drop every cached Batch."""
    with _LOCK:
        _BATCHES.clear()


def model_fields(task, params) -> Dict[str, Array]:
    """Per-MDP changed model fields [B, ...] (the same function ``Task.model`` uses), for
    ``native_step(..., fields=...)``: computed once before a loop over control steps instead
    of at every step."""
    base = {k: jnp.asarray(v) for k, v in task.base_fields.items()}
    return jax.vmap(lambda p: dict(task.param_fields(base, p)))(params)


def _check(task, fields: Dict[str, Array]) -> None:
    allowed = set(mjbatch.MODEL_FIELDS)
    bad = [n for n in fields if n not in allowed]
    if bad:
        raise ValueError(f"task {task.name!r}: param_fields returns fields the batch cannot vary: {bad}")


def _flatten(lead_ndim: int, a: np.ndarray) -> np.ndarray:
    """Merge the first lead_ndim axes (the simulations) into one."""
    a = np.asarray(a)
    return a.reshape((-1,) + a.shape[lead_ndim:])


def _host(task, nthread: int, lead_ndim: int, mode: str, fields, z):
    """Callback body: ``z`` [..., nq + nv + nu] packs qpos, qvel and u (one array each way:
    every array crossing a callback costs about 30 us); fields and z have lead_ndim (or more,
    under vmap) leading axes. Returns [..., nq + nv + nsensordata]."""
    m = task.mj_model
    z = np.asarray(z)
    extra = z.ndim - 1 - lead_ndim  # axes added by vmap (broadcast_all)
    nl = lead_ndim + extra
    lead_shape = z.shape[:nl]
    z = _flatten(nl, z)
    B = z.shape[0]
    sim = _sim(task, B, nthread)
    flat_fields = {k: _flatten(nl, v) for k, v in fields.items()}
    out = np.empty((B, m.nq + m.nv + m.nsensordata), np.float32)
    with sim.lock:
        sim.write_fields(flat_fields)
        sim.qpos[:] = z[:, :m.nq]
        sim.qvel[:] = z[:, m.nq:m.nq + m.nv]
        sim.warmstart[:] = 0.0  # a pure function of the inputs, whatever ran before
        if mode == "step":
            sim.ctrl[:] = z[:, m.nq + m.nv:]
            stage = mujoco.mjtStage.mjSTAGE_VEL if m.nsensordata else mujoco.mjtStage.mjSTAGE_NONE
            sim.batch.step(nstep=task.substeps, stage=stage)
        else:
            sim.ctrl[:] = 0.0
            sim.batch.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)
        out[:, :m.nq] = sim.qpos
        out[:, m.nq:m.nq + m.nv] = sim.qvel
        out[:, m.nq + m.nv:] = sim.sensordata
    return out.reshape(lead_shape + (-1,))


def _call(task, params, qpos, qvel, u, nthread: int, mode: str, fields=None):
    m = task.mj_model
    lead = qpos.shape[:-1]
    sizes = {k: jnp.shape(v)[0] if jnp.ndim(v) else None for k, v in params.items()}
    if any(b != lead[0] for b in sizes.values()):
        raise ValueError(f"task {task.name!r}: params need the state's leading axis B={lead[0]}, got {sizes}")
    if fields is None:
        fields = model_fields(task, params)
    else:
        want = jax.eval_shape(lambda p: model_fields(task, p), params)
        if {k: jnp.shape(v) for k, v in fields.items()} != {k: v.shape for k, v in want.items()}:
            raise ValueError(f"task {task.name!r}: fields must be model_fields(task, params) of these params")
    _check(task, fields)
    out_shape = jax.ShapeDtypeStruct(lead + (m.nq + m.nv + m.nsensordata,), jnp.float32)

    def cb(fields, z):
        return _host(task, nthread, len(lead), mode, fields, z)

    z = jnp.concatenate([qpos, qvel, u], axis=-1)
    out = jax.pure_callback(cb, out_shape, fields, z, vmap_method="broadcast_all")
    return out[..., :m.nq], out[..., m.nq:m.nq + m.nv], out[..., m.nq + m.nv:]


def native_step(task, params, qpos: Array, qvel: Array, u: Array, nthread: int = 0,
                fields=None) -> Tuple[Array, Array, Array]:
    """One control step of B MDPs in native MuJoCo.

    Args:
      task: the ``Task``.
      params: its parameter dict, every leaf with leading axis B (one MDP per simulation).
      qpos [B, nq], qvel [B, nv]: the state; u [B, dU]: the controls (held for
        ``task.substeps`` simulator steps).
      nthread: threads of the batch (0: all CPUs).
      fields: ``model_fields(task, params)``, if already computed (inside a loop over
        control steps, compute it once outside); None computes it here.

    Returns:
      (qpos [B, nq], qvel [B, nv], sensordata [B, nsensordata]) float32 at the new
      state; ``task.features(qpos, qvel, sensordata)`` per row gives x.
    """
    m = task.mj_model
    qpos = jnp.asarray(qpos, jnp.float32)
    qvel = jnp.asarray(qvel, jnp.float32)
    u = jnp.asarray(u, jnp.float32)
    if qpos.ndim != 2 or qpos.shape[-1] != m.nq or qvel.shape != qpos.shape[:-1] + (m.nv,):
        raise ValueError(f"qpos/qvel must be [B, {m.nq}] / [B, {m.nv}], got {qpos.shape} / {qvel.shape}")
    if u.shape != qpos.shape[:-1] + (m.nu,):
        raise ValueError(f"u must be [B, {m.nu}], got {u.shape}")
    return _call(task, params, qpos, qvel, u, nthread, "step", fields)


def native_reset(task, params, nthread: int = 0) -> Tuple[Array, Array, Array]:
    """Initial state of B MDPs (``task.qpos0``/``qvel0``, forward only).

    Returns (qpos [B, nq], qvel [B, nv], sensordata [B, nsensordata]) float32.
    """
    m = task.mj_model
    leaf = jax.tree_util.tree_leaves(params)[0]
    if jnp.ndim(leaf) < 1:
        raise ValueError(f"task {task.name!r}: params need a leading MDP axis B")
    lead = (jnp.shape(leaf)[0],)
    qpos = jnp.broadcast_to(jnp.asarray(task.qpos0, jnp.float32), lead + (m.nq,))
    qvel = jnp.broadcast_to(jnp.asarray(task.qvel0, jnp.float32), lead + (m.nv,))
    u = jnp.zeros(lead + (m.nu,), jnp.float32)
    return _call(task, params, qpos, qvel, u, nthread, "reset")


def native_state_vector(task, qpos: Array, qvel: Array, sensordata: Array) -> Array:
    """x [B, dX] from native outputs (``task.features`` per row)."""
    return jax.vmap(task.features)(qpos, qvel, sensordata)
