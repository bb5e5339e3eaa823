"""envs.contract: check(env) over envs.Env and every stand-in env of the tests; the sensor
geometry the logs draw is the env's own (a LaserScan of an env with a shorter lidar range)."""

from __future__ import annotations

import importlib

import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import contract

# the stand-in envs of the tests (module, class name, what reads them: trainer or evaluator)
STAND_INS = [("test_train", "CoinEnv", "train"), ("test_train", "LimitedCoinEnv", "train"),
             ("_stand_in", "NoiseEnv", "train"),
             ("test_evaluate", "ToyEnv", "eval"), ("test_evaluate", "ToyMapEnv", "eval"),
             ("test_evaluate", "ToyDepthEnv", "eval"), ("test_evaluate", "ToyActionEnv", "eval"),
             ("test_gate", "LineEnv", "eval")]


@pytest.fixture(scope="module")
def short_lidar_env():
    """envs.Env with lidar_max_range overridden (3.5 m instead of the 8 m default)."""
    return envs.make("empty", size=4.0, lidar_max_range=3.5, lidar_beams=8)


@pytest.mark.parametrize("module,name,reads", STAND_INS,
                         ids=[f"{m}.{n}" for m, n, _ in STAND_INS])
def test_stand_in_envs_keep_the_contract(module, name, reads):
    contract.check(getattr(importlib.import_module(module), name)(), reads)


def test_env_keeps_the_contract_and_declares_its_limit_and_sensors(short_lidar_env):
    env = short_lidar_env
    contract.check(env)  # the trainer's keys: a superset of the evaluator's
    assert env.max_steps == env.config.max_steps == 1000  # the EnvConfig default
    from test_train import CoinEnv, LimitedCoinEnv

    from bac.rl.rollout import _step_limit

    # the rollout reads the declared limit (a stand-in without one: None, every-step values)
    assert (_step_limit(env), _step_limit(LimitedCoinEnv()), _step_limit(CoinEnv())) == \
        (1000, 5, None)
    g = env.sensor_geometry
    assert g.lidar_max_range == 3.5 and g.camera_pixels == (32, 32)
    assert g.camera_fovy_deg == pytest.approx(60.0)  # the MJCF camera's fovy
    assert (g.lidar_angle_min, g.lidar_angle_max) == pytest.approx(
        (-np.radians(135.0), np.radians(135.0)))  # 270 degrees, centred on the heading


class _Broken(contract.EnvContract):
    num_actions = 2
    observation_shape = (4, 4, 1)
    max_steps = 0

    def reset(self, key, pose=None):
        return jnp.int32(0), jnp.zeros((4, 4, 1))

    def step(self, state, action):
        return state, jnp.zeros((3, 4, 1)), jnp.float32(1), jnp.int32(0), {"pose": jnp.zeros(3)}


def test_check_names_each_break():
    with pytest.raises(TypeError, match=r"max_steps 0 is neither None nor a positive int"):
        contract.check(_Broken())

    class Unlimited(_Broken):
        max_steps = None

    with pytest.raises(TypeError) as e:
        contract.check(Unlimited())
    text = str(e.value)
    assert "step's obs has shape (3, 4, 1)" in text and "done is int32[], not a bool" in text
    assert "info lacks terminated, truncated, final_obs" in text
    with pytest.raises(TypeError, match="info lacks collision"):
        contract.check(Unlimited(), "eval")


def test_laser_scan_uses_the_envs_overridden_range(tmp_path, short_lidar_env):
    """The logged LaserScan clips at the env's 3.5 m (a beam without a return reads 3.5, not
    the default 8 m), and spans the env's beams."""
    from test_mcap import read_segment

    from bac.io.runlog import RunLog

    g = short_lidar_env.sensor_geometry
    log = RunLog(tmp_path, ["update", "moving_average_reward"], steps_per_update=2,
                 rollout_steps=2, t0_ns=0, mcap=True, trajectory_points=10, segment_updates=10,
                 sensor_geometry=g)
    trace = {"pose": np.zeros((1, 2, 3)), "done": np.zeros((1, 2), bool),
             "action": np.zeros(1, int), "probs": np.full((1, 3), 1 / 3),
             "cov": np.zeros((1, 3, 3)), "depth": np.zeros((1, 32, 32)),
             "lidar": np.array([[1.0, 5.0, np.inf, 3.0, 2.0, 3.5, 0.5, 9.0]])}
    log.record({"update": np.array([1]), "moving_average_reward": np.array([0.0])}, trace,
               np.zeros((1, 5), np.float32), 1.0)
    log.close()
    (path,) = sorted(tmp_path.glob("train-*.mcap"))
    _, msgs = read_segment(path)
    (scan,) = [m[4] for m in msgs if m[0] == "/robot/lidar"]
    assert scan["ranges"] == [1.0, 3.5, 3.5, 3.0, 2.0, 3.5, 0.5, 3.5]
    assert (scan["start_angle"], scan["end_angle"]) == pytest.approx(
        (-np.radians(135.0), np.radians(135.0)))
    cal = next(m[4] for m in msgs if m[0] == "/robot/camera_info")
    assert cal["height"] == 32 and cal["width"] == 32
