"""Policy networks: shapes, init, spatial softmax vs NumPy, feature points track a blob."""

import jax
import jax.numpy as jnp
import numpy as np

from s3g_jax.policy import networks
from s3g_jax.types import NetworkPolicy


def _randn(seed, shape):
    """Test data from NumPy (cheaper than compiling a JAX random op per call)."""
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)


def _np_spatial_softmax(fmap):
    H, W, C = fmap.shape
    out = []
    for c in range(C):
        logits = fmap[:, :, c].astype(np.float64)
        p = np.exp(logits - logits.max())
        p /= p.sum()
        ex = sum(p[i, j] * (j - W / 2.0) / W for i in range(H) for j in range(W))
        ey = sum(p[i, j] * (i - H / 2.0) / H for i in range(H) for j in range(W))
        out += [ex, ey]
    return np.array(out)


def test_spatial_softmax_matches_numpy():
    fmap = np.random.default_rng(0).normal(size=(6, 7, 3)).astype(np.float32) * 3
    got = networks.spatial_softmax(jnp.asarray(fmap))
    np.testing.assert_allclose(np.asarray(got), _np_spatial_softmax(fmap), atol=1e-5)
    # jit / vmap equal the plain call
    np.testing.assert_allclose(jax.jit(networks.spatial_softmax)(fmap), got, atol=1e-6)
    batch = np.stack([fmap, 2 * fmap])
    vm = jax.vmap(networks.spatial_softmax)(batch)
    np.testing.assert_allclose(vm[1], networks.spatial_softmax(2 * fmap), atol=1e-6)


def test_mlp_policy_shapes_init_and_normalizer():
    dO, dU = 6, 2
    mod = networks.MLP(dU)
    params = jax.jit(networks.init_policy, static_argnums=0)(mod, jax.random.key(0), jnp.zeros(dO))
    apply = networks.make_policy_apply(mod)
    assert apply == networks.make_policy_apply(networks.MLP(dU))  # hashable / equal
    kernels = params.net["params"]["hidden_0"]["kernel"]
    assert kernels.shape == (dO, 40)
    assert abs(float(jnp.std(kernels)) - 0.01) < 0.003
    assert float(jnp.abs(params.net["params"]["out"]["bias"]).max()) == 0.0
    obs = _randn(1, (20, dO)) * 3 + 5
    batched = jax.jit(jax.vmap(apply, in_axes=(None, 0)))
    out = batched(params, obs)
    assert out.shape == (20, dU)
    assert float(jnp.abs(out).max()) < 1e-2  # near-zero policy at init

    norm = jax.jit(networks.fit_obs_normalizer)(obs)
    normed = obs * norm.scale + norm.bias
    np.testing.assert_allclose(np.mean(normed, 0), 0.0, atol=1e-4)
    np.testing.assert_allclose(np.std(normed, 0), 1.0, atol=1e-4)
    # constant dims: scale capped at 1 / 1e-3
    norm_c = networks.fit_obs_normalizer(jnp.ones((5, 2)))
    np.testing.assert_allclose(norm_c.scale, 1e3)
    p2 = params._replace(obs_norm=norm)
    np.testing.assert_allclose(batched(p2, obs), jax.jit(mod.apply)(params.net, normed), atol=1e-5)
    np.testing.assert_allclose(jax.jit(apply)(p2, obs[3]), batched(p2, obs)[3], atol=1e-6)
    # NetworkPolicy wiring
    pol = NetworkPolicy(p2, jnp.ones(dU), apply)
    np.testing.assert_allclose(jax.jit(lambda p, o: p.mean(o))(pol, obs[0]), batched(p2, obs)[0],
                               atol=1e-6)
    # the normaliser is frozen
    mask = networks.trainable_mask(p2)
    assert mask.obs_norm.scale is False and mask.obs_norm.bias is False
    assert all(jax.tree.leaves(mask.net))


def _conv_obs(image):
    return {"image": image, "state": jnp.zeros(10)}


