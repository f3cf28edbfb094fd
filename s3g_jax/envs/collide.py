"""MJX's capsule-box contact in closed form, for capsules that move in a plane through a box.

MJX collides a capsule with a box through its general convex routine
(``collision_convex.capsule_convex``): the six face supports, the segment clipped against
the four side planes of the least-penetrated face (two face contacts), and the closest points
of the capsule's segment to each of the box's twelve edges (one possible edge contact, which
replaces the first face contact), all batched over the box as a mesh. On a CPU under ``vmap``
that routine is most of the cheetah's step: its eight capsule-wall pairs cost more than the
rest of the step together.

When the capsule's axis lies in a plane y = const of the box's frame and that plane cuts the
box strictly inside its y extent with room for the capsule's radius (a planar mechanism, every
hinge about y and every slide in x-z, against an axis-aligned wall), the routine's geometry
is two-dimensional: the capsule's points all have the same y, so the y side planes never clip,
and the eight edges in the planes y = +-h_y are at least h_y - |y| > radius from the capsule,
so only the four edges along y (the rectangle's corners in x-z) can give an edge contact.
``planar_capsule_box`` evaluates the routine with those terms dropped, the same formulas in the
same order otherwise (the clipping, the 1e-6 regularisations of MJX's segment-segment closest
points, the tie-breaks of its argmin/argmax, ``make_frame``), so it returns the same two
contacts per pair: distance (1 for "no contact", as MJX), position and frame, to float32
rounding. It is not a different contact model: where MJX's heuristic differs from the exact
distance (for instance its face contacts need all six face supports negative), this follows
MJX.

``step_fn(mj_model, planar_walls, step)`` wraps a step function (``mjx.step`` or
``physics.step``) so that, while it is traced, MJX's collision table maps (capsule, box) to
``capsule_box``; the entry is restored when tracing returns, so other models (and untraced
code) keep MJX's collider. ``reason(mj_model)`` says why a model does not qualify (None if it
does). The check reads the base model: task parameters must not rotate the box out of the
plane, move the capsules' plane, or grow a radius past the box's y extent (the cheetah's only
parameter moves the wall in z). Not thread-safe against a plain MJX step traced at the same
time in another thread (the table is module state).
"""

from __future__ import annotations

import functools
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_convex, collision_driver
from mujoco.mjx._src.types import GeomType

_KEY = (GeomType.CAPSULE, GeomType.BOX)
_TOL = 1e-6  # planarity of the qualifying model at its reference pose
_SLAB_MARGIN = 1e-5  # m: the capsule's cross-section must stay this far inside the box in y


# ---------------------------------------------------------------------- the closed form
def _keep(one, *xs):
    """``xs`` unchanged (x / 1 is exact; booleans pass as 0/1), but computed once: XLA fuses
    chains of cheap elementwise operations into every consumer, recomputing them per consumer
    and per output element, while it does not duplicate a division. Without these the routine
    was three times slower on a CPU (``optimization_barrier`` is dropped there). ``one`` is a
    1 that XLA cannot fold."""
    def keep(x):
        if x.dtype == jnp.bool_:
            return (x.astype(one.dtype) / one) > 0.5
        return x / one
    return jax.tree_util.tree_map(keep, xs)


def _normalize3(x, y, z):
    """``mjx math.normalize`` of a 3-vector in components (its all-zero branch aside: the
    vectors normalised here are never within 1e-8 of zero where the result is used)."""
    n = jnp.sqrt(x * x + y * y + z * z)
    n = n + 1e-6 * (n == 0.0)
    return x / n, y / n, z / n


def _make_frame(x, y, z):
    """``mjx math.make_frame`` in components: rows a (the normal), b, c = a x b."""
    ax, ay, az = _normalize3(x, y, z)
    use_y = (-0.5 < ay) & (ay < 0.5)
    by0, bz0 = jnp.where(use_y, 1.0, 0.0), jnp.where(use_y, 0.0, 1.0)
    ab = jnp.where(use_y, ay, az)
    bx, by, bz = _normalize3(0.0 - ax * ab, by0 - ay * ab, bz0 - az * ab)
    nonzero = ((ax != 0) | (ay != 0) | (az != 0)).astype(ax.dtype)
    bx, by, bz = bx * nonzero, by * nonzero, bz * nonzero
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    return jnp.stack([jnp.stack([ax, ay, az], -1), jnp.stack([bx, by, bz], -1), jnp.stack([cx, cy, cz], -1)], -2)


