"""Videos of policy rollouts, rendered with MuJoCo's offscreen renderer (``mujoco.Renderer``).

    info = video.render_rollouts(task, policy, "rollout.gif", split="test", mdp=3, seed=0)
    video.save_observation_images(task, "images/", split="test")      # vision tasks

How a video is made: the policy is rolled out with ``s3g_jax.rollout.sample`` in the
chosen MDP (closed loop, with the evaluation's exploration noise unless ``noise=False``).
A rollout returns state vectors x, not MuJoCo states, so its actions are replayed open
loop through native MuJoCo from the task's ``qpos0``/``qvel0``, in a copy of the model
with that MDP's parameters written in (``task.param_fields``, and ``mj_setConst`` where
the task needs it), stepping exactly as the native backend does; each control step is
one frame. The rollout itself runs on the native backend (on MJX where native cannot run
the task), so the replay reproduces it; ``info["max_state_error"]`` reports the largest
difference between the replayed and the rolled-out state vectors.

Rendering needs OpenGL. On a machine without a display MuJoCo must use EGL or OSMesa:
set ``MUJOCO_GL=egl`` (or ``osmesa``) before mujoco is imported; when it is unset and
no display is present this module selects EGL, then OSMesa, itself. Debian packages:
``libegl1 libegl-mesa0 libgl1-mesa-dri`` (EGL) or ``libosmesa6`` (OSMesa). GIFs are
written with imageio (pillow); MP4 needs the ``imageio-ffmpeg`` package.
"""

from __future__ import annotations

import copy
import os
import sys
from typing import Optional, Union

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from s3g_jax import rollout
from s3g_jax.envs.base import num_mdps
from s3g_jax.evaluate import broadcast_controllers
from s3g_jax.types import LinearGaussianPolicy

MAX_FPS = 50.0


class RenderError(RuntimeError):
    """Rendering is not possible here (no OpenGL backend, no MP4 writer, ...)."""


# ---------------------------------------------------------------------- OpenGL
_GL_READY = False

_GL_HELP = ("offscreen rendering needs OpenGL. Without a display, set MUJOCO_GL=egl (Debian: apt-get install -y "
            "libegl1 libegl-mesa0 libgl1-mesa-dri) or MUJOCO_GL=osmesa (apt-get install -y libosmesa6) "
            "before starting Python")


def _gl_module():
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # older layouts
        from mujoco import gl_context  # type: ignore
    return gl_context


def _try_context(cls) -> bool:
    try:
        ctx = cls(64, 64)
        ctx.make_current()
        ctx.free()
        return True
    except Exception:
        return False


def ensure_gl() -> None:
    """Make sure ``mujoco.Renderer`` has a working OpenGL context class (headless: EGL or OSMesa)."""
    global _GL_READY
    if _GL_READY:
        return
    gl = _gl_module()
    at_import = str(getattr(gl, "_MUJOCO_GL", "")).lower()
    requested = os.environ.get("MUJOCO_GL", "").lower().strip()
    headless = sys.platform.startswith("linux") and not os.environ.get("DISPLAY") \
        and not os.environ.get("WAYLAND_DISPLAY")
    current = getattr(gl, "GLContext", None)
    if (at_import in ("egl", "osmesa") or not headless) and current is not None and _try_context(current):
        _GL_READY = True
        return
    # mujoco was imported without a working headless backend: swap one in.
    candidates = [requested] if requested in ("egl", "osmesa") else []
    candidates += [c for c in ("egl", "osmesa") if c not in candidates and c != at_import]
    errors = [f"MUJOCO_GL={at_import or '(unset)'}: no context"] if current is not None else []
    for name in candidates:
        try:
            if name == "egl":
                from mujoco.egl import GLContext as cls
            else:
                from mujoco.osmesa import GLContext as cls
        except Exception as e:  # a missing system library
            errors.append(f"{name}: {type(e).__name__}: {e}")
            continue
        if _try_context(cls):
            gl.GLContext = cls
            _GL_READY = True
            return
        errors.append(f"{name}: could not create a context")
    raise RenderError(f"{_GL_HELP} (tried {'; '.join(errors)})")


