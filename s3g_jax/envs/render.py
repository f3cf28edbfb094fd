"""A pure-JAX pinhole camera: one ray per pixel through ``mjx.ray``, flat colours.

``render(m, d)`` images the scene from one of the model's cameras. It is a pure
function of ``(m, d)``, so it works inside ``jax.jit`` and under ``jax.vmap`` over
MDPs (one image per model/data pair).

Image convention: ``image[i, j]`` is pixel row ``i`` (row 0 at the TOP of the image)
and column ``j`` (column 0 at the LEFT). The camera follows MuJoCo's convention: it
looks along its frame's -z axis, its +x axis points to the right of the image and
its +y axis to the top. ``fovy`` (degrees) is the full vertical field of view, and
pixels are square (horizontal field from the aspect ratio W / H), as MuJoCo's own
renderer does for an offscreen buffer of the same size.

Shading is flat: a pixel takes the RGB of the geom its ray hits first
(``m.geom_rgba``; geoms of alpha 0 are invisible), or ``background`` when the ray
hits nothing. An optional mild depth shading darkens farther hits.

Geom types: ``mjx.ray`` intersects planes, spheres, capsules, ellipsoids, boxes
and meshes; it silently skips cylinders, which this module intersects itself, so
cylinders render too. Height fields, SDFs and flexes are not rendered.

``mjx.ray`` alone fails on a model without materials (it indexes ``mat_rgba`` with
every geom's material id); ``cast`` works around it, so any model renders.
"""

from __future__ import annotations

import functools
from typing import Any, Optional, Sequence, Tuple, Union

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from s3g_jax.envs.base import num_mdps

Array = jax.Array

# MuJoCo's renderer shows geom groups 0, 1 and 2 by default.
DEFAULT_GEOMGROUP = (1, 1, 1, 0, 0, 0)


def camera_index(m, camera: Union[int, str]) -> int:
    """The id of ``camera`` (an id or a name) in ``m`` (an ``mjx.Model`` or ``MjModel``)."""
    ncam = int(m.ncam)
    if isinstance(camera, str):
        cid = mjx.name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid is None or cid < 0:
            raise ValueError(f"no camera named {camera!r}")
        return int(cid)
    cid = int(camera)
    if not 0 <= cid < ncam:
        raise ValueError(f"camera id {cid} out of range: the model has {ncam} camera(s)")
    return cid


def _pixel_grid(image_shape: Tuple[int, int], supersample: int) -> Tuple[np.ndarray, np.ndarray]:
    """Normalised image-plane coordinates of the ray samples, each [H*s, W*s].

    u in [-aspect, aspect] grows to the right, v in [-1, 1] grows upwards (row 0 at
    the top); both are in units of tan(fovy / 2).
    """
    H, W = image_shape
    s = supersample
    rows = (np.arange(H * s) + 0.5) / s  # pixel units, sample centres
    cols = (np.arange(W * s) + 0.5) / s
    v = 1.0 - 2.0 * rows / H
    u = (2.0 * cols / W - 1.0) * (W / H)
    uu, vv = np.meshgrid(u, v)  # [H*s, W*s], row index first
    return uu.astype(np.float32), vv.astype(np.float32)


def camera_rays(m: mjx.Model, d: Any, image_shape: Tuple[int, int], camera: Union[int, str] = 0,
                supersample: int = 1) -> Tuple[Array, Array]:
    """Origin [3] and unit world directions [H*s, W*s, 3] of the camera's ray samples."""
    cid = camera_index(m, camera)
    uu, vv = _pixel_grid(image_shape, supersample)
    th = jnp.tan(jnp.deg2rad(jnp.asarray(m.cam_fovy)[cid]) / 2.0)
    dirs_cam = jnp.stack([uu * th, vv * th, -jnp.ones_like(uu)], axis=-1)
    xmat = d.cam_xmat[cid].reshape(3, 3)  # columns: camera axes in world
    dirs = dirs_cam @ xmat.T
    dirs = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    return d.cam_xpos[cid], dirs


def project(m: mjx.Model, d: Any, points: Array, image_shape: Tuple[int, int],
            camera: Union[int, str] = 0) -> Array:
    """Image coordinates (row, col) [..., 2] of world points [..., 3], in pixels.

    Pixel (i, j) covers rows [i, i + 1) and columns [j, j + 1), so its centre is at
    (i + 0.5, j + 0.5). Points behind the camera give meaningless coordinates.
    """
    H, W = image_shape
    cid = camera_index(m, camera)
    th = jnp.tan(jnp.deg2rad(jnp.asarray(m.cam_fovy)[cid]) / 2.0)
    xmat = d.cam_xmat[cid].reshape(3, 3)
    p = (jnp.asarray(points) - d.cam_xpos[cid]) @ xmat  # camera frame
    depth = -p[..., 2]
    u = p[..., 0] / (depth * th)
    v = p[..., 1] / (depth * th)
    col = (u / (W / H) + 1.0) * W / 2.0
    row = (1.0 - v) * H / 2.0
    return jnp.stack([row, col], axis=-1)