def _corner(X, Z, hy, p0x, p0z, ex, ez, dbx, dbz, hlb, bmx, bmz, dy):
    """``math.closest_segment_to_segment_points`` of the box edge along y at the corner (X, Z)
    (from y = -h_y to +h_y, MJX's vertex order) and the capsule's segment p0 + s e (y = dy),
    with the terms that vanish for it dropped. Returns the edge point (X, ey, Z), the capsule
    point (cx, dy, cz) and the squared distance of ``mjx``'s degenerate-direction test."""
    # Lines' closest points: dir_a = (0, 1, 0) exactly, dir_a . dir_b = 0, denom = 1.
    tx, ty, tz = X - bmx, 0.0 - dy, Z - bmz
    dbt = dbx * tx + dbz * tz
    t_a = jnp.clip(-ty / (1.0 + 1e-6), -hy, hy)
    t_b = jnp.clip(dbt, -hlb, hlb)
    bbx, bbz = bmx + dbx * t_b, bmz + dbz * t_b  # best_b (its y is dy)
    # Both clipped: re-project each onto the other segment, keep the nearer pair.
    w = hy + hy
    t1 = jnp.clip(((dy + hy) * w) / (w * w + 1e-6), 0.0, 1.0)
    nay = -hy + t1 * w
    d1 = (bbx - X) ** 2 + (dy - nay) ** 2 + (bbz - Z) ** 2
    t2 = jnp.clip(((X - p0x) * ex + (Z - p0z) * ez) / ((ex * ex + ez * ez) + 1e-6), 0.0, 1.0)
    nbx, nbz = p0x + t2 * ex, p0z + t2 * ez
    d2 = (X - nbx) ** 2 + (t_a - dy) ** 2 + (Z - nbz) ** 2
    near = d1 < d2
    ey = jnp.where(near, nay, t_a)
    cx, cz = jnp.where(near, bbx, nbx), jnp.where(near, bbz, nbz)
    return ey, cx, cz


