"""Maximum-entropy inverse RL with an importance-sampled partition function (paper Eq. 3).

  L(theta) = (1/Nd) sum_{d in D_demo} C_theta(tau_d)
             + log (1/Ns) sum_{j in D_samp} exp(-C_theta(tau_j)) / q(tau_j)
             + mono_weight * R_mono(theta),

with C_theta(tau) = sum_t c_theta(o_t, u_t) (``cost_net``; no factor 0.5), D_samp the
demo minibatch together with the sample minibatch (the demos are part of the sample
set, as in the paper), and q(tau) the density of the "fusion" distribution that
produced the samples: the mixture of every linear-Gaussian controller used so far,
each weighted by the number of samples it produced (:func:`trajectory_log_density`).
Dynamics terms cancel between numerator and denominator and are left out.

Samples live in a fixed-capacity :class:`SampleArchive` (ring buffer with a validity
mask), so the whole update is one compiled function; minibatches are drawn with
replacement by PRNG key from the valid entries only.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from s3g_jax import linalg
import optax

from s3g_jax.reward.cost_net import CostFns
from s3g_jax.types import LinearGaussianPolicy

Array = jax.Array
PyTree = Any

_LOG_2PI = 1.8378770664093453


# ----------------------------------------------------------------------------------------
# Importance weights
# ----------------------------------------------------------------------------------------


def _gaussian_action_loglik(x: Array, u: Array, K: Array, k: Array, cov: Array) -> Array:
    """sum_t log N(u_t | K_t x_t + k_t, cov_t) for one trajectory and one controller.

    x: [T, dX], u: [T, dU], K: [T, dU, dX], k: [T, dU], cov: [T, dU, dU] -> scalar.
    """
    dU = u.shape[-1]
    r = u - jnp.einsum("tux,tx->tu", K, x) - k
    L = linalg.cholesky(cov)
    z = linalg.solve_lower(L, r)
    logdet = linalg.logdet_from_cholesky(L)
    return jnp.sum(-0.5 * jnp.sum(z * z, axis=-1) - 0.5 * logdet - 0.5 * dU * _LOG_2PI)


def trajectory_log_density(x: Array, u: Array, proposals: LinearGaussianPolicy,
                           proposal_counts: Array) -> Array:
    """log q(tau) of each trajectory under the count-weighted mixture of LG controllers.

      log q(tau) = logsumexp_k [ log w_k + sum_{t=0}^{T-1} log N(u_t | K_kt x_t + k_kt, S_kt) ],
      w_k = counts_k / sum(counts),

    with the full Gaussian log density (2 pi terms included) over all T steps. Entries
    with count 0 (padding of a fixed-capacity proposal archive) get weight 0: their
    parameters are never read (they may hold zeros or NaN).

    Args:
      x: [N, T, dX]; u: [N, T, dU].
      proposals: LinearGaussianPolicy with a leading proposal axis:
        K [P, T, dU, dX], k [P, T, dU], cov [P, T, dU, dU].
      proposal_counts: [P] number of samples each proposal produced (>= 0, not all 0).
    Returns:
      [N] log densities.
    """
    chex.assert_rank([x, u, proposals.K, proposals.k, proposals.cov, proposal_counts],
                     [3, 3, 4, 3, 4, 1])
    N, T, dX = x.shape
    dU = u.shape[-1]
    P = proposals.K.shape[0]
    chex.assert_shape(u, (N, T, dU))
    chex.assert_shape(proposals.K, (P, T, dU, dX))
    chex.assert_shape(proposals.k, (P, T, dU))
    chex.assert_shape(proposals.cov, (P, T, dU, dU))
    chex.assert_shape(proposal_counts, (P,))

    counts = jnp.asarray(proposal_counts, jnp.float32)
    used = counts > 0
    # Padding entries are replaced by a harmless controller so nothing NaN is computed.
    Ks = jnp.where(used[:, None, None, None], proposals.K, 0.0)
    ks = jnp.where(used[:, None, None], proposals.k, 0.0)
    eye = jnp.eye(dU, dtype=jnp.float32)
    covs = jnp.where(used[:, None, None, None], proposals.cov, eye)
    log_w = jnp.where(used, jnp.log(jnp.where(used, counts, 1.0)) - jnp.log(jnp.sum(counts)),
                      -jnp.inf)

    per_prop = jax.vmap(  # over proposals
        jax.vmap(_gaussian_action_loglik, in_axes=(0, 0, None, None, None)),  # over samples
        in_axes=(None, None, 0, 0, 0))(x, u, Ks, ks, covs)  # [P, N]
    return jax.nn.logsumexp(log_w[:, None] + per_prop, axis=0)


# ----------------------------------------------------------------------------------------
# The loss
# ----------------------------------------------------------------------------------------


def log_partition(sample_costs: Array, sample_log_q: Array) -> Array:
    """log Z estimate: log( (1/Ns) sum_j exp(-C_j - log q_j) ), via logsumexp.

    Args:
      sample_costs: [Ns] trajectory costs C(tau_j); sample_log_q: [Ns] log q(tau_j).
    """
    chex.assert_rank([sample_costs, sample_log_q], 1)
    chex.assert_equal_shape([sample_costs, sample_log_q])
    n = sample_costs.shape[0]
    return jax.nn.logsumexp(-sample_costs - sample_log_q) - jnp.log(jnp.float32(n))


def loss(demo_costs: Array, sample_costs: Array, sample_log_q: Array) -> Array:
    """Importance-sampled max-ent IRL negative log-likelihood (paper Eq. 3, per demo).

    mean(demo_costs) + log_partition(sample_costs, sample_log_q).
    demo_costs: [Nd]; sample_costs, sample_log_q: [Ns] (the partition set; include the demos).
    """
    chex.assert_rank(demo_costs, 1)
    return jnp.mean(demo_costs) + log_partition(sample_costs, sample_log_q)


def monotonic_regularizer(demo_quadratic_costs: Array) -> Array:
    """Original's monotonicity penalty: demo costs should fall by >= 1 per step.

    sum_d sum_{t=1}^{T-2} 0.5 max(0, cq_{d,t+1} - cq_{d,t} + 1)^2 (steps t = 0 -> 1 excluded,
    as in the original).

    Args:
      demo_quadratic_costs: [Nd, T] quadratic part ||A phi + b||^2 of the per-step cost.
    """
    chex.assert_rank(demo_quadratic_costs, 2)
    cq = demo_quadratic_costs
    slope = cq[:, 2:] - cq[:, 1:-1]
    return 0.5 * jnp.sum(jnp.square(jax.nn.relu(slope + 1.0)))


class IOCBatch(NamedTuple):
    """A batch of trajectories for the IOC loss.

    obs: pytree with leading [B, T] axes; u: [B, T, dU]; log_q: [B].
    """

    obs: PyTree
    u: Array
    log_q: Array


def _ioc_terms(cost_params: PyTree, cost_fns: CostFns, demos: IOCBatch, samples: IOCBatch,
               mono_weight: float):
    tc = jax.vmap(cost_fns.trajectory_cost, in_axes=(None, 0, 0))
    demo_costs = tc(cost_params, demos.obs, demos.u)
    sample_costs = tc(cost_params, samples.obs, samples.u)
    part_costs = jnp.concatenate([demo_costs, sample_costs])
    part_log_q = jnp.concatenate([demos.log_q, samples.log_q])
    nll = loss(demo_costs, part_costs, part_log_q)
    cq = jax.vmap(cost_fns.quadratic_parts, in_axes=(None, 0))(cost_params, demos.obs)
    mono = monotonic_regularizer(cq)
    total = nll + mono_weight * mono
    return total, {"loss": total, "nll": nll, "mono": mono,
                   "demo_cost": jnp.mean(demo_costs), "sample_cost": jnp.mean(sample_costs)}


def ioc_loss(cost_params: PyTree, cost_fns: CostFns, demos: IOCBatch, samples: IOCBatch,
             mono_weight: float = 100.0) -> Array:
    """Eq. 3 on one minibatch plus the monotonic regulariser.

    loss(C(demos), C(demos ++ samples), log_q(demos ++ samples))
      + mono_weight * monotonic_regularizer(quadratic parts along the demos).

    Args:
      cost_params: cost module variables; cost_fns: ``cost_net.make_cost_fns(module)``.
      demos: IOCBatch [Bd, T, ...]; samples: IOCBatch [Bs, T, ...].
    Returns:
      scalar.
    """
    chex.assert_rank([demos.u, samples.u, demos.log_q, samples.log_q], [3, 3, 1, 1])
    return _ioc_terms(cost_params, cost_fns, demos, samples, mono_weight)[0]


# ----------------------------------------------------------------------------------------
# The sample archive
# ----------------------------------------------------------------------------------------


class SampleArchive(NamedTuple):
    """Fixed-capacity ring buffer of trajectories.

    obs: pytree, leaves [cap, T, ...]; u: [cap, T, dU]; x: [cap, T, dX];
    log_q: [cap] log density under the current proposal mixture (see :func:`refresh_log_q`);
    valid: [cap] bool; count: [] int32, number of trajectories ever appended (the next
    write position is count % cap).
    """

    obs: PyTree
    u: Array
    x: Array
    log_q: Array
    valid: Array
    count: Array


def empty_archive(capacity: int, obs: PyTree, u: Array, x: Array) -> SampleArchive:
    """An empty archive shaped after ONE example trajectory (obs [T, ...], u [T, dU], x [T, dX])."""
    z = lambda a: jnp.zeros((capacity,) + jnp.shape(a), jnp.asarray(a).dtype)
    return SampleArchive(jax.tree.map(z, obs), z(u), z(x), jnp.zeros((capacity,), jnp.float32),
                         jnp.zeros((capacity,), bool), jnp.zeros((), jnp.int32))


def append(archive: SampleArchive, obs: PyTree, u: Array, x: Array,
           log_q: Array | None = None) -> SampleArchive:
    """Write n new trajectories at position count % cap, wrapping around (ring buffer).

    Args:
      obs: pytree, leaves [n, T, ...]; u: [n, T, dU]; x: [n, T, dX]; log_q: [n] or None (0).
      n must not exceed the capacity. When full, the oldest entries are overwritten.
    """
    cap = archive.valid.shape[0]
    n = u.shape[0]
    if n > cap:
        raise ValueError(f"cannot append {n} trajectories to an archive of capacity {cap}")
    chex.assert_shape(u, (n,) + archive.u.shape[1:])
    chex.assert_shape(x, (n,) + archive.x.shape[1:])
    if log_q is None:
        log_q = jnp.zeros((n,), jnp.float32)
    idx = (archive.count + jnp.arange(n, dtype=jnp.int32)) % cap
    put = lambda buf, new: buf.at[idx].set(jnp.asarray(new, buf.dtype))
    return SampleArchive(jax.tree.map(put, archive.obs, obs), put(archive.u, u), put(archive.x, x),
                         put(archive.log_q, log_q), archive.valid.at[idx].set(True),
                         archive.count + n)


def refresh_log_q(archive: SampleArchive, proposals: LinearGaussianPolicy,
                  proposal_counts: Array) -> SampleArchive:
    """Recompute log q of every entry under the current proposal mixture.

    The mixture grows with every iteration, so stored log q values go stale; call this
    before :func:`ioc_update`. Invalid entries get log q = 0.
    """
    lq = trajectory_log_density(archive.x, archive.u, proposals, proposal_counts)
    return archive._replace(log_q=jnp.where(archive.valid, lq, 0.0))


def sample_indices(key: Array, valid: Array, n: int) -> Array:
    """n indices drawn uniformly with replacement among the valid entries ([cap] bool).

    Invalid entries are never drawn (they have probability exactly 0). At least one
    entry must be valid.
    """
    logits = jnp.where(valid, 0.0, -jnp.inf)
    return jax.random.categorical(key, logits, shape=(n,))


def _gather(archive: SampleArchive, idx: Array) -> IOCBatch:
    return IOCBatch(jax.tree.map(lambda a: a[idx], archive.obs), archive.u[idx],
                    archive.log_q[idx])


def default_optimizer(learning_rate: float = 1e-3) -> optax.GradientTransformation:
    """Adam, lr 1e-3 (original IOC settings)."""
    return optax.adam(learning_rate)


def ioc_update(cost_params: PyTree, opt_state: PyTree, optimizer: optax.GradientTransformation,
               cost_fns: CostFns, demos: SampleArchive, samples: SampleArchive, key: Array,
               num_steps: int, demo_batch_size: int = 5, sample_batch_size: int = 5,
               mono_weight: float = 100.0) -> tuple[PyTree, PyTree, dict]:
    """``num_steps`` Adam steps on :func:`ioc_loss`, inside ``lax.scan``.

    Each step draws demo_batch_size demos and sample_batch_size samples with replacement
    from the valid entries of the two archives; the partition set of the step is the demo
    minibatch together with the sample minibatch, each with its stored log q.

    Args:
      cost_params, opt_state: cost variables and their optimizer state.
      optimizer: e.g. :func:`default_optimizer` (static).
      cost_fns: ``cost_net.make_cost_fns(module)`` (static).
      demos: SampleArchive of demonstrations (log_q filled, e.g. by :func:`refresh_log_q`).
      samples: SampleArchive of policy samples (log_q filled).
      key: PRNG key; num_steps, batch sizes: static ints.
    Returns:
      (cost_params, opt_state, metrics) with metrics "loss", "nll", "mono", "demo_cost",
      "sample_cost": [num_steps] (minibatch values before each step).
    """
    chex.assert_rank([demos.valid, samples.valid], 1)
    grad_fn = jax.value_and_grad(_ioc_terms, has_aux=True)

    def step(carry, step_key):
        params, opt_state = carry
        kd, ks = jax.random.split(step_key)
        d = _gather(demos, sample_indices(kd, demos.valid, demo_batch_size))
        s = _gather(samples, sample_indices(ks, samples.valid, sample_batch_size))
        (_, metrics), grads = grad_fn(params, cost_fns, d, s, mono_weight)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), metrics

    (cost_params, opt_state), metrics = jax.lax.scan(
        step, (cost_params, opt_state), jax.random.split(key, num_steps))
    return cost_params, opt_state, metrics