def _geom_filter(m: mjx.Model, geomgroup: Sequence[int], flg_static: bool) -> np.ndarray:
    """Static mask of geoms a ray may hit, as in ``mjx.ray``."""
    keep = np.asarray(flg_static | (np.asarray(m.body_weldid)[np.asarray(m.geom_bodyid)] != 0))
    if geomgroup:
        group = np.array(geomgroup, dtype=bool)
        keep = keep & group[np.clip(np.asarray(m.geom_group), 0, len(group) - 1)]
    return keep


def _visible(m: mjx.Model, ids: np.ndarray) -> Array:
    """Dynamic mask: geoms of alpha 0 (or of a material with alpha 0) are invisible."""
    matid = jnp.asarray(m.geom_matid)[ids]
    vis = (matid != -1) | (m.geom_rgba[ids, 3] != 0)
    if int(m.nmat) > 0:
        mat_alpha = jnp.asarray(m.mat_rgba)[jnp.clip(matid, 0, None), 3]
        vis &= (matid == -1) | (mat_alpha != 0)
    return vis


def _ray_cylinder(size: Array, pnt: Array, vec: Array) -> Array:
    """Distance along vec from pnt (geom frame) to a z-axis cylinder of radius size[0],
    half-height size[1]; inf for a miss."""
    r, h = size[0], size[1]
    a = vec[0] ** 2 + vec[1] ** 2
    b = vec[0] * pnt[0] + vec[1] * pnt[1]
    c = pnt[0] ** 2 + pnt[1] ** 2 - r * r
    det = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(det, 0.0))
    a_safe = jnp.where(a < mujoco.mjMINVAL, 1.0, a)
    best = jnp.inf
    for x in ((-b - sq) / a_safe, (-b + sq) / a_safe):
        ok = (det >= mujoco.mjMINVAL) & (a >= mujoco.mjMINVAL) & (x >= 0)
        ok &= jnp.abs(pnt[2] + x * vec[2]) <= h
        best = jnp.minimum(best, jnp.where(ok, x, jnp.inf))
    vz_safe = jnp.where(jnp.abs(vec[2]) < mujoco.mjMINVAL, 1.0, vec[2])
    for side in (1.0, -1.0):
        x = (side * h - pnt[2]) / vz_safe
        px, py = pnt[0] + x * vec[0], pnt[1] + x * vec[1]
        ok = (jnp.abs(vec[2]) >= mujoco.mjMINVAL) & (x >= 0) & (px * px + py * py <= r * r)
        best = jnp.minimum(best, jnp.where(ok, x, jnp.inf))
    return best


def _ray_extra(m: mjx.Model, d: Any, pnt: Array, vec: Array, ids: np.ndarray) -> Tuple[Array, Array]:
    """Closest hit among the cylinders ``ids`` (which ``mjx.ray`` skips)."""
    xmat = d.geom_xmat[ids].reshape(-1, 3, 3)
    lp = jnp.einsum("gji,gj->gi", xmat, pnt - d.geom_xpos[ids])
    lv = jnp.einsum("gji,j->gi", xmat, vec)
    dist = jax.vmap(_ray_cylinder)(m.geom_size[ids], lp, lv)
    dist = jnp.where(_visible(m, ids), dist, jnp.inf)
    k = jnp.argmin(dist)
    return dist[k], jnp.asarray(ids)[k]


def cast(m: mjx.Model, d: Any, pnt: Array, vecs: Array, geomgroup: Sequence[int] = DEFAULT_GEOMGROUP,
         flg_static: bool = True) -> Tuple[Array, Array]:
    """First hits of the rays from pnt [3] along vecs [N, 3]: distance [N] (-1 for none)
    and geom id [N] (-1 for none). Supports every type ``mjx.ray`` does, plus cylinders."""
    if np.shape(m.mat_rgba)[0] == 0:
        # mjx.ray indexes mat_rgba with each geom's material id (-1 for none), which
        # fails on an empty table: give it one opaque dummy row, never selected otherwise.
        m = m.replace(mat_rgba=jnp.ones((1, 4), jnp.float32))
    dist, gid = jax.vmap(lambda v: mjx.ray(m, d, pnt, v, tuple(geomgroup), flg_static))(vecs)
    dist = jnp.where(gid < 0, jnp.inf, dist)
    keep = _geom_filter(m, geomgroup, flg_static)
    (cyl,) = np.nonzero(keep & (np.asarray(m.geom_type) == int(mujoco.mjtGeom.mjGEOM_CYLINDER)))
    if cyl.size:
        cdist, cid = jax.vmap(lambda v: _ray_extra(m, d, pnt, v, cyl))(vecs)
        closer = cdist < dist
        dist = jnp.where(closer, cdist, dist)
        gid = jnp.where(closer, cid, gid)
    hit = jnp.isfinite(dist)
    return jnp.where(hit, dist, -1.0), jnp.where(hit, gid, -1)


