"""Occupancy mapping (envs.mapping) against hand-written numpy references.

Synthetic scans come from an analytic ray-vs-rotated-box lidar written here in numpy (slab
method), independent of both the mapping code and MuJoCo.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import mapping as M

ANGLES = np.linspace(-0.75 * np.pi, 0.75 * np.pi, 100)  # 100 beams over 270 degrees
MAX_RANGE = 8.0
EXTENT = (-2.33, 2.31, -2.29, 2.34)  # not aligned with the walls, so no surface sits on a cell edge


def square_room(side=4.0, thick=0.15):
    """Walls [4, 5] of a square room with interior side ``side`` centred at the origin."""
    a = side / 2 + thick / 2
    length = side + 2 * thick
    return np.array([[a, 0, np.pi / 2, length, thick], [-a, 0, -np.pi / 2, length, thick],
                     [0, a, 0, length, thick], [0, -a, np.pi, length, thick]], np.float64)


def ray_box(origin, direction, wall):
    """Distance along a unit ray to a rotated box [x, y, yaw, length, thickness]; inf if missed."""
    wx, wy, yaw, length, thick = wall
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, s], [-s, c]])  # world -> box frame
    o = rot @ (np.asarray(origin) - (wx, wy))
    d = rot @ np.asarray(direction)
    half = (length / 2, thick / 2)
    t_in, t_out = -np.inf, np.inf
    for ax in range(2):
        if abs(d[ax]) < 1e-12:
            if abs(o[ax]) > half[ax]:
                return np.inf
            continue
        t1, t2 = sorted(((-half[ax] - o[ax]) / d[ax], (half[ax] - o[ax]) / d[ax]))
        t_in, t_out = max(t_in, t1), min(t_out, t2)
    return t_in if (t_in <= t_out and t_in > 0) else np.inf


def lidar(pose, walls, angles=ANGLES, max_range=MAX_RANGE):
    """Analytic planar lidar: ranges [n] (max_range where nothing is hit)."""
    x, y, yaw = pose
    out = np.full(len(angles), max_range)
    for i, a in enumerate(angles):
        d = (np.cos(yaw + a), np.sin(yaw + a))
        for wall in walls:
            out[i] = min(out[i], ray_box((x, y), d, wall))
    return out


def cell_of(cfg, x, y):
    xmin, _, ymin, _ = cfg.extent
    return int(np.floor((y - ymin) / cfg.cell_size)), int(np.floor((x - xmin) / cfg.cell_size))


@pytest.fixture(scope="module")
def room():
    walls = square_room()
    cfg = M.make_config(EXTENT, ANGLES, MAX_RANGE, odometry_noise=0.0)
    truth = np.asarray(M.rasterize_walls(walls, cfg))
    return walls, cfg, truth


@pytest.fixture(scope="module")
def run_map():
    """jit(scan over poses): returns per-step metrics and the final state; compiled per cfg."""
    cache = {}

    def run(cfg, truth, poses, scans, key):
        if cfg not in cache:
            def go(truth, poses, scans, key):
                state = M.reset(cfg, poses[0], scans[0])

                def body(state, xs):
                    k, pose, scan = xs
                    state = M.update(cfg, state, k, pose, scan)
                    return state, M.metrics(state, truth, pose)

                keys = jax.random.split(key, poses.shape[0] - 1)
                state, hist = jax.lax.scan(body, state, (keys, poses[1:], scans[1:]))
                first = M.metrics(M.reset(cfg, poses[0], scans[0]), truth, poses[0])
                hist = {k: jnp.concatenate([first[k][None], v]) for k, v in hist.items()}
                return state, hist

            cache[cfg] = jax.jit(go)
        return cache[cfg](jnp.asarray(truth), jnp.asarray(poses, jnp.float32),
                          jnp.asarray(scans, jnp.float32), key)

    return run


def turn_in_place(walls, start=(0.3, -0.2, 0.1), steps=70, rate=0.1):
    poses = np.array([(start[0], start[1], start[2] + rate * i) for i in range(steps)])
    scans = np.stack([lidar(p, walls) for p in poses])
    return poses, scans


def test_rasterize_walls_matches_point_sampling():
    walls = np.array([[0.1, 0.2, 0.5, 2.0, 0.15], [-1.0, -0.7, -1.2, 1.3, 0.3],
                      [1.2, -1.0, 0.0, 1.0, 0.15], [0.0, 0.0, 0.0, 0.0, 0.0]])  # last: padding
    cfg = M.make_config((-2, 2, -2, 2), ANGLES, MAX_RANGE, cell_size=0.1)
    got = np.asarray(M.rasterize_walls(walls, cfg))
    # Reference: a cell overlaps if any of 21x21 points spread over its square is in a wall.
    n = 21
    offs = (np.arange(n) / (n - 1) - 0.5) * cfg.cell_size * 0.999
    xs, ys = M.cell_centers(cfg)
    px = (xs[None, :, None, None] + offs[None, None, None, :]).astype(np.float64)
    py = (ys[:, None, None, None] + offs[None, None, :, None]).astype(np.float64)
    inside = np.zeros(got.shape + (n, n), bool)
    for wx, wy, yaw, length, thick in walls[:3]:
        u = (px - wx) * np.cos(yaw) + (py - wy) * np.sin(yaw)
        v = -(px - wx) * np.sin(yaw) + (py - wy) * np.cos(yaw)
        inside |= (np.abs(u) < length / 2) & (np.abs(v) < thick / 2)
    ref = inside.any(axis=(2, 3))
    assert np.all(got[ref]), "a cell containing wall points was rasterised free"
    extra = got & ~ref  # may only be cells whose overlap slips between the sample points
    assert extra.sum() <= 0.03 * ref.sum()
    assert not got[0, 0] and ref.sum() > 100


def test_single_scan_matches_beam_geometry(room):
    walls, cfg, _ = room
    pose = np.array([0.4, -0.3, 0.7])
    scan = lidar(pose, walls)
    rows, cols = cfg.shape
    grid = M.scan_update(cfg, jnp.zeros((rows, cols), jnp.int8), jnp.asarray(pose, jnp.float32),
                         jnp.asarray(scan, jnp.float32))
    log_odds = np.asarray(grid, np.float64) * cfg.log_odds_step
    observed = log_odds != 0

    # Occupied cells are exactly the cells holding the returns (just inside the surface).
    occ_ref = np.zeros((rows, cols), bool)
    for a, r in zip(ANGLES, scan, strict=True):
        end = r + cfg.push
        occ_ref[cell_of(cfg, pose[0] + end * np.cos(pose[2] + a),
                        pose[1] + end * np.sin(pose[2] + a))] = True
    np.testing.assert_array_equal(log_odds > 0, occ_ref)
    np.testing.assert_allclose(log_odds[occ_ref], cfg.l_occ, atol=cfg.log_odds_step / 2)

    # Free cells are cells the beams pass through (fine sampling along each beam, short of the
    # return by the margin); most such cells are marked free.
    crossed = np.zeros((rows, cols), bool)
    for a, r in zip(ANGLES, scan, strict=True):
        for t in np.arange(0.0, r - cfg.margin, cfg.cell_size / 50):
            crossed[cell_of(cfg, pose[0] + t * np.cos(pose[2] + a),
                            pose[1] + t * np.sin(pose[2] + a))] = True
    free = observed & (log_odds < 0)
    np.testing.assert_allclose(log_odds[free], cfg.l_free, atol=cfg.log_odds_step / 2)
    grown = crossed.copy()  # tolerance of one cell for rays clipping a corner at their end
    grown[1:] |= crossed[:-1]
    grown[:-1] |= crossed[1:]
    grown[:, 1:] |= grown[:, :-1].copy()
    grown[:, :-1] |= grown[:, 1:].copy()
    assert np.all(grown[free])
    assert (free & crossed).sum() >= 0.9 * crossed.sum()
    assert np.array_equal(observed, free | occ_ref)


def test_no_return_marks_free_only(room):
    _, cfg, _ = room
    rows, cols = cfg.shape
    scan = np.full(len(ANGLES), MAX_RANGE)
    scan[::3] = np.inf
    scan[1::7] = -1.0  # MuJoCo's "no hit"
    grid = np.asarray(M.scan_update(cfg, jnp.zeros((rows, cols), jnp.int8),
                                    jnp.array([0.0, 0.0, 0.0]), jnp.asarray(scan, jnp.float32)))
    assert np.all(grid <= 0)
    assert (grid < 0).sum() > 200


def test_turning_in_place_agrees_with_ground_truth(room, run_map):
    walls, cfg, truth = room
    poses, scans = turn_in_place(walls)
    state, hist = run_map(cfg, truth, poses, scans, jax.random.PRNGKey(0))
    hist = {k: np.asarray(v) for k, v in hist.items()}
    # Independent agreement count from the final grid and the numpy-rasterised truth.
    obs = np.asarray(state.grid) != 0
    pred = np.asarray(state.grid) > 0
    agreement = np.mean(pred[obs] == truth[obs])
    assert agreement >= 0.95
    assert np.isclose(hist["map_accuracy"][-1], agreement, atol=1e-6)
    # The interior of the room ends up observed.
    xs, ys = M.cell_centers(cfg)
    interior = (np.abs(xs)[None, :] < 1.9) & (np.abs(ys)[:, None] < 1.9)
    assert obs[interior].mean() > 0.97
    np.testing.assert_array_equal(hist["pose_error"], 0.0)

    explored, entropy = hist["explored_fraction"], hist["map_entropy"]
    assert explored[-1] > explored[0] + 0.2
    assert np.all(np.diff(explored) >= 0)
    new_space = np.diff(explored) > 0
    assert new_space.sum() >= 10
    assert np.all(np.diff(entropy)[new_space] <= 1e-7), "entropy rose while exploring"
    assert entropy[-1] < entropy[0] < 1.0


def test_large_odometry_noise_lowers_accuracy(room, run_map):
    walls, cfg, truth = room
    noisy = M.make_config(EXTENT, ANGLES, MAX_RANGE, odometry_noise=0.5)
    poses, scans = turn_in_place(walls)
    clean_state, clean = run_map(cfg, truth, poses, scans, jax.random.PRNGKey(1))
    accs, errs = [], []
    for seed in range(3):
        _, hist = run_map(noisy, truth, poses, scans, jax.random.PRNGKey(seed))
        accs.append(float(hist["map_accuracy"][-1]))
        errs.append(float(hist["pose_error"][-1]))
    assert np.mean(accs) < float(clean["map_accuracy"][-1]) - 0.02
    np.testing.assert_array_equal(errs, 0.0)  # turning only: the position never drifts


def test_odometry_zero_noise_is_exact():
    rng = np.random.default_rng(0)
    odom = np.cumsum(rng.normal(0, 0.1, (20, 3)), axis=0)
    est = jnp.asarray(odom[0], jnp.float32)
    for i in range(1, 20):
        est = M.integrate_odometry(jax.random.PRNGKey(i), est, jnp.asarray(odom[i - 1]),
                                   jnp.asarray(odom[i]), 0.0)
    np.testing.assert_allclose(np.asarray(est[:2]), odom[-1, :2], atol=1e-5)
    yaw_err = (float(est[2]) - odom[-1, 2] + np.pi) % (2 * np.pi) - np.pi
    assert abs(yaw_err) < 1e-5


def test_odometry_noise_statistics():
    """One step of 0.1 m forward with noise a: position error std a*0.1 per axis, yaw std a*0.1."""
    noise, n = 0.2, 4000
    prev = jnp.array([1.0, 2.0, 0.3])
    now = prev + jnp.array([0.1 * np.cos(0.3), 0.1 * np.sin(0.3), 0.0])
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    est = jax.vmap(lambda k: M.integrate_odometry(k, prev, prev, now, noise))(keys)
    err = np.asarray(est) - np.asarray(now)
    se = 0.02 * np.sqrt(2 / n)  # std of a sample std
    np.testing.assert_allclose(err[:, :2].std(axis=0), 0.02, atol=4 * se)
    np.testing.assert_allclose(err[:, 2].std(), 0.02, atol=4 * se)
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=4 * 0.02 / np.sqrt(n))


def test_vmap_equals_per_env(room):
    walls, _, truth = room
    cfg = M.make_config(EXTENT, ANGLES, MAX_RANGE, odometry_noise=0.1)
    poses0 = np.array([[0.3, -0.2, 0.1], [-1.0, 0.5, 2.0], [1.2, 1.1, -2.5]])
    poses1 = poses0 + np.array([[0.05, 0.0, 0.03], [0.0, -0.04, -0.03], [0.02, 0.02, 0.0]])
    scans0 = np.stack([lidar(p, walls) for p in poses0]).astype(np.float32)
    scans1 = np.stack([lidar(p, walls) for p in poses1]).astype(np.float32)
    keys = jax.random.split(jax.random.PRNGKey(3), 3)

    def step(truth, p0, s0, k, p1, s1):
        state = M.update(cfg, M.reset(cfg, p0, s0), k, p1, s1)
        return state, M.metrics(state, truth, p1)

    fn = jax.jit(step)
    batched = jax.jit(jax.vmap(step, in_axes=(None, 0, 0, 0, 0, 0)))(
        truth, poses0, scans0, keys, poses1, scans1)
    for i in range(3):
        single = fn(truth, poses0[i], scans0[i], keys[i], poses1[i], scans1[i])
        for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(batched), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], rtol=1e-6, atol=1e-6)


def test_entropy_and_metrics_closed_forms():
    l = np.linspace(-6, 6, 25).reshape(5, 5).astype(np.float32)
    p = 1 / (1 + np.exp(-l.astype(np.float64)))
    h = -(p * np.log2(p) + (1 - p) * np.log2(1 - p))
    np.testing.assert_allclose(np.asarray(M.cell_entropy_bits(jnp.asarray(l))), h, atol=1e-5)
    cfg = M.make_config(EXTENT, ANGLES, MAX_RANGE, log_odds_step=0.25)
    q = np.arange(-24, 25).reshape(7, 7).astype(np.int8)  # log-odds -6..6
    p = 1 / (1 + np.exp(-0.25 * q.astype(np.float64)))
    h = -(p * np.log2(p) + (1 - p) * np.log2(1 - p))
    assert float(M.map_entropy(cfg, jnp.asarray(q))) == pytest.approx(h.mean(), abs=1e-6)
    assert float(M.map_entropy(cfg, jnp.zeros((7, 3), jnp.int8))) == pytest.approx(1.0)

    truth = np.zeros((4, 4), bool)
    truth[0] = True  # 4 occupied, 12 free
    observed = np.zeros((4, 4), bool)
    observed[0, :2] = observed[1] = True  # 2 occupied + 4 free observed
    grid = np.zeros((4, 4), np.int8)
    grid[0, 0], grid[0, 1] = 20, -20  # one right, one wrong
    grid[1] = [-1, -9, 40, -127]  # three right, one wrong
    assert np.array_equal(grid != 0, observed)
    grid = jnp.asarray(grid)
    assert float(M.explored_fraction(grid, ~truth)) == pytest.approx(4 / 12)
    assert float(M.map_accuracy(grid, truth)) == pytest.approx(4 / 6)
    assert float(M.map_accuracy(jnp.zeros((4, 4), jnp.int8), truth)) == 0.0
    assert float(M.pose_error(jnp.array([1.0, 2.0, 0.0]), jnp.array([4.0, 6.0, 1.0]))) == 5.0


@pytest.mark.parametrize("kwargs, key", [
    (dict(cell_size=0.0), "cell_size"),
    (dict(l_free=0.5), "l_free"),
    (dict(odometry_noise=-1.0), "odometry_noise"),
    (dict(log_odds_step=0.01), "l_occ"),
    (dict(bogus=1), "bogus"),
])
def test_bad_options_raise_naming_the_key(kwargs, key):
    with pytest.raises(ValueError, match=key):
        M.make_config(EXTENT, ANGLES, MAX_RANGE, **kwargs)


def test_bad_geometry_raises():
    with pytest.raises(ValueError, match="extent"):
        M.make_config((1, 0, 0, 1), ANGLES, MAX_RANGE)
    with pytest.raises(ValueError, match="lidar_angles"):
        M.make_config(EXTENT, [0.0, 0.1, 0.3], MAX_RANGE)
    with pytest.raises(ValueError, match="max_range"):
        M.make_config(EXTENT, ANGLES, 0.0)
