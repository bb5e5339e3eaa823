"""Environment behaviour against independent references (MuJoCo CPU, closed forms, geometry).

Each world's ``reset``/``step`` is jitted once per module (fixtures) and batches are small, so the
file stays within a few minutes on a 2-core CPU.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs

WORLDS = ("circuit2", "empty", "maze")


class Compiled:
    """One env with its jitted functions (compiled lazily, once). Mapping is off: these tests
    are about physics, sensors and episodes (the map has its own tests), and it keeps them fast."""

    def __init__(self, name, **overrides):
        self.env = envs.make(name, mapping=False, **overrides)
        self.reset = jax.jit(self.env.reset)
        self.reset_at = jax.jit(self.env.reset)  # separate cache entry for the pose path
        self.step = jax.jit(self.env.step)
        self.batch_reset = jax.jit(jax.vmap(self.env.reset))
        self.batch_step = jax.jit(jax.vmap(self.env.step))


@pytest.fixture(scope="module")
def compiled():
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = Compiled(name)
        return cache[name]

    return get


# --- independent references ----------------------------------------------------------------

def cpu_depth(env, state) -> np.ndarray:
    """Planar depth [H, W] by CPU mj_ray along rays built from the CPU camera pose."""
    m = env.mj_model
    d = env.to_mujoco(state)
    cam = m.camera("depth").id
    origin = d.cam_xpos[cam].copy()
    rot = d.cam_xmat[cam].reshape(3, 3)  # columns: camera x, y, z in the world
    h, w = env.observation_shape[:2]
    tan = math.tan(math.radians(m.cam_fovy[cam]) / 2)
    robot = m.body("robot").id
    out = np.empty((h, w))
    for i in range(h):
        for j in range(w):
            x = (2 * (j + 0.5) / w - 1) * tan
            y = (1 - 2 * (i + 0.5) / h) * tan
            ray = rot @ np.array([x, y, -1.0])
            norm = np.linalg.norm(ray)
            dist = mujoco.mj_ray(m, d, origin, ray / norm, None, 1, robot,
                                 np.zeros(1, np.int32))
            planar = dist / norm  # unit ray length times cos(angle to the optical axis)
            out[i, j] = planar if dist >= 0 and 0.05 <= planar <= 8.0 else 8.0
    return out


def cpu_lidar(env, state) -> np.ndarray:
    """Horizontal ranges by CPU mj_ray from the robot centre, walls only."""
    m = env.mj_model
    d = env.to_mujoco(state)
    x, y, yaw = np.asarray(state.qpos, float)
    group = np.array([0, 1, 0, 0, 0, 0], np.uint8)
    out = []
    for a in env.lidar_angles:
        vec = np.array([math.cos(yaw + a), math.sin(yaw + a), 0.0])
        dist = mujoco.mj_ray(m, d, np.array([x, y, 0.2]), vec, group, 1, -1,
                             np.zeros(1, np.int32))
        out.append(dist if 0 <= dist <= env.lidar_max_range else env.lidar_max_range)
    return np.asarray(out)


def distance_to_walls(xy, walls) -> float:
    """Distance (m) from point xy to the nearest wall rectangle, by hand."""
    best = math.inf
    for x, y, yaw, length, thick in np.asarray(walls, float):
        dx, dy = xy[0] - x, xy[1] - y
        u = math.cos(yaw) * dx + math.sin(yaw) * dy
        v = -math.sin(yaw) * dx + math.cos(yaw) * dy
        best = min(best, math.hypot(max(abs(u) - length / 2, 0), max(abs(v) - thick / 2, 0)))
    return best


def tree_index(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


# --- sensors ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", WORLDS)
def test_depth_and_lidar_match_cpu_mj_ray(compiled, name):
    c = compiled(name)
    for seed in (1, 2):
        state, obs = c.reset(jax.random.key(seed))
        assert obs.shape == (32, 32, 1) and obs.dtype == jnp.float32
        assert float(obs.min()) >= 0 and float(obs.max()) <= 1
        # The reset observation (table or rendered path) and the depth after a step.
        np.testing.assert_allclose(np.asarray(obs[..., 0]) * c.env.max_depth,
                                   cpu_depth(c.env, state), atol=1e-3)
        new, _, _, done, info = c.step(state, 1)
        assert not bool(done)
        after = dataclasses.replace(state, qpos=info["pose"])
        np.testing.assert_allclose(np.asarray(info["depth"]), cpu_depth(c.env, after), atol=1e-3)
        np.testing.assert_allclose(np.asarray(info["lidar"]), cpu_lidar(c.env, after), atol=1e-3)
        np.testing.assert_allclose(np.asarray(info["final_obs"][..., 0]),
                                   np.asarray(info["depth"]) / c.env.max_depth, atol=1e-6)


def test_depth_sees_floor_and_walls(compiled):
    """At the room's centre facing a wall 3 m away: floor in the lower rows, wall ahead, and
    rays above the wall's top (1 m) miss everything."""
    c = compiled("empty")
    _, obs = c.reset_at(jax.random.key(0), jnp.array([0.0, 0.0, 0.0]))
    depth = np.asarray(obs[..., 0]) * c.env.max_depth
    wall_plane = 3.0 - 0.10  # inner face at x = 3, camera 0.10 m ahead of the centre
    centre = depth[15:17, 15:17]
    np.testing.assert_allclose(centre, wall_plane, atol=1e-3)  # planar depth of a facing wall
    assert (depth[-1] < 1.0).all()  # bottom row: floor, close
    # Floor hit by the bottom-row centre ray: depth = height / tan(angle below the axis).
    t = math.tan(math.radians(30)) * (1 - 1 / 32)
    np.testing.assert_allclose(depth[-1, 15:17], 0.30 / t, rtol=1e-3)