# ---------------------------------------------------------------------- native replay
def mdp_params(task, split: str, mdp: int):
    """The parameters of MDP ``mdp`` of ``split`` with a leading axis of 1."""
    params = task.split(split)
    M = num_mdps(params)
    if not 0 <= mdp < M:
        raise ValueError(f"mdp {mdp} out of range: the {split} split of {task.name!r} has {M} MDPs")
    return {k: v[mdp:mdp + 1] for k, v in params.items()}, M


def mdp_model(task, params_one) -> mujoco.MjModel:
    """A copy of the task's MjModel with one MDP's parameters (no leading axis) written in."""
    m = copy.deepcopy(task.mj_model)
    base = {k: jnp.asarray(v) for k, v in task.base_fields.items()}
    fields = jax.device_get(dict(task.param_fields(base, params_one)))
    for name, value in fields.items():
        value = np.asarray(value, np.float64)
        if name == "opt.gravity":
            m.opt.gravity[:] = value
            continue
        target = getattr(m, name)
        target[...] = value.reshape(target.shape)
    if task.set_const:
        mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


def replay(task, m: mujoco.MjModel, actions: np.ndarray):
    """Replay actions [T, dU] open loop from ``qpos0``/``qvel0`` as the native backend steps.

    Returns (qpos [T+1, nq], qvel [T+1, nv], x [T+1, dX]) float32: the state before each
    action and after the last.
    """
    d = mujoco.MjData(m)
    qpos = np.asarray(task.qpos0, np.float32)
    qvel = np.asarray(task.qvel0, np.float32)

    def settle(ctrl):
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        d.qacc_warmstart[:] = 0.0
        d.ctrl[:] = ctrl

    settle(np.zeros(m.nu))
    mujoco.mj_forward(m, d)
    qs, vs, xs = [], [], []
    for t in range(len(actions) + 1):
        qs.append(np.array(d.qpos, np.float32))
        vs.append(np.array(d.qvel, np.float32))
        xs.append(np.asarray(task.features(jnp.asarray(qs[-1]), jnp.asarray(vs[-1]),
                                           jnp.asarray(d.sensordata, jnp.float32))))
        if t == len(actions):
            break
        qpos, qvel = qs[-1], vs[-1]
        settle(np.asarray(actions[t], np.float32))
        for _ in range(task.substeps):
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)
    return np.stack(qs), np.stack(vs), np.stack(xs)


def _policy_for(policy, M: int, mdp: int):
    if isinstance(policy, LinearGaussianPolicy):
        full = broadcast_controllers(policy, M)
        return jax.tree.map(lambda a: a[mdp:mdp + 1], full)
    return policy


def _sample(task, params_one, policy, key, n, noise, backend, smooth_noise):
    run = rollout.compiled_sample(task, n, labeled=False, smooth_noise=smooth_noise,
                                  noise_scale=1.0 if noise else 0.0, backend=backend)
    return run(params_one, policy, key)


