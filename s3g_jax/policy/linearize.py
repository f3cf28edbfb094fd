"""The network policy's local time-varying linear-Gaussian fit (reference 4.8).

MDGPS uses this fit as the C-step's KL reference. Two ways:

* :func:`linearize` (the original's): per time step t, a Gaussian fit of the joint
  [x_t; pi(o_t)] over the N samples (a normal-inverse-Wishart posterior when a prior is
  given, e.g. from a GMM over [x, pi(o)] points), conditioned to
  pi(o_t) ~ N(K_t x_t + k_t, S_t); S_t = conditional covariance + diag(policy_var).
* :func:`linearize_jacobian`: K_t from the network's Jacobians averaged over samples.

Both return a ``types.LinearGaussianPolicy`` with K [T, dU, dX], k [T, dU], cov [T, dU, dU].
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp

from s3g_jax import linalg

from s3g_jax.types import LinearGaussianPolicy, symmetrize

Array = jax.Array
PyTree = Any


class NIWPrior(NamedTuple):
    """Normal-inverse-Wishart prior on the joint of y = [x; u] (D = dX + dU).

    mu0: [T, D] or [D]; Phi: [T, D, D] or [D, D]; m: [T] or []; n0: [T] or [].
    Used as Sigma = (N E + Phi + N m / (N + m) (mu - mu0)(mu - mu0)^T) / (N + n0),
    with (mu, E) the empirical mean and biased covariance of the N points. Any
    4-tuple (mu0, Phi, m, n0) is accepted.
    """

    mu0: Array
    Phi: Array
    m: Array
    n0: Array


def _condition(mu: Array, sigma: Array, dX: int, regularization: float):
    """u | x of N(mu, sigma) over y = [x; u]: (K [dU, dX], k [dU], cov [dU, dU])."""
    sxx = sigma[:dX, :dX] + regularization * jnp.eye(dX, dtype=sigma.dtype)
    sxu = sigma[:dX, dX:]
    suu = sigma[dX:, dX:]
    L = linalg.cholesky(sxx)
    K = linalg.cho_solve(L, sxu).T  # Sux Sxx^-1
    k = mu[dX:] - K @ mu[:dX]
    cov = symmetrize(suu - K @ sxx @ K.T)
    return K, k, cov


def _fit_step(x_t: Array, u_t: Array, prior_t: Optional[tuple], regularization: float):
    """x_t: [N, dX], u_t: [N, dU] -> (K, k, conditional cov) at one time step."""
    N, dX = x_t.shape
    y = jnp.concatenate([x_t, u_t], axis=-1)
    mu = jnp.mean(y, axis=0)
    yc = y - mu
    E = yc.T @ yc / N
    if prior_t is None:
        sigma = E
    else:
        mu0, Phi, m, n0 = prior_t
        d = (mu - mu0)[:, None]
        sigma = (N * E + Phi + (N * m / (N + m)) * (d @ d.T)) / (N + n0)
    return _condition(mu, symmetrize(sigma), dX, regularization)


@linalg.full_precision
def linearize(x: Array, mean_u: Array, policy_var: Array, prior: Optional[tuple] = None,
              regularization: float = 1e-8) -> LinearGaussianPolicy:
    """Time-varying LG fit of the policy mean on the samples of one condition.

    Args:
      x: [N, T, dX] sample states.
      mean_u: [N, T, dU] policy means pi(o_nt) at those samples.
      policy_var: [dU] the policy's diagonal variance.
      prior: optional NIW prior (mu0, Phi, m, n0), per time step ([T, ...]) or shared.
      regularization: ridge added to the diagonal of the state block of the covariance
        before conditioning (at every t).
    Returns:
      LinearGaussianPolicy(K [T, dU, dX], k [T, dU], cov [T, dU, dU]).
    """
    chex.assert_rank([x, mean_u, policy_var], [3, 3, 1])
    N, T, dX = x.shape
    dU = mean_u.shape[-1]
    chex.assert_shape(mean_u, (N, T, dU))
    chex.assert_shape(policy_var, (dU,))
    x = jnp.asarray(x, jnp.float32)
    mean_u = jnp.asarray(mean_u, jnp.float32)
    xs, us = jnp.swapaxes(x, 0, 1), jnp.swapaxes(mean_u, 0, 1)  # [T, N, .]

    if prior is None:
        K, k, cov = jax.vmap(lambda a, b: _fit_step(a, b, None, regularization))(xs, us)
    else:
        D = dX + dU
        mu0, Phi, m, n0 = (jnp.asarray(p, jnp.float32) for p in prior)
        mu0 = jnp.broadcast_to(mu0, (T, D))
        Phi = jnp.broadcast_to(Phi, (T, D, D))
        m = jnp.broadcast_to(m, (T,))
        n0 = jnp.broadcast_to(n0, (T,))
        K, k, cov = jax.vmap(lambda a, b, p: _fit_step(a, b, p, regularization))(
            xs, us, (mu0, Phi, m, n0))
    cov = cov + jnp.diag(policy_var)[None]
    return LinearGaussianPolicy(K, k, cov)


@linalg.full_precision
def linearize_jacobian(apply_fn: Callable, params: PyTree, obs_fn: Optional[Callable],
                       x: Array, policy_var: Array) -> LinearGaussianPolicy:
    """Jacobian-based local LG approximation of the policy.

    K_t = mean_n d pi(obs_fn(x)) / dx at x_nt; k_t = mean_n pi(obs_fn(x_nt)) - K_t mean_n x_nt;
    cov_t = diag(policy_var).

    Args:
      apply_fn: apply_fn(params, obs_one) -> [dU].
      params: policy parameters.
      obs_fn: obs_fn(x [dX]) -> the policy's observation for that state (static);
        None means obs = x.
      x: [N, T, dX].
      policy_var: [dU].
    """
    chex.assert_rank([x, policy_var], [3, 1])
    N, T, dX = x.shape
    dU = policy_var.shape[0]
    obs_fn = (lambda s: s) if obs_fn is None else obs_fn

    def pi(s):
        return apply_fn(params, obs_fn(s))

    flat = jnp.reshape(jnp.asarray(x, jnp.float32), (N * T, dX))
    means = jax.vmap(pi)(flat).reshape(N, T, dU)
    jacs = jax.vmap(jax.jacfwd(pi))(flat).reshape(N, T, dU, dX)
    K = jnp.mean(jacs, axis=0)
    k = jnp.mean(means, axis=0) - jnp.einsum("tux,tx->tu", K, jnp.mean(x, axis=0))
    cov = jnp.broadcast_to(jnp.diag(policy_var), (T, dU, dU))
    return LinearGaussianPolicy(K, k, cov)
