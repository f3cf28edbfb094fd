"""Maximum-entropy inverse RL with an importance-sampled partition function (paper Eq. 3).

  L(theta) = (1/Nd) sum_{d in D_demo} C_theta(tau_d)
             + log (1/Ns) sum_{j in D_samp} exp(-C_theta(tau_j)) / q(tau_j)
             + mono_weight * R_mono(theta; mono_margin),

with C_theta(tau) = sum_t c_theta(o_t, u_t) (``cost_net``; no factor 0.5), D_samp the
demo minibatch together with the sample minibatch (the demos are part of the sample
set, as in the paper), and q(tau) the density of the "fusion" distribution that
produced the samples: the mixture of every linear-Gaussian controller used so far,
each weighted by the number of samples it produced (:func:`trajectory_log_density`).
Dynamics terms cancel between numerator and denominator and are left out.

Samples live in a fixed-capacity :class:`SampleArchive` (ring buffer with a validity
mask), so the whole update is one compiled function; minibatches are drawn with
replacement by PRNG key from the valid entries only.

The mixture only gains components, so log q need not be recomputed from scratch:
:func:`update_log_q` adds the new proposals to every stored value and evaluates the new
trajectories under all proposals (:func:`refresh_log_q` is the full recomputation).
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


def _loglik_from_factor(x: Array, u: Array, K: Array, k: Array, L: Array, logdet: Array) -> Array:
    """sum_t log N(u_t | K_t x_t + k_t, L_t L_t^T) for one trajectory and one controller.

    x: [T, dX], u: [T, dU], K: [T, dU, dX], k: [T, dU], L: [T, dU, dU] (lower Cholesky
    factors of the covariances), logdet: [T] (their log determinants) -> scalar.
    """
    dU = u.shape[-1]
    r = u - jnp.einsum("tux,tx->tu", K, x) - k
    z = linalg.solve_lower(L, r)
    return jnp.sum(-0.5 * jnp.sum(z * z, axis=-1) - 0.5 * logdet - 0.5 * dU * _LOG_2PI)


def _gaussian_action_loglik(x: Array, u: Array, K: Array, k: Array, cov: Array) -> Array:
    """sum_t log N(u_t | K_t x_t + k_t, cov_t) for one trajectory and one controller.

    x: [T, dX], u: [T, dU], K: [T, dU, dX], k: [T, dU], cov: [T, dU, dU] -> scalar.
    """
    L = linalg.cholesky(cov)
    return _loglik_from_factor(x, u, K, k, L, linalg.logdet_from_cholesky(L))


def _masked_proposals(proposals: LinearGaussianPolicy, proposal_counts: Array):
    """Padding entries (count 0) replaced by a harmless controller, and log counts (-inf there)."""
    dU = proposals.k.shape[-1]
    counts = jnp.asarray(proposal_counts, jnp.float32)
    used = counts > 0
    Ks = jnp.where(used[:, None, None, None], proposals.K, 0.0)
    ks = jnp.where(used[:, None, None], proposals.k, 0.0)
    eye = jnp.eye(dU, dtype=jnp.float32)
    covs = jnp.where(used[:, None, None, None], proposals.cov, eye)
    log_c = jnp.where(used, jnp.log(jnp.where(used, counts, 1.0)), -jnp.inf)
    return Ks, ks, covs, log_c


def _check_mixture_args(x: Array, u: Array, proposals: LinearGaussianPolicy, proposal_counts: Array) -> int:
    """Shape checks shared by the mixture densities; returns the number of trajectories N."""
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
    return N


@linalg.full_precision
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
    N = _check_mixture_args(x, u, proposals, proposal_counts)

    # Padding entries are replaced by a harmless controller so nothing NaN is computed.
    Ks, ks, covs, log_c = _masked_proposals(proposals, proposal_counts)
    log_w = log_c - jnp.log(jnp.sum(jnp.asarray(proposal_counts, jnp.float32)))

    per_prop = jax.vmap(  # over proposals
        jax.vmap(_gaussian_action_loglik, in_axes=(0, 0, None, None, None)),  # over samples
        in_axes=(None, None, 0, 0, 0))(x, u, Ks, ks, covs)  # [P, N]
    return jax.nn.logsumexp(log_w[:, None] + per_prop, axis=0)


# Default memory bound of :func:`mixture_log_sum`: trajectories are evaluated in blocks of
# at most this many (proposal, trajectory, step, action) elements per intermediate array:
# 2^22 float32 (16 MiB) on CPU, where the blocks run one after the other anyway, and 2^27
# (512 MiB) on accelerators, where each sequential block costs a fixed launch latency (at 1024
# MDPs the 2^22 bound meant about 9000 blocks per reward update on one GPU).
LOG_Q_BLOCK_ELEMENTS = 1 << 22
LOG_Q_BLOCK_ELEMENTS_ACCELERATOR = 1 << 27


def log_q_block_elements() -> int:
    """The default block bound of :func:`mixture_log_sum` for the default JAX backend."""
    return LOG_Q_BLOCK_ELEMENTS if jax.default_backend() == "cpu" else LOG_Q_BLOCK_ELEMENTS_ACCELERATOR


@linalg.full_precision
def mixture_log_sum(x: Array, u: Array, proposals: LinearGaussianPolicy, proposal_counts: Array,
                    block_size: int | None = None) -> Array:
    """Unnormalised mixture log density of each trajectory:

      logsumexp_k [ log counts_k + sum_t log N(u_t | K_kt x_t + k_kt, S_kt) ]
        = log q(tau) + log sum_k counts_k     (see :func:`trajectory_log_density`).

    Entries with count 0 contribute nothing (their parameters are never read); with no
    entry used the result is -inf. The trajectories are evaluated in blocks of
    ``block_size`` (``lax.map``), by default the largest block whose intermediates hold at
    most :func:`log_q_block_elements` elements (at least one trajectory per block), so
    memory does not grow with the number of trajectories.

    Args:
      x: [N, T, dX]; u: [N, T, dU]; proposals: [P, T, ...]; proposal_counts: [P] (>= 0).
      block_size: trajectories per block (static), or None.
    Returns:
      [N].
    """
    N = _check_mixture_args(x, u, proposals, proposal_counts)
    if N == 0:
        return jnp.zeros((0,), jnp.float32)
    Ks, ks, covs, log_c = _masked_proposals(proposals, proposal_counts)
    # One factorisation per proposal step, shared by every block.
    L = linalg.cholesky(covs)
    logdet = linalg.logdet_from_cholesky(L)

    def one(xu):
        xn, un = xu
        ll = jax.vmap(_loglik_from_factor, in_axes=(None, None, 0, 0, 0, 0))(xn, un, Ks, ks, L, logdet)
        return jax.nn.logsumexp(log_c + ll)

    if block_size is None:
        P, T, dU = proposals.k.shape
        block_size = log_q_block_elements() // max(1, P * T * dU)
    block_size = max(1, int(block_size))
    if block_size >= N:
        return jax.vmap(one)((x, u))
    return jax.lax.map(one, (x, u), batch_size=block_size)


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


def partition_diagnostics(sample_costs: Array, sample_log_q: Array, num_demos: int) -> tuple[Array, Array]:
    """How evenly the importance-sampled partition function spreads its weight.

    With w_j = exp(-C_j - log q_j) over the partition set (its first ``num_demos`` entries the
    demonstrations, as in :func:`loss`): the effective sample size (sum w)^2 / sum w^2 (Kish; 1
    when one trajectory carries all the weight, Ns when the weights are equal) and the
    demonstrations' share sum_{j < num_demos} w_j / sum w. Computed in log space.

    Args:
      sample_costs, sample_log_q: [Ns]; num_demos: static int, 0 <= num_demos <= Ns.
    Returns:
      (ess [], demo_share []).
    """
    chex.assert_rank([sample_costs, sample_log_q], 1)
    chex.assert_equal_shape([sample_costs, sample_log_q])
    if not 0 <= num_demos <= sample_costs.shape[0]:
        raise ValueError(f"num_demos must be in [0, {sample_costs.shape[0]}] (got {num_demos})")
    lw = -sample_costs - sample_log_q
    total = jax.nn.logsumexp(lw)
    ess = jnp.exp(2.0 * total - jax.nn.logsumexp(2.0 * lw))
    share = jnp.exp(jax.nn.logsumexp(lw[:num_demos]) - total) if num_demos else jnp.zeros((), lw.dtype)
    return ess, share


def loss(demo_costs: Array, sample_costs: Array, sample_log_q: Array) -> Array:
    """Importance-sampled max-ent IRL negative log-likelihood (paper Eq. 3, per demo).

    mean(demo_costs) + log_partition(sample_costs, sample_log_q).
    demo_costs: [Nd]; sample_costs, sample_log_q: [Ns] (the partition set; include the demos).
    """
    chex.assert_rank(demo_costs, 1)
    return jnp.mean(demo_costs) + log_partition(sample_costs, sample_log_q)


def monotonic_regularizer(demo_quadratic_costs: Array, margin: float = 1.0) -> Array:
    """Original's monotonicity penalty: demo costs should fall by >= ``margin`` per step.

    sum_d sum_{t=1}^{T-2} 0.5 max(0, cq_{d,t+1} - cq_{d,t} + margin)^2 (steps t = 0 -> 1
    excluded, as in the original; its margin is 1).

    Args:
      demo_quadratic_costs: [Nd, T] quadratic part ||A phi + b||^2 of the per-step cost.
      margin: the fall asked for per step (a negative margin lets the cost rise by up to
        -margin per step unpenalised).
    """
    chex.assert_rank(demo_quadratic_costs, 2)
    cq = demo_quadratic_costs
    slope = cq[:, 2:] - cq[:, 1:-1]
    return 0.5 * jnp.sum(jnp.square(jax.nn.relu(slope + margin)))


class IOCBatch(NamedTuple):
    """A batch of trajectories for the IOC loss.

    obs: pytree with leading [B, T] axes; u: [B, T, dU]; log_q: [B].
    """

    obs: PyTree
    u: Array
    log_q: Array


def _ioc_terms(cost_params: PyTree, cost_fns: CostFns, demos: IOCBatch, samples: IOCBatch,
               mono_weight: float, mono_margin: float):
    # One network pass over demos and samples together gives every trajectory's cost and the
    # demos' quadratic parts for the regulariser (cost_net.CostFns.trajectory_parts): fewer,
    # larger operations than a pass per set.
    nd = demos.u.shape[0]
    cat = lambda a, b: jnp.concatenate([a, b], axis=0)
    steps, quad = jax.vmap(cost_fns.trajectory_parts, in_axes=(None, 0, 0))(
        cost_params, jax.tree.map(cat, demos.obs, samples.obs), cat(demos.u, samples.u))
    part_costs = jnp.sum(steps, axis=-1)
    demo_costs, sample_costs, cq = part_costs[:nd], part_costs[nd:], quad[:nd]
    part_log_q = jnp.concatenate([demos.log_q, samples.log_q])
    nll = loss(demo_costs, part_costs, part_log_q)
    mono = monotonic_regularizer(cq, mono_margin)
    total = nll + mono_weight * mono
    ess, demo_share = partition_diagnostics(jax.lax.stop_gradient(part_costs), part_log_q, nd)
    return total, {"loss": total, "nll": nll, "mono": mono,
                   "demo_cost": jnp.mean(demo_costs), "sample_cost": jnp.mean(sample_costs),
                   "ess": ess, "demo_share": demo_share}


def ioc_loss(cost_params: PyTree, cost_fns: CostFns, demos: IOCBatch, samples: IOCBatch,
             mono_weight: float = 100.0, mono_margin: float = 1.0) -> Array:
    """Eq. 3 on one minibatch plus the monotonic regulariser.

    loss(C(demos), C(demos ++ samples), log_q(demos ++ samples))
      + mono_weight * monotonic_regularizer(quadratic parts along the demos, mono_margin).

    Args:
      cost_params: cost module variables; cost_fns: ``cost_net.make_cost_fns(module)``.
      demos: IOCBatch [Bd, T, ...]; samples: IOCBatch [Bs, T, ...].
    Returns:
      scalar.
    """
    chex.assert_rank([demos.u, samples.u, demos.log_q, samples.log_q], [3, 3, 1, 1])
    return _ioc_terms(cost_params, cost_fns, demos, samples, mono_weight, mono_margin)[0]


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


@linalg.full_precision
def refresh_log_q(archive: SampleArchive, proposals: LinearGaussianPolicy,
                  proposal_counts: Array) -> SampleArchive:
    """Recompute log q of every entry under the current proposal mixture.

    The mixture grows with every iteration, so stored log q values go stale; call this
    before :func:`ioc_update`. Invalid entries get log q = 0. This is the reference full
    recomputation (every proposal slot against every archive slot); :func:`update_log_q`
    gives the same values incrementally.
    """
    lq = trajectory_log_density(archive.x, archive.u, proposals, proposal_counts)
    return archive._replace(log_q=jnp.where(archive.valid, lq, 0.0))


@linalg.full_precision
def update_log_q(archive: SampleArchive, proposals: LinearGaussianPolicy, proposal_counts: Array,
                 new_proposals: Array, num_new: int, block_size: int | None = None) -> SampleArchive:
    """:func:`refresh_log_q` done incrementally, for a mixture that only gains components.

    The stored log q of an entry carries its unnormalised mixture sum
    (:func:`mixture_log_sum`): lse_old = log q_old + log(total_old). The proposal slots
    ``new_proposals`` were added since the stored values were computed (their counts were 0,
    no other count changed), and the last ``num_new`` trajectories appended since then have
    no valid log q yet. So

      old entries:  log q = logaddexp(lse_old, mixture_log_sum(tau, new proposals)) - log(total)
      new entries:  log q = mixture_log_sum(tau, all proposals) - log(total)

    which equals the full recomputation to float32 rounding, for O((cap M + P num_new) T)
    density evaluations instead of O(cap P T). With ``num_new`` = capacity every entry is
    recomputed from scratch (no stored value is read). Invalid entries get log q = 0.

    Precondition: the stored log q of every valid entry that is not among the last
    ``num_new`` appended is its log density under the mixture without ``new_proposals``
    (e.g. the previous :func:`refresh_log_q` or :func:`update_log_q` output). Calling it twice
    for the same new proposals counts them twice.

    Args:
      archive: SampleArchive [cap, ...].
      proposals, proposal_counts: the whole proposal archive [P, ...] and its counts [P], the
        new proposals' counts included (> 0 for them; 0 marks padding).
      new_proposals: [Mp] int, distinct slots of the proposals added since the last update
        (slots outside [0, P) are ignored).
      num_new: trajectories appended since the last update (static, 0 <= num_new <= cap).
      block_size: trajectories per block of :func:`mixture_log_sum` (static), or None.
    """
    cap = archive.valid.shape[0]
    if not 0 <= num_new <= cap:
        raise ValueError(f"num_new={num_new} must lie in [0, {cap}] (the archive's capacity)")
    counts = jnp.asarray(proposal_counts, jnp.float32)
    new_proposals = jnp.asarray(new_proposals, jnp.int32)
    chex.assert_rank(new_proposals, 1)
    log_total = jnp.log(jnp.sum(counts))
    log_q = archive.log_q
    if num_new < cap:
        # (a) the new proposals against every entry, added to the stored sums
        is_new = jnp.zeros(counts.shape, bool).at[new_proposals].set(True, mode="drop")
        total_old = jnp.sum(jnp.where(is_new, 0.0, counts))
        new_props = jax.tree.map(lambda a: a.at[new_proposals].get(mode="fill", fill_value=0.0), proposals)
        new_counts = counts.at[new_proposals].get(mode="fill", fill_value=0.0)
        added = mixture_log_sum(archive.x, archive.u, new_props, new_counts, block_size)
        lse_old = jnp.where(total_old > 0, log_q + jnp.log(jnp.where(total_old > 0, total_old, 1.0)),
                            -jnp.inf)
        log_q = jnp.logaddexp(lse_old, added) - log_total
    if num_new > 0:
        # (b) every proposal against the new entries (the last num_new appended)
        idx = (archive.count - num_new + jnp.arange(num_new, dtype=jnp.int32)) % cap
        full = mixture_log_sum(archive.x[idx], archive.u[idx], proposals, counts, block_size) - log_total
        log_q = log_q.at[idx].set(full)
    return archive._replace(log_q=jnp.where(archive.valid, log_q, 0.0))


def sample_indices(key: Array, valid: Array, n: int | tuple[int, ...]) -> Array:
    """Indices drawn uniformly with replacement among the valid entries ([cap] bool).

    ``n``: how many (an int gives [n], a tuple that shape). Invalid entries are never drawn
    (they have probability exactly 0). At least one entry must be valid.

    A rank r is drawn uniformly below the number of valid entries and mapped to the r-th
    valid entry by a binary search in the running count of valid entries: O(n log cap)
    work and memory O(n + cap), where a categorical draw over the archive would cost
    n x cap random numbers.
    """
    chex.assert_rank(valid, 1)
    shape = (n,) if isinstance(n, int) else tuple(n)
    running = jnp.cumsum(jnp.asarray(valid, jnp.int32))  # [cap]
    rank = jax.random.randint(key, shape, 0, jnp.maximum(running[-1], 1))
    return jnp.searchsorted(running, rank, side="right").astype(jnp.int32)


def draw_minibatches(key: Array, demo_valid: Array, sample_valid: Array, num_steps: int,
                     demo_batch_size: int, sample_batch_size: int) -> tuple[Array, Array]:
    """The archive indices of every step of :func:`ioc_update`, drawn in one call.

    Returns (demo_idx [num_steps, demo_batch_size], sample_idx [num_steps, sample_batch_size]),
    uniform with replacement among each archive's valid entries (:func:`sample_indices`).
    Drawing them all before the loop keeps the random-number work out of the sequential
    Adam steps.
    """
    kd, ks = jax.random.split(key)
    return (sample_indices(kd, demo_valid, (num_steps, demo_batch_size)),
            sample_indices(ks, sample_valid, (num_steps, sample_batch_size)))


def _gather(archive: SampleArchive, idx: Array) -> IOCBatch:
    return IOCBatch(jax.tree.map(lambda a: a[idx], archive.obs), archive.u[idx],
                    archive.log_q[idx])


def default_optimizer(learning_rate: float = 1e-3) -> optax.GradientTransformation:
    """Adam, lr 1e-3 (original IOC settings)."""
    return optax.adam(learning_rate)


def ioc_update(cost_params: PyTree, opt_state: PyTree, optimizer: optax.GradientTransformation,
               cost_fns: CostFns, demos: SampleArchive, samples: SampleArchive, key: Array,
               num_steps: int, demo_batch_size: int = 5, sample_batch_size: int = 5,
               mono_weight: float = 100.0, mono_margin: float = 1.0) -> tuple[PyTree, PyTree, dict]:
    """``num_steps`` Adam steps on :func:`ioc_loss`, inside ``lax.scan``.

    Each step takes demo_batch_size demos and sample_batch_size samples, drawn with
    replacement from the valid entries of the two archives (all steps' indices at once, by
    :func:`draw_minibatches`); the partition set of the step is the demo
    minibatch together with the sample minibatch, each with its stored log q.

    Args:
      cost_params, opt_state: cost variables and their optimizer state.
      optimizer: e.g. :func:`default_optimizer` (static).
      cost_fns: ``cost_net.make_cost_fns(module)`` (static).
      demos: SampleArchive of demonstrations (log_q filled, e.g. by :func:`refresh_log_q`).
      samples: SampleArchive of policy samples (log_q filled).
      key: PRNG key; num_steps, batch sizes: static ints.
      mono_weight, mono_margin: the monotonic regulariser's weight and margin
        (:func:`monotonic_regularizer`).
    Returns:
      (cost_params, opt_state, metrics) with metrics "loss", "nll", "mono", "demo_cost",
      "sample_cost", "ess", "demo_share" (:func:`partition_diagnostics` of the step's partition
      set): [num_steps] (minibatch values before each step).
    """
    chex.assert_rank([demos.valid, samples.valid], 1)
    grad_fn = jax.value_and_grad(_ioc_terms, has_aux=True)

    def step(carry, idx):
        params, opt_state = carry
        d, s = _gather(demos, idx[0]), _gather(samples, idx[1])
        (_, metrics), grads = grad_fn(params, cost_fns, d, s, mono_weight, mono_margin)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), metrics

    idx = draw_minibatches(key, demos.valid, samples.valid, num_steps, demo_batch_size, sample_batch_size)
    (cost_params, opt_state), metrics = jax.lax.scan(step, (cost_params, opt_state), idx)
    return cost_params, opt_state, metrics