def planar_capsule_box(cap_pos, cap_mat, cap_size, box_pos, box_mat, box_size):
    """MJX's ``capsule_convex`` for a capsule whose axis has no y component in the box's frame
    and whose plane lies inside the box's y extent by more than the radius (module docstring).

    Args (leading dimensions ``...`` broadcast, one entry per pair): cap_pos [..., 3], cap_mat
    [..., 3, 3] (world), cap_size [..., 3] (radius, half-length), box_pos [..., 3], box_mat
    [..., 3, 3], box_size [..., 3] (half sizes).

    Returns dist [..., 2], pos [..., 2, 3], frame [..., 2, 3, 3] as MJX's function (before the
    collision driver concatenates over pairs): distance (negative: penetration; 1: no
    contact), the contact midpoint, and the frame whose first row is the normal from the
    capsule to the box.
    """
    M = box_mat
    r, L = cap_size[..., 0], cap_size[..., 1]
    one = cap_pos[..., 0] * 0.0 + 1.0  # per pair, from the state (the sizes may be constants)
    hx, hy, hz = box_size[..., 0], box_size[..., 1], box_size[..., 2]

    # The capsule in the box's frame (mat^T v).
    def to_box(v):
        return [M[..., 0, i] * v[..., 0] + M[..., 1, i] * v[..., 1] + M[..., 2, i] * v[..., 2] for i in (0, 2, 1)]

    cx, cz, dy = to_box(cap_pos - box_pos)
    ax, az, _ = to_box(cap_mat[..., :, 2])
    sx, sz = ax * L, az * L
    p0x, p0z, p1x, p1z = cx - sx, cz - sz, cx + sx, cz + sz
    p0x, p0z, p1x, p1z, dy = _keep(one, p0x, p0z, p1x, p1z, dy)

    # Face supports, MJX's face order (-y, -z, +x, +y, +z, -x); argmax takes the first maximum
    # (written as elementwise comparisons, as everything here, rather than a reduce and a gather).
    sup = (
        -((dy + r) + hy),
        jnp.minimum(-((p0z + r) + hz), -((p1z + r) + hz)),
        jnp.minimum((p0x - r) - hx, (p1x - r) - hx),
        (dy - r) - hy,
        jnp.minimum((p0z - r) - hz, (p1z - r) - hz),
        jnp.minimum(-((p0x + r) + hx), -((p1x + r) + hx)),
    )
    has_support = functools.reduce(lambda a, b: a & b, [x < 0 for x in sup])
    best, best_sup = jnp.zeros(r.shape, jnp.int32), sup[0]
    for i, x in enumerate(sup[1:], 1):
        best, best_sup = jnp.where(x > best_sup, i, best), jnp.maximum(x, best_sup)
    on_x, on_y, on_z = (best == 2) | (best == 5), (best == 0) | (best == 3), (best == 1) | (best == 4)
    sign = jnp.where((best >= 2) & (best <= 4), 1.0, -1.0).astype(r.dtype)
    has_support, on_x, on_y, on_z, sign = _keep(one, has_support, on_x, on_y, on_z, sign)
    h_n = jnp.where(on_x, hx, jnp.where(on_y, hy, hz))

    # Clip the segment against the face's side planes: (x = +-hx) unless the face is an x
    # face, (z = +-hz) unless a z face; the y side planes never clip (|dy| < hy). A side
    # plane's normal is the face edge x the face normal: outward, of length 2 h of the axis
    # neither the face's nor the plane's.
    ex, ez = p1x - p0x, p1z - p0z
    planes = []
    for k, (p0k, p1k, hk) in enumerate(((p0x, p1x, hx), (p0z, p1z, hz))):
        length = 2.0 * jnp.where(on_y, hz if k == 0 else hx, hy)
        enabled = ~on_x if k == 0 else ~on_z
        for s in (-1.0, 1.0):
            N, pp = s * length, s * hk
            front0 = enabled & ((p0k - pp) * N > 1e-6)
            front1 = enabled & ((p1k - pp) * N > 1e-6)
            denom = N * (p1k - p0k)
            t = jnp.clip((pp * N - N * p0k) / (denom + 1e-6 * (denom == 0.0)), 0.0, 1.0)
            planes.append((front0, front1, p0x + t * ex, p0z + t * ez))
    n0x, n0z, n1x, n1z = p0x, p0z, p1x, p1z
    best0, best1 = jnp.zeros_like(r), jnp.zeros_like(r)
    both = jnp.zeros_like(has_support)
    for front0, front1, qx, qz in planes:
        # The candidate furthest along the segment from each end (MJX's argmax over planes).
        g0 = jnp.where(front0, (qx - p0x) * ex + (qz - p0z) * ez, 0.0)
        take0 = g0 > best0
        n0x, n0z, best0 = jnp.where(take0, qx, n0x), jnp.where(take0, qz, n0z), jnp.maximum(g0, best0)
        g1 = jnp.where(front1, (qx - p1x) * (-ex) + (qz - p1z) * (-ez), 0.0)
        take1 = g1 > best1
        n1x, n1z, best1 = jnp.where(take1, qx, n1x), jnp.where(take1, qz, n1z), jnp.maximum(g1, best1)
        both = both | (front0 & front1)
    mask = ~both
    n0x, n0z = jnp.where(mask, n0x, p0x), jnp.where(mask, n0z, p0z)
    n1x, n1z = jnp.where(mask, n1x, p1x), jnp.where(mask, n1z, p1z)
    mask = mask & ~((p0x - p1x) * (n0x - n1x) + (p0z - p1z) * (n0z - n1z) < 0)
    n0x, n0z, n1x, n1z, mask = _keep(one, n0x, n0z, n1x, n1z, mask)

    # Face contacts: the clipped points moved by the radius against the normal, projected
    # onto the face; the midpoints, and the depths along the normal.
    f0 = sign * h_n  # the face plane's coordinate
    face = []
    for qx, qz in ((n0x, n0z), (n1x, n1z)):
        qn = jnp.where(on_x, qx, jnp.where(on_y, dy, qz)) - sign * r
        fn = qn - ((qn - f0) * sign) * sign
        mid = (qn + fn) * 0.5
        pen = jnp.where(mask & has_support, (fn - qn) * sign, -1.0)
        face.append((jnp.where(on_x, mid, qx), jnp.where(on_y, mid, dy), jnp.where(on_z, mid, qz), pen))

    # Edge contact: only the four edges along y can be within the radius; MJX's edge order
    # (-x-z, +x-z, +x+z, -x+z) and its argmin (first minimum).
    dbx, dbz, len_b = *_normalize3(ex, 0.0, ez)[::2], jnp.sqrt(ex * ex + ez * ez)
    hlb = len_b * 0.5
    bmx, bmz = p0x + dbx * hlb, p0z + dbz * hlb
    edge = None
    for sx_, sz_ in ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)):
        X, Z = sx_ * hx, sz_ * hz
        ey, ecx, ecz = _corner(X, Z, hy, p0x, p0z, ex, ez, dbx, dbz, hlb, bmx, bmz, dy)
        vx, vy, vz = X - ecx, ey - dy, Z - ecz
        sq = vx * vx + vy * vy + vz * vz
        dist = jnp.sqrt(sq)
        cand = (dist, sq, vx, vy, vz, X, ey, Z, ecx, ecz, jnp.full_like(r, sx_), jnp.full_like(r, sz_))
        if edge is None:
            edge = cand
        else:
            take = dist < edge[0]
            edge = tuple(jnp.where(take, a, b) for a, b in zip(cand, edge))
    dist, sq, vx, vy, vz, X, ey, Z, ecx, ecz, sxe, sze = _keep(one, *edge)
    degenerate = sq < 1e-6
    nrm = dist + 1e-6 * (dist == 0.0)
    ux, uy, uz = vx / nrm, vy / nrm, vz / nrm
    front = (sxe * ux < 0) & (sze * uz < 0)
    pen_e = jnp.where(~degenerate & front, r - dist, -1.0)
    epos = ((X + (ecx + ux * r)) * 0.5, (ey + (dy + uy * r)) * 0.5, (Z + (ecz + uz * r)) * 0.5)
    u_n = jnp.where(on_x, ux, jnp.where(on_y, uy, uz))
    parallel = (jnp.abs(u_n * sign) > 0.99) & ~degenerate
    pen_f = jnp.minimum(face[0][3], face[1][3])
    has_edge = (pen_e > 0) & jnp.where(pen_f > 0, pen_e < pen_f, True) & ~parallel & front

    face, has_edge, pen_e, ux, uy, uz, epos = _keep(one, face, has_edge, pen_e, ux, uy, uz, epos)

    # Assemble (box frame), then back to the world.
    zero = jnp.zeros_like(r)
    fnx, fny, fnz = (jnp.where(a, -sign, zero) for a in (on_x, on_y, on_z))
    c0 = [jnp.where(has_edge, e, f) for e, f in zip(epos, face[0][:3])]
    c1 = list(face[1][:3])
    m0 = [jnp.where(has_edge, e, f) for e, f in zip((ux, uy, uz), (fnx, fny, fnz))]
    m1 = [fnx, fny, fnz]
    dist = jnp.stack([-jnp.where(has_edge, pen_e, face[0][3]), -jnp.where(has_edge, -1.0, face[1][3])], -1)

    def to_world(v, origin):
        out = [M[..., i, 0] * v[0] + M[..., i, 1] * v[1] + M[..., i, 2] * v[2] for i in range(3)]
        if origin is not None:
            out = [origin[..., i] + out[i] for i in range(3)]
        return jnp.stack(out, -1)

    pos = jnp.stack([to_world(c0, box_pos), to_world(c1, box_pos)], -2)
    frame = jnp.stack([_make_frame(*jnp.moveaxis(to_world(n, None), -1, 0)) for n in (m0, m1)], -3)
    return dist, pos, frame