def render(
    m: mjx.Model,
    d: Any,
    image_shape: Tuple[int, int] = (64, 80),
    camera: Union[int, str] = 0,
    *,
    background: Sequence[float] = (0.0, 0.0, 0.0),
    geomgroup: Sequence[int] = DEFAULT_GEOMGROUP,
    depth_shading: float = 0.0,
    supersample: int = 1,
    rows_per_chunk: Optional[int] = 1,
) -> Array:
    """RGB image uint8 [H, W, 3] of the scene seen by camera ``camera`` (id or name).

    ``d`` must hold current kinematics (``mjx.forward`` or ``mjx.kinematics`` and
    ``mjx.camlight``), as after ``Task.reset``. Row 0 is the top of the image.

    Args:
      m, d: the MJX model and data of one scene.
      image_shape: (H, W).
      camera: the model's camera, an id or a name (names are resolved on the host).
      background: RGB in [0, 1] of pixels whose ray hits nothing.
      geomgroup: geom groups rendered (MuJoCo's default: 0, 1, 2).
      depth_shading: in [0, 1): the farthest hit of the image is darkened by this
        fraction, the nearest not at all, linearly in between; 0 is flat shading.
      supersample: s: s x s rays per pixel, averaged (antialiasing).
      rows_per_chunk: rays are cast one chunk of this many sample rows at a time
        (a sequential loop over chunks); None casts all of them at once. Small chunks
        bound the memory and run faster when many images are rendered under vmap
        (measured on CPU, 1024 images: 0.6 ms per image with 1 row per chunk, 3 ms
        with all rows at once).
    """
    H, W = image_shape
    s = int(supersample)
    pnt, dirs = camera_rays(m, d, image_shape, camera, s)
    flat = dirs.reshape(-1, 3)
    if rows_per_chunk is not None and rows_per_chunk < H * s:
        if (H * s) % rows_per_chunk:
            raise ValueError(f"rows_per_chunk={rows_per_chunk} must divide the {H * s} sample rows")
        chunks = dirs.reshape((H * s) // rows_per_chunk, rows_per_chunk * W * s, 3)
        dist, gid = jax.lax.map(lambda v: cast(m, d, pnt, v, geomgroup), chunks)
        dist, gid = dist.reshape(-1), gid.reshape(-1)
    else:
        dist, gid = cast(m, d, pnt, flat, geomgroup)
    hit = gid >= 0
    rgb = jnp.asarray(m.geom_rgba)[jnp.clip(gid, 0, None), :3]
    if depth_shading:
        dmax = jnp.max(jnp.where(hit, dist, -jnp.inf))
        dmin = jnp.min(jnp.where(hit, dist, jnp.inf))
        frac = jnp.clip((dist - dmin) / jnp.maximum(dmax - dmin, 1e-9), 0.0, 1.0)
        rgb = rgb * (1.0 - depth_shading * frac)[:, None]
    rgb = jnp.where(hit[:, None], rgb, jnp.asarray(background, rgb.dtype))
    rgb = rgb.reshape(H, s, W, s, 3).mean(axis=(1, 3))
    return jnp.clip(jnp.round(rgb * 255.0), 0, 255).astype(jnp.uint8)


def render_batch(task, params, chunk: Optional[int] = None, **kwargs) -> Array:
    """Images [M, H, W, 3] uint8 of the reset state of every MDP in ``params`` (leading axis M).

    Uses ``task.image_shape`` (default (64, 80)) and the model's camera 0 unless
    ``camera`` is given. All MDPs are rendered under one vmap, or ``chunk`` at a time
    when ``chunk`` is given. ``kwargs`` go to ``render``. The compiled function is
    cached per (task, chunk, kwargs).
    """
    params = {k: jnp.asarray(v) for k, v in params.items()}
    M = num_mdps(params)
    if chunk is not None and chunk >= M:
        chunk = None
    key = tuple(sorted((k, tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in kwargs.items()))
    return _batch_fn(task, chunk, key)(params)


@functools.lru_cache(maxsize=32)
def _batch_fn(task, chunk: Optional[int], kwargs_key: tuple):
    kwargs = dict(kwargs_key)
    image_shape = task.image_shape or (64, 80)

    def one(p):
        m = task.model(p)
        d = mjx.make_data(m)
        d = d.replace(qpos=jnp.asarray(task.qpos0, d.qpos.dtype), qvel=jnp.asarray(task.qvel0, d.qvel.dtype))
        d = mjx.kinematics(m, d)
        d = mjx.com_pos(m, d)
        d = mjx.camlight(m, d)
        return render(m, d, image_shape, **kwargs)

    if chunk is None:
        return jax.jit(jax.vmap(one))
    return jax.jit(lambda p: jax.lax.map(one, p, batch_size=int(chunk)))
