"""Depth-sensor corruptions in physical terms, each a pure function ``(key, obs, level) -> obs``.

Real depth cameras fail in structured ways, not only with white noise. Each family takes a
normalised depth image (depth / max_depth, [..., H, W, C] in [0, 1]) and one scalar level,
which may be traced, so one compiled program serves every level of a family:

- ``dropped_pixels``: a fraction ``level`` of pixels reads 0 or the maximum range (half each),
  as stereo and time-of-flight sensors do on glass, black or shiny surfaces;
- ``range_noise``: Gaussian error with σ = level · d² metres at depth d metres (level in 1/m),
  the range-squared error of structured-light and stereo sensors;
- ``row_blur``: a causal box blur of ``level`` pixels along each image row (motion blur of a
  turning camera; level ≤ 1 is the identity);
- ``occlusion``: a centred square patch of side ``level`` × the image width reads near (0), a
  smudge on the lens.

All results are clipped to [0, 1]: a real sensor reports within its range.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from bac.base import draws

FAMILIES = ("dropped_pixels", "range_noise", "row_blur", "occlusion")


def dropped_pixels(key, obs, level):
    """Each pixel independently drops out with probability ``level``: to 0 or to 1 (max range)
    with equal chance."""
    k_drop, k_side = jax.random.split(key)
    drop = draws.uniform(k_drop, obs.shape) < level
    far = draws.bernoulli(k_side, 0.5, obs.shape)
    return jnp.where(drop, far.astype(obs.dtype), obs)


def range_noise(key, obs, level, max_depth: float):
    """N(0, (level · d²)²) metres added at depth d = obs · max_depth, renormalised, clipped."""
    depth = obs * max_depth
    noisy = depth + level * jnp.square(depth) * draws.normal(key, obs.shape, obs.dtype)
    return jnp.clip(noisy / max_depth, 0.0, 1.0)


def row_blur(key, obs, level):
    """Mean of the last L = max(1, round(level)) pixels of each row, ending at each pixel
    (pixels before the row's start are not counted). obs [..., H, W, C]."""
    del key
    width = obs.shape[-2]
    length = jnp.clip(jnp.round(level), 1, width).astype(jnp.int32)
    csum = jnp.cumsum(obs, axis=-2)
    idx = jnp.arange(width)
    start = idx - length  # exclusive start index of each window
    before = jnp.where(start[:, None] >= 0,
                       jnp.take(csum, jnp.maximum(start, 0), axis=-2), 0.0)
    count = jnp.minimum(idx + 1, length).astype(obs.dtype)
    return (csum - before) / count[:, None]


def occlusion(key, obs, level):
    """A centred square of side ``level`` · W pixels (rounded) reads 0 (nearest range)."""
    del key
    h, w = obs.shape[-3], obs.shape[-2]
    side = jnp.round(level * w)
    rows = jnp.abs(jnp.arange(h) - (h - 1) / 2.0) < side / 2.0
    cols = jnp.abs(jnp.arange(w) - (w - 1) / 2.0) < side / 2.0
    mask = rows[:, None, None] & cols[None, :, None]
    return jnp.where(mask, jnp.zeros_like(obs), obs)


def apply(family: str, key, obs, level, max_depth: float = 8.0):
    """The corruption ``family`` at ``level`` (max_depth: metres of an observation of 1.0)."""
    if family == "dropped_pixels":
        return dropped_pixels(key, obs, level)
    if family == "range_noise":
        return range_noise(key, obs, level, max_depth)
    if family == "row_blur":
        return jnp.clip(row_blur(key, obs, level), 0.0, 1.0)
    if family == "occlusion":
        return occlusion(key, obs, level)
    raise ValueError(f"family: must be one of {FAMILIES}, got {family!r}")