def capsule_box(m: mjx.Model, d: mjx.Data, key, geom: jax.Array):
    """Drop-in for MJX's ``_COLLISION_FUNC[(CAPSULE, BOX)]`` (``collision_convex.capsule_convex``)
    for qualifying models: the contacts of the pairs ``geom [P, 2]`` (capsule, box), two per
    pair, concatenated over pairs as MJX's collider does (dist [2P], pos [2P, 3], frame
    [2P, 3, 3])."""
    del key
    g1, g2 = geom.T
    dist, pos, frame = planar_capsule_box(
        d.geom_xpos[g1], d.geom_xmat[g1], m.geom_size[g1], d.geom_xpos[g2], d.geom_xmat[g2], m.geom_size[g2]
    )
    return dist.reshape(-1), pos.reshape(-1, 3), frame.reshape(-1, 3, 3)


capsule_box.ncon = 2  # as capsule_convex: the contact layout (make_condim) is unchanged


# ---------------------------------------------------------------------- which models qualify
def capsule_box_pairs(m: mujoco.MjModel):
    """The (capsule, box) geom pairs MJX collides for ``m`` (explicit pairs and filtered ones)."""
    return [(int(g1), int(g2)) for g1, g2, _ in collision_driver.geom_pairs(m)
            if (int(m.geom_type[g1]), int(m.geom_type[g2])) == (int(_KEY[0]), int(_KEY[1]))]


