"""The competence gate's wiring (bac.report.gate) on stand-in episodes whose every number is
known by hand (issue 42's mutation check): which states it keeps for the swap test, when an
episode counts as survived, the two action rules, the per-seed parts at their thresholds, and
the lines that report them."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac import eval as ev
from bac.report import gate
from envs.contract import EnvContract

T_SCALE = 50.0  # the image's pixel (0, 0) shows t / T_SCALE


class S(NamedTuple):
    t: jax.Array
    tag: jax.Array


class GateEnv(EnvContract):
    """Reward 0.5 per step; the episode ends at step ``end`` (a collision there when
    ``crash``); pixel (0, 0) shows t / 50, pixel (1, 1) a value drawn at reset from the key."""

    num_actions = 3
    observation_shape = (2, 2, 1)

    def __init__(self, end=50, crash=False, max_steps=None):
        self.end, self.crash, self.max_steps = end, crash, max_steps

    def _obs(self, s):
        img = jnp.zeros((2, 2, 1), jnp.float32).at[0, 0, 0].set(s.t / T_SCALE)
        return img.at[1, 1, 0].set(s.tag)

    def reset(self, key, pose=None):
        s = S(jnp.int32(0), jax.random.uniform(key))
        return s, self._obs(s)

    def step(self, state, action):
        t = state.t + 1
        done = t >= self.end
        new = S(jnp.where(done, 0, t), state.tag)
        return new, self._obs(new), jnp.float32(0.5), done, {"collision": done & self.crash}


def turning(params, obs):
    """Forward, but the odd rows of the batch turn (action 1) at t = params["turn_at"]."""
    t = jnp.round(obs[:, 0, 0, 0] * T_SCALE)
    odd = jnp.arange(obs.shape[0]) % 2 == 1
    p = jax.nn.one_hot(jnp.where(odd & (t == params["turn_at"]), 1, 0), 3)
    return p, jnp.zeros(p.shape + (3,))


def coin(params, obs):
    """Half forward, half left: greedy takes forward (the first maximum), sampling both."""
    p = jnp.tile(jnp.array([0.5, 0.5, 0.0]), (obs.shape[0], 1))
    return p, jnp.zeros(p.shape + (3,))


PARAMS = {"turn_at": 10}


def test_gate_episodes_keeps_every_25th_state_and_the_returns():
    env = GateEnv(end=50)
    roll = gate.make_gate_rollout(env, turning, 50)  # one compile for the four calls
    eps = gate.gate_episodes(env, turning, PARAMS, episodes=4, max_steps=50, rollout=roll)
    assert np.issubdtype(eps.length.dtype, np.integer)
    assert np.issubdtype(eps.action_counts.dtype, np.integer)
    np.testing.assert_array_equal(eps.length, 50)
    np.testing.assert_allclose(eps.episode_return, 25.0)  # 50 steps of 0.5
    np.testing.assert_array_equal(eps.action_counts, [[50, 0, 0], [49, 1, 0]] * 2)
    # the states at t = 0 and t = 25 of each of the 4 episodes, slot by slot
    t = np.round(eps.snapshots[:, 0, 0, 0] * T_SCALE)
    np.testing.assert_array_equal(t, [0] * 4 + [25] * 4)
    # the default evaluation seed is 0: the same starts; seed 1 draws others
    tags = eps.snapshots[:4, 1, 1, 0]
    again = gate.gate_episodes(env, turning, PARAMS, episodes=4, max_steps=50, seed=0,
                               rollout=roll)
    other = gate.gate_episodes(env, turning, PARAMS, episodes=4, max_steps=50, seed=1,
                               rollout=roll)
    np.testing.assert_array_equal(again.snapshots[:4, 1, 1, 0], tags)
    assert not np.array_equal(other.snapshots[:4, 1, 1, 0], tags)
    with pytest.raises(ValueError, match="rule: must be one of"):
        gate.gate_episodes(env, turning, PARAMS, episodes=4, max_steps=50, rule="argmax")


def test_gate_rules_greedy_and_sampled():
    env = GateEnv(end=50)
    roll = gate.make_gate_rollout(env, coin, 50)
    greedy = gate.gate_episodes(env, coin, None, episodes=8, max_steps=50, rollout=roll)
    assert (greedy.action_counts[:, 1] == 0).all()
    drawn = gate.gate_episodes(env, coin, None, episodes=8, max_steps=50, rule="sample",
                               rollout=roll)
    share = drawn.action_counts[:, 1].sum() / 400
    assert abs(share - 0.5) < 4 * np.sqrt(0.25 / 400), share
    assert drawn.action_counts[:, 2].sum() == 0


@pytest.mark.parametrize("env,survived,length", [
    (GateEnv(end=10), False, 10),  # over before the step cap, no collision: not survived
    (GateEnv(end=20, crash=True), False, 20),  # the full length, but ended in a collision
    (GateEnv(end=10, max_steps=10), True, 10),  # the env's own limit, shorter than the cap
])
def test_survived_is_the_full_length_without_a_collision(env, survived, length):
    eps = gate.gate_episodes(env, turning, PARAMS, episodes=2, max_steps=20)
    np.testing.assert_array_equal(eps.length, length)
    assert eps.survived.tolist() == [survived] * 2


def test_gate_steps_is_the_shorter_limit():
    assert gate.gate_steps(GateEnv(max_steps=10), 20) == 10
    assert gate.gate_steps(GateEnv(max_steps=np.int64(30)), 20) == 20
    assert gate.gate_steps(GateEnv(max_steps=np.int64(7)), 20) == 7
    assert gate.gate_steps(GateEnv(), 20) == 20


def _eps(counts, ret=(1.0,), survived=(True,)):
    counts = np.asarray(counts)
    return gate.GateEpisodes(np.asarray(ret, float), counts.sum(1), np.asarray(survived),
                             counts[:, 0] == counts.sum(1), counts, np.zeros((0, 2, 2, 1)))


def test_gate_row_of_hand_made_episodes():
    row = gate.gate_row(_eps([[1, 0, 0]]), 0.3)  # one episode of one step
    assert row == {"reward": 1.0, "survival": 1.0, "forward_clone_rate": 1.0,
                   "image_swap_change": 0.3, "max_action_share": 1.0, "action_share_0": 1.0,
                   "action_share_1": 0.0, "action_share_2": 0.0}
    row = gate.gate_row(_eps([[3, 1, 0], [0, 0, 4]], ret=(2.0, 4.0), survived=(True, False)),
                        0.0)
    assert row["reward"] == 3.0 and row["survival"] == 0.5
    assert row["action_share_2"] == 0.5 and row["max_action_share"] == 0.5
    assert row["forward_clone_rate"] == 0.0
    assert gate.gate_row(_eps(np.zeros((1, 3), int)), 0.0)["max_action_share"] == 0.0


def test_image_swap_change_with_two_states_and_params():
    imgs = np.stack([np.full((2, 2, 1), v, np.float32) for v in (0.2, 0.8)])

    def by_threshold(params, obs):
        return (obs[:, 0, 0, 0] > params["cut"]).astype(jnp.int32)

    assert gate.image_swap_change(by_threshold, {"cut": 0.5}, imgs) == 1.0
    assert gate.image_swap_change(by_threshold, {"cut": 0.9}, imgs) == 0.0
    six = np.stack([np.full((2, 2, 1), v, np.float32) for v in (0.1, 0.2, 0.3, 0.4, 0.8, 0.9)])
    cls = np.array([0, 0, 0, 0, 1, 1])
    by_seed = [np.mean(cls != cls[gate.swap_permutation(6, seed)]) for seed in (0, 1)]
    assert by_seed == pytest.approx([1 / 3, 2 / 3])  # the seed matters here
    assert gate.image_swap_change(by_threshold, {"cut": 0.5}, six) == pytest.approx(by_seed[0])
    assert gate.image_swap_change(by_threshold, {"cut": 0.5}, six, seed=1) == pytest.approx(
        by_seed[1])
    np.testing.assert_array_equal(gate.swap_permutation(6), gate.swap_permutation(6, seed=0))


def test_passes_at_the_thresholds():
    th = gate.GATE_DEFAULTS
    at = {"image_swap_change": th["min_swap_change"],
          "forward_clone_rate": th["max_forward_clone"],
          "max_action_share": th["max_action_share"]}
    assert gate.passes(at) == {"uses_eyes": True, "not_forward_clone": True,
                               "not_collapsed": True}
    off = {"image_swap_change": 0.09, "forward_clone_rate": 0.21, "max_action_share": 0.96}
    assert gate.passes(off) == {"uses_eyes": False, "not_forward_clone": False,
                                "not_collapsed": False}
    assert gate.passes(off, {"min_swap_change": 0.05})["uses_eyes"]


TH = {"min_swap_change": 0.1, "max_forward_clone": 0.2, "max_action_share": 0.9,
      "min_seed_share": 0.5}


def _row(model, seed, swap, clone, share):
    return {"model": model, "train_seed": seed, "image_swap_change": swap,
            "forward_clone_rate": clone, "max_action_share": share}


def test_gate_checks_per_model_at_the_thresholds_and_their_text():
    rows = [_row("bayes", 0, 0.1, 0.2, 0.9), _row("bayes", 1, 0.3, 0.0, 0.5),
            _row("det", 0, 0.05, 0.5, 0.99), _row("det", 1, 0.0, 0.3, 0.95),
            _row("det", 2, 0.4, 0.1, 0.5)]
    checks = gate.gate_checks(rows, TH)
    got = {(c.model, c.name): c for c in checks}
    assert [(c.model, c.name) for c in checks] == [(m, p) for m in ("bayes", "det")
                                                   for p in gate.PARTS[1:4]]
    # Bayes is exactly at every threshold on seed 0: it passes all three on both seeds
    for part in gate.PARTS[1:4]:
        assert got[("bayes", part)].passed
        assert got[("bayes", part)].text.endswith("on 1 of 2 seeds)")  # no failing list
    assert got[("bayes", "uses its eyes")].text == (
        "image_swap_change per seed 0.10, 0.30 (need ≥ 0.1 on 1 of 2 seeds)")
    eyes = got[("det", "uses its eyes")]
    assert not eyes.passed  # 1 of 3 seeds, 2 needed
    assert eyes.text == ("image_swap_change per seed 0.05, 0.00, 0.40 (need ≥ 0.1 on 2 of 3 "
                         "seeds); failing: seed 0, seed 1")
    assert got[("det", "not a straight-line driver")].text.startswith(
        "forward_clone_rate per seed 0.50, 0.30, 0.10 (need ≤ 0.2 on 2 of 3 seeds)")
    assert got[("det", "not collapsed")].text.startswith(
        "max_action_share per seed 0.99, 0.95, 0.50 (need ≤ 0.9 on 2 of 3 seeds)")
    assert gate.gate_checks(rows, TH, models=("det",))[0].model == "det"


def test_part_lines_and_failing_in_part_order():
    checks = [gate.Check("not collapsed", "det", False, "c"),
              gate.Check("uses its eyes", "bayes", True, "a"),
              gate.Check("uses its eyes", "det", False, "b"),
              gate.Check("an unknown part", "det", False, "d")]
    assert gate.failing(checks) == ["det: uses its eyes", "det: not collapsed",
                                    "det: an unknown part"]
    lines = gate.part_lines(checks)
    assert lines == [f"2. **uses its eyes**: {gate.PART_TITLES['uses its eyes']}. "
                     "bayes passes (a); det FAILS (b).",
                     f"4. **not collapsed**: {gate.PART_TITLES['not collapsed']}. "
                     "det FAILS (c)."]


def test_gate_thresholds_from_the_settings():
    s = ev.EvalSettings(episodes=4, seeds=(0,), gate_min_swap_change=0.2,
                        gate_max_forward_clone=0.3, gate_max_action_share=0.8,
                        gate_min_seed_share=0.6)
    assert gate.gate_thresholds(s) == {"min_swap_change": 0.2, "max_forward_clone": 0.3,
                                       "max_action_share": 0.8, "min_seed_share": 0.6}


def test_beats_fixed_mean_and_integer_rewards():
    got = gate.beats_fixed([7, 8, 9], 5)  # t = 3 / (1 / sqrt 3) with 2 df: p = 0.018
    assert got["mean_minus_fixed"] == 3.0 and got["beats"]
    assert gate.beats_fixed(np.array([5.0, 5.0]), 5.0) == {"mean_minus_fixed": 0.0, "p": 1.0,
                                                          "beats": False}


# --------------------------------------------------------------------- seed_rows' own episodes


def late_turn(params, obs):
    """Forward before t = params["from"], left (action 1) from then on."""
    t = jnp.round(obs[:, 0, 0, 0] * T_SCALE)
    p = jax.nn.one_hot(jnp.where(t >= params["from"], 1, 0), 3)
    return p, jnp.zeros(p.shape + (3,))


class CrashOnLeft(GateEnv):
    """GateEnv whose action 1 (left) is a collision."""

    def step(self, state, action):
        new, obs, reward, done, info = super().step(state, action)
        crash = action == 1
        new = S(jnp.where(crash, 0, new.t), new.tag)
        return new, obs, reward, done | crash, {"collision": info["collision"] | crash}


class _Model(NamedTuple):
    name: str
    apply: object


def _clean(counts, seed=0):
    from bac.eval.levels import LevelResult

    counts = np.asarray(counts)
    n = len(counts)
    z = np.zeros(n)
    return LevelResult("det", "gaussian", 0.0, np.zeros(n, int), np.ones(n), counts.sum(1),
                       np.zeros(n, bool), np.zeros(n, bool), z, z.astype(int), z, z,
                       np.zeros((2, 2)), action_counts=counts, train_seed=seed)


def test_seed_rows_swap_each_seeds_permutation():
    """The swap test of training seed i uses swap_permutation(., seed=i): here 6 visited states
    (t = 0 and t = 25 of 3 episodes) of two classes, where seeds 0 and 1 differ."""
    params = {"from": 25}
    rows = gate.seed_rows(GateEnv(end=50), _Model("det", late_turn), [params, params],
                          [_clean([[50, 0, 0]]), _clean([[50, 0, 0]], 1)], episodes=3,
                          max_steps=50)
    cls = np.array([0, 0, 0, 1, 1, 1])  # the greedy action of each kept state
    want = [np.mean(cls != cls[gate.swap_permutation(6, seed)]) for seed in (0, 1)]
    assert want[0] != want[1]
    assert [r["image_swap_change"] for r in rows] == pytest.approx(want)
    assert [r["swap_states"] for r in rows] == [6, 6]
    assert [r["train_seed"] for r in rows] == [0, 1] and rows[0]["model"] == "det"
    with pytest.raises(ValueError):  # one clean result for two seeds' parameters
        gate.seed_rows(GateEnv(end=50), _Model("det", late_turn), [params, params],
                       [_clean([[50, 0, 0]])], episodes=3, max_steps=50)


def test_seed_rows_sampled_rule_and_its_step_limit():
    crash = gate.seed_rows(CrashOnLeft(end=20), _Model("det", coin), [None],
                           [_clean([[1, 0, 0]])], episodes=8, max_steps=20)[0]
    # greedy never turns left; the sampled rule does, and crashes
    assert crash["sampled_survival"] < 0.5 and crash["sampled_reward"] < 10.0
    assert crash["image_swap_change"] == 0.0  # every state's greedy action is forward
    # the clean result of one 1-step episode: all of its one step on forward
    assert crash["max_action_share"] == 1.0 and crash["action_share_0"] == 1.0
    assert crash["forward_clone_rate"] == 1.0 and crash["reward"] == 1.0
    short = gate.seed_rows(GateEnv(end=10, max_steps=10), _Model("det", coin), [None],
                           [_clean([[3, 1, 0]])], episodes=2, max_steps=20)[0]
    # the env's own limit (10 steps) is the full length: surviving it is surviving
    assert short["sampled_survival"] == 1.0 and short["sampled_reward"] == 5.0


def test_gate_episode_numbers_are_float64_and_float32_rewards_are_summed_so():
    eps = gate.gate_episodes(GateEnv(end=10), turning, PARAMS, episodes=2, max_steps=10)
    assert eps.episode_return.dtype == np.float64
    r = np.array([10000.1, 10000.3, 10000.2, 10000.45], np.float32)
    assert gate.beats_fixed(r, 10000.0)["p"] == pytest.approx(
        gate.beats_fixed(r.astype(np.float64), 10000.0)["p"], rel=1e-12)
    assert gate.gate_steps(object(), 20) == 20  # an env without the attribute at all
