"""Learned cost: formula vs NumPy, nonnegativity, gradients, trajectory sums, vision variant."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from s3g_jax.policy import networks
from s3g_jax.reward import cost_net as C


def _randn(seed, shape):
    """Test data from NumPy (cheaper than compiling a JAX random op per call)."""
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)

dO, dU, T = 5, 2, 4
WU = (0.5, 2.0)


def _setup(init_std=0.3):
    mod = C.CostNet(wu=WU, init_std=init_std)
    params = jax.jit(mod.init)(jax.random.key(0), jnp.zeros(dO), jnp.zeros(dU))
    # perturb A and b away from their identity / zero init
    p = params["params"]
    p = dict(p, quad={"A": p["quad"]["A"] + 0.2 * _randn(1, (42, 42)),
                      "b": 0.1 * _randn(2, (42,))})
    return mod, {"params": p}, C.make_cost_fns(mod)


def _np_cost(params, o, u):
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    h = np.maximum(o @ p["phi"]["hidden_0"]["kernel"] + p["phi"]["hidden_0"]["bias"], 0)
    h = np.maximum(h @ p["phi"]["hidden_1"]["kernel"] + p["phi"]["hidden_1"]["bias"], 0)
    phi = h @ p["phi"]["feat"]["kernel"] + p["phi"]["feat"]["bias"]
    z = p["quad"]["A"] @ phi + p["quad"]["b"]
    q = float(z @ z)
    return q + float(np.sum(np.asarray(WU) * u ** 2)), q


def test_init_structure():
    mod = C.CostNet(wu=WU)
    params = jax.jit(mod.init)(jax.random.key(0), jnp.zeros(dO), jnp.zeros(dU))["params"]
    np.testing.assert_array_equal(params["quad"]["A"], np.eye(42))
    np.testing.assert_array_equal(params["quad"]["b"], np.zeros(42))
    assert params["phi"]["hidden_0"]["kernel"].shape == (dO, 42)
    assert params["phi"]["feat"]["kernel"].shape == (42, 42)
    assert abs(float(jnp.std(params["phi"]["hidden_1"]["kernel"])) - 0.01) < 0.002
    assert float(jnp.abs(params["phi"]["hidden_1"]["bias"]).max()) == 0.0
    # hashable, equal for equal modules (usable as a jit static argument)
    assert C.make_cost_fns(mod) == C.make_cost_fns(C.CostNet(wu=np.array(WU)))


def test_step_cost_matches_numpy_and_is_nonnegative():
    mod, params, fns = _setup()
    step, quad, feat = jax.jit(fns.step_cost), jax.jit(fns.quadratic_part), jax.jit(fns.features)
    rng = np.random.default_rng(0)
    A, b = np.asarray(params["params"]["quad"]["A"]), np.asarray(params["params"]["quad"]["b"])
    for _ in range(5):
        o = rng.normal(size=dO).astype(np.float32)
        u = rng.normal(size=dU).astype(np.float32)
        c_ref, q_ref = _np_cost(params, o.astype(np.float64), u.astype(np.float64))
        np.testing.assert_allclose(step(params, o, u), c_ref, rtol=2e-5)
        q = quad(params, o)
        np.testing.assert_allclose(q, q_ref, rtol=2e-5)
        assert float(q) >= 0.0
        z = A @ np.asarray(feat(params, o)) + b
        np.testing.assert_allclose(z @ z, q, rtol=1e-5)


def test_trajectory_cost_sums_and_batches():
    mod, params, fns = _setup()
    o = _randn(3, (T, dO))
    u = _randn(4, (T, dU))
    per_step = np.array([_np_cost(params, np.asarray(o[t], np.float64),
                                  np.asarray(u[t], np.float64))[0] for t in range(T)])
    np.testing.assert_allclose(jax.jit(fns.step_costs)(params, o, u), per_step, rtol=1e-5)
    traj = jax.jit(fns.trajectory_cost)
    np.testing.assert_allclose(traj(params, o, u), per_step.sum(), rtol=1e-5)
    vm = jax.jit(jax.vmap(fns.trajectory_cost, in_axes=(None, 0, 0)))(
        params, jnp.stack([o, -o]), jnp.stack([u, u]))
    np.testing.assert_allclose(vm[0], per_step.sum(), rtol=1e-5)
    np.testing.assert_allclose(vm[1], traj(params, -o, u), rtol=1e-5)
    # per-step costs and quadratic parts from one pass
    steps, quad = jax.jit(fns.trajectory_parts)(params, o, u)
    np.testing.assert_allclose(steps, per_step, rtol=1e-5)
    np.testing.assert_allclose(quad, [_np_cost(params, np.asarray(o[t], np.float64),
                                               np.asarray(u[t], np.float64))[1] for t in range(T)], rtol=1e-5)


class _NoParts(nn.Module):
    """A cost module without a ``parts`` method: trajectory_parts falls back to two passes."""

    def setup(self):
        self.dense = nn.Dense(3)

    def quadratic(self, o):
        return jnp.sum(jnp.square(self.dense(o)))

    def __call__(self, o, u):
        return self.quadratic(o) + jnp.sum(jnp.square(u))


def test_trajectory_parts_fallback():
    mod = _NoParts()
    params = jax.jit(mod.init)(jax.random.key(0), jnp.zeros(dO), jnp.zeros(dU))
    fns = C.make_cost_fns(mod)
    o, u = _randn(7, (T, dO)), _randn(8, (T, dU))
    steps, quad = jax.jit(fns.trajectory_parts)(params, o, u)
    np.testing.assert_allclose(steps, jax.jit(fns.step_costs)(params, o, u), rtol=1e-6)
    np.testing.assert_allclose(quad, jax.jit(fns.quadratic_parts)(params, o), rtol=1e-6)


def test_gradients():
    mod, params, fns = _setup()
    o = _randn(5, (dO,))
    u = _randn(6, (dU,))
    # action gradient: d/du sum wu u^2 = 2 wu u ; Hessian 2 diag(wu)
    np.testing.assert_allclose(jax.jit(jax.grad(fns.step_cost, argnums=2))(params, o, u),
                               2 * np.asarray(WU) * np.asarray(u), rtol=1e-5)
    np.testing.assert_allclose(jax.jit(jax.hessian(fns.step_cost, argnums=2))(params, o, u),
                               2 * np.diag(WU), rtol=1e-5)
    # observation gradient vs central finite differences (float64 NumPy reference)
    g = np.asarray(jax.jit(jax.grad(fns.step_cost, argnums=1))(params, o, u))
    eps = 1e-4
    on, un = np.asarray(o, np.float64), np.asarray(u, np.float64)
    fd = np.array([(_np_cost(params, on + eps * e, un)[0] - _np_cost(params, on - eps * e, un)[0])
                   / (2 * eps) for e in np.eye(dO)])
    np.testing.assert_allclose(g, fd, rtol=1e-3, atol=1e-4)
    # parameter gradients exist and are finite
    gp = jax.jit(jax.grad(fns.trajectory_cost))(params, jnp.stack([o] * 3), jnp.stack([u] * 3))
    assert all(bool(jnp.all(jnp.isfinite(l))) for l in jax.tree.leaves(gp))
    assert float(jnp.abs(gp["params"]["quad"]["A"]).max()) > 0


def _np_quadratic(p, o):
    """||A phi(o) + b||^2 in float64 NumPy for any number of hidden layers."""
    h = np.asarray(o, np.float64)
    i = 0
    while f"hidden_{i}" in p["phi"]:
        h = np.maximum(h @ p["phi"][f"hidden_{i}"]["kernel"] + p["phi"][f"hidden_{i}"]["bias"], 0)
        i += 1
    z = p["quad"]["A"] @ (h @ p["phi"]["feat"]["kernel"] + p["phi"]["feat"]["bias"]) + p["quad"]["b"]
    return float(z @ z)


def test_parameter_gradients_match_finite_differences_for_any_widths():
    # The cost is evaluated with hidden widths zero-padded to whole SIMD widths and A folded
    # into the last layer; value and parameter gradient must equal the plain formula for
    # widths that need padding (42, 20, 5), one that does not (48) and none at all.
    rng = np.random.default_rng(11)
    # () : no hidden layer, phi linear in o (the ablation s3g_linear_cost)
    for hidden, feat_dim in [((42, 42), 42), ((48, 20), 7), ((5,), 3), ((), 6)]:
        mod = C.CostNet(wu=WU, hidden=hidden, feature_dim=feat_dim, init_std=0.4)
        params = jax.jit(mod.init)(jax.random.key(1), jnp.zeros(dO), jnp.zeros(dU))
        params = jax.tree.map(lambda a: a + 0.3 * jnp.asarray(rng.normal(size=a.shape), jnp.float32), params)
        fns = C.make_cost_fns(mod)
        o = _randn(12, (dO,))
        p64 = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
        np.testing.assert_allclose(jax.jit(fns.quadratic_part)(params, o), _np_quadratic(p64, o), rtol=2e-5)
        g = jax.jit(jax.grad(fns.quadratic_part))(params, o)["params"]
        for _ in range(3):  # directional derivatives along random parameter directions
            d = jax.tree.map(lambda a: rng.normal(size=a.shape), p64)
            eps = 1e-5
            plus = jax.tree.map(lambda a, b: a + eps * b, p64, d)
            minus = jax.tree.map(lambda a, b: a - eps * b, p64, d)
            fd = (_np_quadratic(plus, o) - _np_quadratic(minus, o)) / (2 * eps)
            an = sum(float(np.sum(np.asarray(a, np.float64) * b))
                     for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(d)))
            np.testing.assert_allclose(an, fd, rtol=1e-3, atol=1e-3)


def test_vision_cost_net_frozen_and_finetuned():
    img = jnp.asarray(np.random.default_rng(7).uniform(size=(64, 80, 3)), jnp.float32)
    obs = {"image": img, "state": jnp.ones(10)}
    u = jnp.ones(dU)
    pol_mod = networks.ConvPolicy(out_dim=dU)
    pol_params = jax.jit(networks.init_policy, static_argnums=0)(pol_mod, jax.random.key(8), obs)
    feats = jax.jit(networks.make_features_fn(pol_mod))(pol_params, img)
    for train_conv in (False, True):
        mod = C.VisionCostNet(wu=WU, train_conv=train_conv, init_std=0.3)
        params = jax.jit(mod.init)(jax.random.key(9), obs, u)
        params = C.init_trunk_from_policy(params, pol_params)
        np.testing.assert_array_equal(params["params"]["trunk"]["conv2"]["kernel"],
                                      pol_params.net["params"]["trunk"]["conv2"]["kernel"])
        fns = C.make_cost_fns(mod)
        # phi sees [state, policy feature points]
        flat = jnp.concatenate([obs["state"], feats])
        flat_params = {"params": {"phi": params["params"]["phi"], "quad": params["params"]["quad"]}}
        np.testing.assert_allclose(jax.jit(fns.step_cost)(params, obs, u),
                                   _np_cost(flat_params, np.asarray(flat, np.float64),
                                            np.asarray(u, np.float64))[0], rtol=1e-4)
        if not train_conv:  # the one-pass parts (cost, quadratic part) of a 2-step trajectory
            o2 = jax.tree.map(lambda a: jnp.stack([a, a]), obs)
            steps, quad = jax.jit(fns.trajectory_parts)(params, o2, jnp.stack([u, 2 * u]))
            np.testing.assert_allclose(steps, jax.jit(fns.step_costs)(params, o2, jnp.stack([u, 2 * u])),
                                       rtol=1e-5)
            np.testing.assert_allclose(quad, jax.jit(fns.quadratic_parts)(params, o2), rtol=1e-5)
        g = jax.jit(jax.grad(fns.step_cost))(params, obs, u)
        conv_g = float(jnp.abs(g["params"]["trunk"]["conv1"]["kernel"]).max())
        if train_conv:
            assert conv_g > 0
        else:
            assert conv_g == 0.0
        assert float(jnp.abs(g["params"]["phi"]["feat"]["kernel"]).max()) > 0


def test_vision_cost_net_one_image_per_trajectory():
    """A trajectory that carries its t = 0 image once ({"state": [T, dS], "image": [H, W, 3]}):
    the trunk runs once, and every step's cost and quadratic part equal the per-step network on
    {"state": state_t, "image": image}; the gradient of the summed cost reaches the trunk when
    it is fine-tuned (train_conv) and equals the per-step one."""
    rng = np.random.default_rng(3)
    T = 4
    img = jnp.asarray(rng.integers(0, 256, size=(64, 80, 3)), jnp.uint8)
    states = jnp.asarray(rng.normal(size=(T, 10)), jnp.float32)
    us = jnp.asarray(rng.normal(size=(T, dU)), jnp.float32)
    # the trunk of a policy at the original's initialisation (with 0.3 the softmax saturates and
    # its float32 gradients are rounding noise), the rest of the network large enough to matter
    pol_mod = networks.ConvPolicy(out_dim=dU)
    pol_params = jax.jit(networks.init_policy, static_argnums=0)(pol_mod, jax.random.key(4),
                                                                 {"image": img, "state": states[0]})
    for train_conv in (False, True):
        mod = C.VisionCostNet(wu=WU, train_conv=train_conv, init_std=0.3)
        params = jax.jit(mod.init)(jax.random.key(2), {"image": img, "state": states[0]}, us[0])
        params = C.init_trunk_from_policy(params, pol_params)
        fns = C.make_cost_fns(mod)
        once = {"state": states, "image": img}
        per_step = {"state": states, "image": jnp.broadcast_to(img, (T,) + img.shape)}
        steps, quad = jax.jit(fns.trajectory_parts)(params, once, us)
        assert steps.shape == quad.shape == (T,)
        np.testing.assert_allclose(steps, jax.jit(fns.step_costs)(params, per_step, us), rtol=1e-5)
        np.testing.assert_allclose(quad, jax.jit(fns.quadratic_parts)(params, per_step), rtol=1e-5)
        total = lambda p, o: jnp.sum(fns.trajectory_parts(p, o, us)[0])
        g_once = jax.jit(jax.grad(total))(params, once)
        g_step = jax.jit(jax.grad(lambda p: jnp.sum(fns.step_costs(p, per_step, us))))(params)
        for a, b in zip(jax.tree.leaves(g_once), jax.tree.leaves(g_step)):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(jnp.abs(b).max()))
        conv_g = float(jnp.abs(g_once["params"]["trunk"]["conv1"]["kernel"]).max())
        assert (conv_g > 0) if train_conv else (conv_g == 0.0)
        # vmapped over trajectories (as the reward update runs it)
        batch = jax.tree.map(lambda a: jnp.stack([a, a]), once)
        b_steps, _ = jax.jit(jax.vmap(fns.trajectory_parts, in_axes=(None, 0, 0)))(params, batch, jnp.stack([us, us]))
        np.testing.assert_allclose(b_steps[1], steps, rtol=1e-5)
