"""Gaussian mixture model fitted by EM, and the normal-inverse-Wishart prior it yields.

The mixture is the prior of the dynamics fit (reference 4.7) and of the policy linearisation
(reference 4.8). Everything is a pure function over the ``GMM`` pytree:

- ``init(key, points, K)``: every point gets a uniformly random cluster; mu_k is the mean of its points,
  Sigma_k = (1/K) sum_{n in k} (x_n - mu_k)(x_n - mu_k)^T + 2e-6 I, equal masses (reference 4.7 step 2).
- ``fit(points, gmm, num_iters, early_stop=False)``: EM from a warm start with a FIXED number of
  iterations (``lax.scan``), or with the reference's stopping rule and at most ``num_iters``
  (``lax.while_loop``): responsibilities per point, masses, weighted means, centred weighted
  covariances + 1e-6 I; a cluster whose mass drops below 1e-4 / K is refitted with uniform weights
  over all points.
- ``inference(gmm, points, n_init)``: the normal-inverse-Wishart hyperparameters (mu0, Phi, m, n0) for a
  batch of query points (reference 4.7 step 3).

Shapes: P points of dimension D, K clusters (a static Python int). Optional per-point ``weights`` [P]
(non-negative; 0 marks padding, for example the empty slots of a fixed-capacity buffer) scale each point's
contribution; ``None`` means all ones.

Numerics: covariances are accumulated from centred differences (never as E[x x^T] - mu mu^T), and every
stored covariance carries, besides the absolute ridge, a jitter of 10 eps(dtype) trace(Sigma) (about
1e-13 relative in float64, about 1e-6 D relative to the mean variance in float32) so that the Cholesky
factorisations of the E-step stay defined for degenerate (low-rank) clusters. A Cholesky that still fails
falls back to a diagonal factor, so no NaN can enter the log-likelihoods. Factorisations and triangular
solves use the loop-based ``s3g_jax.linalg`` (batched LAPACK calls can deadlock on small CPU hosts).
The E-step whitens every point for every cluster in one matrix product, L_k^-1 (x - c) - L_k^-1 (mu_k - c)
with c the mixture's mean (so the two terms stay the size of the data's spread, not of its offset from
the origin), rather than forming the K x P differences x - mu_k first.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp

from s3g_jax import linalg

Array = jax.Array

INIT_RIDGE = 2e-6
"""Absolute ridge on the covariances of a fresh initialisation."""
EM_RIDGE = 1e-6
"""Absolute ridge on the covariances after each M-step."""
SMALL_MASS = 1e-4
"""A cluster with mass below SMALL_MASS / K is refitted with uniform weights."""
FLOAT_JITTER = 10.0
"""Covariances also get FLOAT_JITTER * eps(dtype) * trace(Sigma) on the diagonal (rounding guard)."""


class GMM(NamedTuple):
    """A Gaussian mixture. mu: [K, D]; sigma: [K, D, D] (SPD); logmass: [K] (log mixing weights)."""

    mu: Array
    sigma: Array
    logmass: Array


def _sym(a: Array) -> Array:
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def _point_weights(points: Array, weights: Optional[Array]) -> Array:
    if weights is None:
        return jnp.ones(points.shape[:1], points.dtype)
    chex.assert_shape(weights, points.shape[:1])
    return jnp.asarray(weights, points.dtype)


def _regularize(sigma: Array, ridge) -> Array:
    """sym(sigma) + diag(ridge) + FLOAT_JITTER eps(dtype) trace(sigma) I over the last two axes.

    ridge: a scalar or a [D] vector (the diagonal ridge)."""
    d = sigma.shape[-1]
    sigma = _sym(sigma)
    trace = jnp.trace(sigma, axis1=-2, axis2=-1)
    jitter = FLOAT_JITTER * jnp.finfo(sigma.dtype).eps * jnp.abs(trace)
    # (ridge + jitter) summed first, then put on the diagonal: for a scalar ridge these are the
    # bits of the earlier scalar-only form, so training runs repeat exactly
    diag = jnp.asarray(ridge, sigma.dtype) + jitter[..., None]  # [..., D]
    return sigma + diag[..., :, None] * jnp.eye(d, dtype=sigma.dtype)


def _safe_cholesky(sigma: Array) -> Array:
    """Lower Cholesky factor of one SPD matrix [D, D]; if it fails, a diagonal stand-in (no NaN)."""
    d = sigma.shape[-1]
    chol = linalg.cholesky(sigma)
    scale = jnp.maximum(jnp.abs(jnp.trace(sigma)) / d, jnp.finfo(sigma.dtype).tiny)
    diag_only = jnp.diag(jnp.sqrt(jnp.abs(jnp.diagonal(sigma)) + 1e-4 * scale + EM_RIDGE))
    ok = jnp.all(jnp.isfinite(chol)) & jnp.all(jnp.diagonal(chol) > 0)
    return jnp.where(ok, chol, diag_only)


def log_joint(gmm: GMM, points: Array) -> Array:
    """log N(x_n | mu_k, Sigma_k) + log mass_k for every point and cluster.

    gmm: K clusters of dimension D; points: [P, D]. Returns [P, K].
    """
    chex.assert_rank(points, 2)
    k, d = gmm.mu.shape
    chex.assert_shape(points, (None, d))
    chol = jax.vmap(_safe_cholesky)(gmm.sigma)  # [K, D, D]
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)  # [K]
    eye = jnp.broadcast_to(jnp.eye(d, dtype=points.dtype), chol.shape)
    chol_inv = linalg.solve_lower(chol, eye)  # [K, D, D], L_k^-1
    # z_pk = L_k^-1 (x_p - mu_k) = L_k^-1 (x_p - c) - L_k^-1 (mu_k - c), every cluster in ONE product
    # [P, D] x [D, K D] (about twice as fast on a CPU as K products of the [K, P, D] differences).
    # c, the mixture's mean, keeps both terms the size of the data's spread (no cancellation of
    # large offsets) and does not depend on the query points.
    mass = jax.nn.softmax(gmm.logmass)
    center = mass @ gmm.mu  # [D]
    proj = jnp.transpose(chol_inv, (2, 0, 1)).reshape(d, k * d)  # [D, K D]: column (k, e) = row e of L_k^-1
    z_points = ((points - center) @ proj).reshape(points.shape[0], k, d)  # [P, K, D]
    z_means = jnp.einsum("kd,ked->ke", gmm.mu - center, chol_inv)  # [K, D]
    z = z_points - z_means[None, :, :]
    maha = jnp.sum(z * z, axis=-1)  # [P, K]
    return -0.5 * (d * jnp.log(2.0 * jnp.pi) + logdet[None, :] + maha) + gmm.logmass[None, :]


def loglik(gmm: GMM, points: Array, weights: Optional[Array] = None) -> Array:
    """Total (weighted) log-likelihood sum_n w_n log sum_k mass_k N(x_n | mu_k, Sigma_k).

    points: [P, D]; weights: [P] or None. Returns a scalar.
    """
    chex.assert_rank(points, 2)
    w = _point_weights(points, weights)
    return jnp.sum(w * jax.nn.logsumexp(log_joint(gmm, points), axis=1))


def init_from_assignment(points: Array, assignment: Array, num_clusters: int,
                         weights: Optional[Array] = None) -> GMM:
    """Mixture from a hard assignment of points to clusters (reference 4.7 step 2).

    points: [P, D]; assignment: [P] int in [0, K); K = num_clusters (static).
    mu_k = (weighted) mean of the points of cluster k; Sigma_k = (1/K) scatter_k + 2e-6 I; equal masses.
    An empty cluster (no point, or zero total weight) gets the mean and the (biased) covariance of all
    points, so it never carries NaN.
    """
    chex.assert_rank(points, 2)
    chex.assert_shape(assignment, points.shape[:1])
    k = int(num_clusters)
    p, d = points.shape
    w = _point_weights(points, weights)
    onehot = (assignment[:, None] == jnp.arange(k)[None, :]).astype(points.dtype) * w[:, None]  # [P, K]
    counts = jnp.sum(onehot, axis=0)  # [K]
    total = jnp.maximum(jnp.sum(w), jnp.finfo(points.dtype).tiny)
    global_mean = jnp.sum(w[:, None] * points, axis=0) / total
    gdiff = points - global_mean
    global_cov = jnp.einsum("n,nd,ne->de", w, gdiff, gdiff) / total
    empty = counts <= 0
    mu = (onehot.T @ points) / jnp.where(empty, 1.0, counts)[:, None]
    mu = jnp.where(empty[:, None], global_mean[None, :], mu)
    diff = points[None, :, :] - mu[:, None, :]  # [K, P, D]
    scatter = jnp.einsum("knd,kne->kde", onehot.T[:, :, None] * diff, diff)
    sigma = jnp.where(empty[:, None, None], global_cov[None], scatter / k)
    sigma = _regularize(sigma, INIT_RIDGE)
    logmass = jnp.full((k,), -jnp.log(float(k)), points.dtype)
    return GMM(mu, sigma, logmass)


def init(key: Array, points: Array, num_clusters: int, weights: Optional[Array] = None) -> GMM:
    """Fresh mixture: uniformly random cluster per point, then ``init_from_assignment``.

    key: PRNG key; points: [P, D]; num_clusters: K (static Python int); weights: [P] or None.
    The number of points used at init (N_init of ``inference``) is sum(weights) (P without weights).
    """
    chex.assert_rank(points, 2)
    assignment = jax.random.randint(key, points.shape[:1], 0, int(num_clusters))
    return init_from_assignment(points, assignment, num_clusters, weights)


@linalg.full_precision
def em_step(gmm: GMM, points: Array, weights: Optional[Array] = None, ridge=EM_RIDGE) -> tuple[GMM, Array]:
    """One EM iteration. Returns (updated mixture, log-likelihood of the INPUT mixture).

    points: [P, D]; weights: [P] or None; ridge: scalar or [D], added to the diagonal of every
    covariance after the M-step (default EM_RIDGE).
    """
    chex.assert_rank(points, 2)
    k, d = gmm.mu.shape
    dtype = points.dtype
    tiny = jnp.finfo(dtype).tiny
    w = _point_weights(points, weights)
    total = jnp.maximum(jnp.sum(w), tiny)
    logobs = log_joint(gmm, points)  # [P, K]
    ll_n = jax.nn.logsumexp(logobs, axis=1)  # [P]
    ll = jnp.sum(w * ll_n)
    resp = jnp.exp(logobs - ll_n[:, None]) * w[:, None]  # [P, K], rows sum to w_n
    cluster_w = jnp.sum(resp, axis=0)  # [K]
    mass = cluster_w / total
    small = mass < SMALL_MASS / k
    wn = resp / jnp.maximum(cluster_w, tiny)[None, :]
    wn = jnp.where(small[None, :], (w / total)[:, None], wn)  # [P, K], columns sum to 1
    mu = wn.T @ points  # [K, D]
    # sum_n wn_nk d_nk d_nk^T as A_k^T A_k with A_k = sqrt(wn_k) d_k: one operand for both sides of
    # the product (about half the time of the two-operand form on a CPU; wn >= 0).
    scaled = jnp.sqrt(wn.T)[:, :, None] * (points[None, :, :] - mu[:, None, :])  # [K, P, D]
    sigma = jnp.einsum("knd,kne->kde", scaled, scaled)
    sigma = _regularize(sigma, ridge)
    logmass = jnp.log(jnp.maximum(mass, tiny))
    return GMM(mu, sigma, logmass), ll


CONVERGENCE_TOL = 1e-5
"""Relative log-likelihood change below which early-stopped EM ends (the reference's test)."""


def _standardizer(points: Array, w: Array) -> tuple[Array, Array]:
    """Weighted per-dimension mean [D] and scale [D] of the points (scale floored at 1e-3 of the
    largest, and at 1e-12, so constant dimensions are not divided by zero)."""
    total = jnp.maximum(jnp.sum(w), jnp.finfo(points.dtype).tiny)
    mean = jnp.sum(w[:, None] * points, axis=0) / total
    var = jnp.sum(w[:, None] * (points - mean) ** 2, axis=0) / total
    std = jnp.sqrt(var)
    return mean, jnp.maximum(std, jnp.maximum(1e-3 * jnp.max(std), 1e-12))


@linalg.full_precision
def fit(points: Array, gmm_init: GMM, num_iters: int,
        weights: Optional[Array] = None, early_stop: bool = False,
        standardize: bool = False, const_dims: int = 0, const_var0=EM_RIDGE) -> tuple[GMM, Array]:
    """EM warm-started from ``gmm_init``: a fixed number of iterations, or at most that many.

    points: [P, D]; gmm_init: K clusters of dimension D; num_iters: static int; weights: [P] or None;
    early_stop, standardize: static bools. Returns (mixture, loglik_history [num_iters]) where loglik_history[i] is
    the (weighted) log-likelihood of the mixture entering iteration i (so [0] is that of ``gmm_init``).

    ``early_stop=False``: exactly ``num_iters`` M-steps (``lax.scan``).
    ``early_stop=True``: the reference's rule (4.7 step 2), in a ``lax.while_loop``: before each
    M-step the log-likelihood ll of the current mixture is computed, and EM ends, keeping that
    mixture, when ll fell below the previous iteration's or when |ll - prev| < 1e-5 prev (a test that
    can only fire for a positive log-likelihood, as in the reference), else after ``num_iters``
    M-steps. The history entries after the stop repeat the last log-likelihood computed. Under
    ``vmap`` the loop runs until every batch member has stopped; each keeps its own result.

    ``standardize=True``: the iterations run on the points standardised per dimension (x - m) / s,
    with the mixture mapped in and out (mu -> (mu - m) / s, Sigma -> S^-1 Sigma S^-1) and the ridge mapped too
    (EM_RIDGE / s^2 on the diagonal), so the result is the raw-space EM's up to rounding: EM is
    affine-equivariant. Only the rounding changes, and it matters in float32: on the cheetah's
    transitions (dimension scales 0.2 to 5, near-deterministic contact phases) raw float32 EM
    stalled at a log-likelihood of about -4e3 where float64 reaches 7.6e4; standardised, 4.7e4
    (on the mass reacher's, 7.6e4 raw and 8.0e4 standardised against 8.1e4). Off by default: the
    training runs and their results were made with the raw-point EM (docs/fidelity.md).

    ``const_dims``: static int, the number of further dimensions, left out of ``points``, on which
    every point has the same value (``dynamics.fixed_point_dims``). In exact arithmetic EM gives
    every cluster that value as its mean there, the variance EM_RIDGE and no covariance with the
    other dimensions, so those dimensions leave the responsibilities alone and add
    -0.5 log(2 pi EM_RIDGE) per dimension and unit weight to the log-likelihood; that term is
    added here, so the log-likelihoods, and the early-stopping test on them, are those of the
    full EM. ``const_var0`` (a scalar, may be traced) is those dimensions' variance in
    ``gmm_init`` itself, whose log-likelihood is the first: EM_RIDGE after an M-step (a warm
    start), INIT_RIDGE for a fresh ``init``.
    """
    chex.assert_rank(points, 2)
    chex.assert_shape(gmm_init.mu, (None, points.shape[1]))
    n_iters = int(num_iters)
    dtype = points.dtype
    if standardize:
        w = _point_weights(points, weights)
        mean, scale = _standardizer(points, w)
        outer = scale[:, None] * scale[None, :]
        z, ridge = (points - mean) / scale, EM_RIDGE / scale ** 2
        # log-density change of the map: log N(x) = log N(z) - sum log s
        log_jac = jnp.sum(w) * jnp.sum(jnp.log(scale))
        g_in = GMM((gmm_init.mu - mean) / scale, gmm_init.sigma / outer, gmm_init.logmass)

        def to_raw(g):
            return GMM(g.mu * scale + mean, g.sigma * outer, g.logmass)
    else:
        z, ridge, log_jac, g_in, to_raw = points, EM_RIDGE, 0.0, gmm_init, lambda g: g
    # the left-out constant dimensions' share of the log-likelihood (see above): -const_ll(var)
    # per unit weight, for their variance var in the mixture entering the iteration
    total_w = jnp.sum(_point_weights(points, weights))
    const_ll = lambda var: 0.5 * int(const_dims) * jnp.log(2.0 * jnp.pi * jnp.asarray(var, dtype)) * total_w

    def step(g, i):
        """(next mixture, raw-space log-likelihood of ``g``, the i-th mixture of the run)"""
        new, ll = em_step(g, z, weights, ridge)
        if const_dims:
            ll = ll - jnp.where(i == 0, const_ll(const_var0), const_ll(EM_RIDGE))
        return new, ll - log_jac

    if not early_stop:
        g, hist = jax.lax.scan(step, g_in, jnp.arange(n_iters))
        return to_raw(g), hist

    hist0 = jnp.zeros((n_iters,), dtype)

    def cond(carry):
        i, _, _, stop, _ = carry
        return (i < n_iters) & ~stop

    def body(carry):
        i, g, prev, _, hist = carry
        new, ll = step(g, i)
        stop = (ll < prev) | (jnp.abs(ll - prev) < CONVERGENCE_TOL * prev)
        hist = hist.at[i].set(ll)
        g = jax.tree.map(lambda a, b: jnp.where(stop, a, b), g, new)
        prev = jnp.where(stop, prev, ll)
        return i + 1, g, prev, stop, hist

    init = (jnp.zeros((), jnp.int32), g_in, jnp.asarray(-jnp.inf, dtype), jnp.zeros((), bool), hist0)
    i, g, _, _, hist = jax.lax.while_loop(cond, body, init)
    # entries after the stop: the last computed log-likelihood
    idx = jnp.minimum(jnp.arange(n_iters), jnp.maximum(i - 1, 0))
    return to_raw(g), hist[idx]


def cluster_weights(gmm: GMM, points: Array) -> Array:
    """Mean posterior responsibility of each cluster over the query points. points: [N, D] -> [K]."""
    chex.assert_rank(points, 2)
    logobs = log_joint(gmm, points)
    resp = jax.nn.softmax(logobs, axis=1)
    return jnp.mean(resp, axis=0)


def inference(gmm: GMM, points: Array, n_init, strength=1.0, m=1.0,
              n0=None) -> tuple[Array, Array, Array, Array]:
    """Normal-inverse-Wishart prior for a batch of query points (reference 4.7 step 3).

    gmm: K clusters of dimension D; points: [N, D]; n_init: number of points the mixture was initialised
    on (scalar); strength: multiplier of m and n0; m: default 1; n0: default (n_init - 2 - D) / n_init.
    Weights w_k = mean over the points of their posterior responsibilities;
    mu0 = sum_k w_k mu_k; Phi = sum_k w_k (Sigma_k + (mu_k - mu0)(mu_k - mu0)^T).
    Returns (mu0 [D], Phi [D, D], m, n0) with m and n0 multiplied by ``strength`` and Phi multiplied by
    the resulting m (as the original prior's ``eval`` does), ready for the posterior
    Sigma = (N E + Phi + N m / (N + m) (mu - mu0)(mu - mu0)^T) / (N + n0).
    """
    chex.assert_rank(points, 2)
    d = points.shape[1]
    dtype = points.dtype
    wts = cluster_weights(gmm, points)  # [K]
    mu0 = wts @ gmm.mu
    diff = gmm.mu - mu0[None, :]
    phi = jnp.einsum("k,kde->de", wts, gmm.sigma + diff[:, :, None] * diff[:, None, :])
    n_init = jnp.asarray(n_init, dtype)
    if n0 is None:
        n0 = (n_init - 2.0 - d) / n_init
    m_eff = jnp.asarray(m, dtype) * strength
    n0_eff = jnp.asarray(n0, dtype) * strength
    return mu0, _sym(phi) * m_eff, m_eff, n0_eff
