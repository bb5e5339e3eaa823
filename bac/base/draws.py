"""Random draws of any shape, taken as one flat draw and reshaped: the same numbers, compiled
several times faster on XLA:CPU.

With JAX's partitionable Threefry (the default since JAX 0.5), a draw of shape S hashes each
element's row-major index, so ``normal(key, (prod(S),)).reshape(S)`` is bit for bit
``normal(key, S)`` (tests/test_draws.py checks it against ``jax.random``). XLA:CPU compiles the
hash's long elementwise chain far more slowly in a rank-4 loop nest than in a flat one, and a
conv net's initialisation, an image's noise and a dropout mask are rank-4 draws
(``experiments/results/benchmarks/cpu/compile.json``: the trainer's init compiles about 3x
faster with these). Under ``vmap`` the batch adds one axis, which stays cheap. The
non-partitionable Threefry hashes the flat index range whatever the shape, so the two draws are
equal there too.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def _flat(draw, key, shape, *args, **kwargs) -> jax.Array:
    shape = tuple(int(d) for d in shape)
    if len(shape) <= 1:
        return draw(key, *args, shape=shape, **kwargs)
    return draw(key, *args, shape=(math.prod(shape),), **kwargs).reshape(shape)


def normal(key, shape, dtype=jnp.float32) -> jax.Array:
    """``jax.random.normal(key, shape, dtype)``: standard normal draws."""
    return _flat(jax.random.normal, key, shape, dtype=dtype)


def uniform(key, shape, dtype=jnp.float32, minval=0.0, maxval=1.0) -> jax.Array:
    """``jax.random.uniform(key, shape, dtype, minval, maxval)``."""
    return _flat(jax.random.uniform, key, shape, dtype=dtype, minval=minval, maxval=maxval)


def bernoulli(key, p, shape) -> jax.Array:
    """``jax.random.bernoulli(key, p, shape)``: True with probability p (bool)."""
    return _flat(jax.random.bernoulli, key, shape, p)
