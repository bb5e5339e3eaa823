"""Occupancy-grid mapping from a planar lidar at an odometry-estimated pose, in pure JAX.

One env's map is a :class:`MapState` pytree: a log-odds grid over the world's extent (int8 in
quanta of ``log_odds_step``; 0 = never observed) and the pose estimate obtained by integrating
noisy odometry. The ground-truth occupancy used by the metrics is rasterised from the walls
(:func:`rasterize_walls`) and passed in. Every function works on one env and is jit/vmap-able;
batches come from ``jax.vmap``. Shapes are static (set by :class:`MapConfig`). :class:`Mapper`
adapts all this to the env's mapping hook.

Grid convention (matches ``foxglove.Grid``): cell ``[i, j]`` (row i, column j) covers
``x in [xmin + j c, xmin + (j+1) c)``, ``y in [ymin + i c, ymin + (i+1) c)``; rows go along +y.

Inverse sensor model, evaluated densely over all cells (no loop and no scatter per sample): each
cell is assigned the lidar beam nearest to it in bearing; the cell is *free* when that beam's ray
passes through the cell square before the measured range (less ``free_margin``), and each beam
with a return marks the cell containing its end point *occupied* (a scatter of ``n_beams``
indices; occupied wins over free within one scan). Beams without a return (range >= max range,
or a negative / non-finite value) only mark free space up to the max range. A cell receives at
most one update per scan however many beams cross it, so nearby cells are not over-counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import worlds
from envs.map_config import MapConfig, MapState, grid_shape, make_config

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
    "MapperState",
    "Mapper",
    "make_mapper",
]

_LN2 = math.log(2.0)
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
    return MapState(grid=jnp.zeros(cfg.shape, jnp.int8), pose_est=pose, odom_pose=pose,
                    entropy=jnp.float32(1.0))


def reset(cfg: MapConfig, pose, ranges) -> MapState:
    """:func:`init` followed by the first scan ``ranges`` [n_beams] taken at ``pose``."""
    state = init(cfg, pose)
    grid = scan_update(cfg, state.grid, state.pose_est, ranges)
    return state._replace(grid=grid, entropy=map_entropy(cfg, grid))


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


def scan_update(cfg: MapConfig, grid, pose, ranges):
    """Fuse one lidar scan ``ranges`` [n_beams] (metres) taken at robot ``pose`` [3].

    grid: [H, W] int8 stored log-odds; returns the updated grid. See the module docstring for
    the model. A touched cell whose sum comes back to exactly 0 keeps one quantum towards this
    scan's reading, so "observed" stays equivalent to "grid != 0".
    """
    ranges = jnp.asarray(ranges, jnp.float32)
    xs, ys = cell_centers(cfg)
    rows, cols = cfg.shape
    x, y, yaw = pose[0], pose[1], pose[2]
    ox, oy = cfg.sensor_offset
    sx = x + jnp.cos(yaw) * ox - jnp.sin(yaw) * oy
    sy = y + jnp.sin(yaw) * ox + jnp.cos(yaw) * oy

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
    col = jnp.floor((sx + end * bc - xmin) / cfg.cell_size).astype(jnp.int32)
    row = jnp.floor((sy + end * bs - ymin) / cfg.cell_size).astype(jnp.int32)
    inside = hit & (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
    flat = jnp.where(inside, row * cols + col, rows * cols)  # out of range -> dropped
    occ = jnp.zeros(rows * cols, bool).at[flat].set(True, mode="drop").reshape(rows, cols)

    q_occ, q_free = cfg.quanta(cfg.l_occ), cfg.quanta(cfg.l_free)
    delta = jnp.where(occ, q_occ, jnp.where(free, q_free, 0)).astype(jnp.int16)
    new = jnp.clip(grid.astype(jnp.int16) + delta, cfg.quanta(cfg.l_min), cfg.quanta(cfg.l_max))
    new = jnp.where((new == 0) & (delta != 0), jnp.sign(delta), new)
    return new.astype(jnp.int8)


def update(cfg: MapConfig, state: MapState, key, true_pose, ranges) -> MapState:
    """One mapping step: odometry to the new ``true_pose`` [3], then fuse ``ranges`` there.

    The scan is placed at the *estimated* pose, so odometry drift distorts the map the way it
    would for a SLAM front end without loop closure.
    """
    true_pose = jnp.asarray(true_pose, jnp.float32)
    pose_est = integrate_odometry(key, state.pose_est, state.odom_pose, true_pose,
                                  cfg.odometry_noise)
    grid = scan_update(cfg, state.grid, pose_est, ranges)
    return state._replace(grid=grid, pose_est=pose_est, odom_pose=true_pose,
                          entropy=map_entropy(cfg, grid))


def log_odds(cfg: MapConfig, grid):
    """Stored grid [H, W] int8 -> log-odds [H, W] float32."""
    return grid.astype(jnp.float32) * cfg.log_odds_step


def observed(grid):
    """[H, W] bool: cells touched by at least one scan."""
    return grid != 0


def cell_entropy_bits(log_odds):
    """Binary entropy (bits) of each cell's occupancy, from log-odds (stable for large |l|)."""
    p = jax.nn.sigmoid(log_odds)
    return (jax.nn.softplus(log_odds) - log_odds * p) / _LN2