# --- dynamics --------------------------------------------------------------------------------

def _drive(c, pose, action, n):
    state, _ = c.reset_at(jax.random.key(0), jnp.asarray(pose))
    poses = [np.asarray(state.qpos)]
    for _ in range(n):
        state, _, _, done, info = c.step(state, action)
        assert not bool(done)
        poses.append(np.asarray(info["pose"]))
    return np.asarray(poses)


def test_forward_speed(compiled):
    c = compiled("empty")
    poses = _drive(c, [-1.0, 0.0, 0.3], 0, 6)
    moved = poses[-1, :2] - poses[2, :2]  # after the first steps (acceleration)
    speed = np.linalg.norm(moved) / (4 * 0.1)
    assert abs(speed - 0.10) <= 0.005
    heading = math.atan2(moved[1], moved[0])
    assert abs(heading - 0.3) < 1e-3 and abs(poses[-1, 2] - 0.3) < 1e-4


def test_left_turn_rate(compiled):
    c = compiled("empty")
    poses = _drive(c, [0.0, 0.0, 3.0], 1, 6)
    yaw = np.unwrap(poses[:, 2])
    rate = (yaw[-1] - yaw[2]) / (4 * 0.1)
    assert abs(rate - 0.3) <= 0.015
    speed = np.linalg.norm(np.diff(poses[2:, :2], axis=0), axis=1) / 0.1
    np.testing.assert_allclose(speed, 0.05, rtol=0.05)


