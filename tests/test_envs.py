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
from mujoco import mjx

import envs
from envs import robot as robot_mod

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
    xs = (2 * (np.arange(w) + 0.5) / w - 1) * tan
    ys = (1 - 2 * (np.arange(h) + 0.5) / h) * tan
    cam_dirs = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None], -1.0), -1)  # [H, W, 3]
    rays = cam_dirs.reshape(-1, 3) @ rot.T
    norms = np.linalg.norm(rays, axis=1)
    unit = rays / norms[:, None]
    geom_id = np.zeros(1, np.int32)
    dist = np.array([mujoco.mj_ray(m, d, origin, v, None, 1, robot, geom_id) for v in unit])
    planar = dist / norms  # unit ray length times cos(angle to the optical axis)
    out = np.where((dist >= 0) & (planar >= 0.05) & (planar <= 8.0), planar, 8.0)
    return out.reshape(h, w)


def cpu_lidar(env, state, max_range=None) -> np.ndarray:
    """Horizontal ranges by CPU mj_ray from the robot centre, walls only."""
    max_range = env.lidar_max_range if max_range is None else max_range
    m = env.mj_model
    d = env.to_mujoco(state)
    x, y, yaw = np.asarray(state.qpos, float)
    group = np.array([0, 1, 0, 0, 0, 0], np.uint8)
    out = []
    for a in env.lidar_angles:
        vec = np.array([math.cos(yaw + a), math.sin(yaw + a), 0.0])
        dist = mujoco.mj_ray(m, d, np.array([x, y, 0.2]), vec, group, 1, -1,
                             np.zeros(1, np.int32))
        out.append(dist if 0 <= dist <= max_range else max_range)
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

# the open world in make check; the two with walls at every angle (the dearest) in CI
@pytest.mark.parametrize("name", [pytest.param(w, marks=() if w == "empty" else pytest.mark.heavy)
                                  for w in WORLDS])
def test_depth_and_lidar_match_cpu_mj_ray(compiled, name):
    c = compiled(name)
    for seed in (1, 2):
        state, obs = c.reset(jax.random.key(seed))
        assert obs.shape == (32, 32, 1) and obs.dtype == jnp.float32
        assert float(obs.min()) >= 0 and float(obs.max()) <= 1
        # The reset observation (table or rendered path) and the depth after a step.
        np.testing.assert_allclose(np.asarray(obs[..., 0]) * c.env.max_depth,
                                   cpu_depth(c.env, state), atol=1e-4)
        new, _, _, done, info = c.step(state, 1)
        assert not bool(done)
        after = dataclasses.replace(state, qpos=info["pose"])
        np.testing.assert_allclose(np.asarray(info["depth"]), cpu_depth(c.env, after), atol=1e-4)
        np.testing.assert_allclose(np.asarray(info["lidar"]), cpu_lidar(c.env, after), atol=1e-4)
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


# --- exact 2.5-D sensors ---------------------------------------------------------------------

def _sensor_fn(env):
    """jit(vmap) of (poses [P, 3], walls [K, 5]) -> (depth [P, H, W], lidar [P, B]) by the env's
    configured sensor path (kinematics computed for the mjx path)."""
    def one(pose, walls):
        d = mjx.kinematics(env.mjx_model, env.mjx_data(pose, jnp.zeros(3), walls))
        return env._depth(d, pose, walls), env._lidar(d, pose, walls)
    return jax.jit(jax.vmap(one, in_axes=(0, None)))


def _corners(walls) -> np.ndarray:
    """The four footprint corners [4K, 2] of each used wall, by hand."""
    out = []
    for x, y, yaw, length, thick in np.asarray(walls, float):
        if length <= 0:
            continue
        c, s = math.cos(yaw), math.sin(yaw)
        for u in (-length / 2, length / 2):
            for v in (-thick / 2, thick / 2):
                out.append((x + c * u - s * v, y + s * u + c * v))
    return np.asarray(out)


