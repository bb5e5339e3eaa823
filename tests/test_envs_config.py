"""Env configuration, model structure, kinematics, rewards and world tables (no env stepping)."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import rewards, robot, worlds


@pytest.fixture(scope="module")
def empty_env():
    return envs.make("empty", spawn_table=0, mapping=False)


# --- overrides -------------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("name", "overrides", "needle"),
    [
        ("circuit2", {"speed": 1.0}, "'speed'"),
        ("circuit2", {"max_steps": "10"}, "'max_steps'"),
        ("circuit2", {"max_steps": True}, "'max_steps'"),
        ("circuit2", {"max_steps": 0}, "'max_steps'"),
        ("circuit2", {"substeps": 2.0}, "'substeps'"),
        ("circuit2", {"actions": "fast"}, "'actions'"),
        ("circuit2", {"rewards": None}, "'rewards'"),
        ("circuit2", {"spawn": "anywhere"}, "'spawn'"),
        ("circuit2", {"size": 4.0}, "'size'"),
        ("empty", {"maze_cells": 3}, "'maze_cells'"),
        ("maze", {"spawn_table": 8}, "'spawn_table'"),
        ("empty", {"size": float("nan")}, "'size'"),
        ("empty", {"size": 0.5}, "'size'"),
        ("empty", {"clearance": 0.1}, "'clearance'"),
        ("maze", {"maze_cell": 0.9}, "'maze_cell'"),
        ("circuit3", {}, "'circuit3'"),
        ("circuit2", {"mapping": "yes"}, "'mapping'"),
    ],
)
def test_bad_overrides_raise_naming_the_key(name, overrides, needle):
    with pytest.raises(ValueError, match=needle):
        envs.resolve_config(name, **overrides)


def test_overrides_resolve():
    cfg = envs.resolve_config("empty", size=4, max_steps=50, actions="gym-gazebo-camera")
    assert cfg.size == 4.0 and isinstance(cfg.size, float) and cfg.max_steps == 50
    assert cfg.world == "empty" and cfg.rewards == "paper" and cfg.substeps >= 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.size = 5.0  # frozen


# --- model -----------------------------------------------------------------------------------

def test_model_attributes(empty_env):
    env = empty_env
    m = env.mj_model
    assert env.num_actions == 3 and env.observation_shape == (32, 32, 1) and env.max_depth == 8.0
    cam = m.camera("depth")
    assert float(cam.fovy[0]) == pytest.approx(60.0)
    assert m.nmat >= 1 and m.nmocap == env.num_walls == 4
    angles = env.lidar_angles
    assert angles.shape == (100,) and angles[-1] - angles[0] == pytest.approx(math.radians(270))
    assert env.world_extent == pytest.approx((-3.15, 3.15, -3.15, 3.15), abs=1e-5)
    assert env.walls.shape == (4, 5) and env.walls.dtype == np.float32
    assert m.opt.timestep * env.config.substeps == pytest.approx(0.1)
    # No cylinder anywhere (MJX has no cylinder-box collision); the chassis is a 0.18 m sphere.
    assert mujoco.mjtGeom.mjGEOM_CYLINDER not in set(m.geom_type)
    assert m.geom("chassis").size[0] == pytest.approx(0.18)


def test_only_robot_wall_contacts(empty_env):
    """CPU MuJoCo with the robot overlapping a wall corner: contacts are chassis-wall only."""
    env = empty_env
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = [2.95, 2.95, 0.0]  # touching the +x and +y walls
    pos, quat = robot.walls_to_mocap(jnp.asarray(env.walls))
    d.mocap_pos[:], d.mocap_quat[:] = np.asarray(pos), np.asarray(quat)
    mujoco.mj_forward(m, d)
    chassis = m.geom("chassis").id
    pairs = {tuple(sorted((int(c.geom1), int(c.geom2)))) for c in d.contact[: d.ncon]}
    assert len(pairs) == 2
    for g1, g2 in pairs:
        other = g2 if g1 == chassis else g1
        assert chassis in (g1, g2) and m.geom(other).name.startswith("wall")


def test_walls_as_mocap_follow_the_table(empty_env):
    env = empty_env
    state = SimpleNamespace(qpos=np.zeros(3), qvel=np.zeros(3), walls=env.walls)  # no jit needed
    d = env.to_mujoco(state)
    for k, (x, y, yaw, length, thick) in enumerate(env.walls):
        g = env.mj_model.geom(f"wall{k}").id
        np.testing.assert_allclose(d.geom_xpos[g], [x, y, 0.5], atol=1e-6)
        np.testing.assert_allclose(env.mj_model.geom_size[g], [length / 2, thick / 2, 0.5],
                                   atol=1e-6)
        axis = d.geom_xmat[g].reshape(3, 3)[:, 0]
        np.testing.assert_allclose(axis, [math.cos(yaw), math.sin(yaw), 0.0], atol=1e-6)


# --- kinematics ------------------------------------------------------------------------------

def test_differential_drive_closed_form():
    wl, wr = robot.wheel_speeds(0.05, 0.3)
    np.testing.assert_allclose([wl, wr], [(0.05 - 0.3 * 0.115) / 0.035,
                                          (0.05 + 0.3 * 0.115) / 0.035])
    v, w = robot.body_twist(wl, wr)
    np.testing.assert_allclose([v, w], [0.05, 0.3], rtol=1e-6)
    v, w = robot.command_to_twist(jnp.float32(10.0), jnp.float32(0.0))  # saturates
    assert float(v) == pytest.approx(20.0 * 0.035)


def test_action_presets():
    assert envs.ACTION_PRESETS["paper"] == ((0.10, 0.0), (0.05, 0.3), (0.05, -0.3))
    assert envs.ACTION_PRESETS["gym-gazebo-camera"] == ((0.20, 0.0), (0.05, 0.2), (0.05, -0.2))


# --- rewards ---------------------------------------------------------------------------------

def _inputs(action, collision=False, lidar=None, history=(), entropy=math.inf):
    lidar = np.full(100, 2.0, np.float32) if lidar is None else lidar
    return rewards.RewardInputs(jnp.int32(action), jnp.bool_(collision), jnp.asarray(lidar),
                                jnp.asarray(history, bool), jnp.float32(entropy))


def test_paper_rewards():
    terms = rewards.PRESETS["paper"].terms
    assert float(rewards.total(terms(_inputs(0)))) == pytest.approx(1.0)
    assert float(rewards.total(terms(_inputs(2)))) == pytest.approx(-0.1)
    assert float(rewards.total(terms(_inputs(0, entropy=0.02)))) == pytest.approx(
        1 + math.tanh(0.5))
    t = terms(_inputs(1, collision=True, entropy=0.02))
    assert float(rewards.total(t)) == pytest.approx(-100.0) and set(t) == {
        "forward", "turn", "entropy", "collision"}


def test_gym_gazebo_camera_rewards():
    terms = rewards.PRESETS["gym-gazebo-camera"].terms
    lidar = np.ones(100, np.float32)
    lidar[10:20] = 3.0  # left sum 30, right sum 10 -> d = 20 / 5 = 4
    calm = [False] * 50
    assert float(rewards.total(terms(_inputs(0, lidar=lidar, history=calm)))) == \
        pytest.approx(1 / 5)
    assert float(rewards.total(terms(_inputs(1, lidar=lidar, history=calm)))) == \
        pytest.approx(0.5 / 5)
    spinning = [False] * 4 + [True] * 46
    assert float(rewards.total(terms(_inputs(1, lidar=lidar, history=spinning)))) == \
        pytest.approx(-0.5)
    assert float(rewards.total(terms(_inputs(0, lidar=lidar, history=spinning)))) == \
        pytest.approx(1 / 5)
    assert float(rewards.total(terms(_inputs(0, collision=True, history=calm)))) == -1.0


# --- worlds ----------------------------------------------------------------------------------

def test_circuit2_table_transform():
    walls = worlds.circuit2_walls()
    assert walls.shape == (12, 5) and np.all(walls[:, 4] == np.float32(0.15))
    # Row 11, (0.05, 4.675, 180 deg, 9.25) in the model frame, placed at (0, -3.85) yaw 1.567.
    c, s = math.cos(1.567), math.sin(1.567)
    np.testing.assert_allclose(walls[11, :2], [c * 0.05 - s * 4.675, -3.85 + s * 0.05 + c * 4.675],
                               atol=1e-5)
    assert math.cos(walls[11, 2] - (math.pi + 1.567)) == pytest.approx(1.0)
    assert walls[11, 3] == pytest.approx(9.25)


@pytest.mark.parametrize("n", [3, 5])
def test_maze_walls_fixed_count_and_connected(n):
    layout = worlds.maze_layout(n, 1.5)
    walls = np.asarray(jax.jit(jax.vmap(lambda k: worlds.maze_walls(k, layout)))(
        jax.random.split(jax.random.key(0), 8)))
    assert walls.shape == (8, 4 + (n - 1) ** 2, 5)
    for w in walls:
        interior = {(round(float(x), 3), round(float(y), 3)) for x, y in w[4:, :2]}
        assert len(interior) == (n - 1) ** 2  # distinct segments, none repeated
        # Union-find by hand over the open edges: one component.
        parent = list(range(n * n))

        def find(a, parent=parent):
            while parent[a] != a:
                a = parent[a]
            return a

        lo = -n * 1.5 / 2
        for i in range(n):
            for j in range(n):
                for di, dj in ((1, 0), (0, 1)):
                    k, m = i + di, j + dj
                    if k >= n or m >= n:
                        continue
                    mid = (round(lo + (i + k + 1) * 0.75, 3), round(lo + (j + m + 1) * 0.75, 3))
                    if mid not in interior:
                        parent[find(i * n + j)] = find(k * n + m)
        assert len({find(a) for a in range(n * n)}) == 1
