"""Obstacle navigation (paper 5.1; ref 2.1). No network: LG controllers (trajectory-only
mode), as the original ran this task."""

from s3g_jax.algo.mdgps import MDGPSConfig
from s3g_jax.algo.s3g import IOCConfig

from experiments.base import ExperimentConfig, RegressionConfig

# ref 2.1, mjc_pointmass_wall_example. 25 iterations x 10 samples = 250 (Table 2). Entropy weight 1.0,
# not the original's max_ent_traj 10.0: with 10 the mean of the final controller fails its labeled
# MDP in a third of the seeds (docs/fidelity.md).
RL = MDGPSConfig(
    mode="traj_opt", iterations=25, num_samples=10, kl_step=2.0, min_step_mult=0.01, max_step_mult=4.0,
    entropy_weight=1.0, init="pd", init_var=1.0, init_pos_gains=1.0, init_vel_gains_mult=0.0,
    dyn_max_clusters=5, dyn_min_samples_per_cluster=20, dyn_max_samples=20, dyn_regularization=1e-6,
    dyn_em_early_stop=True,  # ref 4.7: EM stops at the first log-likelihood decrease (docs/fidelity.md)
    smooth_noise=False)  # ref 2.1: smooth_noise False

# ref 2.1, mjc_pointmass_wall_ioc_example; 30 iterations x 10 = 300 (Table 2, paper-era commit).
S3G = MDGPSConfig(
    mode="traj_opt", iterations=30, num_samples=10, kl_step=1.0, min_step_mult=0.01, max_step_mult=4.0,
    entropy_weight=1.0, init="pd", init_var=5.0, init_pos_gains=1.0, init_vel_gains_mult=0.0,
    dyn_max_clusters=2, dyn_min_samples_per_cluster=20, dyn_max_samples=20, smooth_noise=False,
    dyn_em_early_stop=True)

CONFIG = ExperimentConfig(
    task="obstacle",
    rl=RL,
    s3g=S3G,
    # ref 2.1 supervised folder: S3G's settings with init_var 1.0; 30 x 10 = 300 (Table 2)
    regression=MDGPSConfig(**{**S3G.__dict__, "init_var": 1.0}),
    # RL's settings in the unlabeled MDP: 25 x 10 = 250 (Table 2)
    oracle=RL,
    # ref 2.1: 2000 IOC steps per iteration, batches 5/5, wu 1e-3
    ioc=IOCConfig(iterations=2000, demo_batch_size=5, sample_batch_size=5, wu=1e-3),
    regression_fit=RegressionConfig(iterations=10000, batch_size=10),  # ref 2.1
    num_demos=20,  # ref 2.1: 20 rollouts, at most 10 kept
)
