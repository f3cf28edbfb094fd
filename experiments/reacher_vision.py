"""2-link reacher with vision, target variation (paper 5.1; ref 2.3, 5). MDGPS with the conv
policy on the t = 0 image; S3G's reward sees the RL policy's frozen image features."""

from s3g_jax.algo.mdgps import MDGPSConfig
from s3g_jax.algo.s3g import IOCConfig

from experiments.base import ExperimentConfig, RegressionConfig

# ref 2.3, reacher_images: 5 labeled x 5 x 10 iterations = 250 (Table 2)
RL = MDGPSConfig(
    mode="mdgps", iterations=10, num_samples=5, kl_step=1.0, min_step_mult=0.1, max_step_mult=3.0,
    entropy_weight=0.001, init="lqr", init_gains=100.0, init_var=1.0,
    dyn_max_clusters=20, dyn_min_samples_per_cluster=40, dyn_max_samples=10,
    dyn_em_early_stop=True,  # ref 4.7: EM stops at the first log-likelihood decrease (docs/fidelity.md)
    policy_iterations=1000, policy_fc_iterations=5000, sample_on_policy=True)

# ref 2.3, reacher_ioc_feat_mdgps: 13 unlabeled x 5 x 20 = 1300 (Table 2)
S3G = MDGPSConfig(
    **{**RL.__dict__, "iterations": 20, "kl_step": 0.5, "min_step_mult": 0.2, "max_step_mult": 2.0,
       "entropy_weight": 1.0, "dyn_max_samples": 5})

CONFIG = ExperimentConfig(
    task="reacher_vision",
    rl=RL,
    s3g=S3G,
    # ref 2.3: 25 iterations at the tip; Table 2: 1170 = 13 x 5 x 18
    regression=MDGPSConfig(**{**S3G.__dict__, "iterations": 18, "min_step_mult": 0.1, "entropy_weight": 0.001}),
    oracle=RL,  # 13 x 5 x 10 = 650 (Table 2)
    ioc=IOCConfig(iterations=1000, demo_batch_size=5, sample_batch_size=5, wu=2000.0),  # ref 2.3
    regression_fit=RegressionConfig(iterations=6000, batch_size=10),  # ref 2.3 (init_fc_iterations)
    num_demos=6,  # ref 2.3 draws <= 30 demos; we draw them in the 5 labeled MDPs only: 6 each
)
