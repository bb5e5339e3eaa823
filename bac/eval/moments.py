"""The moments behind the evaluation's uncertainty numbers (``eval.uncertainty_moments``).

The actor acts on its own mean probabilities (the softmax moments it was trained with, e.g. the
paper's first-order Taylor). Every uncertainty number of the evaluation (action_variance*, the
detection AUROCs, the override) reads a covariance of the action probabilities taken from the
same logit moments by one of:

- "mean_field": ``gaussian.softmax_mean_field`` (each variance ≤ p̄(1 − p̄) ≤ 0.25);
- "mc": Monte Carlo over ``mc_samples`` posterior weight samples, batch norm frozen at the mean
  pass's statistics (the model moment propagation assumes); the sample covariance of the
  sampled networks' probabilities. The draws use one fixed key, so the clean and the perturbed
  image of a state see the same weight samples (common random numbers). A known input
  variance (``eval.propagate_noise``) is not sampled here: weights only;
- "taylor": the first-order J Σ Jᵀ (unbounded: a "variance" can exceed 1).

The bounded variances are those of each method's own mean (mean-field: ≤ p̄(1 − p̄) for its
probit-moderated p̄), which for a Taylor-trained actor is not exactly the softmax of the mean
logits it acts on; every one is ≤ 1/4.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from bac.core import gaussian, variational
from bac.rl import networks

METHODS = ("mean_field", "mc", "taylor")
MC_KEY = 0x3C5A  # the fixed key of the "mc" weight samples


def mc_moments(cfg, params, obs, samples: int, bn_stats, key) -> tuple[jax.Array, jax.Array]:
    """(mean [B, A], cov [B, A, A]) of the probabilities over ``samples`` weight samples of a
    Bayes actor (batch-norm statistics ``bn_stats`` for every sample; unbiased covariance)."""

    def one(k):
        w = variational.sample(k, params)
        return networks.actor_forward(cfg, w, obs, bn_stats=bn_stats)[0]

    probs = jax.lax.map(one, jax.random.split(key, samples))  # [S, B, A]; sequential in S
    return sample_moments(probs)


def sample_moments(probs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(mean [B, A], unbiased covariance [B, A, A]) of S >= 2 probability vectors probs
    [S, B, A] (weight samples, ensemble members).

    Computed on the deviations from the first vector (the shifted-data form): S identical
    vectors give exactly that vector as the mean and exactly zero covariance, which a mean
    rounded in float32 would not."""
    s = probs.shape[0]
    d = probs - probs[0]
    d_mean = jnp.mean(d, axis=0)
    cov = (jnp.einsum("sbi,sbj->bij", d, d) - s * d_mean[:, :, None] * d_mean[:, None, :]) / (
        s - 1)
    return probs[0] + d_mean, cov


def make_eval_apply(actor, method: str = "mean_field", mc_samples: int = 32) -> Callable:
    """apply(params, obs [B, ...], input_var=None) -> (probs_mean [B, A], probs_cov [B, A, A]).

    probs_mean: the actor's own (trained) mean probabilities; probs_cov: by ``method`` (module
    docstring). input_var: a known variance of the observation (normalised units², scalar or
    [B, 1, 1, 1]), propagated through the network (``networks.actor_forward``). A
    deterministic actor with no input variance has a zero covariance under every method.
    """
    if method not in METHODS:
        raise ValueError(f"uncertainty_moments: must be one of {METHODS}, got {method!r}")
    cfg = actor.config
    own = gaussian.SOFTMAX_MOMENTS[cfg.softmax]
    bayes = actor.kind == "bayes"

    def apply(params, obs, input_var=None):
        if input_var is not None:
            input_var = jnp.reshape(input_var, (-1,) + (1,) * (obs.ndim - 1))
        lm, lc, stats = networks.actor_forward(cfg, params, obs, return_logits=True,
                                               return_bn_stats=True, input_var=input_var)
        pm, own_cov = own(lm, lc)
        if method == "mc":
            if not bayes:
                return pm, jnp.zeros_like(own_cov)
            return pm, mc_moments(cfg, params, obs, mc_samples, stats,
                                  jax.random.PRNGKey(MC_KEY))[1]
        if method == cfg.softmax:
            return pm, own_cov
        return pm, gaussian.SOFTMAX_MOMENTS[method](lm, lc)[1]

    return apply
