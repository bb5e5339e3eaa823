"""Action selection from the actor's predictive moments."""

from __future__ import annotations

import jax
import jax.numpy as jnp

MODES = ("sample", "greedy")
PROB_FLOOR = 1e-8
# The env's action 0 (envs.ACTION_NAMES: 0 forward, 1 left, 2 right): what the cautious
# fallback replaces. The paper's action set has no turn in place: its turns drive at 0.05 m/s,
# half the forward speed, while turning at 0.3 rad/s (envs.config.ACTION_PRESETS).
FORWARD = 0


def normalise(probs_mean):
    """Clip the mean probabilities to >= PROB_FLOOR and renormalise each row to sum 1."""
    p = jnp.maximum(probs_mean, PROB_FLOOR)
    return p / jnp.sum(p, axis=-1, keepdims=True)


def chosen_variance(probs_cov, action):
    """Predicted variance of the chosen action's probability: diag(cov)[a], [B].

    probs_cov [B, A, A], action [B] int. Shared by training metrics and evaluation.
    """
    var = jnp.diagonal(probs_cov, axis1=-2, axis2=-1)
    return jnp.take_along_axis(var, action[:, None].astype(jnp.int32), axis=-1)[:, 0]


def select_action(key, probs_mean, probs_cov, mode="sample", uncertainty_override=False,
                  threshold=0.3, fallback=False):
    """Pick one action per row.

    Args:
      key: PRNG key (used by mode="sample").
      probs_mean: [B, A]; probs_cov: [B, A, A] (its diagonal is each action's variance).
      mode: "sample" (categorical draw from the clipped, renormalised mean probabilities) or
        "greedy" (argmax of the mean).
      uncertainty_override: the authors' rule: if the chosen action's variance > threshold and
        the least-uncertain action's variance < threshold, take the least-uncertain action.
      threshold: variance threshold (the authors' 0.3).
      fallback: the cautious fallback (``cautious_fallback``) at ``threshold`` instead of the
        override (not both).
    Returns:
      (action [B] int32, overridden [B] bool: the override, or the fallback, fired).
    """
    if mode not in MODES:
        raise ValueError(f"mode: must be one of {MODES}, got {mode!r}")
    if fallback and uncertainty_override:
        raise ValueError("fallback: not together with uncertainty_override (one rule)")
    if mode == "sample":
        action = jax.random.categorical(key, jnp.log(normalise(probs_mean)), axis=-1)
    else:
        action = jnp.argmax(probs_mean, axis=-1)
    action = action.astype(jnp.int32)
    if fallback:
        return cautious_fallback(probs_mean, probs_cov, action, threshold)
    if not uncertainty_override:
        return action, jnp.zeros(action.shape, bool)
    var = jnp.diagonal(probs_cov, axis1=-2, axis2=-1)
    chosen_var = chosen_variance(probs_cov, action)
    safest = jnp.argmin(var, axis=-1).astype(jnp.int32)
    safest_var = jnp.min(var, axis=-1)
    overridden = (chosen_var > threshold) & (safest_var < threshold)
    return jnp.where(overridden, safest, action), overridden


def cautious_fallback(probs_mean, probs_cov, action, threshold, forward=FORWARD):
    """Where ``action`` is ``forward`` and its probability's variance exceeds ``threshold``,
    the more probable of the other (turning) actions by the mean probabilities (ties: the
    lower index, i.e. left); every other row keeps its action.

    probs_mean [B, A], probs_cov [B, A, A], action [B] int. Returns (action [B] int32,
    fired [B] bool)."""
    action = action.astype(jnp.int32)
    fired = (action == forward) & (chosen_variance(probs_cov, action) > threshold)
    others = jnp.where(jnp.arange(probs_mean.shape[-1]) == forward, -jnp.inf, probs_mean)
    turn = jnp.argmax(others, axis=-1).astype(jnp.int32)
    return jnp.where(fired, turn, action), fired
