"""S-step: LG targets, policy variance, distillation of a linear-Gaussian controller."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from s3g_jax.policy import distill as D
from s3g_jax.policy import networks
from s3g_jax.types import LinearGaussianPolicy


def _randn(seed, shape):
    """Test data from NumPy (cheaper than compiling a JAX random op per call)."""
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)


def _random_lg(seed, T, dU, dX, scale=0.5):
    K = _randn(seed, (T, dU, dX)) * scale
    k = _randn(seed + 100, (T, dU)) * scale
    A = _randn(seed + 200, (T, dU, dU)) * 0.3
    cov = A @ jnp.swapaxes(A, -1, -2) + 0.2 * jnp.eye(dU)
    return LinearGaussianPolicy(K, k, cov)


def test_lg_targets_match_numpy():
    T, dU, dX, N = 4, 2, 3, 5
    pol = _random_lg(0, T, dU, dX)
    x = _randn(1, (N, T, dX))
    tg = jax.jit(D.lg_targets)
    mean, prec = tg(pol, x)
    K, k, cov, xn = map(np.asarray, (pol.K, pol.k, pol.cov, x))
    for n in range(N):
        for t in range(T):
            np.testing.assert_allclose(mean[n, t], K[t] @ xn[n, t] + k[t], rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(prec[n, t], np.linalg.inv(cov[t]), rtol=1e-4, atol=1e-4)
    # vmap over conditions equals per-condition calls
    pols = jax.tree.map(lambda a: jnp.stack([a, 2 * a]), pol)
    mv, pv = jax.jit(jax.vmap(D.lg_targets))(pols, jnp.stack([x, x]))
    m2, p2 = tg(jax.tree.map(lambda a: 2 * a, pol), x)
    np.testing.assert_allclose(mv[0], mean, atol=1e-5)
    np.testing.assert_allclose(mv[1], m2, atol=1e-5)
    np.testing.assert_allclose(pv[1], p2, rtol=1e-5)


def test_policy_variance_matches_numpy():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(7, 3, 3))
    prec = (A @ A.transpose(0, 2, 1) + np.eye(3)).astype(np.float32)
    expected = 1.0 / np.diag(prec.sum(0) / prec.shape[0])
    np.testing.assert_allclose(D.policy_variance(jnp.asarray(prec)), expected, rtol=1e-5)
    np.testing.assert_allclose(jax.jit(D.policy_variance)(prec), expected, rtol=1e-5)
    # any leading axes
    np.testing.assert_allclose(D.policy_variance(prec.reshape(1, 7, 3, 3)), expected, rtol=1e-5)
    vm = jax.vmap(D.policy_variance)(jnp.stack([prec, 2 * prec]))
    np.testing.assert_allclose(vm[1], expected / 2, rtol=1e-5)


def test_distill_matches_linear_gaussian_target():
    T, dU, dX, N = 5, 2, 4, 8
    pol = _random_lg(3, T, dU, dX, scale=0.7)
    # a time-invariant target so a feed-forward policy of x can represent it
    pol = pol._replace(K=jnp.broadcast_to(pol.K[0], pol.K.shape),
                       k=jnp.broadcast_to(pol.k[0], pol.k.shape),
                       cov=jnp.broadcast_to(pol.cov[0], pol.cov.shape))
    x = _randn(4, (N, T, dX))
    mean, prec = jax.jit(D.lg_targets)(pol, x)
    obs, mean, prec = x.reshape(-1, dX), mean.reshape(-1, dU), prec.reshape(-1, dU, dU)

    mod = networks.MLP(dU)
    params = jax.jit(networks.init_policy, static_argnums=0)(mod, jax.random.key(5), obs[0])
    params = params._replace(obs_norm=networks.fit_obs_normalizer(obs))
    apply = networks.make_policy_apply(mod)
    opt = D.default_optimizer()
    opt_state = jax.jit(opt.init)(params)
    dl = jax.jit(D.distill_loss, static_argnums=1)
    loss0, data0 = dl(params, apply, obs, mean, prec, 0.0)

    run = jax.jit(functools.partial(D.distill, optimizer=opt, apply_fn=apply, num_steps=1500,
                                    batch_size=25, weight_decay=1e-5))
    new_params, _, metrics = run(params, opt_state, obs=obs, target_mean=mean,
                                 target_prec=prec, key=jax.random.key(6))
    assert metrics["loss"].shape == (1500,)
    loss1, data1 = dl(new_params, apply, obs, mean, prec, 0.0)
    assert float(data1) < 0.02 * float(data0), (float(data0), float(data1))
    pred = jax.jit(jax.vmap(apply, in_axes=(None, 0)))(new_params, obs)
    err = float(jnp.sqrt(jnp.mean(jnp.sum((pred - mean) ** 2, -1))))
    scale = float(jnp.sqrt(jnp.mean(jnp.sum(mean ** 2, -1))))
    assert err < 0.15 * scale, (err, scale)
    # the normaliser is untouched
    np.testing.assert_array_equal(new_params.obs_norm.scale, params.obs_norm.scale)
    np.testing.assert_array_equal(new_params.obs_norm.bias, params.obs_norm.bias)


def test_distill_loss_and_weight_decay_and_frozen():
    dO, dU, B = 3, 2, 6
    mod = networks.MLP(dU, hidden=(5,))
    params = jax.jit(networks.init_policy, static_argnums=0)(mod, jax.random.key(0), jnp.zeros(dO))
    apply = networks.make_policy_apply(mod)
    obs = _randn(1, (B, dO))
    mean = _randn(2, (B, dU))
    A = _randn(3, (B, dU, dU))
    prec = A @ jnp.swapaxes(A, 1, 2) + jnp.eye(dU)
    total, data = jax.jit(D.distill_loss, static_argnums=1)(params, apply, obs, mean, prec, 0.1)
    pred = np.asarray(jax.jit(jax.vmap(apply, in_axes=(None, 0)))(params, obs))
    r = np.asarray(mean) - pred
    expected_data = sum(r[i] @ np.asarray(prec[i]) @ r[i] for i in range(B)) / (2 * B)
    w2 = sum(float(np.sum(np.asarray(l) ** 2)) for l in jax.tree.leaves(params.net))
    np.testing.assert_allclose(data, expected_data, rtol=1e-5)
    np.testing.assert_allclose(total, expected_data + 0.05 * w2, rtol=1e-5)
    # a frozen subtree does not move
    mask = networks.trainable_mask(params, frozen=("hidden_0",))
    opt = D.default_optimizer()
    run = jax.jit(D.distill, static_argnames=("optimizer", "apply_fn", "num_steps", "batch_size"))
    new, _, _ = run(params, opt.init(params), opt, apply, obs, mean, prec, jax.random.key(4),
                    num_steps=5, batch_size=4, trainable=mask)
    np.testing.assert_array_equal(new.net["params"]["hidden_0"]["kernel"],
                                  params.net["params"]["hidden_0"]["kernel"])
    assert not np.allclose(new.net["params"]["out"]["kernel"], params.net["params"]["out"]["kernel"])
    # vmap over seeds (keys) equals separate runs
    keys = jax.random.split(jax.random.key(5), 2)
    one = functools.partial(D.distill, optimizer=opt, apply_fn=apply, num_steps=5, batch_size=4)
    seeded = lambda k: one(params, opt.init(params), obs=obs, target_mean=mean,
                           target_prec=prec, key=k)
    vm, _, vm_metrics = jax.jit(jax.vmap(seeded))(keys)
    single, _, single_metrics = jax.jit(seeded)(keys[1])
    np.testing.assert_allclose(vm_metrics["loss"][1], single_metrics["loss"], rtol=1e-5)
    np.testing.assert_allclose(vm.net["params"]["out"]["kernel"][1],
                               single.net["params"]["out"]["kernel"], rtol=1e-4, atol=1e-6)


def _shared_image_problem(B=12, K=3, dO=4, dU=2):
    """A tiny conv policy and B rows that share K images (row b sees image index[b]).
    Weights of std 0.3 on [0, 1] pixels (input_scale 1) keep the spatial softmax away from
    saturation, so float32 rounding does not dominate the comparisons."""
    mod = networks.ConvPolicy(out_dim=dU, hidden=(6,), num_filters=(3, 3), init_std=0.3, input_scale=1.0)
    rng = np.random.default_rng(11)
    images = jnp.asarray(rng.integers(0, 256, size=(K, 8, 10, 3)), jnp.uint8)
    index = jnp.asarray(rng.integers(0, K, size=B), jnp.int32)
    state = _randn(12, (B, dO))
    mean = _randn(13, (B, dU))
    A = _randn(14, (B, dU, dU))
    prec = A @ jnp.swapaxes(A, 1, 2) + jnp.eye(dU)
    params = jax.jit(networks.init_policy, static_argnums=0)(
        mod, jax.random.key(15), {"image": images[0], "state": state[0]})
    params = params._replace(obs_norm=networks.fit_obs_normalizer(state))
    fns = (networks.make_policy_apply(mod), networks.make_features_fn(mod), networks.make_head_fn(mod))
    return params, fns, images, index, state, mean, prec


def test_shared_image_loss_and_gradient_equal_the_full_network():
    """The trunk once per image + the head per row: same loss and gradient (conv weights
    included) as the full network on every row's own copy of its image."""
    params, (apply, feats, head), images, index, state, mean, prec = _shared_image_problem()
    rows_obs = {"state": state, "image": images[index]}

    @jax.jit
    def grads(p):
        full = jax.value_and_grad(D.distill_loss, has_aux=True)(p, apply, rows_obs, mean, prec, 0.01)
        shared = jax.value_and_grad(D.shared_image_loss, has_aux=True)(
            p, feats, head, images, index, state, mean, prec, 0.01)
        return full, shared

    ((l_full, d_full), g_full), ((l_sh, d_sh), g_sh) = grads(params)
    np.testing.assert_allclose(l_sh, l_full, rtol=1e-6)
    np.testing.assert_allclose(d_sh, d_full, rtol=1e-6)
    conv1 = g_full.net["params"]["trunk"]["conv1"]["kernel"]
    assert float(jnp.abs(conv1).max()) > 0  # the gradient reaches the conv
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(g_sh)[0], jax.tree.leaves(g_full)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6 * float(jnp.abs(b).max()) + 1e-9,
                                   err_msg=jax.tree_util.keystr(path))


