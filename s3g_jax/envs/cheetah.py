"""Half-cheetah jump: the 6-DOF planar half-cheetah at 10% gravity must jump a wall.

Model (reference 3.3): the standard half-cheetah (total mass 14 kg, joint stiffness and
damping as listed there, motors with gears 120/90/60/120/60/30 and ctrlrange [-1, 1]),
gravity 1.0 m/s^2, Euler at 0.01 s, 5 substeps per control step, T = 200. A box wall of
half-thickness 0.05 at x = 1.8 whose top is at z = 2 wall_height + 0.01 (the original's
geometry: the parameter 0.2 gives a 0.41 m wall, 0.5 a 1.01 m wall).

State x [18] = qpos [9] (rootx, rootz, rooty, bthigh, bshin, bfoot, fthigh, fshin, ffoot;
rootx/rootz are offsets from the torso's start (0, 0.7)) and qvel [9]. The paper quotes 20
dimensions; the original (and we) use 18 (docs/fidelity.md).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from s3g_jax.envs.base import Task, geom_id

WALL_X = 1.8
WALL_HALF_X = 0.05
WALL_HALF_Z = 1.3  # tall enough for the highest test wall (top 2.41 m); bottom below ground
# The original sets settotalmass=14; MuJoCo deprecates it, so the body density is chosen
# to give the same 14 kg total (21.18 kg at the default density of 1000).
DENSITY = 1000.0 * 14.0 / 21.183717375253924
BODY_GEOMS = ("torso", "head", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")

# Reference 2.4: the fixed initial state drawn by the original (numpy seed 47).
QPOS0 = np.array([-0.0773, 0.0949, 0.04575, -0.02971, 0.04152, 0.05992, 0.02911, -0.01708, 0.04121])
QVEL0 = np.array([-0.08228, -0.08543, 0.09761, -0.1383, -0.09925, -0.05611, -0.02137, 0.03892, 0.03684])


def cheetah_xml(tuned: bool = True) -> str:
    """The MJCF. ``tuned`` (for MJX): CG with 4 iterations and 4 line-search steps, the sparse
    Jacobian, and explicit contact pairs (body geoms against floor and wall only); the untuned
    variant keeps MuJoCo's default solver and all-pairs collision. Against a converged solve
    (CG, 100 iterations, 50 line-search steps) over random controls the tuned model's joint
    positions part by a median 0.06 within 25 control steps (0.09 with 8 line-search steps,
    which Table 1's cheetah runs used); the line search was a third of an MJX step."""
    if tuned:
        option = 'iterations="4" ls_iterations="4" solver="CG" jacobian="sparse"'
        geom_default = 'contype="0" conaffinity="0"'
        pairs = "\n".join(
            f'    <pair geom1="{o}" geom2="{g}"/>' for o in ("floor", "wall") for g in BODY_GEOMS
        )
        contact = f"<contact>\n{pairs}\n  </contact>"
        floor_attr = 'contype="0" conaffinity="0"'
    else:
        option = ""
        geom_default = 'contype="1" conaffinity="0"'
        contact = ""
        floor_attr = 'contype="1" conaffinity="1"'
    wall_z = 0.01 - WALL_HALF_Z  # wall_height 0
    return f"""
<mujoco model="cheetah">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.01" gravity="0 0 -1.0" integrator="Euler" {option}/>
  <default>
    <joint armature=".1" damping=".01" limited="true" solimplimit="0 .8 .03" solreflimit=".02 1" stiffness="8"/>
    <geom {geom_default} density="{DENSITY}" condim="3" friction=".4 .1 .1" solimp="0.0 0.8 0.01" solref="0.02 1" material="mat"/>
    <motor ctrllimited="true" ctrlrange="-1 1"/>
  </default>
  <asset><material name="mat" rgba="1 1 1 1"/></asset>
  <worldbody>
    <light pos="0 0 5" dir="0 0 -1" directional="true"/>
    <camera name="side" pos="1.5 -6 1.2" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <geom name="floor" type="plane" pos="0 0 0" size="40 40 40" rgba=".8 .9 .8 1" {floor_attr}/>
    <geom name="wall" type="box" pos="{WALL_X} 0 {wall_z}" size="{WALL_HALF_X} 0.4 {WALL_HALF_Z}" rgba="0.9 0.3 0.3 1" {floor_attr}/>
    <body name="torso" pos="0 0 .7">
      <joint name="rootx" type="slide" axis="1 0 0" armature="0" damping="0" stiffness="0" limited="false"/>
      <joint name="rootz" type="slide" axis="0 0 1" armature="0" damping="0" stiffness="0" limited="false"/>
      <joint name="rooty" type="hinge" axis="0 1 0" armature="0" damping="0" stiffness="0" limited="false"/>
      <geom name="torso" type="capsule" fromto="-.5 0 0 .5 0 0" size="0.046" rgba="0.6 0.5 0.4 1"/>
      <geom name="head" type="capsule" pos=".6 0 .1" axisangle="0 1 0 .87" size="0.046 .15" rgba="0.6 0.5 0.4 1"/>
      <body name="bthigh" pos="-.5 0 0">
        <joint name="bthigh" type="hinge" axis="0 1 0" range="-.52 1.05" stiffness="240" damping="6"/>
        <geom name="bthigh" type="capsule" pos=".1 0 -.13" axisangle="0 1 0 -3.8" size="0.046 .145" rgba="0.7 0.6 0.5 1"/>
        <body name="bshin" pos=".16 0 -.25">
          <joint name="bshin" type="hinge" axis="0 1 0" range="-.785 .785" stiffness="180" damping="4.5"/>
          <geom name="bshin" type="capsule" pos="-.14 0 -.07" axisangle="0 1 0 -2.03" size="0.046 .15" rgba="0.7 0.6 0.5 1"/>
          <body name="bfoot" pos="-.28 0 -.14">
            <joint name="bfoot" type="hinge" axis="0 1 0" range="-.4 .785" stiffness="120" damping="3"/>
            <geom name="bfoot" type="capsule" pos=".03 0 -.097" axisangle="0 1 0 -.27" size="0.046 .094" rgba="0.7 0.6 0.5 1"/>
          </body>
        </body>
      </body>
      <body name="fthigh" pos=".5 0 0">
        <joint name="fthigh" type="hinge" axis="0 1 0" range="-1 .7" stiffness="180" damping="4.5"/>
        <geom name="fthigh" type="capsule" pos="-.07 0 -.12" axisangle="0 1 0 .52" size="0.046 .133" rgba="0.7 0.6 0.5 1"/>
        <body name="fshin" pos="-.14 0 -.24">
          <joint name="fshin" type="hinge" axis="0 1 0" range="-1.2 .87" stiffness="120" damping="3"/>
          <geom name="fshin" type="capsule" pos=".065 0 -.09" axisangle="0 1 0 -.6" size="0.046 .106" rgba="0.7 0.6 0.5 1"/>
          <body name="ffoot" pos=".13 0 -.18">
            <joint name="ffoot" type="hinge" axis="0 1 0" range="-.5 .5" stiffness="60" damping="1.5"/>
            <geom name="ffoot" type="capsule" pos=".045 0 -.07" axisangle="0 1 0 -.6" size="0.046 .07" rgba="0.7 0.6 0.5 1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  {contact}
  <actuator>
    <motor joint="bthigh" gear="120"/>
    <motor joint="bshin" gear="90"/>
    <motor joint="bfoot" gear="60"/>
    <motor joint="fthigh" gear="120"/>
    <motor joint="fshin" gear="60"/>
    <motor joint="ffoot" gear="30"/>
  </actuator>
</mujoco>
"""


def cheetah_features(qpos, qvel, sensordata):
    del sensordata
    return jnp.concatenate([qpos, qvel])


def cheetah_cost(x, u, t, T=200):
    """Reference 2.4 (the RL config's cost):
    0.5e-4 ||u||^2 + 5 (2 (rootx - 5)^2 + (rootz - 5)^2)
    + ramp_t * 5e-2 ((vx - 5)^2 + (vz - 5)^2), ramp_t = 1 + 1/T^2 - ((t+1)/T)^2.
    """
    ramp = 1.0 + 1.0 / T**2 - ((t + 1.0) / T) ** 2
    pos = 5.0 * (2.0 * (x[0] - 5.0) ** 2 + (x[1] - 5.0) ** 2)
    vel = 5e-2 * ((x[9] - 5.0) ** 2 + (x[10] - 5.0) ** 2)
    return 0.5e-4 * jnp.sum(u**2) + pos + ramp * vel


def _rear_extent(xml: str) -> float:
    """How far the rearmost point of the body lies behind the torso centre at the start pose."""
    import mujoco

    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    ids = [geom_id(m, g) for g in BODY_GEOMS]
    rear = min(d.geom_xpos[i, 0] - m.geom_rbound[i] for i in ids)
    torso_x = d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso"), 0]
    return float(torso_x - rear)


def make_cheetah_jump(tuned: bool = True) -> Task:
    xml = cheetah_xml(tuned)
    import mujoco

    wall = geom_id(mujoco.MjModel.from_xml_string(xml), "wall")
    # Fully cleared: the rearmost point of the body (rear extent behind the torso centre,
    # bounded by geom bounding spheres) is past the wall's far face.
    clear_x = WALL_X + WALL_HALF_X + _rear_extent(xml)

    def param_fields(base, params):
        pos = base["geom_pos"].at[wall, 2].add(2.0 * params["wall_height"])
        return {"geom_pos": pos}

    def success(x):
        return jnp.max(x[:, 0]) >= clear_x

    return Task(
        name="cheetah_jump",
        xml=xml,
        T=200,
        substeps=5,
        qpos0=QPOS0,
        qvel0=QVEL0,
        splits={
            "labeled": {"wall_height": np.array([0.2])},
            "unlabeled": {"wall_height": np.array([0.5])},
            # The original sweep 0.0..1.2 (step 0.2) plus the unlabeled 0.5, so it is a superset of both.
            "test": {"wall_height": np.array([0.0, 0.2, 0.4, 0.5, 0.6, 0.8, 1.0, 1.2])},
        },
        param_bounds={"wall_height": (0.0, 1.2)},
        param_fields=param_fields,
        features=cheetah_features,
        cost=cheetah_cost,
        success_fn=success,
        varying="wall_height",
        plot_value=lambda p: np.asarray(p["wall_height"]),
        planar_walls=tuned,
        description="planar half-cheetah at 10% gravity jumping a wall; varying wall height",
    )
