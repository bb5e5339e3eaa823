"""What the trainer and the evaluator need from an environment (``envs.Env`` is one).

An env is a static object with pure functions of explicit state, batched with ``jax.vmap``:

- ``reset(key, pose=None) -> (state, obs)``: a fresh episode; ``pose`` [3] (x m, y m, yaw rad)
  replaces the spawn draw when given. obs: float32 ``observation_shape``.
- ``step(state, action) -> (state, obs, reward, done, info)``: one control step of
  ``control_dt`` seconds. action: int32 scalar in [0, num_actions). reward: float32 scalar,
  done: bool scalar. ``step`` auto-resets: where ``done`` the returned state and obs are a fresh
  episode's, and ``info`` describes the step that just ended.

``info`` keys. Protocol keys, read by the learning and scoring code:

- ``terminated`` (bool): the episode ended in a terminal state (a collision); V(next) = 0.
- ``truncated`` (bool): the episode hit its step limit while not terminated; bootstrap from
  V(``final_obs``).
- ``final_obs`` (obs): the observation the step produced, before any auto-reset.
- ``collision`` (bool), ``episode_return`` (float32: this episode's rewards so far, this step's
  included), ``pose`` ([3] after the step), ``episode_length`` (int32).

Logging keys, only recorded:

- ``reward_terms``: dict name -> float32, every named term of the reward (they sum to it).
- ``depth`` ([H, W] m, before normalisation) and ``lidar`` ([beams] m).
- map metrics, present with a mapper: ``map_entropy``, ``explored_fraction``,
  ``map_accuracy``, ``pose_error``, ``map_info_gain``.

Stand-in envs in tests subclass :class:`EnvContract` to take the defaults of the optional parts.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax


class MapView(Protocol):
    """The optional map hook's display side: what logs read of a mapper."""

    def grid(self, map_state) -> jax.Array:
        """Stored int8 log-odds grid(s) [..., H, W] of a (batched) map state."""

    @property
    def geometry(self) -> dict:
        """Host-side description of :meth:`grid`: origin (xmin, ymin) m, cell_size m,
        log_odds_step (log-odds per stored unit)."""


class EnvContract(Protocol):
    """The env interface (module docstring). Attributes with defaults are optional."""

    num_actions: int
    observation_shape: tuple[int, ...]
    control_dt: float = 0.1
    walls: Any = None  # [K, 5] (x, y, yaw, length, thickness) of a fixed world, else None
    max_depth: float | None = None  # metres an observation of 1.0 stands for (None: no depth)
    mapper: MapView | None = None  # the map hook (its ``grid`` is logged), None without one
    spawn_table: int = 0  # fixed worlds: number of tabled spawn poses (0: none)

    def reset(self, key, pose=None) -> tuple[Any, jax.Array]:
        """(state, obs) of a fresh episode."""

    def step(self, state, action) -> tuple[Any, jax.Array, jax.Array, jax.Array, dict]:
        """(state, obs, reward, done, info) of one control step with auto-reset."""

    def spawn(self, key) -> jax.Array:
        """A random spawn pose [3] for the fixed walls (only called when spawn_table > 0)."""
        raise NotImplementedError
