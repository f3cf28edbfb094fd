"""Learned cost network, the max-ent IRL (IOC) update, and the reward-regression baseline."""

from s3g_jax.reward import cost_net, ioc, regression

__all__ = ["cost_net", "ioc", "regression"]
