"""Two-link planar reacher: the mass family (``reacher_mass``) and the target family
(``reacher_vision``), one MJCF.

Model (reference 3.2): links of length 0.1 (capsules r 0.01) on hinges about z with
armature 1 and damping 1, fingertip sphere r 0.01 at 0.11 along the second link,
motors with gear 200 and ctrlrange [-1, 1], RK4 at 0.01 s, 5 substeps per control
step (0.05 s), T = 50. No contacts (all collisions disabled: none can happen).

State x [16] (reference 6): q1, q2, qd1, qd2, fingertip xyz, target xyz, fingertip
velocity xyz, target velocity xyz. Velocities are the true site velocities from
``framelinvel`` sensors (the original used finite differences, docs/fidelity.md).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from s3g_jax.envs.base import Task, body_id

# Target of the mass family (reference 2.2): (0.1, -0.1, 0.01) + offset (-0.2, 0.2, 0).
MASS_TARGET = (-0.1, 0.1, 0.01)
BASE_DENSITY = 1000.0
CAPSULE_VOLUME = np.pi * 0.01**2 * 0.1 + 4.0 / 3.0 * np.pi * 0.01**3  # one link, MuJoCo's capsule
LINK_LENGTHS = (0.1, 0.11)  # shoulder-elbow, elbow-fingertip: reach 0.21 m
# State dimensions no action changes within an MDP: the fingertip's height and vertical velocity
# (hinges about z), the target's position and velocity.
FIXED_DIMS = (6, 7, 8, 9, 12, 13, 14, 15)


def reacher_xml(target=MASS_TARGET, target_half=0.01, target_rgba="0.9 0.1 0.1 1", tuned: bool = True) -> str:
    """The MJCF. The only constraints are the joint limits; ``tuned`` caps MuJoCo's Newton
    solver at 2 iterations (4 line-search steps) instead of 100 (50): under ``vmap`` MJX runs
    every MDP to the slowest one's count, which made the constraint solve about two thirds of
    an MJX step (3x the closed-loop throughput at 256 MDPs on 2 CPU cores). Newton converges
    in two iterations on this 2-joint arm: pushed into its limits for 250 substeps the capped
    and the default solver part by 2e-4 rad (native MuJoCo); 4 CG iterations part by 2e-5
    rad but MJX's and MuJoCo's CG then differ by 2e-3 in joint velocity."""
    tx, ty, tz = target
    solver = ' iterations="2" ls_iterations="4"' if tuned else ""
    return f"""
<mujoco model="reacher">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.01" integrator="RK4" gravity="0 0 -9.81" jacobian="sparse"{solver}>
    <flag contact="disable"/>
  </option>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom contype="0" conaffinity="0" friction="1 0.1 0.1" density="{BASE_DENSITY}" material="mat"/>
    <motor gear="200" ctrlrange="-1 1" ctrllimited="true"/>
  </default>
  <asset>
    <material name="mat" rgba="1 1 1 1"/>
  </asset>
  <worldbody>
    <camera name="top" pos="0 0 1.5" xyaxes="1 0 0 0 1 0" fovy="30"/>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom name="ground" type="plane" pos="0 0 0" size="1 1 0.1" rgba="0.05 0.05 0.05 1"/>
    <geom name="side_n" type="capsule" fromto="-.3 .3 .01 .3 .3 .01" size=".02" rgba="0.5 0.5 0.5 1"/>
    <geom name="side_s" type="capsule" fromto="-.3 -.3 .01 .3 -.3 .01" size=".02" rgba="0.5 0.5 0.5 1"/>
    <geom name="side_e" type="capsule" fromto=".3 -.3 .01 .3 .3 .01" size=".02" rgba="0.5 0.5 0.5 1"/>
    <geom name="side_w" type="capsule" fromto="-.3 -.3 .01 -.3 .3 .01" size=".02" rgba="0.5 0.5 0.5 1"/>
    <geom name="root" type="cylinder" fromto="0 0 0 0 0 0.02" size=".011" rgba="0.9 0.9 0.1 1"/>
    <body name="body0" pos="0 0 .01">
      <geom name="link0" type="capsule" fromto="0 0 0 0.1 0 0" size=".01" rgba="0.0 0.4 0.6 1"/>
      <joint name="joint0" type="hinge" axis="0 0 1" pos="0 0 0" range="-3.14 3.14"/>
      <body name="body1" pos="0.1 0 0">
        <joint name="joint1" type="hinge" axis="0 0 1" pos="0 0 0" range="-3.0 3.0"/>
        <geom name="link1" type="capsule" fromto="0 0 0 0.1 0 0" size=".01" rgba="0.0 0.4 0.6 1"/>
        <body name="fingertip" pos="0.11 0 0">
          <site name="fingertip" pos="0 0 0" size=".01"/>
          <geom name="fingertip" type="sphere" size=".01" rgba="0.0 0.8 0.6 1"/>
        </body>
      </body>
    </body>
    <body name="target" pos="{tx} {ty} {tz}">
      <site name="target" pos="0 0 0" size=".01"/>
      <geom name="target" type="box" size="{target_half} {target_half} {target_half}" density="0.00001" rgba="{target_rgba}"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="joint0"/>
    <motor joint="joint1"/>
  </actuator>
  <sensor>
    <framepos objtype="site" objname="fingertip"/>
    <framepos objtype="site" objname="target"/>
    <framelinvel objtype="site" objname="fingertip"/>
    <framelinvel objtype="site" objname="target"/>
  </sensor>