def test_driving_into_a_wall_collides_before_passing_it(compiled):
    c = compiled("empty")
    env = c.env
    wall_face = env.config.size / 2  # the +x wall's inner face
    state, _ = c.reset_at(jax.random.key(3), jnp.array([wall_face - 0.6, 0.2, 0.0]))
    rewards, steps = [], 0
    while True:
        state, obs, reward, done, info = c.step(state, 0)
        rewards.append(float(reward))
        steps += 1
        assert steps < 100, "no collision reported"
        if bool(done):
            break
        assert not bool(info["collision"])
        x = float(info["pose"][0])
        assert x + 0.18 < wall_face  # the chassis has not reached the wall
    x = float(info["pose"][0])
    assert bool(info["collision"]) and bool(info["terminated"]) and not bool(info["truncated"])
    assert rewards[-1] == -100.0 and all(r == 1.0 for r in rewards[:-1])
    terms = {k: float(v) for k, v in info["reward_terms"].items()}
    assert terms["collision"] == -100.0 and sum(terms.values()) == -100.0
    assert wall_face - 0.21 - 0.011 <= x < wall_face - 0.18  # within a step, before contact
    assert float(info["episode_return"]) == pytest.approx(sum(rewards))
    assert int(info["episode_length"]) == steps
    # Auto-reset: a fresh episode at a valid spawn, its observation returned.
    assert int(state.t) == 0 and float(state.episode_return) == 0.0
    assert distance_to_walls(np.asarray(state.qpos[:2]), env.walls) >= env.config.clearance - 1e-4
    np.testing.assert_allclose(np.asarray(obs[..., 0]) * env.max_depth, cpu_depth(env, state),
                               atol=1e-3)


def test_contact_keeps_the_chassis_out_of_the_wall(compiled):
    """Bare physics (no collision termination): pushing at 0.2 m/s into the +x wall for 3 s,
    the sphere chassis stays outside the wall face up to the contact softness (~1 cm)."""
    env = compiled("empty").env
    physics = jax.jit(env._physics)
    face = env.config.size / 2
    qpos, qvel, walls = jnp.array([face - 0.19, 0.0, 0.0]), jnp.zeros(3), jnp.asarray(env.walls)
    fronts = []
    for _ in range(30):
        d = physics(qpos, qvel, walls, jnp.float32(0.2), jnp.float32(0.0))
        qpos, qvel = d.qpos, d.qvel
        fronts.append(float(qpos[0]) + 0.18)
    assert max(fronts) < face + 0.015 and fronts[-1] < face + 0.005
    assert abs(float(qvel[0])) < 0.01  # stopped by the wall


def test_truncation_at_max_steps(compiled):
    c = compiled("empty")
    state, _ = c.reset_at(jax.random.key(0), jnp.array([0.0, 0.0, 0.0]))
    state = dataclasses.replace(state, t=jnp.int32(c.env.config.max_steps - 1))
    new, obs, _, done, info = c.step(state, 0)
    assert bool(done) and bool(info["truncated"]) and not bool(info["terminated"])
    assert int(info["episode_length"]) == c.env.config.max_steps and int(new.t) == 0
    assert not np.allclose(np.asarray(info["pose"]), np.asarray(new.qpos))


# --- batching and determinism ----------------------------------------------------------------

def test_vmap_step_equals_single_steps(compiled):
    c = compiled("maze")
    keys = jax.random.split(jax.random.key(7), 3)
    actions = np.array([[0, 1, 2], [2, 0, 1], [1, 1, 0]])
    states, obs = c.batch_reset(keys)
    singles = [c.reset(k) for k in keys]
    for i in range(3):
        np.testing.assert_allclose(obs[i], singles[i][1], atol=1e-5)
    for a in actions:
        states, obs, rew, done, info = c.batch_step(states, jnp.asarray(a))
        for i in range(3):
            s, o, r, d, inf = c.step(singles[i][0], int(a[i]))
            singles[i] = (s, o)
            np.testing.assert_allclose(obs[i], o, atol=1e-5)
            np.testing.assert_allclose(info["pose"][i], inf["pose"], atol=1e-5)
            np.testing.assert_allclose(states.walls[i], s.walls)
            assert float(rew[i]) == pytest.approx(float(r)) and bool(done[i]) == bool(d)


def test_same_key_same_trajectory(compiled):
    c = compiled("maze")

    def rollout(seed):
        state, obs = c.reset(jax.random.key(seed))
        out = [np.asarray(obs)]
        for a in (0, 0, 1, 2, 0):
            state, obs, _, _, _ = c.step(state, a)
            out.append(np.asarray(obs))
        return np.asarray(state.walls), np.stack(out)

    walls_a, obs_a = rollout(11)
    walls_b, obs_b = rollout(11)
    np.testing.assert_array_equal(walls_a, walls_b)
    np.testing.assert_array_equal(obs_a, obs_b)
    walls_c, _ = rollout(12)
    assert not np.array_equal(walls_a, walls_c)


