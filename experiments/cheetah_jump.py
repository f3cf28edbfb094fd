"""Half-cheetah jump, wall height (paper 5.1; ref 2.4). LG controllers (trajectory-only mode),
as the original ran this task; S3G, regression and oracle start from the RL controller."""

from s3g_jax.algo.mdgps import MDGPSConfig
from s3g_jax.algo.s3g import IOCConfig

from experiments.base import ExperimentConfig, RegressionConfig

# ref 2.4, cheetah_hop: 600 samples (Table 2; the original's branch config has 60 x 20, the demos
# came from its iteration 30). Here 20 iterations x 30 samples: with 20 samples per iteration the
# per-step regression of x' on [x; u] (24 inputs and a bias) is underdetermined and leans on the
# GMM prior; with 30 the mean controller clears the labeled wall in 14 of 15 runs (30 x 20: 9 of
# 12), docs/fidelity.md. min_step_mult 1.0 (the floor of the original's own S3G cheetah config)
# where its RL config has 0.1: the multiplier reaches its floor within a few iterations in every
# seed, and a low floor lets some seeds settle where the cheetah does not jump: at 0.1, 2 of 12
# seeds never cleared the labeled wall (an earlier model); at 0.3, 2 of 32; at 1.0, none of 32.
RL = MDGPSConfig(
    mode="traj_opt", iterations=20, num_samples=30, kl_step=1.0, min_step_mult=1.0, max_step_mult=10.0,
    entropy_weight=1.0, init="lqr", init_gains=0.0, init_var=1e-2,
    dyn_max_clusters=20, dyn_min_samples_per_cluster=40, dyn_max_samples=30, dyn_em_iters=20,
    dyn_em_early_stop=False,  # exactly 20 EM iterations, not ref 4.7's stop (docs/fidelity.md)
    keep_best=True)

# ref 2.4, cheetah_hop_ioc at the paper-era commit: 70 x 20 = 1400 (Table 2)
S3G = MDGPSConfig(**{**RL.__dict__, "iterations": 70, "num_samples": 20, "dyn_max_samples": 20,
                     "kl_step": 0.1, "min_step_mult": 1.0, "keep_best": False})

CONFIG = ExperimentConfig(
    task="cheetah_jump",
    rl=RL,
    s3g=S3G,
    regression=S3G,  # ref 2.4: everything else as S3G
    oracle=RL,  # the RL config on the 0.5 wall: 600 (Table 2)
    # ref 2.4, but the reward kept after the first 20 of the 70 iterations (the original's
    # ioc_maxent_iter, which its mass-reacher config sets): updated in every iteration, the loop of
    # reward and policy updates collapses on this task even in the labeled MDP, from the RL
    # policy's demonstrations there; chosen in that labeled-MDP validation (docs/fidelity.md)
    ioc=IOCConfig(iterations=2000, demo_batch_size=10, sample_batch_size=10, wu=1e-4, update_iterations=20),
    regression_fit=RegressionConfig(iterations=10000, batch_size=20),  # ref 2.4
    num_demos=20,  # ref 2.4
    init_from_rl=True,  # paper 5.1
)
