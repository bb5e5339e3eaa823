"""The paper's actor, Bayesian (moment-propagating) and deterministic (the critic:
``bac.rl.critic``; what both are built of: ``bac.rl.convnet``).

Layouts (``make_actor(layout=...)``), input [B, 32, 32, 1]:
- "authors" (their TF code): 10 convs, channels [32,32,32,32,64,64,64,128,128,128],
  kernels [5,3,3,3,3,3,3,3,3,1], no biases; conv1 VALID (32→28), the rest SAME; each conv is
  followed by ELU then batch norm; 2×2/2 SAME max-pools after convs 1,3,5,7,9 (28→14→7→4→2→1);
  dropout 0.2 after pools 2–5; conv10 gives 1×1×128; Bayesian FC 128→3; softmax (first-order
  moments by default, or the bounded mean-field moments: ``softmax="mean_field"``).
- "paper" (the paper's text): 3×32 5×5, 3×64 3×3, 3×128 1×1, FC. The text names no pooling;
  we pool 2×2/2 SAME after each group (after convs 3, 6, 9: 28→14→7→4), conv1 VALID, ELU + batch
  norm after every conv, dropout 0.2 after pools 2 and 3, FC 4·4·128 → 3.

Actors return (probs_mean [B, 3], probs_cov [B, 3, 3]); the deterministic actor is the same
layout with plain weights and returns a zero covariance. Batch norm always uses the batch's own
statistics (as the authors), so outputs depend on the whole batch.

Speed options (``agent.compute_dtype``, ``agent.conv_fusion``; the critic takes them too):
``compute_dtype`` "bfloat16" gives every conv and dense product of either network bfloat16
operands with float32 accumulation (``bac.core.linear``); the activations, variances, batch norm
and softmax moments between them stay float32, and so do the parameters (cast at use). ``fuse``
picks how a Bayesian conv computes its mean and variance convs ("none" | "grouped" | "block",
the same sums), and ``conv_impl`` how every conv is computed: "lax" (XLA's convolution) or
"im2col" (window patches @ kernel as one matrix product: far cheaper on CPU for the
few-channel convs of narrow networks).

Parameters: Bayesian layers are ``{"mean", "rho"}`` (see ``bac.core.variational``), deterministic
layers ``{"w"}``; ``variational.sample(key, bayes_params)`` gives valid parameters for the
deterministic network of the same config.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from bac.core import gaussian, linear, variational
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
class ActorConfig:
    """Static configuration of an actor (hashable; all sizes are Python ints)."""

    convs: tuple[ConvSpec, ...]
    num_actions: int = 3
    activation: str = "elu"
    batch_norm: bool = True
    bn_eps: float = 1e-4
    variance: str = "kernel"  # "kernel" (per output kernel/unit) | "weight"
    mean_std: float = 0.05
    rho_init: float = -6.9
    fuse: str = "none"  # mean and W̄² variance convs: "none" | "grouped" | "block" (linear.py)
    conv_impl: str = "lax"  # "lax" | "im2col" (linear.conv; the same sums)
    softmax: str = "taylor"  # moments of the softmax: a key of gaussian.SOFTMAX_MOMENTS
    compute_dtype: str = "float32"  # conv / dense operands: "float32" | "bfloat16"
    input_noise_var: float = 0.0  # known variance of every input pixel (normalised units²)
    obs_shape: tuple[int, int, int] = OBS_SHAPE


def _layout(name: str, channels=None, dropout=None) -> tuple[ConvSpec, ...]:
    if name == "authors":
        feats = [32, 32, 32, 32, 64, 64, 64, 128, 128, 128]
        kernels = [5, 3, 3, 3, 3, 3, 3, 3, 3, 1]
        pools = {0, 2, 4, 6, 8}
        drops = {2, 4, 6, 8}
    elif name == "paper":
        feats = [32, 32, 32, 64, 64, 64, 128, 128, 128]
        kernels = [5, 5, 5, 3, 3, 3, 1, 1, 1]
        pools = {2, 5, 8}
        drops = {5, 8}
    else:
        raise ValueError(f"layout: must be 'authors' or 'paper', got {name!r}")
    if channels is not None:
        if len(channels) != len(feats):
            raise ValueError(f"channels: layout {name!r} needs {len(feats)} entries")
        feats = [int(c) for c in channels]
    rate = 0.2 if dropout is None else float(dropout)  # the layout's own rate, or the given
    return tuple(
        ConvSpec(f, k, 1, "VALID" if i == 0 else "SAME", i in pools, rate if i in drops else 0.0)
        for i, (f, k) in enumerate(zip(feats, kernels, strict=True))
    )


def _layer_keys(key, train, n):
    if not train:
        return [None] * n
    if key is None:
        raise ValueError("key: required when train=True (it drives dropout)")
    return list(jax.random.split(key, n))


def _init_actor(cfg: ActorConfig, bayes: bool, key):
    keys = jax.random.split(key, len(cfg.convs) + 1)
    shapes, c_in = [], cfg.obs_shape[-1]
    for s in cfg.convs:
        shapes.append((s.kernel, s.kernel, c_in, s.features))
        c_in = s.features
    h, w = conv_out_size(cfg)
    shapes.append((h * w * c_in, cfg.num_actions))
    names = [f"conv{i + 1}" for i in range(len(cfg.convs))] + ["fc"]
    params = {}
    for name, shape, k in zip(names, shapes, keys, strict=True):
        lay = variational.init(k, shape, variance=cfg.variance, mean_std=cfg.mean_std,
                               rho_init=cfg.rho_init)
        params[name] = lay if bayes else {"w": lay["mean"]}
    return params


def actor_forward(cfg: ActorConfig, params, obs, *, key=None, train=False, bn_stats=None,
                  return_bn_stats=False, return_logits=False, input_var=None):
    """Actor forward pass (the function behind ``Network.apply``); one path for both kinds,
    the parameters say which (deterministic weights carry no variance).

    Args:
      cfg: ActorConfig. params: Bayesian or deterministic parameters (module docstring).
      obs: [B, 32, 32, 1]. key: dropout key (needed when train=True).
      bn_stats: optional list of per-conv (μ_b, σ_b²) to use instead of batch statistics
        (e.g. to freeze them when comparing against Monte Carlo over sampled weights).
      return_bn_stats: also return the list of batch statistics used.
      return_logits: return the logits' moments (mean [B, A], cov [B, A, A]; zero cov for
        deterministic parameters) instead of the probabilities' (any softmax moments can then
        be taken of them: ``gaussian.SOFTMAX_MOMENTS``).
      input_var: optional variance of the observation itself (normalised units², a scalar or
        [B, 32, 32, 1]): a known sensor-noise variance, propagated through every layer from
        the first conv on (None: the image is exact). Overrides ``cfg.input_noise_var``.
    Returns:
      (probs_mean [B, A], probs_cov [B, A, A]) [, bn_stats]; the covariance is zero for
      deterministic parameters without input variance.
    """
    check_obs(obs, cfg)
    keys = _layer_keys(key, train, len(cfg.convs))
    cd = COMPUTE_DTYPES[cfg.compute_dtype]
    m = obs.astype(weight_moments(params["conv1"])[0].dtype)
    v = _input_variance(cfg.input_noise_var if input_var is None else input_var, m)
    used = []
    for i, s in enumerate(cfg.convs):
        w_mean, w_var = weight_moments(params[f"conv{i + 1}"])
        m, v = gaussian.conv2d(m, v, w_mean, w_var, s.stride, s.padding, fuse=cfg.fuse,
                               compute_dtype=cd, impl=cfg.conv_impl)
        m, v = gaussian.activation(cfg.activation, m, v)
        if cfg.batch_norm:
            stats = gaussian.batch_stats(m) if bn_stats is None else bn_stats[i]
            used.append(stats)
            m, v = gaussian.batch_norm(m, v, cfg.bn_eps, stats=stats)
        if s.pool:
            m, v = gaussian.max_pool(m, v, 2, 2, "SAME")
        if train and s.dropout > 0:
            m, v = gaussian.dropout(keys[i], m, v, s.dropout)
    m = m.reshape(m.shape[0], -1)
    w_mean, w_var = weight_moments(params["fc"])
    if w_var is None and v is None:  # deterministic: a plain softmax, zero covariance
        logit_m = linear.matmul(m, w_mean, cd)
        if return_logits:
            out = (logit_m, jnp.zeros(logit_m.shape + logit_m.shape[-1:], logit_m.dtype))
        else:
            p = jax.nn.softmax(logit_m, axis=-1)
            out = (p, jnp.zeros(p.shape + p.shape[-1:], p.dtype))
    else:
        if w_var is None:  # deterministic weights, uncertain input: no weight variance
            w_var = jnp.zeros(w_mean.shape[-1:], w_mean.dtype)
        logit_m, logit_cov = gaussian.dense_cov(m, v.reshape(v.shape[0], -1), w_mean, w_var,
                                                compute_dtype=cd)
        out = ((logit_m, logit_cov) if return_logits
               else gaussian.SOFTMAX_MOMENTS[cfg.softmax](logit_m, logit_cov))
    return (*out, used) if return_bn_stats else out


def _input_variance(input_var, obs):
    """The observation's variance as an array broadcast to obs [B, H, W, C], or None (exact).

    The first conv then adds Σ_g M_k² v_g (+ v_k v_g with Bayes weights) to its output
    variance (``gaussian.conv2d``); for a per-pixel constant v that is v·Σ M_k² per output.
    """
    if input_var is None:
        return None
    if isinstance(input_var, int | float) and input_var == 0:
        return None
    return jnp.broadcast_to(jnp.asarray(input_var, obs.dtype), obs.shape)


def make_actor(kind="bayes", layout="authors", **opts) -> Network:
    """Build an actor.

    Args:
      kind: "bayes" (moment propagation) or "det" (plain weights, zero covariance).
      layout: "authors" or "paper" (module docstring).
      **opts: ActorConfig fields (activation, batch_norm, bn_eps, variance, mean_std, rho_init,
        fuse ("none" | "grouped" | "block": ``bac.core.linear.mean_and_var_conv``), softmax
        ("taylor": the paper's first-order moments; "mean_field": bounded variances,
        ``gaussian.softmax_mean_field``), compute_dtype ("float32" | "bfloat16": the operands
        of every conv and dense product; variances, softmax and parameters stay float32),
        num_actions, input_noise_var: a known per-pixel variance of the observation propagated
        from the first conv on, ``actor_forward``), plus ``channels`` (per-conv widths) and
        ``dropout`` (the rate at the layout's dropout positions, applied when train=True;
        default the layout's 0.2).
    """
    if kind not in ("bayes", "det"):
        raise ValueError(f"kind: must be 'bayes' or 'det', got {kind!r}")
    opts = dict(opts)
    convs = _layout(layout, opts.pop("channels", None), opts.pop("dropout", None))
    cfg = configured(ActorConfig(convs=convs), opts, "make_actor")
    if cfg.variance not in variational.VARIANCE_MODES:
        raise ValueError(f"variance: must be one of {variational.VARIANCE_MODES}")
    if cfg.softmax not in gaussian.SOFTMAX_MOMENTS:
        raise ValueError(f"softmax: must be one of {tuple(gaussian.SOFTMAX_MOMENTS)}, "
                         f"got {cfg.softmax!r}")
    bayes = kind == "bayes"

    def init(key):
        return _init_actor(cfg, bayes, key)

    def apply(params, obs, *, key=None, train=False):
        return actor_forward(cfg, params, obs, key=key, train=train)

    return Network(kind, cfg, init, apply)
