"""The paper's critic, deterministic or Bayesian: ``make_critic`` -> (value_mean [B],
value_var [B]).

"det" is the authors' critic (32 4×4/2, 64 4×4/2, 64 3×3/2 convs, 2×2 max-pool, dense 400,
200, 1; ReLU; biases; VALID padding as Keras' default: 32→15→6→2→1); "bayes" is the same
layout with Bayesian weights (per-unit variance) and deterministic biases. The speed options
are the actor's (``bac.rl.networks``); parameters are ``{"mean", "rho", "b"}`` (Bayesian) or
``{"w", "b"}`` per layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from bac.base import draws
from bac.core import gaussian, variational
from bac.rl.convnet import (
    COMPUTE_DTYPES,
    OBS_SHAPE,
    ConvSpec,
    Network,
    check_obs,
    configured,
    conv_out_size,
    weight_moments,
)


@dataclass(frozen=True)
class CriticConfig:
    """Static configuration of a critic."""

    convs: tuple[ConvSpec, ...]
    hidden: tuple[int, ...] = (400, 200)
    pool: int = 2
    activation: str = "relu"
    variance: str = "kernel"
    mean_std: float = 0.05
    rho_init: float = -6.9
    fuse: str = "none"
    conv_impl: str = "lax"
    compute_dtype: str = "float32"
    obs_shape: tuple[int, int, int] = OBS_SHAPE


def _critic_shapes(cfg: CriticConfig):
    shapes, c_in = [], cfg.obs_shape[-1]
    for s in cfg.convs:
        shapes.append((f"conv{len(shapes) + 1}", (s.kernel, s.kernel, c_in, s.features)))
        c_in = s.features
    h, w = conv_out_size(cfg)
    if cfg.pool:  # the critic's own pool after the convs
        h, w = h // cfg.pool, w // cfg.pool
    n_in = h * w * c_in
    for i, n in enumerate((*cfg.hidden, 1)):
        shapes.append((f"dense{i + 1}", (n_in, n)))
        n_in = n
    return shapes


def _init_critic(cfg: CriticConfig, bayes: bool, key):
    shapes = _critic_shapes(cfg)
    keys = jax.random.split(key, len(shapes))
    params = {}
    for (name, shape), k in zip(shapes, keys, strict=True):
        bias = jnp.zeros((shape[-1],), jnp.float32)
        if bayes:
            lay = variational.init(k, shape, variance=cfg.variance, mean_std=cfg.mean_std,
                                   rho_init=cfg.rho_init)
            params[name] = {**lay, "b": bias}
        else:
            # Glorot-uniform (Keras' default) for the deterministic critic.
            receptive = int(np.prod(shape[:-2]))
            limit = (6.0 / (receptive * (shape[-2] + shape[-1]))) ** 0.5
            w = draws.uniform(k, shape, jnp.float32, -limit, limit)
            params[name] = {"w": w, "b": bias}
    return params


def critic_forward(cfg: CriticConfig, params, obs):
    """Critic forward pass: (value_mean [B], value_var [B]) (deterministic params: var zeros)."""
    check_obs(obs, cfg)
    cd = COMPUTE_DTYPES[cfg.compute_dtype]
    m, v = obs.astype(weight_moments(params["conv1"])[0].dtype), None
    for i, s in enumerate(cfg.convs):
        lay = params[f"conv{i + 1}"]
        m, v = gaussian.conv2d(m, v, *weight_moments(lay), s.stride, s.padding, fuse=cfg.fuse,
                               compute_dtype=cd, impl=cfg.conv_impl)
        m, v = gaussian.activation(cfg.activation, m + lay["b"], v)
    if cfg.pool:
        m, v = gaussian.max_pool(m, v, cfg.pool, cfg.pool, "VALID")
    m = m.reshape(m.shape[0], -1)
    v = None if v is None else v.reshape(v.shape[0], -1)
    n_dense = len(cfg.hidden) + 1
    for i in range(n_dense):
        lay = params[f"dense{i + 1}"]
        m, v = gaussian.dense(m, v, *weight_moments(lay), compute_dtype=cd)
        m = m + lay["b"]
        if i < n_dense - 1:
            m, v = gaussian.activation(cfg.activation, m, v)
    value = m[:, 0]
    return value, (jnp.zeros_like(value) if v is None else v[:, 0])


CRITIC_CHANNELS = (32, 64, 64)  # the authors' critic: 4x4/2, 4x4/2, 3x3/2 VALID convs
_CRITIC_KERNELS = ((4, 2), (4, 2), (3, 2))


def make_critic(kind="det", channels=None, **opts) -> Network:
    """Build a critic: "det" (the authors' CNN) or "bayes" (same layout, Bayesian weights).

    Args:
      channels: widths of its three convs (default the authors' 32, 64, 64); a narrower critic
        keeps small CPU runs cheap, since the critic costs more than a narrow actor there.
      **opts: CriticConfig fields (hidden, pool, activation, variance, mean_std, rho_init, fuse,
        compute_dtype).
    """
    if kind not in ("bayes", "det"):
        raise ValueError(f"kind: must be 'bayes' or 'det', got {kind!r}")
    channels = tuple(channels or CRITIC_CHANNELS)
    if len(channels) != len(_CRITIC_KERNELS) or min(channels) < 1:
        raise ValueError(f"channels: the critic has {len(_CRITIC_KERNELS)} convs, expected "
                         f"{len(_CRITIC_KERNELS)} positive widths, got {list(channels)}")
    convs = tuple(ConvSpec(c, k, st, "VALID")
                  for c, (k, st) in zip(channels, _CRITIC_KERNELS, strict=True))
    cfg = configured(CriticConfig(convs=convs), dict(opts), "make_critic")
    bayes = kind == "bayes"

    def init(key):
        return _init_critic(cfg, bayes, key)

    def apply(params, obs, *, key=None, train=False):
        del key, train  # the critic has no dropout
        return critic_forward(cfg, params, obs)

    return Network(kind, cfg, init, apply)
