"""Plain NumPy (float64), sequential versions of the control algorithms, run the way the original ran them.

Written independently of ``s3g_jax.control`` (it imports nothing from it) so that benchmarks can compare
speed against a loop-over-conditions/time implementation and tests can compare values. Python loops over
conditions, time steps and clusters are deliberate here.

Contents (reference sections in brackets):
- GMM EM with the original's early stop and small-cluster reboot, and the NIW prior ``gmm_inference`` [4.7];
- the NIW posterior fit ``gauss_fit_joint_prior`` and the per-condition dynamics fit ``fit_dynamics``
  with its initial-state distribution [4.7];
- the policy linearisation by an NIW fit of [x, pi(x)] ``linearize_policy`` [4.8];
- the LQG backward pass with del0 retries, forward pass, KL, Laplace cost and the eta dual search [4.4];
- the step-size update [4.6].

Arrays: controllers are tuples (K [T, dU, dX], k [T, dU], S [T, dU, dU]); dynamics are tuples
(F [T, dX, dX+dU], f [T, dX], dyn_cov [T, dX, dX], x0_mean [dX], x0_cov [dX, dX]); costs are tuples
(C [T, D, D], c [T, D], c0 [T]).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg


# --------------------------------------------------------------------------------------------------
# GMM


def _logsumexp(a, axis):
    amax = np.max(a, axis=axis, keepdims=True)
    amax = np.where(np.isfinite(amax), amax, 0.0)
    return np.log(np.sum(np.exp(a - amax), axis=axis, keepdims=True)) + amax


def gmm_init(points, num_clusters, assignment=None, rng=None):
    """Random-assignment init. Returns dict(mu [K, D], sigma [K, D, D], logmass [K], N)."""
    n, d = points.shape
    if assignment is None:
        rng = np.random.default_rng() if rng is None else rng
        assignment = rng.integers(0, num_clusters, size=n)
    mu = np.zeros((num_clusters, d))
    sigma = np.zeros((num_clusters, d, d))
    for i in range(num_clusters):
        members = points[assignment == i]
        mean = members.mean(axis=0)
        diff = (members - mean).T
        mu[i] = mean
        sigma[i] = (1.0 / num_clusters) * diff.dot(diff.T) + 2e-6 * np.eye(d)
    logmass = np.log(np.ones(num_clusters) / num_clusters)
    return dict(mu=mu, sigma=sigma, logmass=logmass, N=n)


def gmm_estep(gmm, points):
    """log N(x | mu_k, Sigma_k) + log mass_k, [N, K]."""
    n, d = points.shape
    k = gmm["mu"].shape[0]
    logobs = -0.5 * np.ones((n, k)) * d * np.log(2 * np.pi)
    for i in range(k):
        chol = scipy.linalg.cholesky(gmm["sigma"][i], lower=True)
        logobs[:, i] -= np.sum(np.log(np.diag(chol)))
        diff = (points - gmm["mu"][i]).T
        soln = scipy.linalg.solve_triangular(chol, diff, lower=True)
        logobs[:, i] -= 0.5 * np.sum(soln ** 2, axis=0)
    return logobs + gmm["logmass"][None, :]


def gmm_update(points, gmm, max_iterations=100, early_stop=True):
    """EM from ``gmm`` (not modified). Returns (new gmm, list of log-likelihoods before each M-step)."""
    gmm = {key: (np.array(val, dtype=np.float64) if key != "N" else val) for key, val in gmm.items()}
    n, d = points.shape
    k = gmm["mu"].shape[0]
    prevll = -np.inf
    history = []
    for _ in range(max_iterations):
        logobs = gmm_estep(gmm, points)
        ll = float(np.sum(_logsumexp(logobs, axis=1)))
        history.append(ll)
        if early_stop:
            if ll < prevll:
                break
            if np.abs(ll - prevll) < 1e-5 * prevll:
                break
        prevll = ll
        logw = logobs - _logsumexp(logobs, axis=1)
        logwn = logw - _logsumexp(logw, axis=0)
        w = np.exp(logwn)
        logmass = _logsumexp(logw, axis=0)[0]
        logmass = logmass - _logsumexp(logmass, axis=0)
        gmm["logmass"] = logmass
        mass = np.exp(logmass)
        w[:, mass < (1.0 / k) * 1e-4] = 1.0 / n
        gmm["mu"] = w.T.dot(points)
        for i in range(k):
            mu = gmm["mu"][i]
            diff = points - mu
            sig = (w[:, i][:, None] * diff).T.dot(diff)
            gmm["sigma"][i] = 0.5 * (sig + sig.T) + 1e-6 * np.eye(d)
    return gmm, history


def gmm_inference(gmm, points, strength=1.0):
    """NIW hyperparameters (mu0, Phi (times m), m, n0) for a batch of query points."""
    logobs = gmm_estep(gmm, points)
    logw = logobs - _logsumexp(logobs, axis=1)
    wts = np.exp(_logsumexp(logw, axis=0)[0] - np.log(points.shape[0]))
    mu0 = np.sum(gmm["mu"] * wts[:, None], axis=0)
    phi = np.zeros((points.shape[1], points.shape[1]))
    for i in range(gmm["mu"].shape[0]):
        diff = gmm["mu"][i] - mu0
        phi += wts[i] * (gmm["sigma"][i] + np.outer(diff, diff))
    m = 1.0 * strength
    n0 = (gmm["N"] - 2.0 - mu0.shape[0]) / gmm["N"] * strength
    return mu0, phi * m, m, n0


def num_clusters(num_points, min_samples_per_cluster=20, max_clusters=50):
    return max(2, min(max_clusters, int(np.floor(float(num_points) / min_samples_per_cluster))))


# --------------------------------------------------------------------------------------------------
# NIW dynamics fit and policy linearisation


def gauss_fit_joint_prior(pts, mu0, phi, m, n0, dwts, dxu, sig_reg):
    """MAP joint Gaussian of weighted points under an NIW prior, conditioned on the first dxu entries.

    sig_reg: matrix added to the joint covariance. Returns (F [dY, dxu], f [dY], cov [dY, dY]).
    """
    mun = np.sum(pts * dwts[:, None], axis=0)
    diff = pts - mun
    empsig = diff.T.dot(np.diag(dwts)).dot(diff)
    empsig = 0.5 * (empsig + empsig.T)
    n = dwts.shape[0]
    if mu0 is None:
        sigma = empsig
    else:
        sigma = (n * empsig + phi + (n * m) / (n + m) * np.outer(mun - mu0, mun - mu0)) / (n + n0)
    sigma = 0.5 * (sigma + sigma.T)
    sigma = sigma + sig_reg
    fd = np.linalg.solve(sigma[:dxu, :dxu], sigma[:dxu, dxu:]).T
    fc = mun[dxu:] - fd.dot(mun[:dxu])
    dynsig = sigma[dxu:, dxu:] - fd.dot(sigma[:dxu, :dxu]).dot(fd.T)
    return fd, fc, 0.5 * (dynsig + dynsig.T)


class DynamicsPriorGMM:
    """The original's dynamics prior: a trajectory buffer and a GMM over [x_t, u_t, x_{t+1}]."""

    def __init__(self, max_samples=20, max_clusters=50, min_samples_per_cluster=20, max_iters=100,
                 strength=1.0, rng=None):
        self.X = None
        self.U = None
        self.gmm = None
        self.max_samples = max_samples
        self.max_clusters = max_clusters
        self.min_samples_per_cluster = min_samples_per_cluster
        self.max_iters = max_iters
        self.strength = strength
        self.rng = np.random.default_rng(0) if rng is None else rng

    def update(self, X, U, num_clusters_override=None):
        self.X = X if self.X is None else np.concatenate([self.X, X], axis=0)
        self.U = U if self.U is None else np.concatenate([self.U, U], axis=0)
        start = max(0, self.X.shape[0] - self.max_samples + 1)
        self.X, self.U = self.X[start:], self.U[start:]
        n, t_len, _ = self.X.shape
        pts = np.concatenate([self.X[:, :-1], self.U[:, :-1], self.X[:, 1:]], axis=2)
        pts = pts.reshape(n * (t_len - 1), -1)
        k = num_clusters_override or max(2, min(self.max_clusters,
                                                int(np.floor(float(n * (t_len - 1)) / self.min_samples_per_cluster))))
        if self.gmm is None or self.gmm["mu"].shape[0] != k:
            self.gmm = gmm_init(pts, k, rng=self.rng)
        self.gmm, _ = gmm_update(pts, self.gmm, self.max_iters)

    def initial_state(self):
        mu0 = np.mean(self.X[:, 0, :], axis=0)
        phi = np.diag(np.var(self.X[:, 0, :], axis=0))
        m = n0 = self.X.shape[2] * self.strength
        return mu0, phi * m, m, n0

    def eval(self, pts):
        return gmm_inference(self.gmm, pts, self.strength)


