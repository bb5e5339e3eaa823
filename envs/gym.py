"""Gymnasium adapter (the optional extra ``bac[gym]``): the jitted functional env behind the
``reset(seed=...) -> (obs, info)`` / ``step(a) -> (obs, reward, terminated, truncated, info)``
API that SB3, CleanRL and Gymnasium's wrappers expect.

``make("circuit2", num_envs=N, **overrides)`` returns a ``gymnasium.vector.VectorEnv`` of N envs
(``num_envs=1``: a plain ``gymnasium.Env``); ``overrides`` are ``envs.make``'s (e.g.
``max_steps=200``, ``mapping=False``). Both hold the batched ``EnvState`` on the device and call
one ``jit(vmap(env.step))`` per step; observations, rewards and flags come back as NumPy arrays.

Spaces: observation ``Box(0, 1, (32, 32, 1), float32)`` (the normalised depth image), action
``Discrete(3)`` (0 forward, 1 left, 2 right); the vector env's are the batched spaces.
``render_mode="rgb_array"``: ``render()`` is MuJoCo's top-down frame of the env
(``envs.Env.render``), a tuple of frames for a vector env.

Episode ends: a collision is ``terminated``, the env's ``max_steps`` is ``truncated`` (never
both). The functional env resets itself inside ``step`` (the "same-step" rule); the adapter
presents that as Gymnasium documents:

- ``gymnasium.Env``: no autoreset. The step that ends an episode returns that episode's last
  observation; call ``reset()`` next (stepping on instead continues from the fresh episode the
  functional env already started).
- ``VectorEnv``: ``metadata["autoreset_mode"]`` says which rule runs; ``autoreset_mode=``
  chooses. ``NEXT_STEP`` (the default, as in Gymnasium 1.x): the step that ends a sub-env's
  episode returns its last observation; on the next ``step`` that sub-env ignores its action
  and returns the new episode's first observation with reward 0 and both flags false.
  ``SAME_STEP``: the ending step already returns the new episode's first observation, and the
  last one is in ``info["final_obs"]`` (with ``info["final_info"]`` and the masks
  ``info["_final_obs"]``, ``info["_final_info"]``).

``info`` holds ``episode_return`` (float32, this episode's rewards so far), ``episode_length``
(int32) and ``collision`` (bool) of the step just taken (arrays with ``_key`` masks in a vector
env, as Gymnasium's vector info is laid out). Seeding: ``reset(seed=s)`` seeds the env's
``np_random``; every reset draws the JAX PRNG key of the new episodes from it, so a seed gives
the same episodes. This module imports gymnasium; ``envs`` itself does not.

Registered ids (``IDS``, on import of this module): ``bac/Circuit2-v0``, ``bac/Empty-v0`` and
``bac/Maze-v0``, so ``gymnasium.make("envs.gym:bac/Circuit2-v0")`` (the module part imports
this module first; after ``import envs.gym`` the bare id does) gives a ``GymEnv`` with a spec,
and ``gymnasium.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")`` a
``GymVectorEnv``. Keywords are ``make``'s (``envs.make`` overrides, ``render_size``, ...).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.vector import AutoresetMode, VectorEnv
    from gymnasium.vector.utils import batch_space
except ImportError as e:  # the optional extra
    raise ImportError("envs.gym needs gymnasium>=1.0: pip install 'bac[gym]' "
                      f"(or pip install 'gymnasium>=1.0,<2'); {e}") from None

from envs.env import ACTION_NAMES, Env
from envs.env import make as make_functional

METADATA = {"render_modes": ["rgb_array"], "render_fps": 10}
_INFO_KEYS = ("episode_return", "episode_length", "collision")


def _spaces(env: Env) -> tuple[spaces.Box, spaces.Discrete]:
    """(observation space, action space) of one env."""
    ob = env.observation_space
    return (spaces.Box(ob.low, ob.high, tuple(ob.shape), np.float32),
            spaces.Discrete(env.num_actions))


def _keys(rng: np.random.Generator, n: int) -> jax.Array:
    """n raw JAX PRNG keys [n, 2] drawn from a NumPy generator (deterministic given its seed)."""
    seeds = rng.integers(0, 2**31 - 1, size=n)
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, jnp.int32))


def _check_actions(actions, n: int, num_actions: int) -> np.ndarray:
    """actions as int32 [n]; ValueError for a wrong shape, non-integers or a value out of range
    (under jit an out-of-range index would be clamped silently)."""
    a = np.asarray(actions)
    if a.shape != (n,) and not (n == 1 and a.shape == ()):
        raise ValueError(f"actions: expected shape ({n},), got {a.shape}")
    if a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"actions must be integers in {{0, ..., {num_actions - 1}}} "
                         f"({', '.join(ACTION_NAMES)}), got dtype {a.dtype}")
    if a.size and (a.min() < 0 or a.max() >= num_actions):
        raise ValueError(f"actions must be in {{0, ..., {num_actions - 1}}} "
                         f"({', '.join(ACTION_NAMES)}), got {a.reshape(-1).tolist()}")
    return a.reshape(n).astype(np.int32)


class _Batch:
    """The jitted functional core shared by both adapters: N envs' state on the device.

    ``reset(keys)`` starts N episodes; ``step(actions, skip)`` steps every env, except that a
    sub-env with ``skip`` True keeps its (already fresh) state and reports the fresh obs with
    reward 0 and no flags: the NEXT_STEP autoreset step. Returns NumPy arrays.
    """

    def __init__(self, env: Env, n: int):
        self.env, self.n = env, n
        self._reset = jax.jit(jax.vmap(env.reset))
        self._step = jax.jit(self._masked_step)
        self.state = None
        self.obs = None  # device obs [N, 32, 32, 1]: what the state's next step starts from

    def _masked_step(self, state, obs, actions, skip):
        new, new_obs, reward, _, info = jax.vmap(self.env.step)(state, actions)
        keep = lambda a, b: jnp.where(skip.reshape(skip.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        out_state = jax.tree.map(keep, state, new)
        out = {
            "next_obs": keep(obs, new_obs),  # after the functional env's same-step reset
            "final_obs": keep(obs, info["final_obs"]),  # the observation the step produced
            "reward": jnp.where(skip, 0.0, reward),
            "terminated": info["terminated"] & ~skip,
            "truncated": info["truncated"] & ~skip,
            "episode_return": jnp.where(skip, 0.0, info["episode_return"]),
            "episode_length": jnp.where(skip, 0, info["episode_length"]),
            "collision": info["collision"] & ~skip,
        }
        return out_state, out

    def reset(self, keys: jax.Array) -> np.ndarray:
        self.state, self.obs = self._reset(keys)
        return np.asarray(self.obs)

    def step(self, actions: np.ndarray, skip: np.ndarray) -> dict[str, np.ndarray]:
        if self.state is None:
            raise RuntimeError("step() before reset(): call reset() first")
        self.state, out = self._step(self.state, self.obs, jnp.asarray(actions),
                                     jnp.asarray(skip))
        self.obs = out["next_obs"]
        return {k: np.asarray(v) for k, v in out.items()}

    def render(self, i: int, width: int, height: int) -> np.ndarray:
        if self.state is None:
            raise RuntimeError("render() before reset(): call reset() first")
        one = jax.tree.map(lambda a: a[i], self.state)
        return self.env.render(one, width, height, camera="topdown")


class GymEnv(gymnasium.Env):
    """One env as a ``gymnasium.Env`` (module docstring): no autoreset."""

    metadata = METADATA

    def __init__(self, env: Env, render_mode: str | None = "rgb_array",
                 render_size: tuple[int, int] = (320, 240)):
        if render_mode not in (None, *METADATA["render_modes"]):
            raise ValueError(f"render_mode must be one of {METADATA['render_modes']} or None, "
                             f"got {render_mode!r}")
        self.functional = env
        self.observation_space, self.action_space = _spaces(env)
        self.render_mode, self.render_size = render_mode, tuple(render_size)
        self._core = _Batch(env, 1)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs = self._core.reset(_keys(self.np_random, 1))
        return obs[0], {}

    def step(self, action):
        a = _check_actions(action, 1, self.functional.num_actions)
        out = self._core.step(a, np.zeros(1, bool))
        info = {k: out[k][0] for k in _INFO_KEYS}
        return (out["final_obs"][0], float(out["reward"][0]), bool(out["terminated"][0]),
                bool(out["truncated"][0]), info)

    def render(self):
        if self.render_mode is None:
            return None
        return self._core.render(0, *self.render_size)


class GymVectorEnv(VectorEnv):
    """N envs as a ``gymnasium.vector.VectorEnv`` with the autoreset rule of
    ``metadata["autoreset_mode"]`` (module docstring)."""

    def __init__(self, env: Env, num_envs: int, render_mode: str | None = "rgb_array",
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 render_size: tuple[int, int] = (320, 240)):
        if render_mode not in (None, *METADATA["render_modes"]):
            raise ValueError(f"render_mode must be one of {METADATA['render_modes']} or None, "
                             f"got {render_mode!r}")
        modes = {"next_step": AutoresetMode.NEXT_STEP, "same_step": AutoresetMode.SAME_STEP}
        mode = modes.get(autoreset_mode, autoreset_mode)
        if mode not in modes.values():
            raise ValueError(f"autoreset_mode must be one of {sorted(modes)} (or the "
                             f"AutoresetMode), got {autoreset_mode!r}")
        self.functional = env
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces(env)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.metadata = {**METADATA, "autoreset_mode": mode}
        self.render_mode, self.render_size = render_mode, tuple(render_size)
        self._core = _Batch(env, num_envs)
        self._autoreset = np.zeros(num_envs, bool)  # NEXT_STEP: sub-envs whose episode ended

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        if isinstance(seed, list | tuple):  # one seed per sub-env
            if len(seed) != self.num_envs:
                raise ValueError(f"seed: expected {self.num_envs} seeds, got {len(seed)}")
            keys = jnp.stack([_keys(np.random.default_rng(s), 1)[0] for s in seed])
            self._np_random, self._np_random_seed = gymnasium.utils.seeding.np_random(seed[0])
        else:
            if seed is not None:
                self._np_random, self._np_random_seed = gymnasium.utils.seeding.np_random(seed)
            keys = _keys(self.np_random, self.num_envs)
        self._autoreset[:] = False
        return self._core.reset(keys), {}

    def step(self, actions):
        a = _check_actions(actions, self.num_envs, self.functional.num_actions)
        next_step = self.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
        skip = self._autoreset.copy() if next_step else np.zeros(self.num_envs, bool)
        out = self._core.step(a, skip)
        done = out["terminated"] | out["truncated"]
        info: dict[str, Any] = {}
        for k in _INFO_KEYS:
            info[k], info["_" + k] = out[k], ~skip
        if next_step:
            self._autoreset = done
            obs = np.where(skip[:, None, None, None], out["next_obs"], out["final_obs"])
        else:
            obs = out["next_obs"]
            info["final_obs"], info["_final_obs"] = out["final_obs"], done
            info["final_info"] = {k: out[k] for k in _INFO_KEYS}
            info["final_info"].update({"_" + k: done for k in _INFO_KEYS})
            info["_final_info"] = done
        return obs, out["reward"].astype(np.float32), out["terminated"], out["truncated"], info

    def render(self):
        if self.render_mode is None:
            return None
        return tuple(self._core.render(i, *self.render_size) for i in range(self.num_envs))


def make(name: str, num_envs: int = 1, *, render_mode: str | None = "rgb_array",
         autoreset_mode: str = "next_step", render_size: tuple[int, int] = (320, 240),
         **overrides) -> GymEnv | GymVectorEnv:
    """Env ``name`` ("circuit2", "empty", "maze") with ``envs.make`` overrides, as a
    ``gymnasium.Env`` (``num_envs=1``) or a ``gymnasium.vector.VectorEnv`` of ``num_envs``.

    ``autoreset_mode`` ("next_step" or "same_step") is the vector env's rule; a single env
    never autoresets. ``render_size``: (width, height) of ``render()``'s frames.
    """
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    env = make_functional(name, **overrides)
    if num_envs == 1:
        return GymEnv(env, render_mode, render_size)
    return GymVectorEnv(env, num_envs, render_mode, autoreset_mode, render_size)


# gymnasium ids of the worlds: gymnasium.make("envs.gym:bac/Circuit2-v0")
IDS = {"bac/Circuit2-v0": "circuit2", "bac/Empty-v0": "empty", "bac/Maze-v0": "maze"}


def make_single(name: str, render_mode: str | None = "rgb_array",
                render_size: tuple[int, int] = (320, 240), **overrides) -> GymEnv:
    """The registered ids' entry point: ``make(name, num_envs=1, ...)``."""
    return make(name, 1, render_mode=render_mode, render_size=render_size, **overrides)


def make_vector(name: str, num_envs: int = 1, render_mode: str | None = "rgb_array",
                autoreset_mode: str = "next_step", render_size: tuple[int, int] = (320, 240),
                **overrides) -> GymVectorEnv:
    """The registered ids' vector entry point (``gymnasium.make_vec``): always a
    ``GymVectorEnv``, of ``num_envs`` envs."""
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    return GymVectorEnv(make_functional(name, **overrides), num_envs, render_mode,
                        autoreset_mode, render_size)


make_single.metadata = METADATA  # what gymnasium.make reads for the render modes
make_vector.metadata = METADATA


def register() -> None:
    """Register ``IDS`` with gymnasium (done on import; again is a no-op)."""
    for env_id, name in IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=make_single, vector_entry_point=make_vector,
                               kwargs={"name": name})


register()
