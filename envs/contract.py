"""What the trainer and the evaluator need from an environment (``envs.Env`` is one).

An env is a static object with pure functions of explicit state, batched with ``jax.vmap``:

- ``reset(key, pose=None) -> (state, obs)``: a fresh episode; ``pose`` [3] (x m, y m, yaw rad)
  replaces the spawn draw when given. obs: float32 ``observation_shape``.
- ``step(state, action) -> (state, obs, reward, done, info)``: one control step of
  ``control_dt`` seconds. action: int32 scalar in [0, num_actions). reward: float32 scalar,
  done: bool scalar. ``step`` auto-resets: where ``done`` the returned state and obs are a fresh
  episode's, and ``info`` describes the step that just ended.

``info`` keys. Protocol keys, every one in ``envs.Env``'s info (``READS``: which of them the
trainer and the evaluator read, so which a stand-in env must give):

- ``terminated`` (bool): the episode ended in a terminal state (a collision); V(next) = 0.
- ``truncated`` (bool): the episode hit its step limit while not terminated; bootstrap from
  V(``final_obs``).
- ``final_obs`` (obs): the observation the step produced, before any auto-reset.
- ``collision`` (bool), ``episode_return`` (float32: this episode's rewards so far, this step's
  included), ``pose`` ([3] after the step), ``episode_length`` (int32; ``envs.Env`` counts
  0.1 s control steps, ``action_repeat`` per step call).

Logging keys, only recorded:

- ``reward_terms``: dict name -> float32, every named term of the reward (they sum to it).
- ``depth`` ([H, W] m, before normalisation) and ``lidar`` ([beams] m).
- map metrics, present with a mapper: ``map_entropy``, ``explored_fraction``,
  ``map_accuracy``, ``pose_error``, ``map_info_gain``.

``StepInfo`` spells these out; ``check(env)`` tests an env against the contract (shapes and
dtypes by ``jax.eval_shape``: nothing runs, nothing compiles).

Stand-in envs in tests subclass :class:`EnvContract` to take the defaults of the optional parts.
"""

from __future__ import annotations

from typing import Any, NamedTuple, NotRequired, Protocol, TypedDict

import jax
import jax.numpy as jnp
import numpy as np


class StepInfo(TypedDict):
    """``info`` of ``step`` (module docstring): the protocol keys, then the logging ones."""

    terminated: jax.Array  # bool
    truncated: jax.Array  # bool
    final_obs: jax.Array  # observation_shape
    collision: jax.Array  # bool
    episode_return: jax.Array  # float32
    pose: jax.Array  # [3] (x m, y m, yaw rad)
    episode_length: jax.Array  # int32
    reward_terms: NotRequired[dict]
    depth: NotRequired[jax.Array]  # [H, W] m
    lidar: NotRequired[jax.Array]  # [beams] m
    map_entropy: NotRequired[jax.Array]
    explored_fraction: NotRequired[jax.Array]
    map_accuracy: NotRequired[jax.Array]
    pose_error: NotRequired[jax.Array]
    map_info_gain: NotRequired[jax.Array]


# the keys every env's info has (StepInfo's required ones; spelt out, as the annotations above
# are strings under `from __future__ import annotations`)
PROTOCOL_KEYS = ("terminated", "truncated", "final_obs", "collision", "episode_return", "pose",
                 "episode_length")
# what the code reads of info: the trainer's rollout (bac.rl.rollout), and the evaluator's sweep
# and gate (bac.eval; truncated when present, else an episode ends only by done)
READS = {"train": ("terminated", "truncated", "final_obs", "collision", "episode_return", "pose",
                   "reward_terms"),
         "eval": ("collision",)}


