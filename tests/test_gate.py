"""The competence gate (bac.report.gate, verdict.gate_checks) on constructed cases whose answers
are known by hand: a blind policy, a policy that reads its image, always-forward episodes."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.report import gate
from bac.report.verdict import gate_checks
from envs.contract import EnvContract


class LineState(NamedTuple):
    t: jax.Array
    x: jax.Array


class LineEnv(EnvContract):
    """A corridor of 6 cells; action 0 moves forward (+1), 1 and 2 stay. Reaching x = 6 is a
    collision; otherwise the episode lasts while t < 20. The observation shows x (4x4 image of
    x / 6), so a policy can read where it is."""

    num_actions = 3
    observation_shape = (4, 4, 1)

    def reset(self, key, pose=None):
        x = jax.random.randint(key, (), 0, 3)
        return LineState(jnp.int32(0), x), self.obs(x)

    @staticmethod
    def obs(x):
        return jnp.full((4, 4, 1), x / 6.0, jnp.float32)

    def step(self, state, action):
        x = state.x + (action == 0)
        t = state.t + 1
        collision = x >= 6
        done = collision | (t >= 20)
        new = LineState(jnp.where(done, 0, t), jnp.where(done, 0, x))
        return new, self.obs(new.x), jnp.float32(1.0), done, {"collision": collision}


def fixed(a):
    def apply(params, obs):
        p = jax.nn.one_hot(jnp.full(obs.shape[:1], a), 3)
        return p, jnp.zeros(p.shape + (3,))
    return apply


def reader(params, obs):
    """Forward while x < 3, else turn (action 1): its action depends on the image."""
    x = obs[:, 0, 0, 0] * 6.0
    p = jax.nn.one_hot(jnp.where(x < 2.5, 0, 1), 3)
    return p, jnp.zeros(p.shape + (3,))


def test_always_forward_is_a_clone_and_crashes():
    eps = gate.gate_episodes(LineEnv(), fixed(0), None, episodes=8, max_steps=20)
    # forward from x0 in {0, 1, 2} reaches x = 6 after 6 - x0 steps: every episode crashes
    assert eps.forward_clone.all() and not eps.survived.any()
    np.testing.assert_array_equal(eps.action_counts[:, 0], eps.length)
    assert set(eps.length.tolist()) <= {4, 5, 6}
    row = gate.gate_row(eps, 0.0)
    assert row["forward_clone_rate"] == 1.0 and row["max_action_share"] == 1.0
    assert gate.passes(row) == {"uses_eyes": False, "not_forward_clone": False,
                                "not_collapsed": False}


def test_reader_survives_and_is_no_clone():
    eps = gate.gate_episodes(LineEnv(), reader, None, episodes=8, max_steps=20)
    assert eps.survived.all() and not eps.forward_clone.any()
    assert (eps.length == 20).all()
    # forward until x = 3 (3 - x0 steps), then action 1 for the rest of the 20 steps
    np.testing.assert_array_equal(eps.action_counts[:, 0] + eps.action_counts[:, 1], 20)


def test_swap_permutation_has_no_fixed_point():
    for n in (2, 3, 10, 101):
        perm = gate.swap_permutation(n, seed=n)
        assert sorted(perm.tolist()) == list(range(n))
        assert not np.any(perm == np.arange(n))


def test_image_swap_change_blind_zero_and_distinct_one():
    imgs = np.stack([np.full((4, 4, 1), v, np.float32) for v in (0.0, 0.2, 0.4, 0.6, 0.8)])

    def blind(params, obs):
        return jnp.zeros(obs.shape[:1], jnp.int32)

    def by_value(params, obs):  # a different action class for each distinct image
        return jnp.round(obs[:, 0, 0, 0] * 5).astype(jnp.int32)

    assert gate.image_swap_change(blind, None, imgs) == 0.0
    assert gate.image_swap_change(by_value, None, imgs) == 1.0
    # two classes of 2 and 3 states: a swap keeps the action only within a class
    def two(params, obs):
        return (obs[:, 0, 0, 0] > 0.3).astype(jnp.int32)
    got = gate.image_swap_change(two, None, imgs, seed=3)
    perm = gate.swap_permutation(5, seed=3)
    cls = (imgs[:, 0, 0, 0] > 0.3).astype(int)
    assert got == pytest.approx(np.mean(cls != cls[perm]))
    assert np.isnan(gate.image_swap_change(blind, None, imgs[:1]))


def test_gate_checks_name_failing_seeds():
    th = {"min_swap_change": 0.1, "max_forward_clone": 0.2, "max_action_share": 0.95,
          "min_seed_share": 0.8}
    rows = [{"model": "det", "train_seed": s, "image_swap_change": v, "forward_clone_rate": 0.0,
             "max_action_share": 0.5} for s, v in enumerate([0.3, 0.3, 0.3, 0.3, 0.05])]
    checks = {c.name: c for c in gate_checks(rows, th)}
    assert checks["uses its eyes"].passed  # 4 of 5 seeds >= 0.1 meets 80%
    assert "failing: seed 4" in checks["uses its eyes"].text
    rows[3]["image_swap_change"] = 0.0
    checks = {c.name: c for c in gate_checks(rows, th)}
    assert not checks["uses its eyes"].passed  # 3 of 5
    assert checks["not collapsed"].passed and checks["not a straight-line driver"].passed


def test_beats_fixed_one_sided_t():
    # rewards minus the best fixed action: 10, 12, 14
    got = gate.beats_fixed(np.array([15.0, 17.0, 19.0]), 5.0)
    # t = 12 / (2 / sqrt 3) = 10.39 with 2 df: one-sided p = 0.00457
    assert got["mean_minus_fixed"] == pytest.approx(12.0)
    assert got["p"] == pytest.approx(0.004565, rel=1e-3) and got["beats"]
    assert not gate.beats_fixed(np.array([4.0, 6.0, 5.5]), 5.0)["beats"]


def test_too_few_episodes_for_the_gate():
    assert gate.too_few(gate.MIN_EPISODES, gate.MIN_STEPS) is None
    assert gate.too_few(4, 20) == ("too few episodes for the gate (eval.episodes = 4 < 20, "
                                   "eval.max_steps = 20 < 100)")
    assert gate.too_few(50, 20).endswith("(eval.max_steps = 20 < 100)")


def test_one_list_of_part_names():
    from bac.report.verdict import sanity_checks  # noqa: F401 - parts 1 and 5 live there

    assert len(gate.PARTS) == len(set(gate.PARTS)) == 5 and set(gate.PART_TITLES) == set(
        gate.PARTS)
    checks = [gate.Check(gate.PARTS[4], "det", False, "x"), gate.Check(gate.PARTS[0], "det",
                                                                       True, "y")]
    lines = gate.part_lines(checks)
    assert lines[0].startswith("1. **beats the best fixed action**") and "det passes (y)" in \
        lines[0]
    assert lines[1].startswith("5. **reacts to the noise**") and "det FAILS (x)" in lines[1]
    assert gate.failing(checks) == ["det: reacts to the noise"]


def test_too_few_episodes_for_the_seeds_names_eval_seeds():
    from bac.base.errors import UserError
    from bac.eval.settings import settings_from

    with pytest.raises(UserError, match=r"eval.episodes \(2\) must be >= the number of "
                                        r"eval.seeds \(5\)"):
        settings_from({"episodes": 2, "seeds": 5})
    with pytest.raises(UserError, match=r"multiple of the number of eval.seeds \(2\)"):
        settings_from({"episodes": 3, "seeds": 2})


def test_beats_fixed_subtracts_in_float64_whatever_the_rewards_dtype():
    # float32 rewards (as a sweep returns them) near 1e7, where float32's spacing is 1: the best
    # fixed reward 1e7 + 0.5 would round to 1e7 in float32 and every difference would move by 0.5
    rewards = np.float32([1e7 + 1, 1e7 + 2, 1e7 + 4])
    got = gate.beats_fixed(rewards, 1e7 + 0.5)
    assert got["mean_minus_fixed"] == pytest.approx((0.5 + 1.5 + 3.5) / 3, abs=1e-9)
