"""Time-varying linear-Gaussian dynamics fitted from samples with a GMM normal-inverse-Wishart prior.

Reference 4.7. Per condition one ``DynamicsPrior`` is carried across iterations:

1. ``update_prior``: append the new trajectories to a fixed-capacity buffer (the last ``capacity``
   trajectories are kept; empty slots have weight 0), build the points [x_t, u_t, x_{t+1}] for
   t = 0..T-2 of every stored trajectory and run EM (warm start from the previous mixture when it exists
   and has the requested number of clusters, else a fresh random-assignment init).
2. ``fit``: for every step t (``vmap`` over t) the NIW posterior of the N current points
   [x_t, u_t, x_{t+1}] (weights 1/N): empirical mean mu and biased covariance E;
   Sigma = (N E + Phi + N m / (N + m) (mu - mu0)(mu - mu0)^T) / (N + n0), symmetrised, plus a diagonal
   ridge ``regularization * I`` on the (x, u) block; conditioning gives
   F_t = Sigma_{x', xu} Sigma_{xu, xu}^-1, f_t = mu_x' - F_t mu_xu,
   cov_t = Sigma_{x'x'} - F_t Sigma_{xu, xu} F_t^T (symmetrised; if rounding left it not positive
   definite, the smallest diagonal jitter of 1e-6, 1e-4, 1e-2 times its mean variance that fixes it).
   Without a prior it is the ridge regression Sigma = E. The last step's F, f are zero (its cov repeats
   step T-2 so every cov is SPD).
3. Initial state: x0_mean = mean x_0; x0_cov = diag(max(var x_0, initial_state_var)), plus, with a prior,
   Phi0 + N m0 / (N + m0) (x0_mean - mu0')(x0_mean - mu0')^T / (N + n0) with mu0' and diag(var) of x_0
   over the buffer, Phi0 = diag(var) m0 and m0 = n0 = dX * strength (Phi0 without the 1/(N + n0) factor,
   as the original).

Shapes: N samples, T steps, dX, dU; D = 2 dX + dU. Leading condition axes come from ``vmap``.

Fixed state dimensions (``fixed_dims``, static): state dimensions that no action changes within one
condition (a target's position, the height of a planar body: ``Task.fixed_dims``). Their entries of
x_t and x_{t+1} are the same for every point, so the mixture is fitted without them
(``fixed_point_dims``: D' = D - 2 len(fixed_dims) dimensions; the EM cost falls about as D'^2 / D^2)
and ``fit`` puts back what EM over all D dimensions gives them in exact arithmetic: the points' value
as mean, the variance EM_RIDGE, no covariance with the other dimensions. That is the float64 EM's
result, and it is not float32's over all D: there the covariances' rounding jitter, proportional to
each cluster's trace, is the variance of a constant dimension, and its log enters every point's
responsibilities (docs/fidelity.md, "fixed state dimensions in the dynamics prior").
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp
import numpy as np

from s3g_jax import linalg
from s3g_jax.control import gmm as gmm_lib
from s3g_jax.types import LinearDynamics

Array = jax.Array

DEFAULT_CAPACITY = 19
"""Trajectories kept by the prior's buffer: the original keeps max_samples - 1 = 19."""


class DynamicsPrior(NamedTuple):
    """What the dynamics prior carries across iterations (one condition).

    gmm: mixture over points [x_t, u_t, x_{t+1}] (K clusters, D = 2 dX + dU);
    n_init: scalar, number of points the mixture was (freshly) initialised on;
    x0_mean: [dX] and x0_var: [dX], mean and (biased) variance of x_0 over the buffer;
    buffer_x: [B, T, dX]; buffer_u: [B, T, dU]; buffer_weight: [B] (1 stored trajectory, 0 empty slot),
    newest trajectories last.
    """

    gmm: gmm_lib.GMM
    n_init: Array
    x0_mean: Array
    x0_var: Array
    buffer_x: Array
    buffer_u: Array
    buffer_weight: Array


