"""TurtleBot 2 / Kobuki-like robot: MJCF generated in code, and differential-drive kinematics.

The base is planar (slide x, slide y, hinge yaw) and driven by three velocity actuators whose
targets come from the wheel speeds, so a command (v, omega) goes command -> wheel speeds ->
body twist -> world-frame joint velocities -> ``mjx.step``. Walls are mocap bodies (their pose
lives in ``mjx.Data``), so one model serves every layout of a world with ``num_walls`` boxes.

Why these choices (MJX constraints):
- the chassis collision geom is a sphere: MJX has no cylinder-box collision;
- only robot-wall pairs collide (contype/conaffinity), frictionless (condim 1), no gravity:
  the floor never enters the contact solver;
- Euler integration with actuator gains kv = inertia / timestep is dead-beat: each substep
  reaches the commanded joint velocity exactly in free space, so few substeps suffice;
- warm-start is disabled, so the physics state is fully (qpos, qvel, mocap): the env state
  stores only those, not a whole ``mjx.Data``.
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np

# Kobuki geometry (metres) and a plausible mass/inertia (kg, kg m^2; a 0.18 m disc of 2.4 kg).
CHASSIS_RADIUS = 0.18
WHEEL_SEPARATION = 0.23
WHEEL_RADIUS = 0.035
MASS = 2.4
INERTIA_Z = 0.5 * MASS * CHASSIS_RADIUS**2
MAX_WHEEL_SPEED = 20.0  # rad/s (0.7 m/s at the rim, the Kobuki's top speed)

# Sensor mounts in the robot frame (metres).
CAMERA_POS = (0.10, 0.0, 0.30)
LIDAR_HEIGHT = 0.20
WALL_HEIGHT = 1.0

# Geom groups: rays select what they can see by group (Python constants, as mjx.ray needs).
GROUP_FLOOR, GROUP_WALL, GROUP_ROBOT = 0, 1, 2

# Where unused wall slots are parked: far below the floor, out of every ray and contact.
PARK_Z = -100.0


def _wall_bodies(slot_sizes: np.ndarray) -> str:
    """MJCF for one mocap body per wall slot; slot_sizes [K, 2] = (length, thickness) metres."""
    bodies = []
    for k, (length, thickness) in enumerate(slot_sizes):
        half = f"{length / 2:.6g} {thickness / 2:.6g} {WALL_HEIGHT / 2:.6g}"
        bodies.append(
            f'<body name="wall{k}" mocap="true" pos="0 0 {PARK_Z}">'
            f'<geom name="wall{k}" type="box" size="{half}" material="wall" group="{GROUP_WALL}" '
            f'contype="0" conaffinity="1" condim="1"/></body>'
        )
    return "\n    ".join(bodies)


def mjcf(slot_sizes: np.ndarray, timestep: float, name: str = "kobuki") -> str:
    """The MJCF of the robot in a world of len(slot_sizes) wall boxes.

    slot_sizes: [K, 2] (length, thickness) of each wall slot, metres (height is WALL_HEIGHT).
    timestep: physics substep, seconds (sets the dead-beat actuator gains).
    """
    kv_lin = MASS / timestep
    kv_yaw = INERTIA_Z / timestep
    cx, cy, cz = CAMERA_POS
    r = CHASSIS_RADIUS
    return f"""
<mujoco model="{name}">
  <compiler angle="radian"/>
  <option timestep="{timestep}" integrator="Euler" solver="Newton" iterations="2"
          ls_iterations="4" cone="pyramidal">
    <flag gravity="disable" warmstart="disable" equality="disable" frictionloss="disable"
          limit="disable" spring="disable" damper="disable" sensor="disable"/>
  </option>
  <asset>
    <material name="floor" rgba="0.55 0.55 0.5 1"/>
    <material name="wall" rgba="0.8 0.75 0.65 1"/>
    <material name="robot" rgba="0.15 0.15 0.15 1"/>
  </asset>
  <worldbody>
    <light pos="0 0 6" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 1" material="floor" group="{GROUP_FLOOR}"
          contype="0" conaffinity="0"/>
    <body name="robot">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 {r}" mass="{MASS}"
                diaginertia="{INERTIA_Z / 2} {INERTIA_Z / 2} {INERTIA_Z}"/>
      <geom name="chassis" type="sphere" size="{r}" pos="0 0 {r}" material="robot"
            group="{GROUP_ROBOT}" contype="1" conaffinity="0" condim="1"/>
      <camera name="depth" pos="{cx} {cy} {cz}" xyaxes="0 -1 0 0 0 1" fovy="60"/>
    </body>
    {_wall_bodies(slot_sizes)}
  </worldbody>
  <actuator>
    <velocity name="vx" joint="x" kv="{kv_lin:.6g}"/>
    <velocity name="vy" joint="y" kv="{kv_lin:.6g}"/>
    <velocity name="wz" joint="yaw" kv="{kv_yaw:.6g}"/>
  </actuator>
</mujoco>
"""


def build_model(slot_sizes: np.ndarray, timestep: float, name: str = "kobuki") -> mujoco.MjModel:
    """Compile the MJCF of :func:`mjcf` into a ``mujoco.MjModel``."""
    return mujoco.MjModel.from_xml_string(mjcf(np.asarray(slot_sizes, float), timestep, name))


def wheel_speeds(v, omega):
    """Differential-drive inverse kinematics: (v m/s, omega rad/s) -> (left, right) wheel rad/s."""
    half = 0.5 * WHEEL_SEPARATION
    return (v - omega * half) / WHEEL_RADIUS, (v + omega * half) / WHEEL_RADIUS


def body_twist(w_left, w_right):
    """Differential-drive forward kinematics: wheel rad/s -> (v m/s, omega rad/s)."""
    v = WHEEL_RADIUS * (w_right + w_left) / 2
    omega = WHEEL_RADIUS * (w_right - w_left) / WHEEL_SEPARATION
    return v, omega


def command_to_twist(v, omega):
    """The twist the base actually executes for a command: through wheel speeds, saturated."""
    w_left, w_right = wheel_speeds(v, omega)
    w_left = jnp.clip(w_left, -MAX_WHEEL_SPEED, MAX_WHEEL_SPEED)
    w_right = jnp.clip(w_right, -MAX_WHEEL_SPEED, MAX_WHEEL_SPEED)
    return body_twist(w_left, w_right)


def joint_velocity_targets(yaw, v, omega):
    """Velocity-actuator targets [3] (world vx, vy m/s; yaw rate rad/s) for a body twist."""
    return jnp.stack([v * jnp.cos(yaw), v * jnp.sin(yaw), omega])


def walls_to_mocap(walls):
    """Mocap pose of each wall slot from wall rows [K, 5] (x, y, yaw, length, thickness).

    Returns (mocap_pos [K, 3], mocap_quat [K, 4] wxyz). A slot with length <= 0 is unused and
    parked below the floor (its box size is fixed in the model).
    """
    x, y, yaw, length = walls[:, 0], walls[:, 1], walls[:, 2], walls[:, 3]
    used = length > 0
    z = jnp.where(used, WALL_HEIGHT / 2, PARK_Z)
    pos = jnp.stack([jnp.where(used, x, 0.0), jnp.where(used, y, 0.0), z], axis=-1)
    zeros = jnp.zeros_like(yaw)
    quat = jnp.stack([jnp.cos(yaw / 2), zeros, zeros, jnp.sin(yaw / 2)], axis=-1)
    return pos, quat
