"""The pure-JAX camera (s3g_jax.envs.render) on the reacher tasks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s3g_jax.envs import render
from s3g_jax.envs.reacher import make_reacher_mass, make_reacher_vision

TARGETS = np.array([[0.1, -0.1], [-0.05, 0.1], [0.0, 0.15], [0.18, 0.08]], np.float32)
KEY = jax.random.PRNGKey(0)


@pytest.fixture(scope="module")
def vision():
    return make_reacher_vision()


@pytest.fixture(scope="module")
def batch_images(vision):
    """jit(vmap(reset)) images of TARGETS, and the reset data."""
    st = jax.jit(jax.vmap(vision.reset, in_axes=(0, None)))({"target": jnp.asarray(TARGETS)}, KEY)
    return np.asarray(st.image), st.data


def test_shape_dtype(vision, batch_images):
    images, _ = batch_images
    assert vision.image_shape == (64, 80)
    assert images.shape == (len(TARGETS), 64, 80, 3)
    assert images.dtype == np.uint8


def test_image_changes_with_target(batch_images):
    images, _ = batch_images
    for a in range(len(TARGETS)):
        for b in range(a + 1, len(TARGETS)):
            assert np.any(images[a] != images[b]), (a, b)


def test_image_ignores_arm_mass():
    task = make_reacher_mass()
    dens = jnp.asarray([1e-4, 1e3, 1e8], jnp.float32)

    def image(p):
        st = task.reset(p, KEY)
        return render.render(task.model(p), st.data, (64, 80))

    imgs = np.asarray(jax.jit(jax.vmap(image))({"density": dens}))
    assert imgs.shape == (3, 64, 80, 3)
    assert np.array_equal(imgs[0], imgs[1]) and np.array_equal(imgs[0], imgs[2])
    # The (red) target of the mass family is visible.
    red = (imgs[0, ..., 0] > 200) & (imgs[0, ..., 1] < 60)
    assert red.sum() >= 1


def test_target_pixels_at_projection(vision, batch_images):
    images, data = batch_images
    tid = vision.mj_model.body("target").id
    for k in range(len(TARGETS)):
        bright = np.all(images[k] > 200, axis=-1)  # the white target; nothing else is white
        assert 2 <= bright.sum() <= 25, bright.sum()
        rows, cols = np.nonzero(bright)
        centroid = np.array([rows.mean() + 0.5, cols.mean() + 0.5])
        d = jax.tree_util.tree_map(lambda x: x[k], data)
        m = vision.model({"target": jnp.asarray(TARGETS[k])})
        top = d.xpos[tid] + jnp.array([0.0, 0.0, 0.02])  # centre of the box's top face
        rc = np.asarray(render.project(m, d, top, (64, 80)))
        assert np.all(np.abs(centroid - rc) <= 1.0), (k, centroid, rc)


def test_geometry(vision, batch_images):
    images, data = batch_images
    d = jax.tree_util.tree_map(lambda x: x[0], data)
    m = vision.model({"target": jnp.asarray(TARGETS[0])})
    # The camera looks straight down at the origin: it projects to the image centre,
    # +x to the right, +y to the top (row 0 is the top row).
    rc = np.asarray(render.project(m, d, jnp.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]]), (64, 80)))
    np.testing.assert_allclose(rc[0], [32.0, 40.0], atol=1e-4)
    assert rc[1, 1] > 40 and abs(rc[1, 0] - 32) < 1e-4
    assert rc[2, 0] < 32 and abs(rc[2, 1] - 40) < 1e-4
    img = images[0]
    # Root cylinder (yellow, at the origin; mjx.ray skips cylinders, render adds them).
    np.testing.assert_array_equal(img[31:33, 39:41].reshape(-1, 3)[0], [230, 230, 26])
    # Arm (blue links) to the right of the root along +x, arena (grey) near the border.
    assert tuple(img[31, 44]) == (0, 102, 153) or tuple(img[32, 44]) == (0, 102, 153)
    grey = np.all(img == 128, axis=-1)
    walls = np.asarray(render.project(m, d, jnp.array([[0.3, 0.0, 0.03], [-0.3, 0.0, 0.03],
                                                       [0.0, 0.3, 0.03], [0.0, -0.3, 0.03]]), (64, 80)))
    for r, c in walls.astype(int):
        assert grey[r, c], (r, c)
    assert not grey[20:44, 25:55].any()
    # Outside the arena: the dark ground plane everywhere.
    assert np.all(img[0] == 13) and np.all(img[:, 0] == 13)


def test_jit_vmap_equals_loop(vision, batch_images):
    images, _ = batch_images
    one = jax.jit(lambda p: vision.reset(p, KEY).image)
    for k in range(len(TARGETS)):
        np.testing.assert_array_equal(images[k], np.asarray(one({"target": jnp.asarray(TARGETS[k])})))
    # render_batch (kinematics only, no full forward) gives the same frames.
    np.testing.assert_array_equal(np.asarray(render.render_batch(vision, {"target": TARGETS})), images)


def test_model_without_materials():
    """mjx.ray alone fails without materials; render works around it. Cylinders and
    ellipsoids render, alpha-0 geoms do not."""
    import mujoco
    from mujoco import mjx

    xml = """<mujoco><worldbody><camera name="c" pos="0 0 1" fovy="40"/>
    <geom type="plane" size="1 1 .1" rgba="0.2 0.2 0.2 1"/>
    <geom type="cylinder" pos="0.1 0 0.05" size=".05 .05" rgba="1 0 0 1"/>
    <geom type="ellipsoid" pos="-0.1 0 0.05" size=".05 .03 .02" rgba="0 1 0 1"/>
    <geom type="box" pos="0 0.1 0.05" size=".03 .03 .03" rgba="0 0 1 0"/>
    <body pos="0.3 0.3 0.1"><joint type="slide"/><geom type="sphere" size=".01"/></body>
    </worldbody></mujoco>"""
    m = mjx.put_model(mujoco.MjModel.from_xml_string(xml))

    @jax.jit
    def run(m):
        d = mjx.camlight(m, mjx.kinematics(m, mjx.make_data(m)))
        pts = jnp.array([[0.1, 0, 0.1], [-0.1, 0, 0.07]])  # top centres
        return render.render(m, d, (32, 40), "c"), render.project(m, d, pts, (32, 40), "c")

    img, rc = jax.tree_util.tree_map(np.asarray, run(m))
    for color, expect in (([255, 0, 0], rc[0]), ([0, 255, 0], rc[1])):
        r, c = np.nonzero(np.all(img == color, axis=-1))
        assert len(r) >= 5
        np.testing.assert_allclose([r.mean() + 0.5, c.mean() + 0.5], expect, atol=0.6)
    assert not np.any(np.all(img == [0, 0, 255], axis=-1))  # alpha 0: invisible
