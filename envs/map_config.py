"""The mapping's static settings (:class:`MapConfig`, validated by :func:`make_config`) and one
env's map state (:class:`MapState`); the mapping itself is ``envs.mapping``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import numpy as np

UPDATES = ("window", "full")  # MapConfig.update


@dataclass(frozen=True)
class MapConfig:
    """Static mapping parameters (Python scalars / tuples only, so the config is hashable).

    extent: (xmin, xmax, ymin, ymax) metres, world frame.
    cell_size: metres per (square) cell.
    lidar_angles: beam bearings in the robot frame, radians, uniformly spaced, increasing.
    max_range: lidar max range, metres; ranges >= this are "no return".
    l_free / l_occ: log-odds added to a free / occupied cell per scan (free < 0 < occ).
    l_min / l_max: clamp of the accumulated log-odds (keeps the map able to change).
    log_odds_step: quantum of the stored int8 log-odds; l_free, l_occ, l_min, l_max are
        rounded to multiples of it (at most 127 quanta each way).
    free_margin: metres before a return that are still marked free (None -> one cell), so the
        cells straddling a wall's surface are not cleared by grazing beams.
    hit_push: metres beyond the return at which the occupied cell is looked up (None -> a
        tenth of a cell), so the cell is the one inside the wall, not the one in front of it.
    odometry_noise: relative std of the odometry increments (0 gives the true pose); see
        :func:`integrate_odometry`.
    sensor_offset: (x, y) of the lidar in the robot frame, metres.
    update: "window" (default) recomputes only the :attr:`window_shape` cells around the
        sensor, which hold every cell a scan can change, and keeps the map's statistics by
        increments where that window is smaller than the grid; "full" recomputes every cell
        and the statistics by full passes (the reference; both give the same grid and
        statistics).
    """

    extent: tuple[float, float, float, float]
    lidar_angles: tuple[float, ...]
    max_range: float
    cell_size: float = 0.05
    l_free: float = -0.85  # p = 0.3
    l_occ: float = 2.2  # p = 0.9
    l_min: float = -5.0
    l_max: float = 5.0
    log_odds_step: float = 0.05
    free_margin: float | None = None
    hit_push: float | None = None
    odometry_noise: float = 0.05
    sensor_offset: tuple[float, float] = (0.0, 0.0)
    update: str = "window"

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the grid."""
        return grid_shape(self.extent, self.cell_size)

    @property
    def area(self) -> float:
        """Area covered by the grid, square metres."""
        rows, cols = self.shape
        return rows * cols * self.cell_size**2

    @property
    def margin(self) -> float:
        return self.cell_size if self.free_margin is None else self.free_margin

    @property
    def push(self) -> float:
        return 0.1 * self.cell_size if self.hit_push is None else self.hit_push

    @property
    def window_radius(self) -> int:
        """Cells from the sensor's cell to the window's edge, along each axis:
        ceil((1.001 R + hit_push) / c + 1.25), R = max_range, c = cell_size.

        Why no cell outside can change (``mapping._fuse``): a cell is free only if its centre
        is at most R along its nearest beam and at most half its projected width, h <= 0.71 c,
        across it. The update's Taylor sine and cosine of the bearing offset d are never below
        the true ones (for |d| <= 1.5; beyond, its sine is >= 0.52), so the centre lies within
        sqrt(R^2 + h^2) <= R + 0.71 c of the sensor (or 1.4 c), and its row or column within
        R / c + 1.21 of the sensor's. An occupied cell holds a point at most R + hit_push away:
        at most (R + push) / c + 1 cells. The 1.001 and 0.04 cover float32 rounding.
        """
        return int(math.ceil((1.001 * self.max_range + self.push) / self.cell_size + 1.25))

    @property
    def window_shape(self) -> tuple[int, int]:
        """(rows, cols) of the window the "window" update recomputes: 2 * radius + 1 cells
        centred on the sensor's cell, clipped to the grid (then it is the whole grid)."""
        side = 2 * self.window_radius + 1
        rows, cols = self.shape
        return min(side, rows), min(side, cols)

    @property
    def entropy_bits(self) -> int:
        """Fractional bits b of the map's entropy sum: each cell's entropy is stored as an
        int32 multiple of 2^-b bits, as many bits as keep the all-unknown sum, cells * 2^b, in
        int32 (at most 24). The sum is then exact, so adding each scan's window difference
        gives exactly the sum a full pass gives."""
        rows, cols = self.shape
        return min(24, int(math.floor(math.log2((2**31 - 1) / (rows * cols)))))

    def quanta(self, log_odds: float) -> int:
        """``log_odds`` in stored units (int)."""
        return int(round(log_odds / self.log_odds_step))