def test_distill_shared_images_equals_distill_through_the_full_network():
    """Same minibatches and updates as distill() on per-row observations; with
    freeze_features the trunk is untouched and the head trains as with the trunk masked."""
    params, (apply, feats, head), images, index, state, mean, prec = _shared_image_problem()
    rows_obs = {"state": state, "image": images[index]}
    opt = D.default_optimizer(1e-2)
    key = jax.random.key(16)

    @functools.partial(jax.jit, static_argnums=0)
    def both(freeze, p):
        mask = networks.trainable_mask(p, frozen=("trunk",) if freeze else ())
        full = D.distill(p, opt.init(p), opt, apply, rows_obs, mean, prec, key, num_steps=4,
                         batch_size=5, trainable=mask)
        shared = D.distill_shared_images(p, opt.init(p), opt, feats, head, images, index, state, mean,
                                         prec, key, num_steps=4, batch_size=5, trainable=mask,
                                         freeze_features=freeze)
        return full, shared

    for freeze in (False, True):
        (p_full, _, m_full), (p_sh, _, m_sh) = both(freeze, params)
        np.testing.assert_allclose(m_sh["loss"], m_full["loss"], rtol=1e-5)
        for a, b in zip(jax.tree.leaves(p_sh), jax.tree.leaves(p_full)):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
        trunk = lambda p: p.net["params"]["trunk"]["conv2"]["kernel"]
        moved = not np.array_equal(np.asarray(trunk(p_sh)), np.asarray(trunk(params)))
        assert moved != freeze
