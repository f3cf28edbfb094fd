"""2-link reacher, mass variation (paper 5.1; ref 2.2). MDGPS with the 2x40 MLP."""

from s3g_jax.algo.mdgps import MDGPSConfig
from s3g_jax.algo.s3g import IOCConfig

from experiments.base import ExperimentConfig, RegressionConfig

# ref 2.2, reacher_mdgps_weight: 4 labeled x 5 samples x 10 iterations = 200 (Table 2)
RL = MDGPSConfig(
    mode="mdgps", iterations=10, num_samples=5, kl_step=1.0, min_step_mult=0.2, max_step_mult=2.0,
    entropy_weight=0.001, min_eta=1e-4, max_eta=1.0,  # ref 2.2: traj_opt max_eta 1.0
    init="lqr", init_gains=100.0, init_var=1.0,
    dyn_max_clusters=30, dyn_min_samples_per_cluster=40, dyn_max_samples=10,
    dyn_em_early_stop=True,  # ref 4.7: EM stops at the first log-likelihood decrease (docs/fidelity.md)
    hidden=(40, 40), policy_iterations=1000, sample_on_policy=True)

# ref 2.2, reacher_mdgps_weight_ioc: 6 unlabeled x 10 x 15 = 900 (Table 2)
# The original keeps the RL file's eta <= 1.0 here too; against a learned cost of order 1e5 that
# cap leaves the C-step's KL bound without effect (docs/fidelity.md, "mass reacher S3G eta cap"),
# so the dual variable is free up to the library's default.
S3G = MDGPSConfig(
    **{**RL.__dict__, "iterations": 15, "num_samples": 10, "entropy_weight": 1.0, "init_var": 5.0,
       "init_stiffness": 0.5, "init_stiffness_vel": 0.5, "init_final_weight": 0.5,
       "max_eta": MDGPSConfig.max_eta})

CONFIG = ExperimentConfig(
    task="reacher_mass",
    rl=RL,
    s3g=S3G,
    regression=S3G,  # ref 2.2: the supervised folder uses S3G's settings
    oracle=RL,  # ref 2.2: the RL file with the 6 densities: 6 x 5 x 10 = 300 (Table 2)
    # ref 2.2: 5000 IOC steps, batches 5/5, wu 2000, exact Hessian
    ioc=IOCConfig(iterations=5000, demo_batch_size=5, sample_batch_size=5, wu=2000.0),
    # ref 2.2: 5000 steps, batch 10 + 10, lr 5e-4, labels = 1000 x the RL cost
    regression_fit=RegressionConfig(iterations=5000, batch_size=20, learning_rate=5e-4, label_scale=1000.0),
    num_demos=10,  # ref 2.2
)
