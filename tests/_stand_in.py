"""A stand-in env for trainer tests that need no physics (test_numerics, test_precision)."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.contract import EnvContract


@dataclasses.dataclass(frozen=True)
class NoiseEnv(EnvContract):
    """Every step shows a fresh random image [32, 32, 1] in [0, 1) (whatever the action), reward 1
    for action 0 and 0 otherwise, episodes of 3 steps. Two agents fed the same keys see the same
    observations even where they pick different actions. ``walls``: a fixed world's [K, 5]
    table (one zero wall by default), or None."""

    num_actions: int = 3
    observation_shape: tuple[int, ...] = (32, 32, 1)
    walls: Any = dataclasses.field(default_factory=lambda: np.zeros((1, 5), np.float32))

    def reset(self, key, pose=None):
        return {"t": jnp.int32(0), "key": key}, jax.random.uniform(key, (32, 32, 1))

    def step(self, state, action):
        key, k = jax.random.split(state["key"])
        t = state["t"] + 1
        obs = jax.random.uniform(k, (32, 32, 1))
        reward = jnp.where(action == 0, 1.0, 0.0).astype(jnp.float32)
        truncated = t >= 3
        info = {"pose": jnp.zeros(3), "collision": jnp.bool_(False), "final_obs": obs,
                "terminated": jnp.bool_(False), "truncated": truncated,
                "episode_return": reward, "reward_terms": {"r": reward}}
        return {"t": jnp.where(truncated, 0, t), "key": key}, obs, reward, truncated, info