def _hard_poses(env, walls, spawns) -> np.ndarray:
    """Poses [P, 3] (float32) built to produce the hard cases, from free spawn points:
    - the centre lidar beams aimed at the nearest wall corners and 1 mm either side of them
      (corners, wall ends and rays grazing past them; the camera looks the same way);
    - a beam exactly parallel to each of the first walls (its direction rotated by the wall
      yaw, so in the box frame it runs along a face);
    - the robot facing every axis direction (in axis-aligned worlds many rays run parallel).
    """
    angles = env.lidar_angles
    k_mid = len(angles) // 2
    poses = []
    corners = _corners(walls)
    for x, y, _ in spawns[:2]:
        d = np.hypot(corners[:, 0] - x, corners[:, 1] - y)
        for cx, cy in corners[np.argsort(d)[:2]]:
            bearing = math.atan2(cy - y, cx - x)
            for miss in (-1e-3, 1e-3):  # exactly at a free corner is ill-posed
                poses.append((x, y, bearing + miss / max(d.min(), 0.1) - angles[k_mid]))
    for (x, y, _), wall in zip(spawns[:2], np.asarray(walls)[:2], strict=True):
        poses.append((x, y, np.float32(wall[2]) - angles[k_mid]))
        poses.append((x, y, wall[2]))
    for q in range(2):
        poses.append((spawns[0][0], spawns[0][1], q * math.pi / 2))
    return np.asarray(poses, np.float32)


@pytest.fixture(scope="module")
def hard_cases(compiled):
    """Per world: (planar env, jitted planar sensors, walls, poses) with hard poses + spawns."""
    cache = {}

    def get(name):
        if name not in cache:
            env = compiled(name).env
            states, _ = compiled(name).batch_reset(jax.random.split(jax.random.key(7), 3))
            walls = np.asarray(states.walls[0])  # one layout (the maze's differs per key)
            spawns = np.asarray(states.qpos)
            poses = np.concatenate([_hard_poses(env, walls, spawns), spawns])
            cache[name] = env, _sensor_fn(env), walls, poses
        return cache[name]

    return get


def _state_at(env, pose, walls):
    return envs.EnvState(qpos=jnp.asarray(pose), qvel=jnp.zeros(3), walls=jnp.asarray(walls),
                         key=jax.random.key(0), t=jnp.int32(0), episode_return=jnp.float32(0),
                         turn_history=jnp.zeros(0, bool), map_state=(),
                         map_entropy=jnp.float32(jnp.inf))


@pytest.mark.parametrize("name", WORLDS)
def test_planar_sensors_match_cpu_mj_ray_in_hard_cases(hard_cases, name):
    """Every pixel and beam of the 2.5-D path within 1e-4 m of CPU mj_ray, on poses aimed at
    corners / wall ends / along walls; with a 2 m lidar range many beams also miss."""
    env, fn, walls, poses = hard_cases(name)
    assert env.config.sensors == "planar" and env.planar_scene is not None
    depth, ranges = (np.asarray(a) for a in fn(jnp.asarray(poses), jnp.asarray(walls)))
    short = np.asarray(jax.jit(jax.vmap(
        lambda p: envs.sensors.lidar_planar(env.planar_scene, jnp.asarray(walls), p,
                                            env.lidar_angles, 2.0)))(jnp.asarray(poses)))
    n_far = n_short_miss = 0
    for i, pose in enumerate(poses):
        state = _state_at(env, pose, walls)
        np.testing.assert_allclose(depth[i], cpu_depth(env, state), atol=1e-4, rtol=0,
                                   err_msg=f"depth, pose {i} {pose}")
        np.testing.assert_allclose(ranges[i], cpu_lidar(env, state), atol=1e-4, rtol=0,
                                   err_msg=f"lidar, pose {i} {pose}")
        np.testing.assert_allclose(short[i], cpu_lidar(env, state, 2.0), atol=1e-4, rtol=0,
                                   err_msg=f"2 m lidar, pose {i} {pose}")
        n_far += int((depth[i] == env.max_depth).sum())
        n_short_miss += int((short[i] == 2.0).sum())
    assert n_far > 0 and n_short_miss > 0  # the miss cases were exercised


@pytest.mark.parametrize("name", WORLDS)
def test_planar_and_mjx_sensors_agree_on_random_poses(compiled, name):
    """The 2.5-D path and vmap(mjx.ray) on random free poses (uniform in the world's extent,
    at least 0.2 m from every wall; for the maze, in a fresh layout)."""
    planar = compiled(name).env
    no_table = {} if name == "maze" else {"spawn_table": 0}  # no 1024 mjx renders at build
    ref = envs.make(name, mapping=False, sensors="mjx", **no_table)
    assert ref.planar_scene is None
    rng = np.random.default_rng(0)
    walls = np.asarray(jax.jit(planar.world.walls)(jax.random.key(3)))
    xmin, xmax, ymin, ymax = planar.world_extent
    pts = rng.uniform([xmin, ymin], [xmax, ymax], size=(400, 2))
    pts = pts[envs.worlds.wall_distance(pts, walls) > 0.2][:12]
    poses = np.concatenate([pts, rng.uniform(-math.pi, math.pi, (len(pts), 1))], 1)
    poses = jnp.asarray(poses, jnp.float32)
    a_depth, a_lidar = _sensor_fn(planar)(poses, jnp.asarray(walls))
    b_depth, b_lidar = _sensor_fn(ref)(poses, jnp.asarray(walls))
    np.testing.assert_allclose(np.asarray(a_depth), np.asarray(b_depth), atol=1e-4, rtol=0)
    np.testing.assert_allclose(np.asarray(a_lidar), np.asarray(b_lidar), atol=1e-4, rtol=0)


