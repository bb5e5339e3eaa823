"""Bootstrapped returns and advantages for a rollout of T steps of N envs.

Conventions (time-major, all arrays [T, N]): at step t the agent saw s_t, took a_t and got r_t;
``next_values[t]`` is V of the observation that followed a_t *before any auto-reset*
(``info["final_obs"]``). An episode that ends by termination contributes no bootstrap; one that
ends by truncation (time limit) bootstraps from V(final_obs), as does the last step of the rollout.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def nstep_returns(rewards, next_values, terminated, truncated, gamma: float):
    """Discounted returns up to the rollout end, bootstrapped as described above.

    G_t = r_t + gamma * (1 - term_t) * (V'_t  if trunc_t or t = T-1  else  G_{t+1}).

    Args: rewards, next_values [T, N] float; terminated, truncated [T, N] bool; gamma scalar.
    Returns: G [T, N] float (same dtype as rewards).
    """
    not_term = 1.0 - terminated.astype(rewards.dtype)
    cut = truncated.astype(rewards.dtype)

    def back(carry, x):
        r, v_next, nt, c = x
        g = r + gamma * nt * (c * v_next + (1.0 - c) * carry)
        return g, g

    _, g = jax.lax.scan(back, next_values[-1], (rewards, next_values, not_term, cut), reverse=True)
    return g


def td_targets(rewards, next_values, terminated, gamma: float):
    """One-step TD targets r_t + gamma * (1 - term_t) * V'_t, [T, N]."""
    return rewards + gamma * (1.0 - terminated.astype(rewards.dtype)) * next_values


ADVANTAGE_MODES = ("nstep", "td")


def make_targets(mode: str, gamma: float):
    """targets(rewards, next_values, terminated, truncated) -> critic targets [T, N], the
    estimator chosen once (``agent.advantage``).

    mode "nstep": the n-step return G_t (n up to T). mode "td": r_t + gamma V'_t.
    """
    if mode == "nstep":
        return functools.partial(nstep_returns, gamma=gamma)
    if mode == "td":
        return lambda rewards, next_values, terminated, truncated: td_targets(
            rewards, next_values, terminated, gamma)
    raise ValueError(f"agent.advantage: unknown mode {mode!r}")


def advantages(rewards, values, next_values, terminated, truncated, gamma: float,
               mode: str = "nstep"):
    """Critic targets and advantages, both [T, N].

    mode "nstep": target G_t (n-step return, n up to T), advantage G_t - V(s_t).
    mode "td":    target r_t + gamma V'_t, advantage = the one-step TD error (the paper's A).
    """
    target = make_targets(mode, gamma)(rewards, next_values, terminated, truncated)
    return target, target - values


def standardise(x, eps: float = 1e-8):
    """(x - mean) / std over all elements."""
    return (x - jnp.mean(x)) / (jnp.std(x) + eps)