def fit_dynamics(X, U, prior=None, regularization=1e-6, all_ones_reg=False, initial_state_var=1e-6):
    """Per-step NIW dynamics fit of one condition. X: [N, T, dX]; U: [N, T, dU].

    prior: a ``DynamicsPriorGMM`` already updated with these samples, or None (ridge regression).
    all_ones_reg: add ``regularization`` to every entry of the (x, u) block as the original does;
    False adds it on the diagonal only. Returns (F, f, dyn_cov, x0_mean, x0_cov).
    """
    n, t_len, dx = X.shape
    du = U.shape[2]
    dxu = dx + du
    F = np.zeros((t_len, dx, dxu))
    f = np.zeros((t_len, dx))
    dyn_cov = np.zeros((t_len, dx, dx))
    sig_reg = np.zeros((dxu + dx, dxu + dx))
    if all_ones_reg:
        sig_reg[:dxu, :dxu] = regularization
    else:
        sig_reg[:dxu, :dxu] = regularization * np.eye(dxu)
    dwts = np.ones(n) / n
    for t in range(t_len - 1):
        pts = np.concatenate([X[:, t], U[:, t], X[:, t + 1]], axis=1)
        if prior is None:
            mu0 = phi = m = n0 = None
        else:
            mu0, phi, m, n0 = prior.eval(pts)
        F[t], f[t], dyn_cov[t] = gauss_fit_joint_prior(pts, mu0, phi, m, n0, dwts, dxu, sig_reg)
    x0 = X[:, 0]
    x0_mean = x0.mean(axis=0)
    x0_cov = np.diag(np.maximum(x0.var(axis=0), initial_state_var))
    if prior is not None:
        mu0, phi0, m0, n00 = prior.initial_state()
        x0_cov = x0_cov + phi0 + (n * m0) / (n + m0) * np.outer(x0_mean - mu0, x0_mean - mu0) / (n + n00)
    return F, f, dyn_cov, x0_mean, x0_cov


