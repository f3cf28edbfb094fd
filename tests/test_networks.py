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
    # a uint8 image and the same image as floats in [0, 1] give the same features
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


def test_conv_policy_sees_the_target_at_initialisation():
    """With the original's initialisation (N(0, 0.01^2) weights, zero biases) the feature points
    must depend on where a target sits in the image from the start: the conv stack sees raw pixel
    values (input_scale 255), as the original's did. On [0, 1] pixels the three bias-free ReLU
    layers scale every logit by 1/255 and the features of two such images differ by about 3e-6,
    too little for the S-step to pick up (the vision RL policy then learned one target in some
    seeds)."""

    def image(r, c):
        a = np.full((64, 80, 3), 200, np.uint8)
        a[r:r + 4, c:c + 4] = (230, 25, 25)
        return jnp.asarray(a)

    imgs = jnp.stack([image(10, 10), image(40, 60)])
    spreads = {}
    for scale in (255.0, 1.0):
        mod = networks.ConvPolicy(out_dim=2, input_scale=scale)
        params = networks.init_policy(mod, jax.random.key(0), _conv_obs(imgs[0]))
        f = jax.vmap(networks.make_features_fn(mod), in_axes=(None, 0))(params, imgs)
        spreads[scale] = float(jnp.abs(f[0] - f[1]).max())
    assert networks.ConvPolicy(out_dim=2).input_scale == 255.0
    assert spreads[255.0] > 2e-4, spreads
    assert spreads[1.0] < 2e-5, spreads  # the former [0, 1] input: almost blind


def _small_conv_policy(seed, key, n=3):
    """A small conv policy on n random uint8 8x10 images and states: (module, images [n, 8, 10, 3],
    states [n, 10], freshly initialised PolicyParams)."""
    mod = networks.ConvPolicy(out_dim=2, hidden=(6,), num_filters=(3, 4), init_std=0.3)
    imgs = jnp.asarray(np.random.default_rng(seed).integers(0, 256, size=(n, 8, 10, 3)), jnp.uint8)
    states = _randn(seed + 1, (n, 10))
    params = jax.jit(networks.init_policy, static_argnums=0)(
        mod, jax.random.key(key), {"image": imgs[0], "state": states[0]})
    return mod, imgs, states, params


def test_conv_split_trunk_head_equals_full_apply():
    """head(p, features(p, image), state) is the full apply (same ops: identical eagerly,
    equal to float32 rounding when jitted and vmapped); the normaliser acts in the head."""
    mod, imgs, states, params = _small_conv_policy(3, 2)
    params = params._replace(obs_norm=networks.ObsNormalizer(_randn(5, (10,)), _randn(6, (10,))))
    apply, feats_fn, head = (networks.make_policy_apply(mod), networks.make_features_fn(mod),
                             networks.make_head_fn(mod))
    assert head == networks.make_head_fn(mod)  # hashable / equal: a static argument
    full = apply(params, {"image": imgs[1], "state": states[1]})
    split = head(params, feats_fn(params, imgs[1]), states[1])
    np.testing.assert_array_equal(np.asarray(split), np.asarray(full))
    assert float(jnp.abs(full).max()) > 1e-3  # not a vacuous comparison

    @jax.jit
    def both(p):
        f = jax.vmap(feats_fn, in_axes=(None, 0))(p, imgs)
        return (jax.vmap(apply, in_axes=(None, 0))(p, {"image": imgs, "state": states}),
                jax.vmap(head, in_axes=(None, 0, 0))(p, f, states))

    a, b = both(params)
    np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-7)