_BAD_WORLDS = {
    "tilted camera": ('xyaxes="0 -1 0 0 0 1"', 'xyaxes="0 -1 0 0.3 0 1"'),
    "finite floor": ('type="plane" size="0 0 1"', 'type="plane" size="5 5 1"'),
    "round wall": ('type="box" size="', 'type="ellipsoid" size="'),
    "low camera": ('name="depth" pos="0.1 0.0 0.3"', 'name="depth" pos="0.1 0.0 -0.05"'),
    "seen robot": ('group="2" contype="1"', 'group="1" contype="1"'),
    "tilted floor": ('contype="0" conaffinity="0"/>', 'contype="0" conaffinity="0" '
                     'euler="0.1 0 0"/>'),
}


@pytest.mark.parametrize("case", sorted(_BAD_WORLDS))
def test_planar_sensors_refuse_worlds_that_are_not_2_5d(case):
    old, new = _BAD_WORLDS[case]
    xml = envs.robot.mjcf(np.array([[2.0, 0.15], [1.0, 0.15]]), 0.05)
    assert old in xml
    m = mujoco.MjModel.from_xml_string(xml.replace(old, new, 1))
    cam = envs.sensors.camera_from_model(m, "depth", 8, 0.05, 8.0)
    with pytest.raises(ValueError, match="not a 2.5-D world"):
        envs.sensors.planar_scene(m, cam)
    good = mujoco.MjModel.from_xml_string(xml)  # the unmodified world is accepted
    envs.sensors.planar_scene(good, envs.sensors.camera_from_model(good, "depth", 8, 0.05, 8.0))


def test_env_refuses_a_tilted_camera_unless_sensors_mjx(monkeypatch):
    build = envs.robot.build_model

    def tilted(slot_sizes, timestep, name="kobuki"):
        xml = envs.robot.mjcf(np.asarray(slot_sizes, float), timestep, name)
        return mujoco.MjModel.from_xml_string(xml.replace(*_BAD_WORLDS["tilted camera"]))

    monkeypatch.setattr(envs.robot, "build_model", tilted)
    with pytest.raises(ValueError, match="env override 'sensors'.*not level.*sensors='mjx'"):
        envs.make("empty", mapping=False, spawn_table=0)
    env = envs.make("empty", mapping=False, spawn_table=0, sensors="mjx")
    assert env.planar_scene is None and build is not envs.robot.build_model


def test_sensors_override_is_checked():
    with pytest.raises(ValueError, match="'sensors'"):
        envs.make("empty", sensors="raytrace")


# --- dynamics --------------------------------------------------------------------------------

def _drive(c, pose, action, n):
    state, _ = c.reset_at(jax.random.key(0), jnp.asarray(pose))
    poses = [np.asarray(state.qpos)]
    for _ in range(n):
        state, _, _, done, info = c.step(state, action)
        assert not bool(done)
        poses.append(np.asarray(info["pose"]))
    return np.asarray(poses)


@pytest.mark.heavy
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
        qpos, qvel, _ = physics(qpos, qvel, walls, jnp.float32(0.2), jnp.float32(0.0))
        fronts.append(float(qpos[0]) + 0.18)
    assert max(fronts) < face + 0.015 and fronts[-1] < face + 0.005
    assert abs(float(qvel[0])) < 0.01  # stopped by the wall