class SensorGeometry(NamedTuple):
    """Host-side description of an env's sensors, for logs (camera frustum, LaserScan)."""

    camera_pixels: tuple[int, int]  # (height, width) of the depth image
    camera_fovy_deg: float  # vertical field of view
    camera_pos: tuple[float, float, float]  # m, the camera in the robot frame (base_link)
    lidar_angle_min: float  # rad, first beam's bearing in the robot frame
    lidar_angle_max: float  # rad, last beam's
    lidar_max_range: float  # m, the range a beam without a return reads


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
    # the episode limit in step calls (truncated at the max_steps-th), None for none: with it
    # the rollout reads V(final_obs) only where an episode can be cut, else at every step
    max_steps: int | None = None
    sensor_geometry: SensorGeometry | None = None  # what logs draw; None: no camera / lidar

    def reset(self, key, pose=None) -> tuple[Any, jax.Array]:
        """(state, obs) of a fresh episode."""

    def step(self, state, action) -> tuple[Any, jax.Array, jax.Array, jax.Array, dict]:
        """(state, obs, reward, done, info) of one control step with auto-reset."""

    def spawn(self, key) -> jax.Array:
        """A random spawn pose [3] for the fixed walls (only called when spawn_table > 0)."""
        raise NotImplementedError


def check(env, reads: str = "train") -> None:
    """Raise TypeError naming every way ``env`` breaks the contract (module docstring).

    Reads the attributes and traces ``reset`` and ``step`` with ``jax.eval_shape`` (abstract
    values: nothing runs); checks the shapes and dtypes of what they return and the ``info``
    keys that ``reads`` reads (``READS``: "train", the trainer's, or "eval", the evaluator's;
    ``envs.Env`` has every protocol key)."""
    bad = []
    n, shape = getattr(env, "num_actions", None), getattr(env, "observation_shape", None)
    if not (isinstance(n, int | np.integer) and n > 0):
        bad.append(f"num_actions {n!r} is not a positive int")
    if not (isinstance(shape, tuple) and all(isinstance(s, int | np.integer) for s in shape)):
        bad.append(f"observation_shape {shape!r} is not a tuple of ints")
    limit = getattr(env, "max_steps", None)
    if limit is not None and not (isinstance(limit, int | np.integer) and limit > 0):
        bad.append(f"max_steps {limit!r} is neither None nor a positive int")
    table = getattr(env, "spawn_table", 0)
    if not (isinstance(table, int | np.integer) and table >= 0):
        bad.append(f"spawn_table {table!r} is not an int >= 0")
    geometry = getattr(env, "sensor_geometry", None)
    if geometry is not None and not isinstance(geometry, SensorGeometry):
        bad.append(f"sensor_geometry is a {type(geometry).__name__}, not a SensorGeometry")
    if not bad:
        bad += _check_functions(env, tuple(int(s) for s in shape), READS[reads])
    if bad:
        raise TypeError(f"{type(env).__name__} breaks the env contract: " + "; ".join(bad))


def _check_functions(env, shape: tuple[int, ...], keys: tuple[str, ...]) -> list[str]:
    bad = []
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)  # a raw PRNG key
    state, obs = jax.eval_shape(env.reset, key)
    if obs.shape != shape:
        bad.append(f"reset's obs has shape {obs.shape}, observation_shape is {shape}")
    out = jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((), jnp.int32))
    if len(out) != 5:
        return bad + [f"step returns {len(out)} values, not (state, obs, reward, done, info)"]
    _, obs2, reward, done, info = out
    if obs2.shape != shape:
        bad.append(f"step's obs has shape {obs2.shape}, observation_shape is {shape}")
    if reward.shape != () or reward.dtype != jnp.float32:
        bad.append(f"reward is {reward.dtype}{list(reward.shape)}, not a float32 scalar")
    if done.shape != () or done.dtype != jnp.bool_:
        bad.append(f"done is {done.dtype}{list(done.shape)}, not a bool scalar")
    missing = [k for k in keys if k not in info]
    if missing:
        return bad + [f"info lacks {', '.join(missing)}"]
    want = {"terminated": ((), jnp.bool_), "truncated": ((), jnp.bool_),
            "collision": ((), jnp.bool_), "episode_return": ((), jnp.float32),
            "pose": ((3,), None), "episode_length": ((), None), "final_obs": (shape, None)}
    for k, (s, dtype) in want.items():
        if k not in info:
            continue
        v = info[k]
        if v.shape != s or (dtype is not None and v.dtype != dtype):
            bad.append(f"info[{k!r}] is {v.dtype}{list(v.shape)}, expected "
                       f"{'' if dtype is None else jnp.dtype(dtype)}{list(s)}")
    return bad
