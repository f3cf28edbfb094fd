"""An MJX step with an exact constraint solve for models whose only constraints are a few
joint limits (the reachers).

MJX solves the constraint problem of every step with an iterative solver (Newton or CG
inside a ``lax.while_loop``). Under ``vmap`` on a CPU that loop, with its line search, is
most of a contact-free arm's step, although the problem it solves is tiny: for hinge and
slide joints whose only constraints are their limits, the step's accelerations minimise

    0.5 (a - a0)^T M (a - a0) + sum_i 0.5 D_i min(J_i a - r_i, 0)^2

(MuJoCo's soft-constraint problem, a0 the unconstrained accelerations, one row i per
limited joint). The objective is convex and piecewise quadratic; on each active set S of
rows it is the quadratic whose minimiser is

    a_S = (M + J_S^T D_S J_S)^-1 (M a0 + J_S^T D_S r_S),

and the global minimiser is the a_S whose own active set is S. With R rows there are 2^R
candidates, evaluated at once (static shapes, no loop), so for R <= ``MAX_ROWS`` this is
exact where the iterative solver stops after ``opt.iterations`` steps. Everything else of
the step (kinematics, smooth dynamics, the constraint rows, the RK4 or Euler integration)
is MJX's own.

``step_fn(mj_model, exact_limits)`` returns ``mjx.step`` or this step; ``reason(mj_model)``
says why a model does not qualify (None if it does).
"""

from __future__ import annotations

import itertools
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from s3g_jax import linalg

MAX_ROWS = 4  # 16 candidate active sets

_RK4_A = (0.5, 0.5, 1.0)  # the diagonal of the classic tableau (its only non-zeros; also its nodes)
_RK4_B = (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)


def reason(m: mujoco.MjModel) -> Optional[str]:
    """Why the exact limit solve does not apply to ``m`` (None if it does)."""
    T = mujoco.mjtJoint
    if not np.all(np.isin(m.jnt_type, (T.mjJNT_HINGE, T.mjJNT_SLIDE))):
        return "it has free or ball joints"
    if m.na:
        return "it has actuator activations"
    if m.neq:
        return "it has equality constraints"
    if np.any(m.dof_frictionloss > 0) or np.any(m.tendon_frictionloss > 0):
        return "it has friction loss"
    if m.ntendon and np.any(m.tendon_limited):
        return "it has tendon limits"
    dis = m.opt.disableflags
    if not (dis & mujoco.mjtDisableBit.mjDSBL_CONTACT or dis & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT):
        return "contacts are enabled"
    if m.opt.integrator not in (mujoco.mjtIntegrator.mjINT_RK4, mujoco.mjtIntegrator.mjINT_EULER):
        return "its integrator is neither RK4 nor Euler"
    if int(np.sum(m.jnt_limited)) > MAX_ROWS:
        return f"it has more than {MAX_ROWS} limited joints"
    return None


def _spd_solve(H: jax.Array, b: jax.Array) -> jax.Array:
    """a with H a = b for symmetric positive definite H [..., n, n], b [..., n]: Cholesky
    unrolled over the static, small n. ``linalg.cho_solve(linalg.cholesky(H), b)`` gives the
    same solve with ``fori_loop``s; inside the four RK4 stages of every substep it made the
    reacher's MJX step 9 % slower (256 MDPs, alternated in one process)."""
    n = H.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        L[j][j] = jnp.sqrt(H[..., j, j] - sum(L[j][k] ** 2 for k in range(j)))
        for i in range(j + 1, n):
            L[i][j] = (H[..., i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[..., i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return jnp.stack(x, axis=-1)


@linalg.full_precision
def solve_limits(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """The exact constraint solve (module docstring) of one MDP: sets ``qacc``,
    ``qfrc_constraint`` and the rows' forces, as ``mjx.solve`` does. ``d`` holds the smooth
    dynamics and the constraint rows (``efc_J [R, nv]``, ``efc_D [R]``, ``efc_aref [R]``;
    rows of joints away from their limits are zero)."""
    J, D, r = d._impl.efc_J, d._impl.efc_D, d._impl.efc_aref
    R = J.shape[0]
    if R == 0:
        return d.replace(qacc=d.qacc_smooth)
    S = jnp.asarray(np.array(list(itertools.product((0.0, 1.0), repeat=R))), J.dtype)  # [2^R, R]
    M = mjx.full_m(m, d)
    DS = S * D
    H = M[None] + jnp.einsum("ri,kr,rj->kij", J, DS, J)
    a = _spd_solve(H, d.qfrc_smooth[None] + (DS * r) @ J)  # [2^R, nv]
    jar = a @ J.T - r
    da = a - d.qacc_smooth
    cost = 0.5 * jnp.einsum("ki,ij,kj->k", da, M, da) + 0.5 * jnp.sum(D * jnp.minimum(jar, 0.0) ** 2, -1)
    # The minimiser is the candidate consistent with its own active set; the true objective
    # breaks ties (and stands in if rounding leaves no candidate consistent).
    consistent = jnp.all(jnp.where(S > 0, jar <= 0.0, jar >= 0.0), axis=-1)
    best = jnp.where(jnp.any(consistent), jnp.argmin(jnp.where(consistent, cost, jnp.inf)), jnp.argmin(cost))
    force = -D * jnp.minimum(jar[best], 0.0)
    return d.tree_replace({"qacc": a[best], "qfrc_constraint": J.T @ force, "_impl.efc_force": force})


def forward(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mjx.forward`` with the exact limit solve in place of the iterative solver."""
    d = mjx.fwd_position(m, d)
    d = mjx.sensor_pos(m, d)
    d = mjx.fwd_velocity(m, d)
    d = mjx.sensor_vel(m, d)
    d = mjx.fwd_actuation(m, d)
    d = mjx.fwd_acceleration(m, d)
    d = solve_limits(m, d)
    return mjx.sensor_acc(m, d)


def _rk4(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """MJX's RK4 step (``mjx.rungekutta4``) for hinge and slide joints (qpos integrates
    linearly) without activations, with ``forward`` above; ``d`` holds ``forward(m, d)``."""
    h = m.opt.timestep
    q0, v0, t0 = d.qpos, d.qvel, d.time
    qvel, qacc = _RK4_B[0] * v0, _RK4_B[0] * d.qacc
    kv, ka = v0, d.qacc
    for a, b in zip(_RK4_A, _RK4_B[1:]):
        kq = q0 + a * kv * h
        kv = v0 + a * ka * h
        d = forward(m, d.replace(qpos=kq, qvel=kv, time=t0 + a * h))
        ka = d.qacc
        qvel, qacc = qvel + b * kv, qacc + b * ka
    return d.replace(qpos=q0 + qvel * h, qvel=v0 + qacc * h, time=t0 + h, qacc_warmstart=d.qacc)


def step(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """One simulator step: ``mjx.step`` with the exact limit solve (a model that qualifies,
    ``reason`` None; not checked here, ``step_fn`` checks)."""
    d = forward(m, d)
    if m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
        return _rk4(m, d)
    return mjx.euler(m, d)


def step_fn(mj_model: mujoco.MjModel, exact_limits: bool) -> Callable[[mjx.Model, mjx.Data], mjx.Data]:
    """``mjx.step``, or ``step`` above if ``exact_limits`` (ValueError if the model does not
    qualify, saying why)."""
    if not exact_limits:
        return mjx.step
    why = reason(mj_model)
    if why is not None:
        raise ValueError(f"exact_limits: the model does not qualify ({why}); set exact_limits=False")
    return step