# --- worlds ----------------------------------------------------------------------------------

def _maze_cells_connected(walls, n, cell) -> bool:
    """BFS over the n x n cells, an edge open unless a wall's centre sits on it (by hand)."""
    lo = -n * cell / 2
    centres = {(round(float(x), 3), round(float(y), 3)) for x, y in np.asarray(walls)[4:, :2]}

    def blocked(a, b):
        (i, j), (k, m) = a, b
        mid = (lo + (i + k + 1) * cell / 2, lo + (j + m + 1) * cell / 2)
        return (round(mid[0], 3), round(mid[1], 3)) in centres

    seen, todo = {(0, 0)}, [(0, 0)]
    while todo:
        i, j = todo.pop()
        for k, m in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if 0 <= k < n and 0 <= m < n and (k, m) not in seen and not blocked((i, j), (k, m)):
                seen.add((k, m))
                todo.append((k, m))
    return len(seen) == n * n


def test_maze_layouts_differ_connected_and_spawns_free(compiled):
    c = compiled("maze")
    env = c.env
    n, cell = env.config.maze_cells, env.config.maze_cell
    states, _ = c.batch_reset(jax.random.split(jax.random.key(5), 3))
    walls = np.asarray(states.walls)
    assert walls.shape == (3, 4 + (n - 1) ** 2, 5)
    assert len({w.tobytes() for w in walls}) == 3  # three keys, three layouts
    for w, pose in zip(walls, np.asarray(states.qpos), strict=True):
        assert _maze_cells_connected(w, n, cell)
        assert abs(pose[0]) < n * cell / 2 and abs(pose[1]) < n * cell / 2
        assert distance_to_walls(pose[:2], w) >= env.config.clearance - 1e-4


# Circuit 2's corridors, by hand from the plotted walls (world frame, rounded): the outer and
# inner wall loops; a valid spawn is inside the outer and outside the inner one.
_C2_OUTER = [(-4.67, 0.78), (4.68, 0.76), (4.68, -4.62), (1.07, -4.62), (1.06, -8.45),
             (-4.67, -8.45)]
_C2_INNER = [(-2.74, -0.82), (3.10, -0.83), (3.10, -3.05), (-0.51, -3.05), (-0.51, -6.88),
             (-2.74, -6.88)]


def _inside(p, poly) -> bool:
    inside = False
    for (x1, y1), (x2, y2) in zip(poly, poly[1:] + poly[:1], strict=True):
        if (y1 > p[1]) != (y2 > p[1]) and p[0] < x1 + (p[1] - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def test_circuit2_spawns_in_corridors(compiled):
    c = compiled("circuit2")
    env = c.env
    states, _ = c.batch_reset(jax.random.split(jax.random.key(9), 3))  # shapes as above
    poses = [np.asarray(states.qpos[i]) for i in range(3)]
    poses += [np.asarray(c.reset(jax.random.key(k))[0].qpos) for k in range(20, 60)]
    for pose in poses:
        assert _inside(pose[:2], _C2_OUTER) and not _inside(pose[:2], _C2_INNER), pose
        assert distance_to_walls(pose[:2], env.walls) >= env.config.clearance - 1e-4
    assert len({tuple(np.round(p, 4)) for p in poses}) > 30  # spawns vary


def test_circuit2_start_is_origin_in_a_corridor():
    env = envs.make("circuit2", spawn="start", mapping=False)
    state, _ = env.reset(jax.random.key(0))
    np.testing.assert_allclose(np.asarray(state.qpos), 0.0)
    assert 0.6 < distance_to_walls((0.0, 0.0), env.walls) < 0.8  # a ~1.6 m wide corridor
