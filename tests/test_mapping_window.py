"""The windowed map update and the incremental map metrics (envs.mapping, envs.mapper).

The window update must give exactly the full-grid update's grid (which test_mapping checks
against numpy references), also near and beyond the grid's edges, and the metrics kept by
increments must equal a full recount, exactly, and a numpy recount of the grid.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_mapping import ANGLES, EXTENT, lidar, square_room

from envs import config as env_config
from envs import mapper as H
from envs import mapping as M


def _random_scans(rng, n, max_range):
    """Ranges [n, beams]: returns inside, just below, at and beyond the range, no-hit values."""
    r = rng.uniform(0.0, 1.3 * max_range, (n, len(ANGLES)))
    r[:, ::7] = max_range
    r[:, 3::11] = max_range * (1 - 1e-6)
    r[:, 5::13] = np.inf
    r[:, 6::17] = np.nan
    r[:, 2::19] = -1.0
    r[: n // 4] = max_range  # whole scans without a return: free space out to the range
    return r.astype(np.float32)


@pytest.mark.parametrize("extent, cell, max_range, offset", [
    (EXTENT, 0.1, 1.2, (0.0, 0.0)),  # window 27 x 27 of a 47 x 47 grid
    ((-1.03, 1.21, -3.07, 3.1), 0.1, 0.9, (0.1, -0.05)),  # spans the columns, not the rows
])
def test_window_update_equals_full_update(extent, cell, max_range, offset):
    cfg = M.make_config(extent, ANGLES, max_range, cell_size=cell, sensor_offset=offset)
    full = dataclasses.replace(cfg, update="full")
    assert cfg.update == "window" and cfg.window_shape[0] < cfg.shape[0]
    rng = np.random.default_rng(0)
    n = 96
    xmin, xmax, ymin, ymax = extent
    poses = np.c_[rng.uniform(xmin - 0.3, xmax + 0.3, n), rng.uniform(ymin - 0.3, ymax + 0.3, n),
                  rng.uniform(-4, 4, n)].astype(np.float32)
    poses[:8, :2] = [[xmin, ymin], [xmax, ymax], [xmin + 1e-3, ymax - 1e-3], [xmax, ymin],
                     [xmin - 2, 0], [0, ymax + 2], [0.5 * (xmin + xmax), ymin + 0.02],
                     [xmax - 0.02, 0.5 * (ymin + ymax)]]
    scans = _random_scans(rng, n, max_range)
    grids = rng.integers(-100, 101, (n,) + cfg.shape).astype(np.int8)  # +-100 = l_min / l_max
    grids[rng.random(grids.shape) < 0.4] = 0

    def both(g, p, r):
        return M.scan_update(cfg, g, p, r), M.scan_update(full, g, p, r)

    win, ref = (np.asarray(a) for a in jax.jit(jax.vmap(both))(grids, poses, scans))
    np.testing.assert_array_equal(win, ref)

    # The premise of the window (numpy): every changed cell's centre is within
    # R + push + half a cell diagonal of the sensor, and changes reach close to that bound.
    changed = ref != grids
    assert changed.sum() > 50 * n
    xs, ys = M.cell_centers(cfg)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    sx = poses[:, 0] + c * offset[0] - s * offset[1]
    sy = poses[:, 1] + s * offset[0] + c * offset[1]
    k, i, j = np.nonzero(changed)
    dist = np.hypot(xs[j] - sx[k], ys[i] - sy[k])
    bound = max_range + cfg.push + 0.5 * np.sqrt(2) * cell
    assert dist.max() <= bound + 1e-4 and dist.max() > max_range - cell
    cheb = np.maximum(np.abs(i - np.floor((sy[k] - ymin) / cell)),
                      np.abs(j - np.floor((sx[k] - xmin) / cell)))
    assert cfg.window_radius - 2 <= cheb.max() <= cfg.window_radius


def test_window_spans_the_grid_at_the_lidar_range():
    cfg = M.make_config(EXTENT, ANGLES, 8.0, cell_size=0.05)
    assert cfg.window_shape == cfg.shape  # then the window update does no slicing at all
    assert cfg.window_radius == int(np.ceil((1.001 * 8.0 + 0.005) / 0.05 + 1.25))


@pytest.fixture(scope="module")
def walk():
    """A 40-step random walk of the robot in the 4 m room, out to its walls (so the window is
    clipped at the grid's edges), with the numpy lidar's scans (8 m: beyond the map range)."""
    rng = np.random.default_rng(1)
    poses = [np.array([0.3, -0.2, 0.1])]
    for _ in range(39):
        x, y, yaw = poses[-1]
        yaw += rng.uniform(-0.8, 0.8)
        x, y = np.clip([x + 0.25 * np.cos(yaw), y + 0.25 * np.sin(yaw)], -1.75, 1.75)
        poses.append(np.array([x, y, yaw]))
    poses = np.asarray(poses)
    walls = square_room()
    return walls, poses, np.stack([lidar(p, walls) for p in poses])


def test_incremental_metrics_equal_full_recount(walk):
    walls, poses, scans = walk
    opts = dict(cell_size=0.1, odometry_noise=0.1)
    fixed = H.make_mapper(EXTENT, ANGLES, 1.5, fixed_walls=walls, start=(0.3, -0.2), **opts)
    per_episode = H.make_mapper(EXTENT, ANGLES, 1.5, **opts)  # truth rasterised at init
    full = H.make_mapper(EXTENT, ANGLES, 1.5, fixed_walls=walls, start=(0.3, -0.2),
                         update="full", **opts)
    cfg = fixed.config
    assert cfg.window_shape == (35, 35) and cfg.shape == (47, 47)

    def run(mapper, key):
        state = mapper.init(key, jnp.asarray(walls, jnp.float32), poses[0])

        def body(state, xs):
            k, pose, scan = xs
            state, entropy, m = mapper.update(k, state, pose, scan)
            return state, (state.map.grid, entropy, m)

        keys = jax.random.split(key, len(poses))
        return jax.lax.scan(body, state, (keys, jnp.asarray(poses, jnp.float32),
                                          jnp.asarray(scans, jnp.float32)))[1]

    out = jax.jit(lambda k: [run(m, k) for m in (fixed, per_episode, full)])(
        jax.random.PRNGKey(2))
    (grids, entropy, got), (grids_e, _, got_e), (grids_f, _, ref) = jax.tree.map(np.asarray, out)
    np.testing.assert_array_equal(grids, grids_f)  # window == full update, step by step
    np.testing.assert_array_equal(grids_e, grids)
    for key in ("map_entropy", "explored_fraction", "map_accuracy", "map_info_gain"):
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    np.testing.assert_array_equal(entropy, got["map_entropy"])

    # Numpy recount of every step's grid, independent of the counts.
    truth = np.asarray(M.rasterize_walls(walls, cfg))
    free = M.reachable_free(truth, cfg, (0.3, -0.2))
    seen = grids != 0
    np.testing.assert_allclose(got["explored_fraction"],
                               (seen & free).sum((1, 2)) / free.sum(), rtol=1e-6)
    np.testing.assert_allclose(got_e["explored_fraction"],
                               (seen & ~truth).sum((1, 2)) / (~truth).sum(), rtol=1e-6)
    acc = (seen & ((grids > 0) == truth)).sum((1, 2)) / np.maximum(seen.sum((1, 2)), 1)
    np.testing.assert_allclose(got["map_accuracy"], acc, rtol=1e-6)
    np.testing.assert_allclose(got_e["map_accuracy"], acc, rtol=1e-6)
    p = 1 / (1 + np.exp(-grids.astype(np.float64) * cfg.log_odds_step))
    with np.errstate(divide="ignore", invalid="ignore"):
        bits = np.nan_to_num(-(p * np.log2(p) + (1 - p) * np.log2(1 - p)))
    h = bits.mean((1, 2))
    np.testing.assert_allclose(got["map_entropy"], h, atol=2.0**-cfg.entropy_bits)
    np.testing.assert_allclose(got["map_info_gain"], -np.diff(h, prepend=1.0) * cfg.area,
                               atol=2.0**-cfg.entropy_bits * cfg.area)
    assert got["explored_fraction"][-1] > 0.5 and got["map_accuracy"][-1] > 0.9


def test_mapping_window_options_are_validated():
    with pytest.raises(ValueError, match="map_range"):
        env_config.resolve_config("empty", map_range=9.0)  # above lidar_max_range (8 m)
    with pytest.raises(ValueError, match="map_update"):
        env_config.resolve_config("empty", map_update="sparse")
    with pytest.raises(ValueError, match="update"):
        M.make_config(EXTENT, ANGLES, 8.0, update="sparse")
    cfg = env_config.resolve_config("circuit2", map_range=3.5, map_update="full")
    assert (cfg.map_range, cfg.map_update) == (3.5, "full")