def test_conv_policy_shapes_and_features():
    mod = networks.ConvPolicy(out_dim=2)
    img = jnp.asarray(np.random.default_rng(0).uniform(size=(64, 80, 3)), jnp.float32)
    params = jax.jit(networks.init_policy, static_argnums=0)(mod, jax.random.key(1), _conv_obs(img))
    assert params.obs_norm.scale.shape == (10,)
    apply = networks.make_policy_apply(mod)
    feats_fn = networks.make_features_fn(mod)
    img_u8 = jnp.round(img * 255).astype(jnp.uint8)
    imgs = jnp.stack([img, img[::-1]])

    @jax.jit
    def everything(p):
        return (apply(p, _conv_obs(img)), feats_fn(p, img), feats_fn(p, img_u8),
                jax.vmap(feats_fn, in_axes=(None, 0))(p, imgs), feats_fn(p, img[::-1]),
                jax.vmap(apply, in_axes=(None, 0))(p, {"image": imgs, "state": jnp.zeros((2, 10))}))

    out, f, f_u8, fb, f_flip, out_b = everything(params)
    assert out.shape == (2,)
    assert f.shape == (30,)
    assert bool(jnp.all(jnp.abs(f) <= 0.5))
    # uint8 input is cast to [0, 1]
    np.testing.assert_allclose(f_u8, f, atol=1e-4)
    # batched calls = per-example calls
    np.testing.assert_allclose(fb[0], f, atol=1e-5)
    np.testing.assert_allclose(fb[1], f_flip, atol=1e-5)
    np.testing.assert_allclose(out_b[0], out, atol=1e-6)
    # the trunk and the three conv layers' shapes
    trunk = params.net["params"]["trunk"]
    assert trunk["conv1"]["kernel"].shape == (5, 5, 3, 15)
    assert trunk["conv3"]["kernel"].shape == (5, 5, 15, 15)
    head = params.net["params"]["head"]
    assert [head[f"hidden_{i}"]["kernel"].shape for i in range(3)] == [(40, 20), (20, 20), (20, 20)]
    # FC-only mask freezes the trunk
    mask = networks.trainable_mask(params, frozen=("trunk",))
    assert not any(jax.tree.leaves(mask.net["params"]["trunk"]))
    assert all(jax.tree.leaves(mask.net["params"]["head"]))


def _blob_image(row, col, H=64, W=80):
    img = np.zeros((H, W, 3), np.float32)
    img[row - 2:row + 2, col - 2:col + 2, :] = 1.0
    return jnp.asarray(img)


def test_features_track_a_bright_blob():
    """With hand-set 'pass-through' filters the feature points sit on the blob."""
    mod = networks.ConvPolicy(out_dim=2)
    params = jax.jit(networks.init_policy, static_argnums=0)(mod, jax.random.key(0),
                                                            _conv_obs(_blob_image(30, 40)))
    gain = 8.0
    k1 = np.zeros((5, 5, 3, 15), np.float32)
    k1[2, 2, :, :] = gain / 3.0
    k23 = np.zeros((5, 5, 15, 15), np.float32)
    k23[2, 2] = np.eye(15) * gain
    trunk = {"conv1": {"kernel": jnp.asarray(k1), "bias": jnp.zeros(15)},
             "conv2": {"kernel": jnp.asarray(k23), "bias": jnp.zeros(15)},
             "conv3": {"kernel": jnp.asarray(k23), "bias": jnp.zeros(15)}}
    net = {"params": dict(params.net["params"], trunk=trunk)}
    feats = jax.jit(networks.make_features_fn(mod))
    f0 = np.asarray(feats(net, _blob_image(20, 20)))
    f1 = np.asarray(feats(net, _blob_image(20, 60)))  # moved right by 40 px
    f2 = np.asarray(feats(net, _blob_image(44, 20)))  # moved down by 24 px
    x0, y0 = f0[0::2], f0[1::2]
    # blob centre (stride-2 map 32x40): column 10, row 10 -> x=(10-20)/40, y=(10-16)/32
    np.testing.assert_allclose(x0, -0.25, atol=0.03)
    np.testing.assert_allclose(y0, (10 - 16) / 32, atol=0.03)
    np.testing.assert_allclose(f1[0::2] - x0, 0.5, atol=0.03)
    np.testing.assert_allclose(f1[1::2] - y0, 0.0, atol=0.03)
    np.testing.assert_allclose(f2[1::2] - y0, 12 / 32, atol=0.03)
    np.testing.assert_allclose(f2[0::2] - x0, 0.0, atol=0.03)
