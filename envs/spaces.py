"""The env's spaces (Gymnasium-like, no gymnasium dependency) and its eager action check:
``Discrete`` actions named by ``ACTION_NAMES``, ``Box`` observations, ``check_action``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

ACTION_NAMES = ("forward", "left", "right")


@dataclass(frozen=True)
class Discrete:
    """A Gymnasium-like discrete space {0, ..., n - 1} (no gymnasium dependency).

    n: number of actions; names: what each action index does.
    """

    n: int
    names: tuple[str, ...] = ()
    dtype: Any = np.int32

    def contains(self, x) -> bool:
        """True for an integer scalar in [0, n)."""
        a = np.asarray(x)
        return a.shape == () and np.issubdtype(a.dtype, np.integer) and 0 <= int(a) < self.n

    def sample(self, key) -> jax.Array:
        """A uniform random action (int32 scalar) from a PRNG key."""
        return jax.random.randint(key, (), 0, self.n, jnp.int32)


@dataclass(frozen=True)
class Box:
    """A Gymnasium-like box: arrays of ``shape`` and ``dtype`` with values in [low, high]."""

    shape: tuple[int, ...]
    low: float
    high: float
    dtype: Any = np.float32

    def contains(self, x) -> bool:
        a = np.asarray(x)
        return a.shape == self.shape and bool(np.all((a >= self.low) & (a <= self.high)))

    def sample(self, key) -> jax.Array:
        """Uniform values in [low, high] (float32), from a PRNG key."""
        # one flat draw, reshaped: the same numbers, and a rank-1 draw compiles much faster
        flat = jax.random.uniform(key, (int(np.prod(self.shape)),), jnp.float32, self.low,
                                  self.high)
        return flat.reshape(self.shape)


def check_action(action, num_actions: int) -> None:
    """Reject an out-of-range or non-integer action where its value is known (eagerly).

    Under ``jit``/``vmap`` the action is a tracer whose value is unknown, so nothing is checked:
    there an index >= n acts as n - 1 and a negative one counts from the end (JAX indexing).
    """
    if isinstance(action, jax.core.Tracer):
        return
    a = np.asarray(action)
    if a.shape != ():
        raise ValueError(f"action must be a scalar in {{0, ..., {num_actions - 1}}} (vmap "
                         f"step for a batch), got shape {a.shape}")
    if a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"action must be an integer in {{0, ..., {num_actions - 1}}}, "
                         f"got {action!r} ({a.dtype})")
    if not 0 <= int(a) < num_actions:
        raise ValueError(f"action must be in {{0, ..., {num_actions - 1}}} "
                         f"({', '.join(ACTION_NAMES)}), got {int(a)}")
