"""The env's mapping hook: ``envs.mapping`` per env, with the map's metrics kept by increments.

:class:`Mapper` holds what is fixed per world (the config, a fixed world's ground truth as
``classes``, see ``envs.map_stats``); :class:`MapperState` is one env's part of the env state.
With ``MapConfig.update = "window"`` a step reads and writes only the scan's window (and the
window of the truth), and the metrics come from int32 counts the window's before/after
difference updates, exactly equal to a full recount; a window that spans the grid (a range
that reaches across the world) is recounted, which reads less. With "full" every step
recomputes every cell and recounts the whole grid (the reference, and the benchmark's old
path).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import map_stats, mapping
from envs.map_config import MapConfig, MapState, make_config


class MapperState(NamedTuple):
    """The env's ``state.map_state``.

    map: the :class:`MapState`. classes: [H, W] int8 ground-truth classes of per-episode
    walls (None for fixed worlds, whose classes are one constant shared by all envs).
    counts: int32 [3], ``map_stats.grid_counts`` of ``map.grid``, kept by increments when
    the window is smaller than the grid; None when each step recounts the grid (then metrics
    nobody reads cost nothing: XLA drops them). n_free: int32, cells in the area the explored
    fraction counts.
    """

    map: MapState
    classes: jax.Array | None
    counts: jax.Array
    n_free: jax.Array


@dataclass(frozen=True, eq=False)
class Mapper:
    """The env's mapping hook (see ``envs.env``): :class:`MapperState` per env, updated each step.

    classes: [H, W] int8 classes (``map_stats.cell_classes``) of a fixed world, computed once,
    or None to rasterise each episode's walls at init (maze; the counted area is then the free
    cells).
    """

    config: MapConfig
    classes: np.ndarray | None = None

    def init(self, key, walls, pose) -> MapperState:
        """An empty map at the episode's start ``pose`` (exact). The first scan is fused by the
        first step, which keeps the env's every-step auto-reset branch cheap."""
        del key
        if self.classes is None:
            classes = map_stats.cell_classes(mapping.rasterize_walls(walls, self.config))
            n_free = jnp.sum((classes & 2) != 0, dtype=jnp.int32)
        else:
            classes, n_free = None, jnp.int32(np.count_nonzero(self.classes & 2))
        counts = None if self._recount else jnp.zeros(3, jnp.int32)
        return MapperState(mapping.init(self.config, pose), classes, counts, n_free)

    @property
    def _recount(self) -> bool:
        """Whether each step recounts the whole grid (full update, or a window spanning it)."""
        cfg = self.config
        return cfg.update == "full" or cfg.window_shape == cfg.shape

    def update(self, key, state: MapperState, pose, lidar):
        """Returns (state, entropy, metrics): metrics are ``mapping.metrics`` (map_entropy,
        explored_fraction, map_accuracy, pose_error) plus ``map_info_gain``, this step's
        entropy decrease in bits x m^2 (normalised entropy decrease times the grid's area), so
        its scale does not depend on the cell size."""
        cfg, old_sum = self.config, state.map.entropy_sum
        new, origin, old_cells, new_cells = mapping.update_window(cfg, state.map, key, pose,
                                                                  lidar)
        classes = jnp.asarray(self.classes) if state.classes is None else state.classes
        if self._recount:  # the whole grid was recomputed: a recount reads less than a change
            counts = map_stats.grid_counts(new.grid, classes)
            state = state._replace(map=new)
        else:
            classes = jax.lax.dynamic_slice(classes, origin, new_cells.shape)
            counts = state.counts + map_stats.count_change(old_cells, new_cells, classes)
            state = state._replace(map=new, counts=counts)
        explored, accuracy = map_stats.counts_metrics(counts, state.n_free)
        gain = (old_sum - new.entropy_sum).astype(jnp.float32) * np.float32(
            cfg.cell_size**2 / 2**cfg.entropy_bits)
        out = {"map_entropy": new.entropy.astype(jnp.float32), "explored_fraction": explored,
               "map_accuracy": accuracy,
               "pose_error": map_stats.pose_error(new.pose_est, pose).astype(jnp.float32),
               "map_info_gain": gain}
        return state, new.entropy, out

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
    only the free cells reachable from it. ``max_range``: the range (m) the map uses of each
    beam (returns at or beyond it count as none). ``options`` are :class:`MapConfig` fields."""
    cfg = make_config(extent, lidar_angles, max_range, **options)
    if fixed_walls is None:
        return Mapper(cfg)
    truth = np.asarray(mapping.rasterize_walls(fixed_walls, cfg))
    free = None if start is None else mapping.reachable_free(truth, cfg, start)
    return Mapper(cfg, map_stats.cell_classes(truth, free))
