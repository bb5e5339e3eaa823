"""Depth camera and planar lidar by ``jax.vmap(mjx.ray)``.

Both sensors take their pose from the robot pose (x, y, yaw) and the mount fixed in the MJCF,
not from ``mjx.Data`` body poses (which ``mjx.step`` leaves at the start of its substep); the
wall geoms' poses in ``Data`` are exact because walls do not move within an episode.

Camera convention (MuJoCo's): the camera looks along its -z axis, +y is up, +x is right; image
row 0 is the top. Each pixel's ray passes through the pixel centre with direction
(x_ndc tan(fov/2), y_ndc tan(fov/2), -1) in the camera frame. Because that direction has unit
component along the optical axis, the ray parameter returned by ``mjx.ray`` *is* the planar
depth (distance along the optical axis), with no normalisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import robot

# mjx.ray group masks (Python constants): the camera sees floor and walls, the lidar only walls
# (it is horizontal), neither sees the robot itself.
_N_GROUPS = 6
DEPTH_GROUPS = tuple(int(g in (robot.GROUP_FLOOR, robot.GROUP_WALL)) for g in range(_N_GROUPS))
LIDAR_GROUPS = tuple(int(g == robot.GROUP_WALL) for g in range(_N_GROUPS))


@dataclass(frozen=True)
class Camera:
    """Static camera parameters.

    pos: [3] camera position in the robot frame, metres.
    rot: [3, 3] camera-to-robot rotation (columns = camera x, y, z axes in the robot frame).
    dirs: [H*W, 3] ray directions in the camera frame (z component -1), row-major from the top.
    height, width: pixels. near, far: clip distances, metres (planar depth).
    """

    pos: np.ndarray
    rot: np.ndarray
    dirs: np.ndarray
    height: int
    width: int
    near: float
    far: float


def pixel_directions(height: int, width: int, fovy_deg: float) -> np.ndarray:
    """Camera-frame ray directions [H*W, 3] through pixel centres, z = -1 (square pixels)."""
    t = math.tan(math.radians(fovy_deg) / 2)
    aspect = width / height
    cols = ((np.arange(width) + 0.5) / width * 2 - 1) * t * aspect
    rows = (1 - (np.arange(height) + 0.5) / height * 2) * t
    x, y = np.meshgrid(cols, rows)  # [H, W], row 0 at the top (largest y)
    return np.stack([x, y, -np.ones_like(x)], axis=-1).reshape(-1, 3).astype(np.float32)


def camera_from_model(m: mujoco.MjModel, name: str, resolution: int, near: float,
                      far: float) -> Camera:
    """Read camera ``name``'s mount and vertical field of view from the compiled model."""
    cam = m.camera(name)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, cam.quat)
    return Camera(
        pos=np.asarray(cam.pos, np.float32),
        rot=rot.reshape(3, 3).astype(np.float32),
        dirs=pixel_directions(resolution, resolution, float(cam.fovy[0])),
        height=resolution,
        width=resolution,
        near=near,
        far=far,
    )


def _yaw_matrix(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]),
                      jnp.stack([zero, zero, one])])


def camera_pose(pose, cam: Camera):
    """World camera position [3] and rotation [3, 3] for robot pose [3] (x, y, yaw)."""
    r_body = _yaw_matrix(pose[2])
    origin = jnp.array([pose[0], pose[1], 0.0]) + r_body @ jnp.asarray(cam.pos)
    return origin, r_body @ jnp.asarray(cam.rot)


def _cast(m: mjx.Model, d: mjx.Data, origin, dirs, groups):
    """Ray parameters [R] (-1 where nothing is hit) from one origin along dirs [R, 3]."""
    dist, _ = jax.vmap(lambda v: mjx.ray(m, d, origin, v, geomgroup=groups))(dirs)
    return dist


def depth(m: mjx.Model, d: mjx.Data, pose, cam: Camera):
    """Planar depth image [H, W] in metres; no hit or outside [near, far] -> far."""
    origin, rot = camera_pose(pose, cam)
    dirs = jnp.asarray(cam.dirs) @ rot.T
    t = _cast(m, d, origin, dirs, DEPTH_GROUPS)
    valid = (t >= cam.near) & (t <= cam.far)
    return jnp.where(valid, t, cam.far).reshape(cam.height, cam.width)


def lidar_angles(n_beams: int, fov_deg: float = 270.0) -> np.ndarray:
    """Beam bearings [n_beams] in the robot frame (rad), evenly from -fov/2 to +fov/2."""
    half = math.radians(fov_deg) / 2
    return np.linspace(-half, half, n_beams).astype(np.float32)


def lidar(m: mjx.Model, d: mjx.Data, pose, angles: np.ndarray, max_range: float):
    """Horizontal ranges [n_beams] (metres) from the robot centre at LIDAR_HEIGHT, walls only;
    no hit or beyond max_range -> max_range."""
    origin = jnp.array([pose[0], pose[1], robot.LIDAR_HEIGHT])
    bearing = pose[2] + jnp.asarray(angles)
    dirs = jnp.stack([jnp.cos(bearing), jnp.sin(bearing), jnp.zeros_like(bearing)], axis=-1)
    t = _cast(m, d, origin, dirs, LIDAR_GROUPS)
    return jnp.where((t < 0) | (t > max_range), max_range, t)