def _geom_name(m: mujoco.MjModel, g: int) -> str:
    return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom {g}"


def reason(m: mujoco.MjModel) -> Optional[str]:
    """Why the planar capsule-box contact does not apply to ``m`` (None if it does): every
    capsule-box pair needs a box fixed in the world whose local y axis is the world's y axis,
    and a capsule that moves in a plane y = const (every joint between it and the world a
    hinge about y or a slide in x-z, its axis in x-z) inside the box's y extent by more than
    its radius. Checked at the model's reference pose; the mechanism keeps it at every pose."""
    if m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
        return "contacts are disabled"
    pairs = capsule_box_pairs(m)
    if not pairs:
        return "it has no capsule-box contact pairs"
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    for cap, box in pairs:
        what = f"pair {_geom_name(m, cap)}-{_geom_name(m, box)}"
        b = int(m.geom_bodyid[box])
        chain = []
        while b != 0:
            chain.append(b)
            b = int(m.body_parentid[b])
        if any(m.body_dofnum[b] or m.body_mocapid[b] >= 0 for b in chain):
            return f"{what}: the box moves"
        mb = d.geom_xmat[box].reshape(3, 3)
        if abs(abs(mb[1, 1]) - 1.0) > _TOL:
            return f"{what}: the box's y axis is not the world's y axis"
        b = int(m.geom_bodyid[cap])
        while b != 0:
            for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
                t, ay = m.jnt_type[j], abs(d.xaxis[j][1])
                if t == mujoco.mjtJoint.mjJNT_HINGE and abs(ay - 1.0) > _TOL:
                    return f"{what}: a hinge of the capsule's chain is not about y"
                if t == mujoco.mjtJoint.mjJNT_SLIDE and ay > _TOL:
                    return f"{what}: a slide of the capsule's chain is not in the x-z plane"
                if t in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_BALL):
                    return f"{what}: the capsule's chain has a free or ball joint"
            if m.body_mocapid[b] >= 0:
                return f"{what}: the capsule is on a mocap body"
            b = int(m.body_parentid[b])
        if abs(d.geom_xmat[cap].reshape(3, 3)[1, 2]) > _TOL:
            return f"{what}: the capsule's axis is not in the x-z plane"
        room = m.geom_size[box, 1] - abs(d.geom_xpos[cap][1] - d.geom_xpos[box][1]) - m.geom_size[cap, 0]
        if room <= _SLAB_MARGIN:
            return f"{what}: the capsule does not lie inside the box's y extent by more than its radius"
    return None


# ---------------------------------------------------------------------- the step
def _check_mjx() -> None:
    current = collision_driver._COLLISION_FUNC.get(_KEY)
    if current is not collision_convex.capsule_convex and current is not capsule_box:
        raise RuntimeError("planar_walls: MJX's capsule-box collider is not collision_convex.capsule_convex; "
                           "this MJX version is not supported")


def with_planar_walls(step: Callable[[mjx.Model, mjx.Data], mjx.Data]) -> Callable[[mjx.Model, mjx.Data], mjx.Data]:
    """``step`` traced with ``capsule_box`` in MJX's collision table (restored afterwards)."""

    @functools.wraps(step)
    def planar_step(m: mjx.Model, d: mjx.Data) -> mjx.Data:
        _check_mjx()
        table = collision_driver._COLLISION_FUNC
        old = table[_KEY]
        table[_KEY] = capsule_box
        try:
            return step(m, d)
        finally:
            table[_KEY] = old

    planar_step.planar_walls = True
    return planar_step


def step_fn(mj_model: mujoco.MjModel, planar_walls: bool,
            step: Callable[[mjx.Model, mjx.Data], mjx.Data] = mjx.step) -> Callable[[mjx.Model, mjx.Data], mjx.Data]:
    """``step`` unchanged, or with the planar capsule-box contact if ``planar_walls``
    (ValueError if the model does not qualify, saying why)."""
    if not planar_walls:
        return step
    why = reason(mj_model)
    if why is not None:
        raise ValueError(f"planar_walls: the model does not qualify ({why}); set planar_walls=False")
    _check_mjx()
    return with_planar_walls(step)