def test_image_mean_centres_the_trunk_input():
    """fit_obs_normalizer(images=...) keeps the mean image; a policy with it feeds its trunk
    image / 255 - mean (a NumPy re-derivation through the raw-variables path), in apply, in
    features_fn and in the head split alike, under jit, vmap and grad; the all-zero mean of a
    fresh policy is the raw input exactly; the mean is not trainable."""
    mod, imgs, states, params = _small_conv_policy(7, 4, n=4)
    assert params.obs_norm.image_mean.shape == (8, 10, 3)
    assert float(jnp.abs(params.obs_norm.image_mean).max()) == 0.0
    apply, feats_fn, head = (networks.make_policy_apply(mod), networks.make_features_fn(mod),
                             networks.make_head_fn(mod))
    # the zero mean of a fresh policy: the raw input, bit for bit
    np.testing.assert_array_equal(np.asarray(feats_fn(params, imgs[1])), np.asarray(feats_fn(params.net, imgs[1])))

    norm = jax.jit(networks.fit_obs_normalizer)(states, images=imgs)
    mean_np = np.asarray(imgs, np.float64).mean(0) / 255.0
    np.testing.assert_allclose(norm.image_mean, mean_np, atol=1e-6)
    assert networks.fit_obs_normalizer(states).image_mean is None
    p2 = params._replace(obs_norm=norm)
    np.testing.assert_allclose(networks.center_image(norm, imgs), np.asarray(imgs, np.float64) / 255.0 - mean_np,
                               atol=1e-6)
    # the reference input in the same float32 arithmetic (the trunk's hard softmax amplifies rounding)
    centred = jnp.asarray(np.asarray(imgs, np.float32) / np.float32(255.0) - np.asarray(norm.image_mean))

    @jax.jit
    def both(p):
        f = jax.vmap(feats_fn, in_axes=(None, 0))(p, imgs)
        return (jax.vmap(apply, in_axes=(None, 0))(p, {"image": imgs, "state": states}), f,
                jax.vmap(head, in_axes=(None, 0, 0))(p, f, states))

    out, f, out_split = both(p2)
    f_ref = jax.vmap(feats_fn, in_axes=(None, 0))(p2.net, centred)  # raw variables: input as given
    normed_states = states * norm.scale + norm.bias
    out_ref = jax.vmap(lambda im, st: mod.apply(p2.net, {"image": im, "state": st}))(centred, normed_states)
    np.testing.assert_allclose(f, f_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out, out_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out_split, out, rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(f - jax.vmap(feats_fn, in_axes=(None, 0))(params, imgs)).max()) > 1e-4  # it matters

    # gradients reach the network, not the normaliser (frozen and stop-gradient)
    g = jax.jit(jax.grad(lambda p: jnp.sum(jax.vmap(apply, in_axes=(None, 0))(p, {"image": imgs, "state": states}) ** 2)))(p2)
    assert float(jnp.abs(g.net["params"]["trunk"]["conv1"]["kernel"]).max()) > 0.0
    assert float(jnp.abs(g.obs_norm.image_mean).max()) == 0.0
    assert not any(jax.tree.leaves(networks.trainable_mask(p2).obs_norm))


def test_conv2d_equals_flax_conv_values_and_derivatives():
    """Conv2D = flax.linen.Conv(SAME): same parameters at init, the same values bit for bit;
    its patch-form derivative equals lax's (reverse and forward mode) to float32 rounding."""
    import flax.linen as nn

    x = _randn(20, (2, 9, 11, 3))
    for stride in (1, 2):
        ref = nn.Conv(4, (5, 5), strides=(stride, stride), padding="SAME",
                      kernel_init=nn.initializers.normal(0.3), bias_init=nn.initializers.zeros)
        new = networks.Conv2D(4, 5, stride=stride, init_std=0.3)
        p_ref, p_new = ref.init(jax.random.key(0), x), new.init(jax.random.key(0), x)
        assert jax.tree.structure(p_ref) == jax.tree.structure(p_new)
        for a, b in zip(jax.tree.leaves(p_ref), jax.tree.leaves(p_new)):
            np.testing.assert_array_equal(a, b)
        p = jax.tree.map(lambda a: a + 0.1, p_ref)  # a non-zero bias too
        np.testing.assert_array_equal(np.asarray(new.apply(p, x)), np.asarray(ref.apply(p, x)))
        np.testing.assert_array_equal(np.asarray(new.apply(p, x[0])), np.asarray(ref.apply(p, x[0])))

        loss = lambda mod: lambda p, x: jnp.sum(jnp.sin(mod.apply(p, x)))
        g_ref = jax.grad(loss(ref), argnums=(0, 1))(p, x)
        g_new = jax.grad(loss(new), argnums=(0, 1))(p, x)
        for a, b in zip(jax.tree.leaves(g_new), jax.tree.leaves(g_ref)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(jnp.abs(b).max()))
        tangents = (jax.tree.map(lambda a: jnp.full_like(a, 0.5), p), jnp.cos(x))
        t_ref = jax.jvp(lambda p, x: ref.apply(p, x), (p, x), tangents)[1]
        t_new = jax.jvp(lambda p, x: new.apply(p, x), (p, x), tangents)[1]
        np.testing.assert_allclose(t_new, t_ref, rtol=1e-5, atol=1e-5 * float(jnp.abs(t_ref).max()))
        # jitted, inside a scan (where the form of the gradient matters for speed)
        step = jax.jit(lambda p: jax.lax.scan(
            lambda c, _: (c, jax.grad(loss(new))(c, x)), p, None, length=2)[1])
        for a, b in zip(jax.tree.leaves(step(p)), jax.tree.leaves(g_ref[0])):
            np.testing.assert_allclose(a[1], b, rtol=1e-5, atol=1e-5 * float(jnp.abs(b).max()))


