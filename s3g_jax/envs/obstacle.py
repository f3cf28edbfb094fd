"""Obstacle navigation: a 2-D point mass that must pass around a wall to the goal.

Model (reference 3.1): sphere r 0.05 (density 1000, 0.52 kg) on x and y slides with
damping 1, motors of gear 1 and ctrlrange [-20, 20], zero gravity, Euler at 0.01 s,
one substep per control step, T = 200. Start (-1, 0), goal (1.3, 0). The wall is a
capsule of radius 0.1 along y at x = 0.5, from far below up to its top end.

Varying parameter ``height`` (not observed). We follow the paper's numbers (0.2
labeled, 0.5 unlabeled, sweep 0.0..0.5 as Figure 3's axis) in the original's
geometry, where the parameter is ``wall_center`` with a 0.2 hole: the capsule axis
ends at y = 2 height - 0.2, so its top surface is at y = 2 height - 0.1 (0.3 for the
labeled wall, 0.9 for the unlabeled one). See docs/fidelity.md.

State x [10] (reference 2.1): x, y, vx, vy, particle site xyz, particle site
velocity xyz (true velocity; the original's was 1/5 of it, docs/fidelity.md).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from s3g_jax.envs.base import Task, geom_id

GOAL = (1.3, 0.0)
WALL_X = 0.5
WALL_R = 0.1
WALL_HALF = 5.0


def obstacle_xml(tuned: bool = True) -> str:
    # Tuned for MJX: one explicit contact pair (particle-wall), sparse Jacobian, few solver
    # iterations; the untuned variant keeps MuJoCo's defaults and all-pairs collision.
    if tuned:
        option = 'iterations="4" ls_iterations="8" solver="CG" jacobian="sparse"'
        geom_default = 'contype="0" conaffinity="0"'
        pair = '<contact><pair geom1="particle" geom2="wall" condim="1" margin="0.002"/></contact>'
    else:
        option = 'iterations="20"'
        geom_default = 'contype="1" conaffinity="1"'
        pair = ""
    top_axis = -0.2  # height 0: axis end at 2*0 - 0.2
    return f"""
<mujoco model="obstacle">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.01" gravity="0 0 0" integrator="Euler" {option}/>
  <default>
    <joint limited="false" damping="1"/>
    <geom {geom_default} condim="1" friction="0.5 0.1 0.1" density="1000" margin="0.002" material="mat"/>
    <motor gear="1" ctrlrange="-20 20" ctrllimited="true"/>
  </default>
  <asset><material name="mat" rgba="1 1 1 1"/></asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <camera name="top" pos="0.15 0.3 4" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="background" type="plane" pos="0 0 -0.2" size="5 5 0.1" rgba="0.1 0.1 0.1 1" contype="0" conaffinity="0"/>
    <body name="particle" pos="0 0 0">
      <joint name="ball_x" type="slide" axis="1 0 0"/>
      <joint name="ball_y" type="slide" axis="0 1 0"/>
      <geom name="particle" type="sphere" size="0.05" rgba="0.2 0.6 1 1"/>
      <site name="particle" pos="0 0 0" size="0.01"/>
    </body>
    <body name="target" pos="{GOAL[0]} {GOAL[1]} 0">
      <geom name="target" type="sphere" size="0.07" rgba="0.2 1 0.2 1" contype="0" conaffinity="0"/>
    </body>
    <geom name="wall" type="capsule" pos="{WALL_X} {top_axis - WALL_HALF} 0" zaxis="0 1 0" size="{WALL_R} {WALL_HALF}" rgba="0.9 0.3 0.3 1"/>
  </worldbody>
  {pair}
  <actuator>
    <motor joint="ball_x"/>
    <motor joint="ball_y"/>
  </actuator>
</mujoco>
"""


def obstacle_features(qpos, qvel, sensordata):
    """x [10] = position [2], velocity [2], site position [3], site velocity [3].

    The particle's site sits at its body's origin and the body moves on two world-aligned
    slide joints from the origin, so the site's position is (qpos, 0) and its velocity
    (qvel, 0) exactly: computed here, not by sensors (a model without sensors saves the
    native backend a second evaluation per control step)."""
    del sensordata
    z = jnp.zeros((1,), qpos.dtype)
    return jnp.concatenate([qpos, qvel, qpos, z, qvel, z])


def obstacle_cost(x, u, t):
    """Reference 2.1: 0.5 * 10 ||q - goal||^2 + 0.5 * 1e-3 ||u||^2."""
    del t
    goal = jnp.asarray(GOAL, x.dtype)
    return 5.0 * jnp.sum((x[0:2] - goal) ** 2) + 0.5e-3 * jnp.sum(u**2)


def obstacle_success(x, radius=0.05):
    """Paper: the particle comes within 5 cm of the goal at some time step."""
    goal = jnp.asarray([GOAL[0], GOAL[1], 0.0], x.dtype)
    d = jnp.sqrt(jnp.sum((x[:, 4:7] - goal) ** 2, axis=-1))
    return jnp.min(d) <= radius


def make_obstacle(tuned: bool = True) -> Task:
    xml = obstacle_xml(tuned)
    import mujoco

    wall = geom_id(mujoco.MjModel.from_xml_string(xml), "wall")

    def param_fields(base, params):
        # Raise the wall: its top end moves to y = 2 height - 0.2 (surface 2 height - 0.1).
        pos = base["geom_pos"].at[wall, 1].add(2.0 * params["height"])
        return {"geom_pos": pos}

    return Task(
        name="obstacle",
        xml=xml,
        T=200,
        substeps=1,
        qpos0=np.array([-1.0, 0.0]),
        qvel0=np.zeros(2),
        splits={
            "labeled": {"height": np.array([0.2])},
            "unlabeled": {"height": np.array([0.5])},
            "test": {"height": np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])},
        },
        param_bounds={"height": (-0.5, 1.0)},
        param_fields=param_fields,
        features=obstacle_features,
        cost=obstacle_cost,
        success_fn=obstacle_success,
        varying="height",
        plot_value=lambda p: np.asarray(p["height"]),
        fixed_dims=(6, 9),  # the particle site's height and vertical velocity (a planar slide)
        description="2-D point mass around a wall to the goal; varying wall height, not observed",
    )
