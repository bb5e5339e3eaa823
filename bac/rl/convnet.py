"""What the actor (``networks``) and the critic (``critic``) are both built of: a stack of
convs (``ConvSpec``) over a [B, 32, 32, 1] depth image, then dense layers, returned as a
``Network`` (``init`` and ``apply``).

Both run every layer through the moment primitives (``bac.core.gaussian``): Bayesian layers
(``{"mean", "rho"}``) carry a weight variance, deterministic ones (``{"w"}``) none
(``weight_moments``), so one forward pass serves both kinds. ``configured`` checks the speed
options both share (``compute_dtype``, ``conv_impl``, ``fuse``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax.numpy as jnp

from bac.core import linear, variational

OBS_SHAPE = (32, 32, 1)


@dataclass(frozen=True)
class ConvSpec:
    """One conv layer: features, square kernel, stride, padding; then optional pool / dropout."""

    features: int
    kernel: int
    stride: int = 1
    padding: str = "SAME"
    pool: bool = False
    dropout: float = 0.0


@dataclass(frozen=True)
class Network:
    """``init(key) -> params``; ``apply(params, obs, *, key=None, train=False) -> (mean, var)``."""

    kind: str
    config: Any
    init: Callable = field(repr=False)
    apply: Callable = field(repr=False)


COMPUTE_DTYPES = {"float32": None, "bfloat16": jnp.bfloat16}
"""``compute_dtype`` names -> the operand dtype given to bac.core.gaussian (None: the inputs')."""


def configured(cfg, opts: dict, what: str):
    """``cfg`` (an actor's or critic's config) with ``opts`` replaced; an unknown option or a
    bad ``compute_dtype`` / ``conv_impl`` / ``fuse`` raises ValueError naming ``what``."""
    names = {f.name for f in dataclasses.fields(cfg)}
    for k in opts:
        if k not in names:
            raise ValueError(f"{what}: unknown option {k!r}")
    cfg = dataclasses.replace(cfg, **opts)
    if cfg.compute_dtype not in COMPUTE_DTYPES:
        raise ValueError(f"compute_dtype: must be one of {tuple(COMPUTE_DTYPES)}, "
                         f"got {cfg.compute_dtype!r}")
    if cfg.conv_impl not in linear.CONV_IMPLS:
        raise ValueError(f"conv_impl: must be one of {linear.CONV_IMPLS}, got {cfg.conv_impl!r}")
    return dataclasses.replace(cfg, fuse=linear.fuse_mode(cfg.fuse))


def conv_out_size(cfg) -> tuple[int, int]:
    """Spatial size after ``cfg.convs`` and their pools (static shape arithmetic)."""
    h, w = cfg.obs_shape[:2]
    for s in cfg.convs:
        if s.padding == "VALID":
            h, w = (h - s.kernel) // s.stride + 1, (w - s.kernel) // s.stride + 1
        else:
            h, w = -(-h // s.stride), -(-w // s.stride)
        if s.pool:
            h, w = -(-h // 2), -(-w // 2)
    return h, w


def check_obs(obs, cfg):
    if obs.ndim != 4 or tuple(obs.shape[1:]) != tuple(cfg.obs_shape):
        raise ValueError(f"obs: expected shape [B, {', '.join(map(str, cfg.obs_shape))}], "
                         f"got {tuple(obs.shape)}")


def weight_moments(layer):
    """(w_mean, w_var) of a layer's parameters: Bayesian ``{"mean", "rho"}`` give the posterior
    variance, deterministic ``{"w"}`` give None (exactly zero)."""
    if "w" in layer:
        return layer["w"], None
    return layer["mean"], variational.variance(layer)
