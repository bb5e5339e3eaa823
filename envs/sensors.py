"""Depth camera and planar lidar: exact 2.5-D ray casting (default) or ``jax.vmap(mjx.ray)``.

Two implementations of the same sensors, chosen by the env override ``sensors``:

- ``"planar"`` (default; the exact 2.5-D path, named by a bare word so that
  ``--set env.sensors=planar`` parses): the walls are vertical boxes on a flat floor and both
  sensors are level, so each image column is one 2-D ray against the wall rectangles (a face test in
  each box's frame, vectorised over rays x walls x faces); every pixel of the column then hits
  the nearest wall at the column's ray parameter if its height there lies in [0, wall top],
  else the floor (rays below the horizon), else nothing. The lidar is the same 2-D test.
  ``planar_scene`` checks the model against these assumptions and refuses any other world.
- ``"mjx"``: ``vmap(mjx.ray)`` over every pixel / beam, for any model; it is the reference the
  2.5-D path is tested against (and both against CPU ``mujoco.mj_ray``).

Both return the same values: same planar-depth convention, same clipping, same geoms seen
(floor + walls for the camera, walls for the lidar, never the robot; parked wall slots are
below the floor, so neither path ever sees them).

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

SENSORS = ("planar", "mjx")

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
    # mjx's plane test masks hits outside the plane's rectangle with `all(size <= 0 | ...)`; for
    # the infinite floor that mask is constant True, and XLA then constant-folds a batch-sized
    # pred[N, R, 1] reduce at compile time (seconds at N in the thousands). Hiding the sizes
    # behind a barrier keeps that mask a (cheap) runtime op.
    m = m.replace(geom_size=jax.lax.optimization_barrier(m.geom_size))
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


# --- exact 2.5-D path ------------------------------------------------------------------------

@dataclass(frozen=True)
class PlanarScene:
    """What the 2.5-D sensors need from the model (checked by ``planar_scene``).

    half_sizes: [K, 2] half length and half thickness (m) of wall slot k's box (the model's,
    which the physics and ``mjx.ray`` use; a wall row's own length only says if it is used).
    wall_top: height (m) of the walls' top faces (their bottoms are on the floor, z = 0).
    camera_height, lidar_height: sensor heights above the floor (m).
    columns: [W, 2] robot-frame horizontal part of each image column's ray direction (the part
    along the optical axis is 1, so ray parameters are planar depths).
    slopes: [H] vertical part of each image row's ray direction (height gained per unit of
    ray parameter; negative below the horizon).
    """

    half_sizes: np.ndarray
    wall_top: float
    camera_height: float
    lidar_height: float
    columns: np.ndarray
    slopes: np.ndarray


def _fail(reason: str):
    raise ValueError(f"not a 2.5-D world: {reason}")


def planar_scene(m: mujoco.MjModel, cam: Camera, camera_name: str = "depth",
                 lidar_height: float = robot.LIDAR_HEIGHT, tol: float = 1e-6) -> PlanarScene:
    """Check that ``m`` meets the 2.5-D assumptions and return its ``PlanarScene``.

    Assumptions (ValueError "not a 2.5-D world: ..." naming the first one broken): the robot
    body moves in the plane (slide x, slide y, hinge z, no offset); the camera rides on it,
    level (its image y axis is world up), between the floor and the wall top; every geom a
    sensor can see is either the one infinite upward floor plane at z = 0 or a visible
    axis-aligned box on wall slot k's mocap body whose half height is half the wall height
    (``robot.walls_to_mocap`` stands it on the floor); the robot's geoms are in no sensor group.
    """
    seen = np.array([DEPTH_GROUPS[g] or LIDAR_GROUPS[g] if g < _N_GROUPS else 0
                     for g in m.geom_group], bool)
    body = m.body("robot")
    if m.body_parentid[body.id] != 0 or np.abs(body.pos).max() > tol \
            or np.abs(body.quat - [1, 0, 0, 0]).max() > tol:
        _fail("the robot body is not at the world origin")
    axes = [(int(m.jnt_type[j]), tuple(np.round(m.jnt_axis[j], 9)))
            for j in range(m.njnt) if m.jnt_bodyid[j] == body.id]
    planar = [(int(mujoco.mjtJoint.mjJNT_SLIDE), (1.0, 0.0, 0.0)),
              (int(mujoco.mjtJoint.mjJNT_SLIDE), (0.0, 1.0, 0.0)),
              (int(mujoco.mjtJoint.mjJNT_HINGE), (0.0, 0.0, 1.0))]
    if axes != planar or np.abs(m.jnt_pos[m.jnt_bodyid == body.id]).max() > tol:
        _fail("the robot's joints are not slide x, slide y, hinge z at its origin")
    cam_id = m.camera(camera_name).id
    if m.cam_bodyid[cam_id] != body.id:
        _fail(f"camera {camera_name!r} is not on the robot body")
    if np.abs(cam.rot[2] - [0.0, 1.0, 0.0]).max() > tol:
        _fail(f"camera {camera_name!r} is not level (its image y axis must be world up)")
    floors, walls = [], []
    for g in np.nonzero(seen)[0]:
        if m.geom_bodyid[g] == body.id:
            _fail(f"robot geom {g} is in a sensor group")
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            floors.append(g)
        else:
            walls.append(g)
    if len(floors) != 1:
        _fail(f"{len(floors)} floor planes seen by the sensors, expected 1")
    f = floors[0]
    if m.geom_bodyid[f] != 0 or np.abs(m.geom_pos[f]).max() > tol \
            or np.abs(m.geom_quat[f] - [1, 0, 0, 0]).max() > tol or (m.geom_size[f, :2] > 0).any():
        _fail("the floor is not the infinite plane z = 0 facing up")
    if m.geom_group[f] != robot.GROUP_FLOOR:
        _fail("the floor plane is not in the floor group")
    wall_top = robot.WALL_HEIGHT
    sizes = []
    for k, g in enumerate(walls):
        b = m.geom_bodyid[g]
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX:
            _fail(f"geom {g} seen by the sensors is not a box")
        if m.body_mocapid[b] != k or m.geom_group[g] != robot.GROUP_WALL:
            _fail(f"geom {g} is not wall slot {k}'s box on mocap body {k}")
        if np.abs(m.geom_pos[g]).max() > tol or np.abs(m.geom_quat[g] - [1, 0, 0, 0]).max() > tol:
            _fail(f"wall box {g} is offset or rotated in its body")
        if abs(m.geom_size[g, 2] - wall_top / 2) > tol:
            _fail(f"wall box {g} is not {wall_top} m high")
        mat = m.geom_matid[g]
        alpha = m.mat_rgba[mat, 3] if mat >= 0 else m.geom_rgba[g, 3]
        if alpha == 0:  # mjx.ray skips invisible geoms
            _fail(f"wall box {g} is invisible")
        sizes.append(m.geom_size[g, :2])
    if len(walls) != m.nmocap:
        _fail(f"{m.nmocap} mocap bodies but {len(walls)} wall boxes")
    for name, height in (("camera", float(cam.pos[2])), ("lidar", float(lidar_height))):
        if not 0.0 < height < wall_top:
            _fail(f"the {name} height {height} m is not between the floor and the wall top")
    grid = cam.dirs.reshape(cam.height, cam.width, 3) @ cam.rot.T  # robot frame
    return PlanarScene(
        half_sizes=np.asarray(sizes, np.float32).reshape(-1, 2), wall_top=wall_top,
        camera_height=float(cam.pos[2]), lidar_height=float(lidar_height),
        columns=grid[0, :, :2].astype(np.float32), slopes=grid[:, 0, 2].astype(np.float32))


def _safe_div(num, den):
    """num / den with den = 0 replaced by a tiny number, as mjx.ray does (so a ray parallel to
    a face gets a huge, never-valid parameter for it rather than inf/nan)."""
    return num / (den + mujoco.mjMINVAL * (den == 0))


def wall_hits(scene: PlanarScene, walls, origin, dirs):
    """2-D ray parameter of the nearest wall face each ray meets (inf where none).

    walls: [K, 5] rows (x, y, yaw, length, thickness); a row with length <= 0 is unused.
    origin: [2] world (x, y), metres. dirs: [R, 2] world directions (any length; the parameter
    is in units of the direction). Returns [R]. Each box side is tested as a face (hit point
    within the face, parameter >= 0), as mjx.ray's box test does. Vectorised over R x K x 4.
    """
    c, s = jnp.cos(walls[:, 2]), jnp.sin(walls[:, 2])  # [K]
    dx, dy = origin[0] - walls[:, 0], origin[1] - walls[:, 1]
    px, py = c * dx + s * dy, -s * dx + c * dy  # origin in each box frame, [K]
    vx = c * dirs[:, :1] + s * dirs[:, 1:]  # [R, K]
    vy = -s * dirs[:, :1] + c * dirs[:, 1:]
    a, b = jnp.asarray(scene.half_sizes[:, 0]), jnp.asarray(scene.half_sizes[:, 1])
    tx = jnp.stack([_safe_div(a - px, vx), -_safe_div(a + px, vx)], -1)  # x = +-a faces
    ty = jnp.stack([_safe_div(b - py, vy), -_safe_div(b + py, vy)], -1)  # y = +-b faces
    ok_x = (jnp.abs(py[:, None] + tx * vy[..., None]) <= b[:, None]) & (tx >= 0)
    ok_y = (jnp.abs(px[:, None] + ty * vx[..., None]) <= a[:, None]) & (ty >= 0)
    t = jnp.concatenate([jnp.where(ok_x, tx, jnp.inf), jnp.where(ok_y, ty, jnp.inf)], -1)
    t = jnp.where((walls[:, 3] > 0)[:, None], t, jnp.inf)  # [R, K, 4]
    return jnp.min(t, axis=(1, 2))


def _yaw2(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def depth_planar(scene: PlanarScene, walls, pose, cam: Camera):
    """Planar depth image [H, W] in metres by the 2.5-D test; no hit or outside [near, far]
    -> far (as ``depth``). walls: [K, 5]; pose: [3] robot (x, y, yaw)."""
    r = _yaw2(pose[2])
    origin = pose[:2] + r @ jnp.asarray(cam.pos[:2])
    t_wall = wall_hits(scene, walls, origin, jnp.asarray(scene.columns) @ r.T)  # [W]
    slope = jnp.asarray(scene.slopes)[:, None]  # [H, 1]
    z = scene.camera_height + t_wall[None, :] * slope  # height where each pixel meets the wall
    on_wall = (z >= 0) & (z <= scene.wall_top)
    t_floor = jnp.where(slope < 0, scene.camera_height / -jnp.minimum(slope, -1e-30), jnp.inf)
    t = jnp.minimum(jnp.where(on_wall, t_wall[None, :], jnp.inf), t_floor)  # [H, W]
    return jnp.where((t >= cam.near) & (t <= cam.far), t, cam.far)


def lidar_planar(scene: PlanarScene, walls, pose, angles: np.ndarray, max_range: float):
    """Horizontal ranges [n_beams] (metres) by the 2.5-D test, as ``lidar``: walls only, no hit
    or beyond max_range -> max_range."""
    bearing = pose[2] + jnp.asarray(angles)
    dirs = jnp.stack([jnp.cos(bearing), jnp.sin(bearing)], axis=-1)
    t = wall_hits(scene, walls, pose[:2], dirs)
    return jnp.where(t > max_range, max_range, t)
