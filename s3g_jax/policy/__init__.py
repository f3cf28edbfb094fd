"""Network policies, the S-step (distillation) and the policy's local LG fit."""

from s3g_jax.policy import distill, linearize, networks

__all__ = ["distill", "linearize", "networks"]
