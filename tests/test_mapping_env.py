"""Mapping inside the env: map state in EnvState, info signals, entropy reward, mapping off.

Compiled rollouts are shared per module; batches are small (CPU CI).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import mapping as M
from envs import worlds

TURN = 1  # left: 0.05 m/s with 0.3 rad/s (paper preset), an arc of radius ~0.17 m
MAP_KEYS = ("map_entropy", "explored_fraction", "map_accuracy", "pose_error")


@functools.cache
def rollout_fn(env):
    """jit: (state, actions [T]) -> (final state, (rewards, infos)) for one env (cached per env,
    so tests share compilations)."""
    @jax.jit
    def run(state, actions):
        def body(state, a):
            state, _, reward, _, info = env.step(state, a)
            return state, (reward, info)

        return jax.lax.scan(body, state, actions)

    return run


def room_truth(size, cfg):
    """Independent truth for the axis-aligned ``empty`` room: a cell is occupied when its square
    overlaps a wall rectangle (closed-form interval test per axis)."""
    xs, ys = M.cell_centers(cfg)
    occ = np.zeros(cfg.shape, bool)
    h = cfg.cell_size / 2
    for x, y, yaw, length, thick in worlds.room_walls(size):
        hx, hy = (length / 2, thick / 2) if abs(math.sin(yaw)) < 0.5 else (thick / 2, length / 2)
        occ |= ((np.abs(xs[None, :] - x) < hx + h - 1e-4)
                & (np.abs(ys[:, None] - y) < hy + h - 1e-4))
    return occ


# The tests of this fixture are one xdist group: one worker computes it (a compiled 120-step
# MJX rollout) and runs them all, instead of each worker that takes one computing its own.
ON_TURNING = pytest.mark.xdist_group("mapping-env-turning")


@pytest.fixture(scope="module")
def turning():
    env = envs.make("empty", odometry_noise=0.0)
    state, _ = env.reset(jax.random.PRNGKey(0), pose=jnp.array([0.3, -0.2, 0.1]))
    final, (rewards, info) = rollout_fn(env)(state, jnp.full(120, TURN, jnp.int32))
    return env, final, np.asarray(rewards), jax.tree.map(np.asarray, info)


@pytest.mark.slow
@ON_TURNING
def test_info_has_map_signals_in_range(turning):
    _, _, _, info = turning
    for k in MAP_KEYS:
        assert info[k].shape == (120,) and info[k].dtype == np.float32
        assert np.all(np.isfinite(info[k]))
    for k in ("map_entropy", "explored_fraction", "map_accuracy"):
        assert np.all((info[k] >= 0) & (info[k] <= 1))
    np.testing.assert_allclose(info["pose_error"], 0.0, atol=1e-5)  # odometry_noise=0: dead
    # reckoning reproduces the pose up to float rounding
    assert not info["collision"].any()


@pytest.mark.slow
@ON_TURNING
def test_turning_in_empty_room_agrees_with_truth(turning):
    env, final, _, info = turning
    cfg = env.mapper.config
    grid = np.asarray(final.map_state.map.grid)
    seen = grid != 0
    truth = room_truth(env.config.size, cfg)
    assert np.mean((grid > 0)[seen] == truth[seen]) >= 0.95
    explored = info["explored_fraction"]
    assert explored[-1] > explored[0] + 0.3 and np.all(np.diff(explored) >= 0)
    grows = np.diff(explored) > 0
    assert grows.sum() >= 20
    assert np.all(np.diff(info["map_entropy"])[grows] <= 1e-7), "entropy rose while exploring"


@pytest.mark.slow
@ON_TURNING
def test_paper_reward_uses_the_map_entropy(turning):
    _, _, rewards, info = turning
    terms = info["reward_terms"]
    expected = np.tanh(0.01 / info["map_entropy"].astype(np.float64))
    np.testing.assert_allclose(terms["entropy"], expected, rtol=1e-5)
    assert np.all(terms["entropy"] > 0)
    np.testing.assert_allclose(rewards, -0.1 + expected, rtol=1e-5, atol=1e-6)  # turns only


ON_EXPLORE = pytest.mark.xdist_group("mapping-env-explore")  # the env and its rollout, shared


@pytest.fixture(scope="module")
def explore_env():
    return envs.make("empty", rewards="explore", odometry_noise=0.2, map_cell_size=0.1)


@pytest.mark.heavy
@ON_EXPLORE
def test_vmap_step_equals_single_steps(explore_env):
    env = explore_env
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    actions = jnp.array([[0, 1, 2, 0], [1, 1, 0, 2]], jnp.int32)
    run = rollout_fn(env)
    batched_reset = jax.vmap(env.reset)(keys)[0]
    batched = jax.jit(jax.vmap(run))(batched_reset, actions)
    for i in range(2):
        single = run(env.reset(keys[i])[0], actions[i])
        for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(batched), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], rtol=1e-5, atol=1e-6)
    assert np.asarray(batched[0].map_state.map.grid).any()


@ON_EXPLORE
def test_explore_reward_is_information_gain(explore_env):
    env = explore_env
    state, _ = env.reset(jax.random.PRNGKey(5))
    _, (rewards, info) = rollout_fn(env)(state, jnp.array([1, 1, 0, 2], jnp.int32))
    terms = jax.tree.map(np.asarray, info["reward_terms"])
    assert set(terms) == {"info_gain", "collision"}
    # Gain = entropy decrease x grid area (bits m^2); the first step starts from an empty map.
    area = env.mapper.config.area
    entropy = np.concatenate([[1.0], np.asarray(info["map_entropy"], np.float64)])
    alive = ~np.asarray(info["collision"])
    np.testing.assert_allclose(terms["info_gain"], alive * -np.diff(entropy) * area, rtol=1e-4,
                               atol=1e-5)
    assert terms["info_gain"][0] > 1.0  # the first scan reveals square metres
    np.testing.assert_allclose(np.asarray(rewards), terms["info_gain"] + terms["collision"])


def test_mapping_off_has_no_map_state():
    env = envs.make("empty", mapping=False)
    state, _ = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    _, _, _, _, info = jax.eval_shape(env.step, state, jnp.int32(0))
    assert env.mapper is None and state.map_state == ()
    assert not set(MAP_KEYS) & set(info)
    assert "entropy" in info["reward_terms"]  # the paper term is still there, and 0


def test_mapping_overrides_are_validated():
    with pytest.raises(ValueError, match="map_cell_size"):
        envs.make("empty", map_cell_size=0.0)
    with pytest.raises(ValueError, match="odometry_noise"):
        envs.make("empty", odometry_noise=-0.1)
    with pytest.raises(ValueError, match="mapping"):
        envs.make("empty", mapping="yes")
    with pytest.raises(ValueError, match="explore"):
        envs.make("empty", rewards="explore", mapping=False)
