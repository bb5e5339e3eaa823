"""Reward presets as named terms; the reward is the sum of the terms.

Every term is a scalar and every preset returns all its terms every step, so they can be logged
one by one (``info["reward_terms"]``). On a collision step only the collision term is non-zero,
as in the reference code, where the collision reward replaces the others.

``paper``: forward 1 + tanh(0.01/H), turn -0.1 + tanh(0.01/H), collision -100, with H the map
entropy (``envs.mapping``: mean cell entropy in [0, 1], floored at 1e-6 so H -> 0 stays finite).
H comes through ``RewardInputs.map_entropy``; without mapping it is +inf, so the ``entropy``
term tanh(0.01/H) contributes exactly 0.

``explore`` (needs mapping): the classic active-SLAM objective, information gain per step (the
map's entropy decrease in bits x m^2, ``info["map_info_gain"]``) plus the collision penalty -100.

``gym-gazebo-camera`` (gym-gazebo's env): forward 1/(d+1), turn 0.5/(d+1), -0.5 instead of the turn
reward when more than 45 of the last 50 actions were turns, collision -1, with
d = |sum(ranges[10:20]) - sum(ranges[80:90])| / 5 (indices for 100 beams, scaled otherwise).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

FORWARD = 0  # action index of the forward command; 1 and 2 are turns


class RewardInputs(NamedTuple):
    """What the reward may read about one env step.

    action: int32 scalar. collision: bool scalar. lidar: [n_beams] metres (after the step).
    turn_history: bool [history_len], oldest first, including this step's action.
    map_entropy: float32 scalar, +inf when no mapping component is attached.
    map_info_gain: float32 scalar, this step's map entropy decrease in bits x m^2 (0 without
    mapping).
    """

    action: jax.Array
    collision: jax.Array
    lidar: jax.Array
    turn_history: jax.Array
    map_entropy: jax.Array
    map_info_gain: jax.Array = 0.0


@dataclass(frozen=True)
class RewardPreset:
    """A named reward: ``terms(inputs) -> {name: scalar}``; history_len actions are kept."""

    name: str
    history_len: int
    terms: Callable[[RewardInputs], dict[str, jax.Array]]


def _paper_terms(x: RewardInputs) -> dict[str, jax.Array]:
    alive = 1.0 - x.collision.astype(jnp.float32)
    forward = (x.action == FORWARD).astype(jnp.float32)
    return {
        "forward": alive * forward * 1.0,
        "turn": alive * (1.0 - forward) * -0.1,
        "entropy": alive * jnp.tanh(0.01 / jnp.maximum(x.map_entropy, 1e-6)),
        "collision": (1.0 - alive) * -100.0,
    }


def _beam_slice(n_beams: int, lo: int, hi: int) -> slice:
    """The beams [lo, hi) of a 100-beam scan, scaled to n_beams."""
    start = round(lo * n_beams / 100)
    return slice(start, max(round(hi * n_beams / 100), start + 1))


def _gym_gazebo_camera_terms(x: RewardInputs) -> dict[str, jax.Array]:
    n = x.lidar.shape[0]
    detour = jnp.abs(x.lidar[_beam_slice(n, 10, 20)].sum() - x.lidar[_beam_slice(n, 80, 90)].sum())
    centred = 1.0 / (detour / 5.0 + 1.0)
    alive = 1.0 - x.collision.astype(jnp.float32)
    forward = (x.action == FORWARD).astype(jnp.float32)
    spinning = (x.turn_history.sum() > 45).astype(jnp.float32)
    turn = alive * (1.0 - forward)
    return {
        "forward": alive * forward * centred,
        "turn": turn * (1.0 - spinning) * 0.5 * centred,
        "spinning": turn * spinning * -0.5,
        "collision": (1.0 - alive) * -1.0,
    }


def _explore_terms(x: RewardInputs) -> dict[str, jax.Array]:
    alive = 1.0 - x.collision.astype(jnp.float32)
    return {
        "info_gain": alive * x.map_info_gain,
        "collision": (1.0 - alive) * -100.0,
    }


# Presets whose terms read the map: they need the env's mapping on.
NEEDS_MAPPING = frozenset({"explore"})

PRESETS = {
    "paper": RewardPreset("paper", history_len=0, terms=_paper_terms),
    "gym-gazebo-camera": RewardPreset("gym-gazebo-camera", history_len=50,
                                      terms=_gym_gazebo_camera_terms),
    "explore": RewardPreset("explore", history_len=0, terms=_explore_terms),
}


def total(terms: dict[str, jax.Array]) -> jax.Array:
    """The reward: sum of the terms (float32 scalar)."""
    return sum(terms.values(), jnp.float32(0.0))