# ---------------------------------------------------------------------- videos
def check_writer(path: str) -> str:
    """The video format of ``path`` (".gif" or ".mp4"), if it can be written here."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".gif", ".mp4"):
        raise RenderError(f"{path}: the file must end in .gif or .mp4")
    if ext == ".mp4":
        import importlib.util

        if importlib.util.find_spec("imageio_ffmpeg") is None:
            raise RenderError("writing MP4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg); "
                              "or write a .gif")
    return ext


def _write(path: str, frames: list, fps: float) -> None:
    import imageio.v3 as iio

    ext = check_writer(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if ext == ".gif":
        iio.imwrite(path, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    else:
        import warnings

        with warnings.catch_warnings():  # ffmpeg runs as a subprocess (fork + exec at once)
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
            iio.imwrite(path, np.stack(frames), extension=".mp4", fps=fps, codec="libx264", plugin="FFMPEG")


def render_rollouts(task, policy, path: str, split: str = "test", mdp: int = 0, seed: int = 0,
                    num_rollouts: int = 1, noise: bool = True, backend: str = "native",
                    width: int = 320, height: int = 240, camera: Optional[Union[int, str]] = None,
                    smooth_noise: bool = True) -> dict:
    """Write a GIF (``.gif``) or MP4 (``.mp4``) of ``num_rollouts`` rollouts of ``policy`` in
    MDP ``mdp`` of ``split``, one after the other.

    policy: a ``NetworkPolicy`` or LG controllers (broadcast over the split's MDPs as the
    evaluation does). backend: the rollout's physics ("native" reproduces exactly in the
    replay; falls back to "mjx" where native cannot run the task). camera: a camera name or
    id (default: the model's first camera, else MuJoCo's free camera).

    Returns {"frames", "fps", "success" [num_rollouts], "max_state_error", "backend"}.
    """
    if num_rollouts < 1:
        raise ValueError(f"num_rollouts must be >= 1, got {num_rollouts}")
    check_writer(path)
    ensure_gl()
    params_one, M = mdp_params(task, split, mdp)
    pol = _policy_for(policy, M, mdp)
    key = jax.random.PRNGKey(seed)
    used = backend
    try:
        traj = _sample(task, params_one, pol, key, num_rollouts, noise, backend, smooth_noise)
    except Exception as e:  # e.g. a model field mujoco.batch cannot vary
        if backend != "native":
            raise
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        print(f"warning: the native backend cannot run {task.name!r} ({first}); rendering an MJX rollout, "
              f"replayed open loop", file=sys.stderr)
        used = "mjx"
        traj = _sample(task, params_one, pol, key, num_rollouts, noise, "mjx", smooth_noise)
    x = np.asarray(traj.x[0])  # [N, T, dX]
    u = np.asarray(traj.u[0])
    success = [bool(task.success(jnp.asarray(x[n]))) for n in range(num_rollouts)]

    m = mdp_model(task, jax.tree.map(lambda a: a[0], params_one))
    w = min(width, m.vis.global_.offwidth)
    h = min(height, m.vis.global_.offheight)
    cam = camera if camera is not None else (0 if m.ncam > 0 else -1)
    if isinstance(cam, str):
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam)
        if cid < 0:
            raise ValueError(f"task {task.name!r} has no camera named {cam!r}")
        cam = cid
    stride = max(1, int(round((1.0 / task.dt) / MAX_FPS)))
    fps = 1.0 / (task.dt * stride)
    frames, err = [], 0.0
    try:
        renderer = mujoco.Renderer(m, h, w)
    except Exception as e:
        raise RenderError(f"{_GL_HELP} ({type(e).__name__}: {e})") from None
    with renderer:
        for n in range(num_rollouts):
            qpos, qvel, xr = replay(task, m, u[n])
            scale = np.maximum(1.0, np.abs(x[n]))
            err = max(err, float(np.max(np.abs(xr[:-1] - x[n]) / scale)))
            d = mujoco.MjData(m)
            for t in range(0, len(qpos), stride):
                d.qpos[:], d.qvel[:] = qpos[t], qvel[t]
                mujoco.mj_forward(m, d)
                renderer.update_scene(d, camera=cam)
                frames.append(renderer.render().copy())
            if n < num_rollouts - 1:  # a short pause between rollouts
                frames += [frames[-1]] * max(1, int(fps / 2))
    if err > 1e-3:
        print(f"warning: the replayed states differ from the rollout's by up to {err:.3g} (relative); the video "
              f"shows the open-loop replay of its actions", file=sys.stderr)
    _write(path, frames, fps)
    return {"frames": len(frames), "fps": fps, "success": success, "max_state_error": err, "backend": used}


def observation_images(task, split: str = "test") -> np.ndarray:
    """The t = 0 camera image the policy sees in every MDP of ``split``: [M, H, W, 3] uint8."""
    if task.image_shape is None:
        raise ValueError(f"task {task.name!r} has no camera observation")
    params = task.split(split)
    key = jax.random.PRNGKey(0)
    return np.asarray(jax.jit(jax.vmap(lambda p: task.reset(p, key).image))(params))


def save_observation_images(task, out_dir: str, split: str = "test") -> list:
    """Save ``observation_images`` as ``out_dir/mdpK.png``; returns the paths."""
    import imageio.v3 as iio

    images = observation_images(task, split)
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for i, img in enumerate(images):
        p = os.path.join(out_dir, f"mdp{i:02d}.png")
        iio.imwrite(p, img)
        paths.append(p)
    return paths