def test_conv2d_same_derivatives_as_convolutions_equal_lax():
    """conv2d_same's derivative (NHWC convolutions for the kernel and, at stride 1, the input
    cotangent; patches for a strided input) equals lax's on odd and even kernels, strides
    larger than the kernel (no padding), per-image vmap (as the S-step's trunk runs) and jit:
    value, gradient and forward-mode tangent."""
    from jax import lax

    def ref(x, k, s):
        dn = lax.conv_dimension_numbers(x.shape, k.shape, ("NHWC", "HWIO", "NHWC"))
        return lax.conv_general_dilated(x, k, (s, s), "SAME", dimension_numbers=dn)

    cases = [((3, 10, 13, 4), 5, 1), ((3, 10, 13, 4), 4, 1), ((3, 10, 13, 4), 4, 2), ((3, 9, 11, 2), 3, 2),
             ((3, 8, 7, 2), 2, 3)]
    for n, (shape, ksz, s) in enumerate(cases):
        x = _randn(30 + n, shape)
        k = _randn(40 + n, (ksz, ksz, shape[-1], 6))
        y_ref = ref(x, k, s)
        ct = _randn(50 + n, y_ref.shape)
        loss = lambda f: lambda x, k: jnp.sum(jnp.tanh(f(x, k, s)) * ct)
        new, per_image = networks.conv2d_same, lambda x, k, s: jax.vmap(
            lambda xi: networks.conv2d_same(xi[None], k, s)[0])(x)
        g_ref = jax.grad(loss(ref), argnums=(0, 1))(x, k)
        tol = lambda b: dict(rtol=1e-5, atol=1e-5 * float(jnp.abs(b).max()))
        for f in (new, per_image):
            np.testing.assert_array_equal(np.asarray(jax.jit(f, static_argnums=2)(x, k, s)), np.asarray(y_ref))
            for a, b in zip(jax.jit(jax.grad(loss(f), argnums=(0, 1)))(x, k), g_ref):
                np.testing.assert_allclose(a, b, **tol(b))
            tangents = (jnp.cos(x), jnp.sin(k))
            t_ref = jax.jvp(lambda x, k: ref(x, k, s), (x, k), tangents)[1]
            t_new = jax.jit(lambda x, k, dx, dk: jax.jvp(lambda x, k: f(x, k, s), (x, k), (dx, dk))[1])(x, k, *tangents)
            np.testing.assert_allclose(t_new, t_ref, **tol(t_ref))
        # per-example gradients (vmap of grad) over the batch
        per_example = lambda f: jax.jit(jax.vmap(jax.grad(
            lambda xi, k: jnp.sum(jnp.tanh(f(xi[None], k, s))), argnums=(0, 1)), in_axes=(0, None)))
        for a, b in zip(per_example(new)(x, k), per_example(ref)(x, k)):
            np.testing.assert_allclose(a, b, **tol(b))


def test_conv_policy_trunk_init_std():
    """``trunk_init_std`` sets the conv layers' initial weight scale alone (the head keeps init_std);
    None keeps init_std for both."""
    img = jnp.zeros((64, 80, 3), jnp.uint8)
    for trunk_std, want in ((None, 0.01), (0.03, 0.03)):
        mod = networks.ConvPolicy(out_dim=2, trunk_init_std=trunk_std)
        params = networks.init_policy(mod, jax.random.key(1), _conv_obs(img))
        flat = jax.tree_util.tree_flatten_with_path(params)[0]
        conv = [np.asarray(v) for p, v in flat if "conv" in jax.tree_util.keystr(p) and np.ndim(v) == 4]
        dense = [np.asarray(v) for p, v in flat if "conv" not in jax.tree_util.keystr(p) and np.ndim(v) == 2
                 and np.size(v) > 100]
        assert len(conv) == 3 and dense
        for k in conv:
            assert abs(k.std() / want - 1) < 0.1, (trunk_std, k.std())
        for w in dense:
            assert abs(w.std() / 0.01 - 1) < 0.2, w.std()
