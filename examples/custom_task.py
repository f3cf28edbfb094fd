"""Your own MDP family: a point mass whose sliding damping (viscous friction) varies.

    python examples/custom_task.py                    # trains the RL policy, prints its success
    s3g run point_damping --import examples/custom_task.py --method s3g --out runs/pd_s3g
    s3g eval runs/pd_s3g

The family is one MJCF model plus pure functions of a parameter pytree
(``{"damping": []}`` for one MDP); ``register_task`` makes it a task that every
method and every ``s3g`` command accepts, without editing s3g_jax.
"""

import argparse
import dataclasses

import jax.numpy as jnp
import numpy as np

from experiments.base import ExperimentConfig, RegressionConfig
from s3g_jax import registry
from s3g_jax.algo.mdgps import MDGPSConfig
from s3g_jax.algo.s3g import IOCConfig
from s3g_jax.envs.base import Task

GOAL = (0.6, 0.3)

XML = f"""
<mujoco model="point_damping">
  <option timestep="0.05" gravity="0 0 0" integrator="Euler">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <camera name="top" pos="0.3 0.15 1.6" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="floor" type="plane" pos="0 0 -0.05" size="2 2 0.1" rgba="0.15 0.15 0.15 1"/>
    <geom name="goal" type="sphere" pos="{GOAL[0]} {GOAL[1]} 0" size="0.04" rgba="0.2 0.9 0.2 1"/>
    <body name="mass">
      <joint name="x" type="slide" axis="1 0 0" damping="1"/>
      <joint name="y" type="slide" axis="0 1 0" damping="1"/>
      <geom name="mass" type="sphere" size="0.03" mass="1" rgba="0.2 0.6 1 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" ctrlrange="-3 3" ctrllimited="true"/>
    <motor joint="y" ctrlrange="-3 3" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


def param_fields(base, params):
    # The model fields one MDP changes: both slide joints get the MDP's damping. The same
    # function serves MJX (mjx.Model.replace) and native MuJoCo (per-simulation fields).
    del base
    return {"dof_damping": jnp.full((2,), params["damping"])}


def features(qpos, qvel, sensordata):
    return jnp.concatenate([qpos, qvel])  # x = [x, y, vx, vy]


def cost(x, u, t):
    del t
    goal = jnp.asarray(GOAL, x.dtype)
    return 10.0 * jnp.sum((x[:2] - goal) ** 2) + 1e-2 * jnp.sum(u**2)


def success(x):  # x [T, dX]: within 10 cm of the goal at some step
    return jnp.min(jnp.linalg.norm(x[:, :2] - jnp.asarray(GOAL, x.dtype), axis=-1)) <= 0.1


def make_point_damping() -> Task:
    return Task(
        name="point_damping",
        xml=XML,
        T=20,
        substeps=1,
        qpos0=np.zeros(2),
        qvel0=np.zeros(2),
        splits={
            "labeled": {"damping": np.array([0.5, 1.0])},
            "unlabeled": {"damping": np.array([3.0])},
            "test": {"damping": np.array([0.5, 1.0, 2.0, 3.0, 5.0])},
        },
        param_bounds={"damping": (0.0, 20.0)},
        param_fields=param_fields,
        features=features,
        cost=cost,
        success_fn=success,
        varying="damping",
        plot_value=lambda p: np.asarray(p["damping"]),
        description="2-D point mass to a goal; varying damping of its slide joints, not observed",
    )


POLICY = MDGPSConfig(mode="mdgps", iterations=8, num_samples=5, kl_step=2.0, dyn_max_samples=10, hidden=(32, 32),
                     policy_iterations=300, init="lqr", init_gains=1.0, init_var=0.5)
CONFIG = ExperimentConfig(
    task="point_damping",
    rl=POLICY,
    s3g=dataclasses.replace(POLICY, entropy_weight=1.0),
    regression=POLICY,
    oracle=POLICY,
    ioc=IOCConfig(iterations=200, demo_batch_size=5, sample_batch_size=5, hidden=(32, 32), feature_dim=16),
    regression_fit=RegressionConfig(iterations=500),
    num_demos=5,
    eval_rollouts=5,
)

registry.register_task("point_damping", make_point_damping, config=CONFIG)


if __name__ == "__main__":
    import jax

    from s3g_jax import evaluate
    from s3g_jax.algo import methods

    ap = argparse.ArgumentParser(description="Train the RL policy on point_damping and print its success.")
    ap.add_argument("--iterations", type=int, default=CONFIG.rl.iterations)
    ap.add_argument("--policy-iterations", type=int, default=CONFIG.rl.policy_iterations)
    args = ap.parse_args()
    config = dataclasses.replace(CONFIG, rl=dataclasses.replace(
        CONFIG.rl, iterations=args.iterations, policy_iterations=args.policy_iterations))

    result = methods.run("point_damping", "rl", config, seed=0)
    ev = evaluate.evaluate(result.task, result.policy, jax.random.PRNGKey(1), num_rollouts=config.eval_rollouts)
    for d, s in zip(ev["test_values"], ev["test"]):
        print(f"damping {d:4.1f}: success {100 * s:5.1f}%")
