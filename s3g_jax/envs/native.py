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

import hashlib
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
        self.params_digest = None
        self.lock = threading.Lock()

    def write_fields(self, fields: Dict[str, np.ndarray]) -> None:
        h = hashlib.blake2b(digest_size=16)
        for name in sorted(fields):
            a = np.ascontiguousarray(fields[name])
            h.update(name.encode())
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
        digest = h.digest()
        if digest == self.params_digest:
            return
        for name, value in fields.items():
            target = self.batch.expand(name)
            target[...] = np.asarray(value, np.float64).reshape(target.shape)
        if self.task.set_const:
            self.batch.set_const()
        self.params_digest = digest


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


def _fields(task, params) -> Dict[str, Array]:
    """Per-MDP changed model fields [B, ...] (the same function ``Task.model`` uses)."""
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


def _host(task, nthread: int, lead_ndim: int, mode: str, fields, qpos, qvel, u):
    """Callback body: fields/qpos/qvel/u have lead_ndim (or more, under vmap) leading axes."""
    qpos = np.asarray(qpos)
    extra = qpos.ndim - 1 - lead_ndim  # axes added by vmap (broadcast_all)
    nl = lead_ndim + extra
    lead_shape = qpos.shape[:nl]
    qp = _flatten(nl, qpos)
    qv = _flatten(nl, qvel)
    B = qp.shape[0]
    sim = _sim(task, B, nthread)
    flat_fields = {k: _flatten(nl, v) for k, v in fields.items()}
    with sim.lock:
        sim.write_fields(flat_fields)
        sim.qpos[:] = qp
        sim.qvel[:] = qv
        sim.warmstart[:] = 0.0  # a pure function of the inputs, whatever ran before
        if mode == "step":
            sim.ctrl[:] = _flatten(nl, u)
            stage = mujoco.mjtStage.mjSTAGE_VEL if task.mj_model.nsensordata else mujoco.mjtStage.mjSTAGE_NONE
            sim.batch.step(nstep=task.substeps, stage=stage)
        else:
            sim.ctrl[:] = 0.0
            sim.batch.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)
        out = (
            np.array(sim.qpos, np.float32).reshape(lead_shape + (-1,)),
            np.array(sim.qvel, np.float32).reshape(lead_shape + (-1,)),
            np.array(sim.sensordata, np.float32).reshape(lead_shape + (-1,)),
        )
    return out


def _call(task, params, qpos, qvel, u, nthread: int, mode: str):
    m = task.mj_model
    lead = qpos.shape[:-1]
    sizes = {k: jnp.shape(v)[0] if jnp.ndim(v) else None for k, v in params.items()}
    if any(b != lead[0] for b in sizes.values()):
        raise ValueError(f"task {task.name!r}: params need the state's leading axis B={lead[0]}, got {sizes}")
    fields = _fields(task, params)
    _check(task, fields)
    out_shape = (
        jax.ShapeDtypeStruct(lead + (m.nq,), jnp.float32),
        jax.ShapeDtypeStruct(lead + (m.nv,), jnp.float32),
        jax.ShapeDtypeStruct(lead + (m.nsensordata,), jnp.float32),
    )

    def cb(fields, qpos, qvel, u):
        return _host(task, nthread, len(lead), mode, fields, qpos, qvel, u)

    return jax.pure_callback(
        cb, out_shape, fields, qpos, qvel, u, vmap_method="broadcast_all"
    )


def native_step(task, params, qpos: Array, qvel: Array, u: Array, nthread: int = 0) -> Tuple[Array, Array, Array]:
    """One control step of B MDPs in native MuJoCo.

    Args:
      task: the ``Task``.
      params: its parameter dict, every leaf with leading axis B (one MDP per simulation).
      qpos [B, nq], qvel [B, nv]: the state; u [B, dU]: the controls (held for
        ``task.substeps`` simulator steps).
      nthread: threads of the batch (0: all CPUs).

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
    return _call(task, params, qpos, qvel, u, nthread, "step")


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