</mujoco>
"""


def reacher_features(qpos, qvel, sensordata):
    """x [16] = q [2], qd [2], fingertip [3], target [3], fingertip vel [3], target vel [3]."""
    return jnp.concatenate([qpos, qvel, sensordata[0:12]])


def fingertip_distance(x):
    return jnp.sqrt(jnp.sum((x[..., 4:7] - x[..., 7:10]) ** 2, axis=-1))


def reach_success(x, radius=0.05):
    """Paper: the end effector comes within 5 cm of the target at some time step."""
    return jnp.min(fingertip_distance(x)) <= radius


def mass_cost(x, u, t):
    """Reference 2.2: ||u||^2 + 5 ||d||^2 + 0.1 sqrt(1e-5 + ||d||^2), d = fingertip - target."""
    del t
    d2 = jnp.sum((x[4:7] - x[7:10]) ** 2)
    return jnp.sum(u**2) + 5.0 * d2 + 0.1 * jnp.sqrt(1e-5 + d2)


def vision_cost(x, u, t):
    """Reference 2.3: ||u||^2 + ||d||; smoothed as sqrt(1e-5 + ||d||^2) to be twice differentiable."""
    del t
    d2 = jnp.sum((x[4:7] - x[7:10]) ** 2)
    return jnp.sum(u**2) + jnp.sqrt(1e-5 + d2)


# ---------------------------------------------------------------------- reacher_mass
# Reference 2.2: densities of links and fingertip.
MASS_LABELED = [1e-4, 1e-3, 1e5, 1e6]
MASS_UNLABELED = [1e-4, 1e-3, 1e5, 1e6, 1e7, 1e8]
_HEAVY = [6.25, 6.375, 6.5, 6.625, 6.75, 6.875, 7.0, 7.125, 7.25, 7.375, 7.5, 7.625, 7.75,
          7.875, 8.0, 8.1, 8.15, 8.2, 8.25, 8.3]
# Test sweep: the original's 20 heavy densities joined with every labeled/unlabeled one, so it
# is a superset of both (paper 5.2).
MASS_TEST = sorted(set(MASS_UNLABELED) | {float(10.0**p) for p in _HEAVY})


def make_reacher_mass(tuned: bool = True) -> Task:
    xml = reacher_xml(tuned=tuned)
    import mujoco

    m = mujoco.MjModel.from_xml_string(xml)
    arm = np.array([body_id(m, n) for n in ("body0", "body1", "fingertip")])

    # The joint-space inertia at qpos0 is linear in the arm's density plus the armature:
    # M(s) = s M_arm + diag(armature). MuJoCo's mj_setConst derives dof_invweight0 (the
    # joint-limit constraints' regularisation scale) from it as diag(M^-1); MJX does not
    # recompute it when masses change, so it is written here (the native backend's set_const
    # gives the same numbers).
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    assert m.nv == 2, "the closed-form inverse below is for the 2-joint arm"
    armature = np.asarray(m.dof_armature, np.float64)
    m_arm = jnp.asarray(full - np.diag(armature), jnp.float32)
    armature = jnp.asarray(armature, jnp.float32)

    def param_fields(base, params):
        scale = params["density"] / BASE_DENSITY
        mass = base["body_mass"].at[arm].multiply(scale)
        inertia = base["body_inertia"].at[arm].multiply(scale)
        M = scale * m_arm + jnp.diag(armature)
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        invweight = jnp.stack([M[1, 1], M[0, 0]]) / det
        return {"body_mass": mass, "body_inertia": inertia, "dof_invweight0": invweight}

    return Task(
        name="reacher_mass",
        xml=xml,
        T=50,
        substeps=5,
        qpos0=np.zeros(2),
        qvel0=np.zeros(2),
        splits={
            "labeled": {"density": np.array(MASS_LABELED)},
            "unlabeled": {"density": np.array(MASS_UNLABELED)},
            "test": {"density": np.array(MASS_TEST)},
        },
        param_bounds={"density": (1e-6, 1e9)},
        param_fields=param_fields,
        features=reacher_features,
        cost=mass_cost,
        success_fn=reach_success,
        varying="density",
        plot_value=lambda p: np.log10(np.asarray(p["density"])) - 4.0,
        set_const=True,
        exact_limits=tuned,
        fixed_dims=FIXED_DIMS,
        description="2-link reacher; varying arm mass (link density), not observed",
    )


# ---------------------------------------------------------------------- reacher_vision
# Reference 2.3 lists targets as (0.1, -0.1) + offset. Two of the five labeled targets of the
# original, (0.2, +-0.2), lie at 0.283 m, beyond the arm's 0.21 m reach; we pull them in to
# radius 0.198 on the same bearing. All targets below are within reach (radius <= 0.2).
VISION_LABELED = [(0.2, 0.0), (0.14, 0.14), (0.14, -0.14), (0.1, 0.1), (0.1, -0.1)]
VISION_UNLABELED = [(0.0, 0.1), (0.0, -0.1), (0.09, 0.18), (0.09, -0.18), (0.2, 0.0),
                    (0.1, -0.1), (0.1, 0.1), (0.05, 0.15), (0.1, 0.0), (0.05, -0.15),
                    (-0.05, 0.1), (0.18, -0.08), (0.18, 0.08)]
# The original's S3G drew its demonstrations (the RL policy's successful rollouts) in 15 MDPs
# (reference 2.3): the 5 labeled ones and 10 more, so beyond the paper's "labeled MDPs only". Those
# 10, mapped as the labeled ones were (the three beyond reach pulled in to radius 0.198 on the same
# bearing; (0.15, +-0.15) then coincide with labeled targets): the split "original_demos", used only by
# the diagnostic experiments/gcl_check.py (--demonstrator rl_original), never by a Table 1 method.
VISION_ORIGINAL_DEMOS = VISION_LABELED + [(0.177, -0.089), (0.177, 0.089), (0.14, -0.14), (0.15, -0.05),
                                          (0.15, 0.05), (0.14, 0.14), (0.0, 0.0), (0.05, 0.05), (0.05, -0.05),
                                          (0.05, 0.0)]
_EXTRA = [(-0.05, -0.1), (0.15, 0.0), (0.0, 0.15), (0.0, -0.15), (0.12, 0.04), (0.12, -0.04)]
VISION_TEST = sorted(set(VISION_LABELED) | set(VISION_UNLABELED) | set(_EXTRA))
IMAGE_SHAPE = (64, 80)
ROBOT_IDX = np.array([0, 1, 2, 3, 4, 5, 6, 10, 11, 12])  # q, qd, fingertip xyz, fingertip vel


def vision_obs(x, image):
    """Policy/reward observation: robot state [10] and the t = 0 image, never the target."""
    return {"state": x[ROBOT_IDX], "image": image}


def make_reacher_vision(tuned: bool = True) -> Task:
    xml = reacher_xml(target=(0.0, 0.0, 0.01), target_half=0.02, target_rgba="1 1 1 1", tuned=tuned)
    import mujoco

    m = mujoco.MjModel.from_xml_string(xml)
    tgt = body_id(m, "target")

    def param_fields(base, params):
        pos = base["body_pos"].at[tgt, 0:2].set(params["target"])
        return {"body_pos": pos}

    return Task(
        name="reacher_vision",
        xml=xml,
        T=50,
        substeps=5,
        qpos0=np.zeros(2),
        qvel0=np.zeros(2),
        splits={
            "labeled": {"target": np.array(VISION_LABELED)},
            "unlabeled": {"target": np.array(VISION_UNLABELED)},
            "test": {"target": np.array(VISION_TEST)},
            "original_demos": {"target": np.array(VISION_ORIGINAL_DEMOS)},
        },
        param_bounds={"target": (-0.21, 0.21)},
        param_fields=param_fields,
        features=reacher_features,
        cost=vision_cost,
        success_fn=reach_success,
        varying="target",
        plot_value=lambda p: np.arctan2(np.asarray(p["target"])[:, 1], np.asarray(p["target"])[:, 0]),
        image_shape=IMAGE_SHAPE,
        obs_fn=vision_obs,
        exact_limits=tuned,
        fixed_dims=FIXED_DIMS,
        description="2-link reacher; varying target position, seen only in a 64x80 RGB image of t=0",
    )