def _entropy_table(cfg: MapConfig) -> np.ndarray:
    """Entropy (bits) of every int8 value, indexed by value + 128 (numpy, float32 [256])."""
    l = np.arange(-128, 128, dtype=np.float64) * cfg.log_odds_step
    p = 1.0 / (1.0 + np.exp(-l))
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -(p * np.log2(p) + (1 - p) * np.log2(1 - p))
    return np.nan_to_num(h, nan=0.0).astype(np.float32)


def map_entropy(cfg: MapConfig, grid):
    """Mean cell entropy in [0, 1] (1 = all unknown), by table lookup on the int8 grid."""
    table = jnp.asarray(_entropy_table(cfg))
    return jnp.mean(table[grid.astype(jnp.int32) + 128])


def explored_fraction(grid, free):
    """Fraction of the ``free`` cells ([H, W] bool: the world's free area, e.g. ``~truth`` or
    :func:`reachable_free`) that have been observed, in [0, 1]."""
    return jnp.sum(observed(grid) & free) / jnp.maximum(jnp.sum(free), 1)


def map_accuracy(grid, truth):
    """Fraction of observed cells whose occupancy (log-odds > 0) matches the ground truth.

    0 when nothing has been observed.
    """
    seen = observed(grid)
    agree = seen & ((grid > 0) == truth)
    return jnp.sum(agree) / jnp.maximum(jnp.sum(seen), 1)


def pose_error(pose_est, true_pose):
    """Euclidean position error of the estimate, metres."""
    return jnp.hypot(pose_est[0] - true_pose[0], pose_est[1] - true_pose[1])


def metrics(state: MapState, truth, true_pose, free=None) -> dict[str, jax.Array]:
    """The four info signals, float32 scalars: map_entropy, explored_fraction, map_accuracy,
    pose_error. truth: [H, W] bool ground truth (:func:`rasterize_walls`); free: the area the
    explored fraction is relative to (default ``~truth``)."""
    f32 = jnp.float32
    free = ~truth if free is None else free
    return {
        "map_entropy": state.entropy.astype(f32),
        "explored_fraction": explored_fraction(state.grid, free).astype(f32),
        "map_accuracy": map_accuracy(state.grid, truth).astype(f32),
        "pose_error": pose_error(state.pose_est, true_pose).astype(f32),
    }


def occupancy_probability(cfg: MapConfig, grid):
    """Occupancy probability per cell [H, W] in [0, 1] (0.5 = unknown), for display."""
    return jax.nn.sigmoid(log_odds(cfg, grid))


class MapperState(NamedTuple):
    """The env's ``state.map_state``: the map and, for per-episode walls, its ground truth
    [H, W] bool (None for fixed worlds, whose truth is one constant shared by all envs)."""

    map: MapState
    truth: jax.Array | None


@dataclass(frozen=True, eq=False)
class Mapper:
    """The env's mapping hook (see ``envs.env``): :class:`MapperState` per env, updated each step.

    truth: [H, W] bool ground truth of a fixed world (computed once), or None to rasterise each
    episode's walls at init (maze). free: [H, W] bool area the explored fraction counts (a fixed
    world's reachable free cells), None for ``~truth``.
    """

    config: MapConfig
    truth: np.ndarray | None = None
    free: np.ndarray | None = None

    def init(self, key, walls, pose) -> MapperState:
        """An empty map at the episode's start ``pose`` (exact). The first scan is fused by the
        first step, which keeps the env's every-step auto-reset branch cheap."""
        del key
        truth = None if self.truth is not None else rasterize_walls(walls, self.config)
        return MapperState(init(self.config, pose), truth)

    def update(self, key, state: MapperState, pose, lidar):
        """Returns (state, entropy, metrics): metrics are :func:`metrics` plus
        ``map_info_gain``, this step's entropy decrease in bits x m^2 (normalised entropy
        decrease times the grid's area), so its scale does not depend on the cell size."""
        new = update(self.config, state.map, key, pose, lidar)
        truth = jnp.asarray(self.truth) if state.truth is None else state.truth
        free = None if self.free is None else jnp.asarray(self.free)
        out = metrics(new, truth, pose, free)
        out["map_info_gain"] = ((state.map.entropy - new.entropy) * self.config.area).astype(
            jnp.float32)
        return state._replace(map=new), new.entropy, out

    @staticmethod
    def grid(state: MapperState):
        """The stored int8 log-odds grid(s) [..., H, W] of a (batched) mapper state, for logs."""
        return state.map.grid

    @property
    def geometry(self) -> dict:
        """Host-side description of :meth:`grid` for display: origin (xmin, ymin) m, cell_size
        m, log_odds_step (log-odds per stored unit)."""
        cfg = self.config
        return {"origin": (cfg.extent[0], cfg.extent[2]), "cell_size": cfg.cell_size,
                "log_odds_step": cfg.log_odds_step}


def make_mapper(extent, lidar_angles, max_range, fixed_walls=None, start=None,
                **options) -> Mapper:
    """A :class:`Mapper` for a world. ``fixed_walls`` [K, 5] (None for per-episode walls) lets
    the ground truth be rasterised once; with ``start`` (x, y) too, the explored fraction counts
    only the free cells reachable from it. ``options`` are :class:`MapConfig` fields."""
    cfg = make_config(extent, lidar_angles, max_range, **options)
    if fixed_walls is None:
        return Mapper(cfg)
    truth = np.asarray(rasterize_walls(fixed_walls, cfg))
    free = None if start is None else reachable_free(truth, cfg, start)
    return Mapper(cfg, truth, free)
