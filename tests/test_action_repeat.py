"""``env.action_repeat``: one step call holds its action for k control steps.

The reference is the same env without the repeat, stepped k times by hand (stopping at the
episode's end): rewards, reward terms and map gains summed, the rest the last step's.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

import envs
from bac.report import gate

K = 4


def _envs(**overrides):
    kw = {"physics": "kinematic", **overrides}
    return envs.make("circuit2", **kw), envs.make("circuit2", action_repeat=K, **kw)


def _by_hand(step1, state, action):
    """K control steps of the unrepeated env, stopping at done: (state, reward, done, info,
    reward terms, map_info_gain), the rewards, terms and gains summed."""
    total, terms, gain = 0.0, None, 0.0
    for _ in range(K):
        state, _, reward, done, info = step1(state, action)
        total += float(reward)
        step_terms = {k: float(v) for k, v in info["reward_terms"].items()}
        terms = step_terms if terms is None else {k: terms[k] + v for k, v in step_terms.items()}
        gain += float(info.get("map_info_gain", 0.0))
        if bool(done):
            break
    return state, total, bool(done), info, terms, gain


@pytest.mark.parametrize("mapping", [False, True], ids=["no-map", "map"])
def test_one_call_is_k_control_steps_up_to_the_collision(mapping):
    # odometry noise off: the map then does not depend on how the keys are split
    env1, envk = _envs(mapping=mapping, odometry_noise=0.0, max_steps=5000)
    step1, stepk = jax.jit(env1.step), jax.jit(envk.step)
    s1, o1 = env1.reset(jax.random.key(7))
    sk, ok = envk.reset(jax.random.key(7))
    np.testing.assert_array_equal(o1, ok)
    actions = [1, 1, 2] + [0] * 400  # a few turns, then straight on into a wall
    calls = 0
    for a in actions:
        calls += 1
        s1, ref, done1, info1, terms1, gain1 = _by_hand(step1, s1, a)
        sk, _, reward, done, info = stepk(sk, a)
        assert bool(done) == done1
        assert float(reward) == pytest.approx(ref, abs=1e-4)
        for k, v in terms1.items():
            assert float(info["reward_terms"][k]) == pytest.approx(v, abs=1e-4), k
        for key in ("terminated", "truncated", "collision", "episode_length"):
            assert int(info[key]) == int(info1[key]), key
        np.testing.assert_allclose(info["pose"], info1["pose"], atol=1e-5)
        np.testing.assert_allclose(info["final_obs"], info1["final_obs"], atol=1e-6)
        np.testing.assert_allclose(info["lidar"], info1["lidar"], atol=1e-5)
        assert float(info["episode_return"]) == pytest.approx(float(info1["episode_return"]),
                                                              abs=1e-3)
        if mapping:
            assert float(info["map_info_gain"]) == pytest.approx(gain1, abs=1e-4)
            for key in ("map_entropy", "explored_fraction", "map_accuracy"):
                assert float(info[key]) == pytest.approx(float(info1[key]), abs=1e-6), key
        if done1:
            break
    assert done1 and bool(info["collision"]) and calls > 3, "the episode should end in the wall"


@pytest.mark.heavy
def test_episode_limit_counts_control_steps():
    env1, envk = _envs(mapping=False, max_steps=10)
    assert (env1.max_steps, envk.max_steps) == (10, 3)  # step calls: 4 + 4 + 2 control steps
    assert envk.control_dt == pytest.approx(K * env1.control_dt)
    assert envk.action_repeat == K and env1.action_repeat == 1
    state, _ = envk.reset(jax.random.key(0), pose=np.asarray(envk.world.start))
    lengths = []
    for _ in range(3):
        state, _, reward, done, info = envk.step(state, 1)  # turning in place: no collision
        lengths.append(int(info["episode_length"]))
    assert lengths == [4, 8, 10]
    assert bool(done) and bool(info["truncated"]) and not bool(info["terminated"])
    assert float(reward) == pytest.approx(2 * -0.1, abs=0.05)  # two turn steps (+ map term)
    # the gate's episodes last the env's own limit in step calls, so reaching it is survival
    assert gate.gate_steps(envk, 500) == 3 and gate.gate_steps(env1, 5) == 5


def test_bad_action_repeat_is_one_clear_error():
    for bad in (0, -1, 2.5, 101):
        with pytest.raises(ValueError, match="action_repeat"):
            envs.make("circuit2", action_repeat=bad)