def test_kinematic_physics_is_mujocos_free_space_motion():
    """physics = "kinematic" against MuJoCo's own CPU mj_step of the same model: 60 control
    steps of random commands from the middle of a 40 m room (no wall within reach) give the same
    joint positions and velocities, substep by substep."""
    env = envs.make("empty", physics="kinematic", size=40.0, mapping=False)
    m = env.mj_model
    d = mujoco.MjData(m)
    mocap_pos, mocap_quat = robot_mod.walls_to_mocap(jnp.asarray(env.walls))
    d.mocap_pos[:], d.mocap_quat[:] = np.asarray(mocap_pos), np.asarray(mocap_quat)
    d.qpos[:] = [0.3, -0.2, 2.9]  # near +pi, so the yaw crosses the wrap
    physics = jax.jit(env._physics)
    qpos, qvel, walls = jnp.asarray(d.qpos, jnp.float32), jnp.zeros(3), jnp.asarray(env.walls)
    commands = np.asarray(envs.config.ACTION_PRESETS[env.config.actions], np.float32)
    for a in np.random.default_rng(0).integers(0, len(commands), 60):
        v, omega = (np.float32(x) for x in robot_mod.command_to_twist(*commands[a]))
        for _ in range(env.config.substeps):
            d.ctrl[:] = np.asarray(robot_mod.joint_velocity_targets(d.qpos[2], v, omega))
            mujoco.mj_step(m, d)
        qpos, qvel, data = physics(qpos, qvel, walls, v, omega)
        assert data is None  # the planar sensors read no Data
        np.testing.assert_allclose(np.asarray(qpos), d.qpos, atol=2e-5)
        np.testing.assert_allclose(np.asarray(qvel), d.qvel, atol=1e-5)
    assert d.ncon == 0


@pytest.mark.heavy
def test_kinematic_and_mjx_physics_play_the_same_episodes():
    """Whole env steps in circuit 2 under both physics, the same random actions from the same
    spawns: the same poses, rewards and episode ends (the lidar ends an episode before the
    chassis can touch a wall it sees, so contacts never act)."""
    runs = {}
    for physics in ("mjx", "kinematic"):
        env = envs.make("circuit2", physics=physics, mapping=False, lidar_beams=32)
        step = jax.jit(jax.vmap(env.step))
        state, _ = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(3), 8))
        actions = np.random.default_rng(1).integers(0, 3, (120, 8))
        poses, rewards, dones = [], [], []
        for a in actions:
            state, _, reward, done, info = step(state, jnp.asarray(a, jnp.int32))
            poses.append(np.asarray(info["pose"]))
            rewards.append(np.asarray(reward))
            dones.append(np.asarray(done))
        runs[physics] = np.array(poses), np.array(rewards), np.array(dones)
    (p_m, r_m, d_m), (p_k, r_k, d_k) = runs["mjx"], runs["kinematic"]
    assert d_m.sum() >= 2  # some episodes end on a wall within the window
    np.testing.assert_array_equal(d_m, d_k)
    np.testing.assert_allclose(r_m, r_k, atol=1e-4)
    np.testing.assert_allclose(p_m, p_k, atol=1e-3)


def test_truncation_at_max_steps(compiled):
    c = compiled("empty")
    state, _ = c.reset_at(jax.random.key(0), jnp.array([0.0, 0.0, 0.0]))
    state = dataclasses.replace(state, t=jnp.int32(c.env.config.max_steps - 1))
    new, obs, _, done, info = c.step(state, 0)
    assert bool(done) and bool(info["truncated"]) and not bool(info["terminated"])
    assert int(info["episode_length"]) == c.env.config.max_steps and int(new.t) == 0
    assert not np.allclose(np.asarray(info["pose"]), np.asarray(new.qpos))


# --- batching and determinism ----------------------------------------------------------------

@pytest.mark.heavy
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


@pytest.mark.heavy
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


def test_spawn_table_is_drawn_once_per_config_and_walls(monkeypatch):
    """Two envs of one config share one spawn table (it is drawn with a fixed key), equal to a
    fresh draw; another config draws its own; a process keeps the newest 8."""
    from envs import env as env_mod

    monkeypatch.setattr(env_mod, "_SPAWN_TABLES", {("old", i): None for i in range(10)})
    a, b = (envs.make("empty", mapping=False, spawn_table=8) for _ in range(2))
    assert a._spawns is b._spawns and len(env_mod._SPAWN_TABLES) == 8
    assert ("old", 0) not in env_mod._SPAWN_TABLES and ("old", 9) in env_mod._SPAWN_TABLES
    fresh = a._draw_spawn_table(jnp.asarray(a.walls))
    for got, want in zip(a._spawns, fresh, strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    c = envs.make("empty", mapping=False, spawn_table=4)
    assert c._spawns[0].shape == (4, 3) and c._spawns is not a._spawns
