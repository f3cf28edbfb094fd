"""Render the reset frame of every test target of ``reacher_vision`` as one grid.

    python -m experiments.render_targets [--out docs/results/vision_targets.png]

Each panel is the 64x80 image the policy sees at t = 0 (pure-JAX ray-cast camera,
``s3g_jax.envs.render``), titled with the target position; a red cross marks the
target's projection, to check the camera geometry. Labeled targets have a green
frame, unlabeled-only targets an orange one, the rest (test only) a grey one.
"""

from __future__ import annotations

import argparse
import os

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from s3g_jax.envs import render  # noqa: E402
from s3g_jax.envs.reacher import make_reacher_vision  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join("docs", "results", "vision_targets.png"))
    ap.add_argument("--cols", type=int, default=6)
    args = ap.parse_args(argv)

    task = make_reacher_vision()
    params = task.test_sweep()
    targets = np.asarray(params["target"])
    images = np.asarray(render.render_batch(task, params))
    labeled = {tuple(np.round(t, 4)) for t in np.asarray(task.labeled()["target"])}
    unlabeled = {tuple(np.round(t, 4)) for t in np.asarray(task.unlabeled()["target"])}

    # Projected target centres (top face), for the overlay.
    def proj(p):
        m = task.model(p)
        d = mjx.kinematics(m, mjx.make_data(m))
        d = mjx.camlight(m, d)
        top = d.xpos[task.mj_model.body("target").id] + jax.numpy.array([0.0, 0.0, 0.02])
        return render.project(m, d, top, task.image_shape)

    rc = np.asarray(jax.jit(jax.vmap(proj))(params))

    n = len(targets)
    cols = min(args.cols, n)
    rows = -(-n // cols)
    H, W = task.image_shape
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 2.0, rows * 1.75), squeeze=False)
    for k, ax in enumerate(axes.ravel()):
        ax.set_xticks([])
        ax.set_yticks([])
        if k >= n:
            ax.axis("off")
            continue
        ax.imshow(images[k], interpolation="nearest", extent=(0, W, H, 0))
        ax.plot(rc[k, 1], rc[k, 0], "+", color="red", ms=6, mew=0.8)
        key = tuple(np.round(targets[k], 4))
        color = "tab:green" if key in labeled else ("tab:orange" if key in unlabeled else "0.6")
        for side in ax.spines.values():
            side.set_edgecolor(color)
            side.set_linewidth(2.0)
        ax.set_title(f"({targets[k, 0]:+.2f}, {targets[k, 1]:+.2f})", fontsize=8)
    fig.suptitle(
        f"reacher_vision: t = 0 camera image ({H}x{W}) for the {n} test targets\n"
        "frame: green labeled, orange unlabeled, grey test only; red +: projected target",
        fontsize=9,
    )
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out} ({n} targets)")


if __name__ == "__main__":
    main()
