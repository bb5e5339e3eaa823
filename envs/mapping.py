"""Occupancy-grid mapping from a planar lidar at an odometry-estimated pose, in pure JAX.

One env's map is a :class:`MapState` pytree: a log-odds grid over the world's extent (int8 in
quanta of ``log_odds_step``; 0 = never observed) and the pose estimate obtained by integrating
noisy odometry. The ground-truth occupancy used by the metrics is rasterised from the walls
(:func:`rasterize_walls`) and passed in. Every function works on one env and is jit/vmap-able;
batches come from ``jax.vmap``. Shapes are static (set by :class:`MapConfig`). The statistics
(entropy, explored fraction, accuracy) are ``envs.map_stats``, re-exported here;
``envs.mapper.Mapper`` adapts all this to the env's mapping hook.

Grid convention (matches ``foxglove.Grid``): cell ``[i, j]`` (row i, column j) covers
``x in [xmin + j c, xmin + (j+1) c)``, ``y in [ymin + i c, ymin + (i+1) c)``; rows go along +y.

Inverse sensor model, evaluated densely over all cells (no loop and no scatter per sample): each
cell is assigned the lidar beam nearest to it in bearing; the cell is *free* when that beam's ray
passes through the cell square before the measured range (less ``free_margin``), and each beam
with a return marks the cell containing its end point *occupied* (a scatter of ``n_beams``
indices; occupied wins over free within one scan). Beams without a return (range >= max range,
or a negative / non-finite value) only mark free space up to the max range. A cell receives at
most one update per scan however many beams cross it, so nearby cells are not over-counted.

Only cells within the max range (plus a cell) of the sensor can change, so with
``MapConfig.update = "window"`` (the default) the model is evaluated on a fixed-shape window
around the sensor (``lax.dynamic_slice`` / ``dynamic_update_slice``; :func:`scan_window`), which
gives exactly the grid of the full evaluation (``update = "full"``) because each cell's new
value is computed from the same inputs by the same operations either way.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from envs import worlds
from envs.map_config import MapConfig, MapState, grid_shape, make_config
from envs.map_stats import (
    cell_entropy_bits,
    entropy_change,
    entropy_from_sum,
    entropy_sum,
    explored_fraction,
    log_odds,
    map_accuracy,
    map_entropy,
    metrics,
    observed,
    occupancy_probability,
    pose_error,
)

__all__ = [
    "MapConfig",
    "MapState",
    "make_config",
    "grid_shape",
    "cell_centers",
    "rasterize_walls",
    "reachable_free",
    "init",
    "reset",
    "integrate_odometry",
    "scan_update",
    "update",
    "cell_entropy_bits",
    "map_entropy",
    "explored_fraction",
    "map_accuracy",
    "pose_error",
    "metrics",
    "occupancy_probability",
    "log_odds",
    "observed",
    "scan_window",
    "window_origin",
    "update_window",
    "entropy_sum",
    "entropy_change",
    "entropy_from_sum",
]

_TOUCH = 1e-4  # metres of overlap below which a cell merely touches a wall


def cell_centers(cfg: MapConfig) -> tuple[np.ndarray, np.ndarray]:
    """Cell-centre coordinates: xs [W] and ys [H], metres (numpy constants)."""
    rows, cols = cfg.shape
    xmin, _, ymin, _ = cfg.extent
    xs = xmin + (np.arange(cols) + 0.5) * cfg.cell_size
    ys = ymin + (np.arange(rows) + 0.5) * cfg.cell_size
    return xs.astype(np.float32), ys.astype(np.float32)


def rasterize_walls(walls, cfg: MapConfig) -> jax.Array:
    """Ground-truth occupancy [H, W] bool: cells whose square overlaps any wall rectangle.

    walls: [K, 5] (x, y, yaw, length, thickness), world frame. Rows with length or thickness
    <= 0 are ignored (padding). Overlap is decided exactly by the separating-axis test on the
    four edge normals (the grid axes and the wall's own axes); squares that only touch a wall
    (penetration below 0.1 mm, e.g. a wall surface on a cell boundary) count as free.
    """
    walls = jnp.asarray(walls, jnp.float32).reshape(-1, 5)
    xs, ys = cell_centers(cfg)
    h = 0.5 * cfg.cell_size

    def one(wall):
        wx, wy, yaw, length, thick = wall
        c, s = jnp.abs(jnp.cos(yaw)), jnp.abs(jnp.sin(yaw))
        dx = xs[None, :] - wx
        dy = ys[:, None] - wy
        along = dx * jnp.cos(yaw) + dy * jnp.sin(yaw)
        across = -dx * jnp.sin(yaw) + dy * jnp.cos(yaw)
        cell_on_wall_axes = h * (c + s)  # half-extent of the cell square on either wall axis
        wall_on_x = 0.5 * length * c + 0.5 * thick * s
        wall_on_y = 0.5 * length * s + 0.5 * thick * c
        overlap = (
            (jnp.abs(along) < 0.5 * length + cell_on_wall_axes - _TOUCH)
            & (jnp.abs(across) < 0.5 * thick + cell_on_wall_axes - _TOUCH)
            & (jnp.abs(dx) < h + wall_on_x - _TOUCH)
            & (jnp.abs(dy) < h + wall_on_y - _TOUCH)
        )
        return overlap & (length > 0) & (thick > 0)

    return jnp.any(jax.vmap(one)(walls), axis=0)


def reachable_free(truth, cfg: MapConfig, start) -> np.ndarray:
    """Free cells [H, W] bool 4-connected to the cell of ``start`` (x, y) through free cells
    (numpy, host side): the part of a fixed world the robot can explore. ``truth``: [H, W]."""
    free = ~np.asarray(truth, bool)
    rows, cols = free.shape
    xmin, _, ymin, _ = cfg.extent
    i = int(np.clip((start[1] - ymin) // cfg.cell_size, 0, rows - 1))
    j = int(np.clip((start[0] - xmin) // cfg.cell_size, 0, cols - 1))
    if not free[i, j]:
        raise ValueError(f"start {tuple(start)} lies in an occupied map cell")
    return worlds.flood_fill(free, (i, j))


def init(cfg: MapConfig, pose) -> MapState:
    """An empty map (all unknown) with the pose estimate set to the known start ``pose`` [3]."""
    pose = jnp.asarray(pose, jnp.float32)
    rows, cols = cfg.shape
    return MapState(grid=jnp.zeros(cfg.shape, jnp.int8), pose_est=pose, odom_pose=pose,
                    entropy=jnp.float32(1.0),
                    entropy_sum=jnp.int32(rows * cols * 2**cfg.entropy_bits))


def reset(cfg: MapConfig, pose, ranges) -> MapState:
    """:func:`init` followed by the first scan ``ranges`` [n_beams] taken at ``pose``."""
    state = init(cfg, pose)
    grid = scan_update(cfg, state.grid, state.pose_est, ranges)
    total = entropy_sum(cfg, grid)
    return state._replace(grid=grid, entropy=entropy_from_sum(cfg, total), entropy_sum=total)


def _wrap(a):
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


def integrate_odometry(key, pose_est, odom_prev, odom_now, noise: float):
    """Dead-reckon ``pose_est`` [3] by the odometer's increment from ``odom_prev`` to ``odom_now``.

    The increment is taken in the odometer's own frame (forward, left, turn) and corrupted by
    independent Gaussians whose std is proportional to the motion (a standard odometry model):
    forward/left get ``noise * |translation|``, the turn gets ``noise * (|turn| + |translation|)``
    (metres, rad). ``noise`` = 0 reproduces the odometer exactly; no motion adds no error.
    Returns the new estimate [3] (yaw wrapped to [-pi, pi)).
    """
    d = odom_now[:2] - odom_prev[:2]
    c, s = jnp.cos(odom_prev[2]), jnp.sin(odom_prev[2])
    fwd = c * d[0] + s * d[1]
    left = -s * d[0] + c * d[1]
    turn = _wrap(odom_now[2] - odom_prev[2])
    trans = jnp.hypot(fwd, left)
    n = jax.random.normal(key, (3,), jnp.float32)
    fwd = fwd + noise * trans * n[0]
    left = left + noise * trans * n[1]
    turn = turn + noise * (jnp.abs(turn) + trans) * n[2]
    ce, se = jnp.cos(pose_est[2]), jnp.sin(pose_est[2])
    return jnp.stack([
        pose_est[0] + ce * fwd - se * left,
        pose_est[1] + se * fwd + ce * left,
        _wrap(pose_est[2] + turn),
    ])


def _fast_atan2(y, x):
    """atan2 to within 3e-4 rad by a minimax polynomial on [0, 1] and octant folding.

    The bearing picks the nearest beam (beam steps are ~0.05 rad) and the offset from it; 3e-4
    rad moves a cell's across-beam distance by < 3 mm at 8 m. The exact atan2 was the most
    expensive op of the dense update on CPU.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    a = jnp.minimum(ax, ay) / jnp.maximum(jnp.maximum(ax, ay), 1e-30)
    s = a * a
    r = a + a * s * (-0.327622764 + s * (0.15931422 - 0.0464964749 * s))
    r = jnp.where(ay > ax, 0.5 * math.pi - r, r)
    r = jnp.where(x < 0, math.pi - r, r)
    return jnp.where(y < 0, -r, r)


def _nearest_beam(cfg: MapConfig, bearing):
    """For each ``bearing`` (robot frame, any real angle): the index k of the beam nearest in
    bearing (int32) and the offset bearing - angle_k wrapped to [-pi, pi) (rad)."""
    angles = cfg.lidar_angles
    n = len(angles)
    step = (angles[-1] - angles[0]) / (n - 1)
    period = 2 * math.pi / step  # beam steps per full turn
    u = jnp.mod(bearing - angles[0], 2 * math.pi) / step  # in [0, period)
    k = jnp.minimum(jnp.round(u), n - 1)
    # Past the middle of the blind gap behind the robot, beam 0 is nearer than beam n-1.
    k = jnp.where(u > 0.5 * (n - 1 + period), 0.0, k)
    offset = (u - k) * step
    offset = jnp.where(offset > math.pi, offset - 2 * math.pi, offset)
    return k.astype(jnp.int32), offset


def _sensor_xy(cfg: MapConfig, pose):
    """World (x, y) of the lidar for robot ``pose`` [3]."""
    x, y, yaw = pose[0], pose[1], pose[2]
    ox, oy = cfg.sensor_offset
    return x + jnp.cos(yaw) * ox - jnp.sin(yaw) * oy, y + jnp.sin(yaw) * ox + jnp.cos(yaw) * oy


def _fuse(cfg: MapConfig, cells, xs, ys, sx, sy, yaw, ranges, row0=0, col0=0):
    """Fuse a scan into ``cells`` [h, w] int8: the grid's rows row0.. and columns col0.., whose
    centres are ys [h] and xs [w]; (sx, sy) the sensor, yaw the robot's heading. Each cell's
    value depends only on its own centre and stored value, so any block of the grid gives the
    same values as the whole grid gives there."""
    rows, cols = cells.shape
    hit = (ranges > 0) & (ranges < cfg.max_range)  # NaN compares False: no return
    free_to = jnp.where(hit, ranges - cfg.margin, cfg.max_range)

    # Free space: each cell against its nearest-bearing beam k, by the cell centre's offset
    # d from that beam in bearing: across = r sin d, along = r cos d. The cell is crossed when
    # |across| is within the cell square's half-width seen across the ray. (|d| <= half a beam
    # step, except in the blind sector where the width test fails anyway.) Working in bearing
    # offsets needs one gather per cell (the range), not four.
    dx = xs[None, :] - sx
    dy = ys[:, None] - sy
    r = jnp.sqrt(dx * dx + dy * dy)
    k, d = _nearest_beam(cfg, _fast_atan2(dy, dx) - yaw)
    d2 = d * d
    sin_d = d * (1 - d2 / 6 * (1 - d2 / 20))  # Taylor, < 1e-4 abs error for |d| <= pi/4
    cos_d = 1 - d2 / 2 * (1 - d2 / 12)
    half_width = 0.5 * cfg.cell_size * (jnp.abs(dx) + jnp.abs(dy)) / jnp.maximum(r, 1e-6)
    free = (r * jnp.abs(sin_d) <= half_width) & (r * cos_d <= free_to[k])

    # Occupied: the cell holding each return, looked up just inside the surface.
    end = ranges + cfg.push
    beam_yaw = yaw + jnp.asarray(cfg.lidar_angles, jnp.float32)
    bc, bs = jnp.cos(beam_yaw), jnp.sin(beam_yaw)
    xmin, _, ymin, _ = cfg.extent
    col = jnp.floor((sx + end * bc - xmin) / cfg.cell_size).astype(jnp.int32) - col0
    row = jnp.floor((sy + end * bs - ymin) / cfg.cell_size).astype(jnp.int32) - row0
    inside = hit & (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
    flat = jnp.where(inside, row * cols + col, rows * cols)  # out of range -> dropped
    occ = jnp.zeros(rows * cols, bool).at[flat].set(True, mode="drop").reshape(rows, cols)

    q_occ, q_free = cfg.quanta(cfg.l_occ), cfg.quanta(cfg.l_free)
    delta = jnp.where(occ, q_occ, jnp.where(free, q_free, 0)).astype(jnp.int16)
    new = jnp.clip(cells.astype(jnp.int16) + delta, cfg.quanta(cfg.l_min), cfg.quanta(cfg.l_max))
    new = jnp.where((new == 0) & (delta != 0), jnp.sign(delta), new)
    return new.astype(jnp.int8)


def window_origin(cfg: MapConfig, pose):
    """(row0, col0) int32: the first cell of the :attr:`MapConfig.window_shape` window of a
    scan at robot ``pose`` [3]: centred on the sensor's cell, shifted to lie inside the grid
    (so near an edge it still holds every grid cell within the window radius)."""
    rows, cols = cfg.shape
    wh, ww = cfg.window_shape
    sx, sy = _sensor_xy(cfg, pose)
    xmin, _, ymin, _ = cfg.extent
    h = cfg.window_radius

    def first(s, lo, n, w):  # clipped as floats first, so a far-off pose cannot overflow int32
        return jnp.clip(jnp.floor((s - lo) / cfg.cell_size) - h, 0, n - w).astype(jnp.int32)

    return first(sy, ymin, rows, wh), first(sx, xmin, cols, ww)


def scan_window(cfg: MapConfig, grid, pose, ranges):
    """Fuse one scan into the window around the sensor only (see :attr:`MapConfig.window_radius`
    for why no cell outside it can change). grid [H, W] int8, pose [3], ranges [n_beams] m.

    Returns (new grid [H, W], (row0, col0) the window's first cell, the window's cells before
    [h, w] and after [h, w]), so that statistics can be kept by increments. When the window
    spans the grid, it is the whole grid with origin (0, 0) and no slicing.
    """
    ranges = jnp.asarray(ranges, jnp.float32)
    xs, ys = cell_centers(cfg)
    sx, sy = _sensor_xy(cfg, pose)
    if cfg.window_shape == cfg.shape:
        new = _fuse(cfg, grid, xs, ys, sx, sy, pose[2], ranges)
        return new, (0, 0), grid, new
    row0, col0 = window_origin(cfg, pose)
    wh, ww = cfg.window_shape
    old = jax.lax.dynamic_slice(grid, (row0, col0), (wh, ww))
    xw = jax.lax.dynamic_slice(jnp.asarray(xs), (col0,), (ww,))
    yw = jax.lax.dynamic_slice(jnp.asarray(ys), (row0,), (wh,))
    new = _fuse(cfg, old, xw, yw, sx, sy, pose[2], ranges, row0, col0)
    return jax.lax.dynamic_update_slice(grid, new, (row0, col0)), (row0, col0), old, new


def scan_update(cfg: MapConfig, grid, pose, ranges):
    """Fuse one lidar scan ``ranges`` [n_beams] (metres) taken at robot ``pose`` [3].

    grid: [H, W] int8 stored log-odds; returns the updated grid. See the module docstring for
    the model. A touched cell whose sum comes back to exactly 0 keeps one quantum towards this
    scan's reading, so "observed" stays equivalent to "grid != 0". ``cfg.update`` = "full"
    evaluates every cell, "window" only the window around the sensor: the same grid.
    """
    if cfg.update == "window":
        return scan_window(cfg, grid, pose, ranges)[0]
    xs, ys = cell_centers(cfg)
    sx, sy = _sensor_xy(cfg, pose)
    return _fuse(cfg, grid, xs, ys, sx, sy, pose[2], jnp.asarray(ranges, jnp.float32))


def update_window(cfg: MapConfig, state: MapState, key, true_pose, ranges):
    """:func:`update`, also returning what the scan may have changed: (state, (row0, col0),
    window before [h, w], window after [h, w]). With ``cfg.update`` = "full" the window is the
    whole grid; with "window" only the window is read, and where it is smaller than the grid
    the entropy sum is updated by the window's difference (the same integer as a full sum)."""
    true_pose = jnp.asarray(true_pose, jnp.float32)
    pose_est = integrate_odometry(key, state.pose_est, state.odom_pose, true_pose,
                                  cfg.odometry_noise)
    if cfg.update == "full":
        grid = scan_update(cfg, state.grid, pose_est, ranges)
        origin, old, new = (0, 0), state.grid, grid
    else:
        grid, origin, old, new = scan_window(cfg, state.grid, pose_est, ranges)
    if new.shape == cfg.shape:  # the whole grid: summing it reads less than a difference
        total = entropy_sum(cfg, grid)
    else:
        total = state.entropy_sum + entropy_change(cfg, old, new)
    state = state._replace(grid=grid, pose_est=pose_est, odom_pose=true_pose,
                           entropy=entropy_from_sum(cfg, total), entropy_sum=total)
    return state, origin, old, new


def update(cfg: MapConfig, state: MapState, key, true_pose, ranges) -> MapState:
    """One mapping step: odometry to the new ``true_pose`` [3], then fuse ``ranges`` there.

    The scan is placed at the *estimated* pose, so odometry drift distorts the map the way it
    would for a SLAM front end without loop closure.
    """
    return update_window(cfg, state, key, true_pose, ranges)[0]