def default_num_clusters(num_trajectories: int, T: int, min_samples_per_cluster: int = 20,
                         max_clusters: int = 50) -> int:
    """The original's cluster count max(2, min(max_clusters, floor(N (T-1) / min_samples_per_cluster)))."""
    return max(2, min(max_clusters, (num_trajectories * (T - 1)) // min_samples_per_cluster))


def fixed_point_dims(dx: int, du: int, fixed_dims=()) -> Optional[np.ndarray]:
    """Indices of the transition points' dimensions the mixture is fitted on, or None for all.

    dx, du: state and action sizes; fixed_dims: state indices (a static sequence) that are constant
    within a condition. Returns the indices [D'] into [x_t, u_t, x_{t+1}] (D = 2 dx + du) of every
    dimension but those, x_t's and x_{t+1}'s, sorted; None if ``fixed_dims`` is empty.
    """
    fixed = sorted({int(i) for i in fixed_dims})
    if not fixed:
        return None
    if fixed[0] < 0 or fixed[-1] >= dx:
        raise ValueError(f"fixed_dims {tuple(fixed_dims)}: every index must be a state dimension in [0, {dx})")
    if len(fixed) == dx:
        raise ValueError(f"fixed_dims {tuple(fixed_dims)}: names every state dimension; leave some free")
    drop = set(fixed) | {dx + du + i for i in fixed}
    return np.array([i for i in range(2 * dx + du) if i not in drop], np.int32)


def transition_points(x: Array, u: Array) -> Array:
    """Points [x_t, u_t, x_{t+1}] for t = 0..T-2. x: [N, T, dX]; u: [N, T, dU] -> [N, T-1, 2 dX + dU]."""
    chex.assert_rank([x, u], 3)
    return jnp.concatenate([x[:, :-1], u[:, :-1], x[:, 1:]], axis=-1)


@linalg.full_precision
def update_prior(prior: Optional[DynamicsPrior], key: Array, x: Array, u: Array, num_clusters: int,
                 num_iters: int, capacity: int = DEFAULT_CAPACITY, fresh: Optional[Array] = None,
                 early_stop: bool = False, standardize: bool = False, fixed_dims=()) -> DynamicsPrior:
    """Add this iteration's trajectories to the prior and refit its mixture by EM.

    prior: the previous ``DynamicsPrior`` or None (first iteration); key: PRNG key (used only for a fresh
    init); x: [N, T, dX]; u: [N, T, dU]; num_clusters: K (static); num_iters: EM iterations (static);
    capacity: buffer size B (static; ignored when ``prior`` is given, whose buffer fixes it).
    The mixture is warm-started from ``prior.gmm`` when it has K clusters (N_init is then kept), else
    freshly initialised on the stored points (N_init = their number). x0_mean / x0_var are taken over the
    stored trajectories (the current ones included), the initial-state prior of ``fit``.
    fresh: optional traced bool scalar; where true, ``prior`` only fixes the shapes: its buffer is
    emptied and the mixture initialised afresh, exactly as ``prior=None`` would. One code path for
    both cases, so under ``vmap`` over a batched flag (seeds at their own iteration) only one EM
    runs, where ``lax.cond`` between the two calls would run both.
    early_stop: static bool; EM ends by the reference's rule, after at most ``num_iters`` iterations
    (``gmm.fit``), instead of running exactly ``num_iters``. standardize: static bool; EM on the
    points standardised per dimension (``gmm.fit``: the same EM, float32 rounding that follows
    float64 on dimensions of very different scales). fixed_dims: static sequence of state indices
    constant within the condition; the mixture is fitted on the other dimensions (module docstring),
    and the same ``fixed_dims`` must then be given to ``fit``.
    """
    chex.assert_rank([x, u], 3)
    chex.assert_equal_shape_prefix([x, u], 2)
    n, t_len, _ = x.shape
    keep = fixed_point_dims(x.shape[-1], u.shape[-1], fixed_dims)
    dtype = x.dtype
    k = int(num_clusters)
    if prior is None:
        b = int(capacity)
        buf_x = jnp.zeros((b,) + x.shape[1:], dtype)
        buf_u = jnp.zeros((b,) + u.shape[1:], dtype)
        buf_w = jnp.zeros((b,), dtype)
    else:
        buf_x, buf_u, buf_w = prior.buffer_x, prior.buffer_u, prior.buffer_weight
        b = buf_x.shape[0]
        chex.assert_shape(buf_x, (b,) + x.shape[1:])
        chex.assert_shape(buf_u, (b,) + u.shape[1:])
        if fresh is not None:
            buf_x, buf_u, buf_w = (jnp.where(fresh, jnp.zeros_like(a), a) for a in (buf_x, buf_u, buf_w))
    buf_x = jnp.concatenate([buf_x, x], axis=0)[-b:]
    buf_u = jnp.concatenate([buf_u, u], axis=0)[-b:]
    buf_w = jnp.concatenate([buf_w, jnp.ones((n,), dtype)], axis=0)[-b:]

    points = transition_points(buf_x, buf_u).reshape(b * (t_len - 1), -1)
    const_dims = 0
    if keep is not None:
        const_dims = points.shape[-1] - keep.shape[0]
        points = points[:, keep]
    point_w = jnp.repeat(buf_w, t_len - 1)
    # the fixed dimensions' variance in the starting mixture (for its log-likelihood, gmm.fit)
    const_var0 = gmm_lib.INIT_RIDGE
    if prior is None or prior.gmm.mu.shape[0] != k:
        gmm0 = gmm_lib.init(key, points, k, point_w)
        n_init = jnp.sum(point_w)
    else:
        gmm0 = prior.gmm
        n_init = jnp.asarray(prior.n_init, dtype)
        const_var0 = gmm_lib.EM_RIDGE
        if fresh is not None:  # a cond: an unbatched call initialises only when fresh
            gmm0 = jax.lax.cond(fresh, lambda: gmm_lib.init(key, points, k, point_w), lambda: prior.gmm)
            n_init = jnp.where(fresh, jnp.sum(point_w), n_init)
            const_var0 = jnp.where(fresh, gmm_lib.INIT_RIDGE, gmm_lib.EM_RIDGE)
    mixture, _ = gmm_lib.fit(points, gmm0, num_iters, point_w, early_stop=early_stop,
                              standardize=standardize, const_dims=const_dims, const_var0=const_var0)

    total = jnp.maximum(jnp.sum(buf_w), 1.0)
    x0 = buf_x[:, 0]
    x0_mean = jnp.sum(buf_w[:, None] * x0, axis=0) / total
    x0_var = jnp.sum(buf_w[:, None] * (x0 - x0_mean) ** 2, axis=0) / total
    return DynamicsPrior(mixture, n_init, x0_mean, x0_var, buf_x, buf_u, buf_w)


def _sym(a: Array) -> Array:
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def _jittered_cholesky(a: Array, scale: Array, rels: tuple) -> tuple[Array, Array]:
    """Cholesky of a + (rel scale + 1e-12) I for the first rel of the ladder ``rels`` that succeeds.

    a: [d, d] symmetric; scale: scalar. Returns (lower factor, the jittered matrix). A ``while_loop``
    tries the ladder in order, so only as many factorisations run as needed (one, normally).
    """
    d = a.shape[-1]
    eye = jnp.eye(d, dtype=a.dtype)
    ladder = jnp.asarray(rels, a.dtype)
    scale = jnp.abs(scale)

    def attempt(i):
        cand = a + (ladder[i] * scale + 1e-12) * eye
        chol = linalg.cholesky(cand)
        ok = jnp.all(jnp.isfinite(chol)) & jnp.all(jnp.diagonal(chol) > 0)
        return cand, chol, ok

    def cond(state):
        i, _, _, ok = state
        return (~ok) & (i < len(rels))

    def body(state):
        i = state[0]
        cand, chol, ok = attempt(i)
        return i + 1, cand, chol, ok

    init = (jnp.zeros((), jnp.int32), a, jnp.full_like(a, jnp.nan), jnp.zeros((), bool))
    _, cand, chol, _ = jax.lax.while_loop(cond, body, init)
    return chol, cand


def _spd_cholesky(a: Array) -> Array:
    """Lower Cholesky factor of an SPD matrix, with jittered retries if float rounding breaks it."""
    scale = jnp.trace(a) / a.shape[-1]
    return _jittered_cholesky(a, scale, (0.0, 1e-6, 1e-3))[0]


def _make_spd(a: Array, scale: Array) -> Array:
    """Symmetric ``a`` plus the smallest jitter of the ladder (0, 1e-6, 1e-4, 1e-2) * scale + 1e-12 for
    which its Cholesky factorisation succeeds (the floor 1e-12 keeps an exactly zero matrix SPD)."""
    return _jittered_cholesky(_sym(a), scale, (0.0, 1e-6, 1e-4, 1e-2))[1]


def condition(mu: Array, sigma: Array, dxu: int) -> tuple[Array, Array, Array]:
    """Linear-Gaussian conditional of the last block given the first ``dxu`` entries of a joint Gaussian.

    mu: [dxu + dY]; sigma: [dxu + dY, dxu + dY]. Returns (F [dY, dxu], f [dY], cov [dY, dY] SPD).
    """
    chex.assert_rank([mu, sigma], [1, 2])
    chex.assert_shape(sigma, (mu.shape[0], mu.shape[0]))
    s_aa = sigma[:dxu, :dxu]
    s_ab = sigma[:dxu, dxu:]
    s_bb = sigma[dxu:, dxu:]
    chol = _spd_cholesky(s_aa)
    fmat = linalg.cho_solve(chol, s_ab).T  # [dY, dxu]
    fvec = mu[dxu:] - fmat @ mu[:dxu]
    cov = s_bb - fmat @ s_aa @ fmat.T
    dy = s_bb.shape[0]
    cov = _make_spd(cov, jnp.trace(s_bb) / dy)
    return fmat, fvec, cov


def posterior(points: Array, mu0: Optional[Array] = None, phi: Optional[Array] = None, m=None,
              n0=None) -> tuple[Array, Array]:
    """NIW posterior (MAP) mean and covariance of equally weighted points (reference 4.7 step 4).

    points: [N, D]; mu0: [D]; phi: [D, D]; m, n0: scalars. Without a prior (mu0 None) it returns the
    empirical mean and the biased empirical covariance. Returns (mu [D], sigma [D, D]), symmetrised.
    """
    chex.assert_rank(points, 2)
    n = points.shape[0]
    mu = jnp.mean(points, axis=0)
    diff = points - mu
    emp = _sym(diff.T @ diff / n)
    if mu0 is None:
        return mu, emp
    dm = mu - mu0
    sigma = (n * emp + phi + (n * m / (n + m)) * jnp.outer(dm, dm)) / (n + n0)
    return mu, _sym(sigma)


@linalg.full_precision
def prior_moments(prior: DynamicsPrior, points: Array, strength: float = 1.0,
                  fixed_dims=()) -> tuple[Array, Array, Array, Array]:
    """The NIW prior (mu0 [D], Phi [D, D], m, n0) of the prior's mixture for query points [N, D].

    With ``fixed_dims`` (those ``update_prior`` was given) the mixture covers the other dimensions
    only; the fixed ones get what EM over all D dimensions gives them in exact arithmetic: mu0 = the
    query points' mean there (the constant), Phi = m EM_RIDGE on the diagonal, no cross terms; n0
    is the default of the full dimension D, (N_init - 2 - D) / N_init (reference 4.7 step 3).
    """
    chex.assert_rank(points, 2)
    d = points.shape[1]
    dx = prior.x0_mean.shape[-1]
    keep = fixed_point_dims(dx, d - 2 * dx, fixed_dims)
    want = d if keep is None else keep.shape[0]
    if prior.gmm.mu.shape[-1] != want:
        raise ValueError(f"the dynamics prior's mixture has dimension {prior.gmm.mu.shape[-1]}, but fixed_dims "
                         f"{tuple(fixed_dims)} leave {want} of the points' {d}: give fit the fixed_dims that "
                         "update_prior was given")
    if keep is None:
        return gmm_lib.inference(prior.gmm, points, prior.n_init, strength)
    n_init = jnp.asarray(prior.n_init, points.dtype)
    mu0_k, phi_k, m, n0 = gmm_lib.inference(prior.gmm, points[:, keep], n_init, strength,
                                            n0=(n_init - 2.0 - d) / n_init)
    mu0 = jnp.mean(points, axis=0).at[keep].set(mu0_k)
    phi = (m * gmm_lib.EM_RIDGE) * jnp.eye(d, dtype=points.dtype)
    phi = phi.at[keep[:, None], keep[None, :]].set(phi_k)
    return mu0, phi, m, n0


@linalg.full_precision
def fit(x: Array, u: Array, prior: Optional[DynamicsPrior] = None, regularization: float = 1e-6,
        strength: float = 1.0, initial_state_var: float = 1e-6, fixed_dims=()) -> LinearDynamics:
    """Fit time-varying linear-Gaussian dynamics to N trajectories of one condition.

    x: [N, T, dX]; u: [N, T, dU]; prior: a ``DynamicsPrior`` (updated with these samples first, as the
    original does) or None for ridge regression; regularization: diagonal ridge on the (x, u) block of
    the joint covariance; strength: multiplier of the prior's m and n0 (and of m0 = n0 = dX for x_0);
    initial_state_var: floor of the per-dimension variance of x_0; fixed_dims: the static state
    indices the prior's mixture leaves out (as given to ``update_prior``; ``prior_moments``).
    Returns ``LinearDynamics`` with F [T, dX, dX+dU], f [T, dX], cov [T, dX, dX] (last step F = f = 0),
    x0_mean [dX], x0_cov [dX, dX].
    """
    chex.assert_rank([x, u], 3)
    chex.assert_equal_shape_prefix([x, u], 2)
    n, t_len, dx = x.shape
    du = u.shape[-1]
    dxu = dx + du
    dtype = x.dtype
    if t_len < 2:
        raise ValueError("dynamics.fit needs T >= 2")
    pts = jnp.swapaxes(transition_points(x, u), 0, 1)  # [T-1, N, D]
    ridge = jnp.zeros((dxu + dx,), dtype).at[:dxu].set(regularization)

    def one_step(p):
        if prior is None:
            mu, sigma = posterior(p)
        else:
            mu0, phi, m, n0 = prior_moments(prior, p, strength, fixed_dims)
            mu, sigma = posterior(p, mu0, phi, m, n0)
        sigma = sigma + jnp.diag(ridge)
        return condition(mu, sigma, dxu)

    fmat, fvec, cov = jax.vmap(one_step)(pts)
    fmat = jnp.concatenate([fmat, jnp.zeros((1, dx, dxu), dtype)], axis=0)
    fvec = jnp.concatenate([fvec, jnp.zeros((1, dx), dtype)], axis=0)
    cov = jnp.concatenate([cov, cov[-1:]], axis=0)

    x0 = x[:, 0]
    x0_mean = jnp.mean(x0, axis=0)
    x0_cov = jnp.diag(jnp.maximum(jnp.var(x0, axis=0), initial_state_var))
    if prior is not None:
        m0 = dx * strength
        n0 = dx * strength
        phi0 = jnp.diag(prior.x0_var) * m0
        dm = x0_mean - prior.x0_mean
        x0_cov = x0_cov + phi0 + (n * m0 / (n + m0)) * jnp.outer(dm, dm) / (n + n0)
    return LinearDynamics(fmat, fvec, cov, x0_mean, _sym(x0_cov))
