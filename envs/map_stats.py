"""The map's statistics: entropy, explored fraction, accuracy, pose error (``envs.mapping``).

Two ways to the same numbers. The full functions (:func:`map_entropy`, :func:`explored_fraction`,
:func:`map_accuracy`, :func:`metrics`) read the whole grid. The counts (:func:`grid_counts`,
:func:`count_change`) are int32 sums that a scan's window changes by its before/after
difference, so the env keeps them by increments without a pass over the grid; being integers,
the increments add up to exactly what a full pass counts (and :func:`counts_metrics` divides
them the way the full functions do). The entropy is summed the same way: each cell's entropy
is an int32 multiple of 2^-entropy_bits bits (:func:`entropy_sum`).

``classes`` [H, W] int8 describe the ground truth per cell: bit 0 set = occupied, bit 1 set =
in the area the explored fraction counts (:func:`cell_classes`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.map_config import MapConfig, MapState

_LN2 = math.log(2.0)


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


def _entropy_quanta(cfg: MapConfig) -> np.ndarray:
    """:func:`_entropy_table` in units of 2^-entropy_bits bits, int32 [256] (unknown: 2^b)."""
    return np.round(_entropy_table(cfg).astype(np.float64) * 2.0**cfg.entropy_bits).astype(
        np.int32)


def _cell_quanta(cfg: MapConfig, cells):
    return jnp.asarray(_entropy_quanta(cfg))[cells.astype(jnp.int32) + 128]


def entropy_sum(cfg: MapConfig, grid):
    """The cells' entropies summed, int32, in units of 2^-entropy_bits bits (exact)."""
    return jnp.sum(_cell_quanta(cfg, grid), dtype=jnp.int32)


def entropy_change(cfg: MapConfig, old, new):
    """entropy_sum(new) - entropy_sum(old) of two same-shape blocks of cells, int32."""
    return jnp.sum(_cell_quanta(cfg, new) - _cell_quanta(cfg, old), dtype=jnp.int32)


def entropy_from_sum(cfg: MapConfig, total, cells: int | None = None):
    """Mean cell entropy in [0, 1] (float32) from an :func:`entropy_sum` over ``cells`` cells
    (default: the grid's)."""
    cells = cfg.shape[0] * cfg.shape[1] if cells is None else cells
    return total.astype(jnp.float32) / np.float32(cells * 2**cfg.entropy_bits)


def map_entropy(cfg: MapConfig, grid):
    """Mean cell entropy in [0, 1] (1 = all unknown), by table lookup on the int8 grid; each
    cell's entropy is rounded to a multiple of 2^-entropy_bits bits (< 3e-5 for a grid of up
    to 65k cells), so that the sum is an exact integer."""
    return entropy_from_sum(cfg, entropy_sum(cfg, grid), grid.size)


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


def cell_classes(truth, free=None):
    """classes [H, W] int8 from the ground truth [H, W] bool and the counted area ``free``
    [H, W] bool (default ``~truth``); numpy in, numpy out, jax in, jax out."""
    xp = np if isinstance(truth, np.ndarray) else jnp
    free = ~truth if free is None else free
    return (truth.astype(xp.int8) + 2 * free.astype(xp.int8)).astype(xp.int8)


def _counted(cells, classes):
    """Per cell, int32: observed; observed and agreeing with the truth; observed and in the
    counted area."""
    seen = cells != 0
    agree = seen & ((cells > 0) == ((classes & 1) != 0))
    explored = seen & ((classes & 2) != 0)
    return seen.astype(jnp.int32), agree.astype(jnp.int32), explored.astype(jnp.int32)


def grid_counts(grid, classes):
    """int32 [3]: observed cells, observed cells whose occupancy (log-odds > 0) matches the
    truth, observed cells in the counted area; grid and classes [H, W] (or any same shape)."""
    return jnp.stack([jnp.sum(c, dtype=jnp.int32) for c in _counted(grid, classes)])


def count_change(old, new, classes):
    """grid_counts(new) - grid_counts(old) for a block of cells before / after a scan, int32
    [3]; old, new, classes [h, w] (the block's classes)."""
    before, after = _counted(old, classes), _counted(new, classes)
    return jnp.stack([jnp.sum(a - b, dtype=jnp.int32) for a, b in zip(after, before,
                                                                        strict=True)])


def counts_metrics(counts, n_free):
    """(explored_fraction, map_accuracy) float32 from :func:`grid_counts` and the number of
    cells in the counted area, divided as :func:`explored_fraction` / :func:`map_accuracy`."""
    explored = counts[2] / jnp.maximum(n_free, 1)
    accuracy = counts[1] / jnp.maximum(counts[0], 1)
    return explored.astype(jnp.float32), accuracy.astype(jnp.float32)