class MapState(NamedTuple):
    """One env's mapping state (add a leading batch axis with vmap).

    grid: [H, W] int8, log-odds of occupancy in units of ``cfg.log_odds_step`` (0 = never
        observed; an observed cell never returns to 0, see :func:`scan_update`). One byte per
        cell keeps 4096 maps of circuit2 at 0.05 m in ~150 MB and the update bandwidth-light.
    pose_est: [3] float32 (x, y, yaw) odometry estimate, metres / rad.
    odom_pose: [3] float32 true pose at the last update: the odometer's previous reading.
    entropy: float32 scalar, :func:`map_entropy` of ``grid``: mean cell entropy in [0, 1].
    entropy_sum: int32 scalar, the cells' entropies summed in units of 2^-entropy_bits bits
        (``entropy`` is it over cells * 2^entropy_bits); the window update adds each scan's
        difference, so no step needs a pass over the whole grid.
    """

    grid: jax.Array
    pose_est: jax.Array
    odom_pose: jax.Array
    entropy: jax.Array
    entropy_sum: jax.Array


def grid_shape(extent, cell_size: float) -> tuple[int, int]:
    """(rows, cols) covering ``extent`` with square cells (rounded up)."""
    xmin, xmax, ymin, ymax = (float(v) for v in extent)
    cols = int(math.ceil((xmax - xmin) / cell_size - 1e-6))
    rows = int(math.ceil((ymax - ymin) / cell_size - 1e-6))
    return rows, cols


def make_config(extent, lidar_angles, max_range, **overrides) -> MapConfig:
    """Validated :class:`MapConfig`; a bad value raises ValueError naming its key."""
    extent = tuple(float(v) for v in extent)
    if len(extent) != 4 or not all(math.isfinite(v) for v in extent):
        raise ValueError(f"extent must be 4 finite numbers (xmin, xmax, ymin, ymax), got {extent}")
    if not (extent[0] < extent[1] and extent[2] < extent[3]):
        raise ValueError(f"extent must have xmin < xmax and ymin < ymax, got {extent}")
    angles = np.asarray(lidar_angles, dtype=np.float64).reshape(-1)
    if angles.size < 2:
        raise ValueError("lidar_angles needs at least 2 beams")
    steps = np.diff(angles)
    if not (np.all(steps > 0) and np.allclose(steps, steps[0], rtol=1e-4, atol=1e-7)):
        raise ValueError("lidar_angles must be uniformly spaced and increasing")
    if angles[-1] - angles[0] > 2 * math.pi - steps[0] + 1e-6:
        raise ValueError("lidar_angles must span less than a full turn (no repeated bearing)")
    if not (math.isfinite(max_range) and max_range > 0):
        raise ValueError(f"max_range must be > 0, got {max_range}")
    known = {f for f in MapConfig.__dataclass_fields__} - {"extent", "lidar_angles", "max_range"}
    for key in overrides:
        if key not in known:
            raise ValueError(f"unknown mapping option {key!r} (known: {sorted(known)})")
    cfg = MapConfig(extent=extent, lidar_angles=tuple(float(a) for a in angles),
                    max_range=float(max_range), **overrides)
    _check(cfg)
    return cfg


def _check(cfg: MapConfig) -> None:
    def positive(name):
        v = getattr(cfg, name)
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive number, got {v!r}")

    positive("cell_size")
    positive("l_occ")
    positive("l_max")
    positive("log_odds_step")
    for name in ("l_free", "l_occ", "l_min", "l_max"):
        q = cfg.quanta(getattr(cfg, name))
        if q == 0 or abs(q) > 127:
            raise ValueError(f"{name} / log_odds_step must round to 1..127 quanta in size, got "
                             f"{getattr(cfg, name)} / {cfg.log_odds_step}")
    if not (isinstance(cfg.l_free, int | float) and cfg.l_free < 0):
        raise ValueError(f"l_free must be negative, got {cfg.l_free!r}")
    if not (isinstance(cfg.l_min, int | float) and cfg.l_min < 0):
        raise ValueError(f"l_min must be negative, got {cfg.l_min!r}")
    if not (isinstance(cfg.odometry_noise, int | float) and cfg.odometry_noise >= 0):
        raise ValueError(f"odometry_noise must be >= 0, got {cfg.odometry_noise!r}")
    for name in ("free_margin", "hit_push"):
        v = getattr(cfg, name)
        if v is not None and not (isinstance(v, int | float) and v >= 0):
            raise ValueError(f"{name} must be >= 0 or None, got {v!r}")
    if cfg.update not in UPDATES:
        raise ValueError(f"update must be one of {UPDATES}, got {cfg.update!r}")
    if len(cfg.sensor_offset) != 2:
        raise ValueError(f"sensor_offset must be (x, y), got {cfg.sensor_offset!r}")
    rows, cols = cfg.shape
    if rows * cols > 4_000_000:
        raise ValueError(f"cell_size {cfg.cell_size} gives a {rows}x{cols} grid; use larger cells")
