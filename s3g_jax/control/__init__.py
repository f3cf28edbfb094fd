"""Trajectory-centric RL: GMM prior, dynamics fit, cost quadratisation, KL-constrained LQG, step size."""

from s3g_jax.control import gmm, dynamics, quadratize, lqg, step_size

__all__ = ["gmm", "dynamics", "quadratize", "lqg", "step_size"]