def linearize_policy(X, pol_mu, pol_var, gmm=None, strength=1.0):
    """NIW fit of [x_t, pi(x_t)] per step (policy prior GMM, reference 4.8).

    X: [N, T, dX]; pol_mu: [N, T, dU] network means; pol_var: [dU] diagonal policy variance (or [dU, dU]);
    gmm: mixture over [x, pi] points (None: plain regression). Returns (K, k, S).
    """
    n, t_len, dx = X.shape
    du = pol_mu.shape[2]
    pol_sig = np.diag(pol_var) if np.ndim(pol_var) == 1 else pol_var
    K = np.zeros((t_len, du, dx))
    k = np.zeros((t_len, du))
    S = np.zeros((t_len, du, du))
    dwts = np.ones(n) / n
    for t in range(t_len):
        pts = np.concatenate([X[:, t], pol_mu[:, t]], axis=1)
        if gmm is None:
            mu0 = phi = m = n0 = None
        else:
            mu0, phi, m, n0 = gmm_inference(gmm, pts, strength)
        sig_reg = np.zeros((dx + du, dx + du))
        if t == 0:
            sig_reg[:dx, :dx] = 1e-8
        K[t], k[t], S[t] = gauss_fit_joint_prior(pts, mu0, phi, m, n0, dwts, dx, sig_reg)
    return K, k, S + pol_sig


