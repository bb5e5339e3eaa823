"""Mean-field Gaussian posteriors over weights: parameters, variance, KL, sampling.

A Bayesian layer is a dict ``{"mean": [..., n_out], "rho": r}`` (optionally with other keys such
as a deterministic bias ``"b"``), with σ² = softplus(ρ). ``rho`` has the weight's shape
(per-weight variance) or size 1 on every axis but the last (one variance per output kernel or
unit, the paper's and the authors' choice); it broadcasts against ``mean``.

Initialisation follows the authors: means ~ N(0, 0.05²) (0.05 read as the standard deviation,
as in TF's ``random_normal_initializer(stddev=0.05)``) and ρ = −6.9 (σ² ≈ 1.0e-3).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bac.base import draws

VARIANCE_MODES = ("kernel", "weight")
KL_FORMS = ("closed", "authors")


def rho_shape(shape: tuple[int, ...], variance: str) -> tuple[int, ...]:
    """Shape of ρ for a weight of ``shape``: per output kernel/unit or per weight."""
    if variance not in VARIANCE_MODES:
        raise ValueError(f"variance: must be one of {VARIANCE_MODES}, got {variance!r}")
    return tuple(shape) if variance == "weight" else (1,) * (len(shape) - 1) + (shape[-1],)


def init(key, shape, *, variance="kernel", mean_std=0.05, rho_init=-6.9, dtype=jnp.float32):
    """A Bayesian layer's parameters: mean ~ N(0, mean_std²), ρ = rho_init everywhere."""
    mean = mean_std * draws.normal(key, tuple(shape), dtype)
    rho = jnp.full(rho_shape(tuple(shape), variance), rho_init, dtype)
    return {"mean": mean, "rho": rho}


def softplus_inverse(var: float) -> float:
    """ρ with softplus(ρ) = var (for choosing an initial variance)."""
    if var <= 0:
        raise ValueError(f"var: must be > 0, got {var}")
    return float(np.log(np.expm1(var)))


def variance(layer) -> jax.Array:
    """σ² = softplus(ρ), shaped like ``layer["rho"]`` (broadcasts against the mean)."""
    return jax.nn.softplus(layer["rho"])


def is_layer(node: Any) -> bool:
    """True for a Bayesian layer dict (has "mean" and "rho")."""
    return isinstance(node, dict) and "mean" in node and "rho" in node


def layers(params) -> list:
    """All Bayesian layer dicts in a nested-dict pytree, in sorted-key order."""
    if is_layer(params):
        return [params]
    if isinstance(params, dict):
        return [lay for k in sorted(params) for lay in layers(params[k])]
    return []


def _kl_closed(layer, prior_var):
    """KL(q || N(0, prior_var)) summed over every weight of the layer.

    A per-kernel σ² is shared by all fan-in weights of its kernel, so its term counts
    mean.size / rho.size times.
    """
    mean, var = layer["mean"], variance(layer)
    count = mean.size // var.size
    ratio = var / prior_var
    per_var_terms = count * jnp.sum(ratio - 1.0 - jnp.log(ratio))
    return 0.5 * (per_var_terms + jnp.sum(mean * mean) / prior_var)


def _kl_authors(layer):
    """The authors' regulariser: Σ μ² − mean(1 + log σ² − σ²) (mean over their σ² vector)."""
    mean, var = layer["mean"], variance(layer)
    return jnp.sum(mean * mean) - jnp.mean(1.0 + jnp.log(var) - var)


def kl(params, *, prior_var=1.0, form="closed") -> jax.Array:
    """Total KL-type regulariser over every Bayesian layer in ``params``.

    Args:
      params: nested dicts containing Bayesian layers (deterministic leaves are ignored).
      prior_var: variance of the N(0, prior_var) prior (form="closed").
      form: "closed" (exact KL of the mean-field posterior to the prior, nats) or "authors"
        (their per-layer Σμ² − mean(1 + log σ² − σ²), summed over layers; not a KL).
    """
    if form not in KL_FORMS:
        raise ValueError(f"form: must be one of {KL_FORMS}, got {form!r}")
    if prior_var <= 0:
        raise ValueError(f"prior_var: must be > 0, got {prior_var}")
    terms = [
        _kl_closed(lay, prior_var) if form == "closed" else _kl_authors(lay)
        for lay in layers(params)
    ]
    return sum(terms, jnp.zeros((), jnp.float32))


def sample(key, params):
    """Deterministic weights drawn from the posterior, same tree with layers -> {"w", ...}.

    Each Bayesian layer ``{"mean", "rho", **rest}`` becomes ``{"w": mean + σ ε, **rest}``, the
    parameter structure of the matching deterministic network.
    """
    if is_layer(params):
        eps = draws.normal(key, params["mean"].shape, params["mean"].dtype)
        rest = {k: v for k, v in params.items() if k not in ("mean", "rho")}
        return {"w": params["mean"] + jnp.sqrt(variance(params)) * eps, **rest}
    if isinstance(params, dict):
        names = sorted(params)
        keys = jax.random.split(key, max(len(names), 1))
        return {k: sample(kk, params[k]) for k, kk in zip(names, keys, strict=False)}
    return params


def means(params):
    """The posterior means as deterministic weights (same structure as ``sample``)."""
    if is_layer(params):
        rest = {k: v for k, v in params.items() if k not in ("mean", "rho")}
        return {"w": params["mean"], **rest}
    if isinstance(params, dict):
        return {k: means(v) for k, v in params.items()}
    return params
