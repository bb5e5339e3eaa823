"""The Gymnasium adapter (envs.gym): Gymnasium's own checker, a 1000-step vector smoke test with
the documented NEXT_STEP autoreset, and SAME_STEP against the functional env run directly."""

import subprocess
import sys
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from _subproc import clean_env  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402

from envs import gym as egym  # noqa: E402

# A small world, short episodes (so the smoke test crosses many episode ends), no map: fast.
SMALL = {"max_steps": 12, "mapping": False, "spawn_table": 8}


def _can_render(env) -> bool:
    try:
        env.render()
        return True
    except RuntimeError:  # no headless OpenGL here (envs.render's one-line backend error)
        return False


@pytest.mark.heavy
def test_single_env_passes_gymnasiums_checker():
    # In a fresh process: in one that had run the env tests' programs first, MuJoCo's EGL
    # renderer aborted the whole process (seen under pytest's fd capture, at any XLA level).
    proc = subprocess.run([sys.executable, "-c", "import test_gym; test_gym.check_single_env()"],
                          cwd=Path(__file__).parent, capture_output=True, text=True, timeout=600,
                          env=clean_env(PYTHONPATH=str(Path(__file__).resolve().parents[1])))
    assert proc.returncode == 0, proc.stderr[-3000:]


def check_single_env():
    """Gymnasium's checker on one registered env, its render, and its episode end."""
    # a registered id: the "module:" part imports envs.gym, which registers bac/*-v0
    env = gymnasium.make("envs.gym:bac/Empty-v0", render_size=(64, 48), **SMALL)
    assert env.spec.id == "bac/Empty-v0" and env.unwrapped.spec.kwargs["name"] == "empty"
    assert isinstance(env.unwrapped, egym.GymEnv)
    assert isinstance(env, gymnasium.Env) and not isinstance(env, gymnasium.vector.VectorEnv)
    assert env.observation_space == gymnasium.spaces.Box(0.0, 1.0, (32, 32, 1), np.float32)
    assert env.action_space == gymnasium.spaces.Discrete(3)
    env.reset(seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=not _can_render(env))
    gym_warnings = [str(w.message) for w in caught if "gymnasium" in w.filename]
    assert not gym_warnings, gym_warnings  # the "no spec" warning included
    frame = env.render() if _can_render(env) else np.zeros((48, 64, 3), np.uint8)
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    # no autoreset: the step that ends the episode returns its last observation, not a new one
    env.reset(seed=1)
    for t in range(1, SMALL["max_steps"] + 1):  # noqa: B007 - t is read after the loop
        obs, reward, terminated, truncated, info = env.step(0)
        if terminated or truncated:
            break
    assert terminated or truncated
    assert int(info["episode_length"]) == t
    assert truncated == (t == SMALL["max_steps"] and not terminated)
    with pytest.raises(ValueError, match="in \\{0, ..., 2\\}"):
        env.step(3)


def test_every_world_is_registered_with_a_vector_entry_point():
    assert set(egym.IDS) == {"bac/Circuit2-v0", "bac/Empty-v0", "bac/Maze-v0"}
    egym.register()  # again: a no-op
    for env_id, name in egym.IDS.items():
        spec = gymnasium.spec(env_id)
        assert spec.kwargs == {"name": name} and spec.vector_entry_point is egym.make_vector
    venv = gymnasium.make_vec("bac/Empty-v0", num_envs=3, vectorization_mode="vector_entry_point",
                              **SMALL)  # built, not stepped: nothing compiles
    assert isinstance(venv, egym.GymVectorEnv) and venv.num_envs == 3
    assert venv.spec.id == "bac/Empty-v0" and venv.metadata["autoreset_mode"] == \
        AutoresetMode.NEXT_STEP


@pytest.mark.heavy
def test_vector_env_1000_random_steps_next_step_autoreset():
    n, max_steps = 4, SMALL["max_steps"]
    env = egym.make("empty", num_envs=n, **SMALL)
    assert isinstance(env, gymnasium.vector.VectorEnv) and env.num_envs == n
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.single_action_space == gymnasium.spaces.Discrete(3)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (n, 32, 32, 1) and obs in env.observation_space
    env.action_space.seed(0)
    ended = np.zeros(n, bool)  # the previous step ended that sub-env's episode
    length = np.zeros(n, int)  # steps of the current episode, counted here
    episodes = 0
    for _ in range(1000):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.shape == (n, 32, 32, 1) and obs.dtype == np.float32
        assert obs.min() >= 0.0 and obs.max() <= 1.0 and np.all(np.isfinite(reward))
        assert not np.any(terminated & truncated)
        # Gymnasium's NEXT_STEP rule: the step after an episode end is the reset step
        assert np.all(reward[ended] == 0.0) and not np.any((terminated | truncated)[ended])
        assert np.array_equal(info["_episode_length"], ~ended)
        length = np.where(ended, 0, length + 1)
        assert np.array_equal(info["episode_length"][~ended], length[~ended])
        # the time limit truncates at exactly max_steps (a collision first terminates)
        assert np.array_equal(truncated, (length == max_steps) & ~terminated & ~ended)
        ended = terminated | truncated
        episodes += int(ended.sum())
    assert episodes >= 1000 * n // (max_steps + 1) // 2  # many episodes, so many resets seen
    with pytest.raises(ValueError, match="expected shape \\(4,\\)"):
        env.step(np.zeros(3, np.int64))


@pytest.mark.slow
def test_same_step_mode_matches_the_functional_env():
    n, seed, steps = 3, 5, 30
    env = egym.make("empty", num_envs=n, autoreset_mode="same_step", **SMALL)
    assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, _ = env.reset(seed=seed)
    # reference: the functional env vmapped by hand, from the keys the adapter draws
    ref_env = env.functional
    keys = egym._keys(gymnasium.utils.seeding.np_random(seed)[0], n)
    state, ref_obs = jax.jit(jax.vmap(ref_env.reset))(keys)
    np.testing.assert_array_equal(obs, np.asarray(ref_obs))
    step = jax.jit(jax.vmap(ref_env.step))
    rng = np.random.default_rng(0)
    for _ in range(steps):
        a = rng.integers(0, 3, n)
        obs, reward, terminated, truncated, info = env.step(a)
        state, ref_obs, ref_reward, ref_done, ref_info = step(state, jax.numpy.asarray(a))
        np.testing.assert_array_equal(obs, np.asarray(ref_obs))
        np.testing.assert_array_equal(reward, np.asarray(ref_reward))
        np.testing.assert_array_equal(terminated | truncated, np.asarray(ref_done))
        done = np.asarray(ref_done)
        np.testing.assert_array_equal(info["_final_obs"], done)
        np.testing.assert_array_equal(info["final_obs"][done],
                                      np.asarray(ref_info["final_obs"])[done])