def fit_policy_prior(X, pol_mu, rng, max_iters=100, min_samples_per_cluster=20, max_clusters=50):
    """Fresh policy-prior GMM on [x_t, pi_t] for all t. Returns the mixture dict."""
    n, t_len, _ = X.shape
    pts = np.concatenate([X, pol_mu], axis=2).reshape(n * t_len, -1)
    k = num_clusters(n * t_len, min_samples_per_cluster, max_clusters)
    gmm = gmm_init(pts, k, rng=rng)
    return gmm_update(pts, gmm, max_iters)[0]


# --------------------------------------------------------------------------------------------------
# LQG


def forward(dynamics, policy):
    """State-action marginals (mu [T, D], sigma [T, D, D])."""
    F, f, dyn_cov, x0_mean, x0_cov = dynamics
    K, k, S = policy
    t_len, du, dx = K.shape
    mu = np.zeros((t_len, dx + du))
    sigma = np.zeros((t_len, dx + du, dx + du))
    mu_x, sig_x = x0_mean.copy(), x0_cov.copy()
    for t in range(t_len):
        mu[t, :dx] = mu_x
        mu[t, dx:] = K[t].dot(mu_x) + k[t]
        sigma[t, :dx, :dx] = sig_x
        sigma[t, :dx, dx:] = sig_x.dot(K[t].T)
        sigma[t, dx:, :dx] = K[t].dot(sig_x)
        sigma[t, dx:, dx:] = K[t].dot(sig_x).dot(K[t].T) + S[t]
        if t < t_len - 1:
            mu_x = F[t].dot(mu[t]) + f[t]
            sig_x = F[t].dot(sigma[t]).dot(F[t].T) + dyn_cov[t]
            sig_x = 0.5 * (sig_x + sig_x.T)
    return mu, sigma


def estimate_cost(cost, mu, sigma):
    C, c, c0 = cost
    total = 0.0
    for t in range(mu.shape[0]):
        total += (c0[t] + 0.5 * np.sum(sigma[t] * C[t]) + 0.5 * mu[t].dot(C[t]).dot(mu[t])
                  + mu[t].dot(c[t]))
    return total


def traj_kl(mu, sigma, policy, reference):
    """Original quadratic-form KL, sum_t max(0, KL_t)."""
    K_new, k_new, S_new = policy
    K_ref, k_ref, S_ref = reference
    t_len, du, dx = K_new.shape
    total = 0.0
    for t in range(t_len):
        p_new = np.linalg.inv(S_new[t])
        p_ref = np.linalg.inv(S_ref[t])

        def terms(K, k, P):
            M = np.block([[K.T.dot(P).dot(K), -K.T.dot(P)], [-P.dot(K), P]])
            v = np.concatenate([K.T.dot(P).dot(k), -P.dot(k)])
            c = 0.5 * k.dot(P).dot(k)
            return M, v, c

        M_new, v_new, c_new = terms(K_new[t], k_new[t], p_new)
        M_ref, v_ref, c_ref = terms(K_ref[t], k_ref[t], p_ref)
        logdet_new = 2 * np.sum(np.log(np.diag(np.linalg.cholesky(S_new[t]))))
        logdet_ref = 2 * np.sum(np.log(np.diag(np.linalg.cholesky(S_ref[t]))))
        kl_t = (-0.5 * mu[t].dot(M_new - M_ref).dot(mu[t]) - mu[t].dot(v_new - v_ref) - c_new + c_ref
                - 0.5 * np.sum(sigma[t] * (M_new - M_ref)) - 0.5 * logdet_new + 0.5 * logdet_ref)
        total += max(0.0, kl_t)
    return total


class NotPositiveDefinite(Exception):
    pass


