"""Embedding the pure functions: s3g_jax's pieces inside your own jitted code.

    python examples/embed.py

Every function of ``s3g_jax.control`` and ``s3g_jax.reward`` is a pure function of
arrays and pytrees, so it composes with ``jax.jit``, ``jax.vmap`` and ``jax.grad``.
Here: the KL-constrained LQG C-step (``lqg.solve``) on a double integrator, batched
over several KL bounds, and the max-ent IRL loss (``ioc.loss``) of a linear cost,
differentiated with respect to the cost's weights.
"""

import jax
import jax.numpy as jnp

from s3g_jax.control import lqg
from s3g_jax.reward import ioc
from s3g_jax.types import LinearDynamics, LinearGaussianPolicy, QuadraticCost

T, dX, dU, dt = 20, 2, 1, 0.1

# A double integrator x = (position, velocity), u = force: x' = F [x; u] + f.
F = jnp.broadcast_to(jnp.array([[1.0, dt, 0.0], [0.0, 1.0, dt]]), (T, dX, dX + dU))
dynamics = LinearDynamics(F=F, f=jnp.zeros((T, dX)), cov=jnp.broadcast_to(1e-4 * jnp.eye(dX), (T, dX, dX)),
                          x0_mean=jnp.array([1.0, 0.0]), x0_cov=1e-4 * jnp.eye(dX))
# Cost 0.5 y^T C y with y = [x; u]: drive the position to 0 with a small action penalty.
cost = QuadraticCost(C=jnp.broadcast_to(jnp.diag(jnp.array([1.0, 0.1, 1e-2])), (T, 3, 3)),
                     c=jnp.zeros((T, 3)), c0=jnp.zeros((T,)))
# The KL reference: a do-nothing controller with unit exploration noise.
reference = LinearGaussianPolicy(K=jnp.zeros((T, dU, dX)), k=jnp.zeros((T, dU)), cov=jnp.ones((T, dU, dU)))


@jax.jit
def c_step(kl_bounds):
    """One C-step per KL bound (vmapped): the new controllers, their eta and KL."""
    solve = lambda bound: lqg.solve(dynamics, cost, reference, bound, 1.0, 1e-3)
    return jax.vmap(solve)(kl_bounds)


@jax.jit
def irl_loss_and_grad(weights, demo_features, sample_features, sample_log_q):
    """Eq. 3 of the paper for a linear trajectory cost w . phi(tau), and its gradient in w."""

    def loss_fn(w):
        return ioc.loss(demo_features @ w, sample_features @ w, sample_log_q)

    return jax.value_and_grad(loss_fn)(weights)


def main():
    policies, etas, kls = c_step(jnp.array([0.5, 2.0, 8.0]))
    for bound, eta, kl in zip([0.5, 2.0, 8.0], etas, kls):
        print(f"KL bound {bound:4.1f}: eta {float(eta):9.4g}, KL of the new controller {float(kl):6.3f}")
    print(f"feedback gain at t=0 (loosest bound): {policies.K[-1, 0].tolist()}")

    key_d, key_s = jax.random.split(jax.random.PRNGKey(0))
    demos = jax.random.normal(key_d, (8, 3)) * 0.1  # demonstrations: small features
    samples = jnp.concatenate([demos, 1.0 + jax.random.normal(key_s, (16, 3))])  # the partition set
    log_q = jnp.zeros(samples.shape[0])
    value, grad = irl_loss_and_grad(jnp.ones(3), demos, samples, log_q)
    print(f"IRL loss {float(value):.4f}, gradient {[round(float(g), 4) for g in grad]}")
    return {"eta": etas, "kl": kls, "loss": value, "grad": grad}


if __name__ == "__main__":
    main()