def backward(dynamics, cost, reference, eta, omega=0.0, del0=1e-4, max_eta=1e16, retry=True):
    """Backward pass with the original's del0 retries. Returns (policy, eta actually used)."""
    F, f = dynamics[0], dynamics[1]
    C, c, _ = cost
    t_len, dx, dxu = F.shape
    du = dxu - dx
    if reference is not None:
        K_ref, k_ref, S_ref = reference
        P = np.zeros((t_len, dxu, dxu))
        p = np.zeros((t_len, dxu))
        for t in range(t_len):
            prec = np.linalg.inv(S_ref[t])
            P[t] = np.block([[K_ref[t].T.dot(prec).dot(K_ref[t]), -K_ref[t].T.dot(prec)],
                             [-prec.dot(K_ref[t]), prec]])
            p[t] = np.concatenate([K_ref[t].T.dot(prec).dot(k_ref[t]), -prec.dot(k_ref[t])])
    eta0 = eta
    delta = del0
    while True:
        e = eta if reference is not None else 0.0
        div = e + omega
        if div <= 0:
            div = 1.0
        K = np.zeros((t_len, du, dx))
        k = np.zeros((t_len, du))
        S = np.zeros((t_len, du, du))
        vxx = np.zeros((dx, dx))
        vx = np.zeros(dx)
        failed = False
        for t in range(t_len - 1, -1, -1):
            cm = C[t] / div
            cv = c[t] / div
            if reference is not None:
                cm = cm + e / div * P[t]
                cv = cv + e / div * p[t]
            Q = cm
            q = cv
            if t < t_len - 1:
                Q = Q + F[t].T.dot(vxx).dot(F[t])
                q = q + F[t].T.dot(vx + vxx.dot(f[t]))
            Q = 0.5 * (Q + Q.T)
            try:
                U_chol = scipy.linalg.cholesky(Q[dx:, dx:])
            except np.linalg.LinAlgError:
                failed = True
                break
            L = U_chol.T
            solve = lambda b: scipy.linalg.solve_triangular(
                U_chol, scipy.linalg.solve_triangular(L, b, lower=True))
            S[t] = solve(np.eye(du))
            K[t] = -solve(Q[dx:, :dx])
            k[t] = -solve(q[dx:])
            vxx = Q[:dx, :dx] + Q[:dx, dx:].dot(K[t])
            vx = q[:dx] + Q[:dx, dx:].dot(k[t])
            vxx = 0.5 * (vxx + vxx.T)
        if not failed:
            return (K, k, S), eta
        if not retry or reference is None:
            raise NotPositiveDefinite("Q_uu not positive definite")
        eta = eta0 + delta
        delta *= 2
        if eta >= max_eta:
            raise NotPositiveDefinite("eta reached max_eta without a positive-definite Q_uu")


def dual_search(dynamics, cost, reference, kl_bound, eta=1.0, omega=0.0, min_eta=1e-4, max_eta=1e16,
                max_rounds=50):
    """The original eta search. Returns (policy, eta, kl, rounds)."""
    rounds = 0
    kl_div = np.nan
    policy = None
    for rounds in range(1, max_rounds + 1):
        policy, eta = backward(dynamics, cost, reference, eta, omega)
        mu, sigma = forward(dynamics, policy)
        kl_div = traj_kl(mu, sigma, policy, reference)
        con = kl_div - kl_bound
        if abs(con) < 0.1 * kl_bound:
            break
        if con < 0:
            max_eta = eta
            eta = max(np.sqrt(min_eta * max_eta), 0.1 * max_eta)
        else:
            min_eta = eta
            eta = min(np.sqrt(min_eta * max_eta), 10.0 * min_eta)
    return policy, eta, kl_div, rounds


def solve_conditions(dynamics_list, cost_list, reference_list, kl_bounds, etas, omega=0.0, **kwargs):
    """Sequential C-step over conditions (the original's loop). Returns lists of results."""
    out = []
    for dyn, cost, ref, bound, eta in zip(dynamics_list, cost_list, reference_list, kl_bounds, etas):
        out.append(dual_search(dyn, cost, ref, bound, eta, omega, **kwargs))
    return out


# --------------------------------------------------------------------------------------------------
# Step size


def new_step_mult(predicted, actual, step_mult, min_mult=0.01, max_mult=10.0):
    new_mult = predicted / (2.0 * max(1e-4, predicted - actual))
    new_mult = max(0.1, min(5.0, new_mult))
    return max(min(new_mult * step_mult, max_mult), min_mult)
