"""A trained agent loaded from a run directory: ``bac.load(run_dir).act(key, obs)``."""

from __future__ import annotations

import dataclasses
import functools
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from bac.base import config as config_mod
from bac.base.config import Config
from bac.base.errors import UserError
from bac.build import build_env, build_networks
from bac.io import checkpoint
from bac.rl import policy


@dataclasses.dataclass(frozen=True)
class Agent:
    """Actor network + parameters + the run's config.

    ``act(key, obs)`` with obs [B, 32, 32, 1] float32 in [0, 1] returns
    (action [B] int32, probs_mean [B, 3], probs_cov [B, 3, 3]); one unbatched observation
    [32, 32, 1] (what ``env.reset`` / ``env.step`` give) returns (action int32 scalar,
    probs_mean [3], probs_cov [3, 3]). Action selection follows ``config.agent``
    (action_mode, uncertainty_override, override_threshold) unless overridden: the training
    rule, ``agent.action_mode = "sample"`` by default (a draw from the mean probabilities).
    ``act(key, obs, mode="greedy")`` is the evaluation's rule (argmax of the mean
    probabilities, as ``eval-noise`` and ``bac render`` act).

    Observations must be floating point, finite, and [32, 32, 1] or [B, 32, 32, 1]; anything
    else is a ValueError naming the shape or dtype as given.

    An unbatched observation is a batch of one; with batch norm on (``actor_batch_norm``) the
    statistics are then those of that single image, as they are for a batch at training time.
    """

    config: Config
    actor: Any
    actor_params: Any
    step: int
    run_dir: Path
    skipped: tuple[str, ...] = ()  # why newer checkpoints were passed over (unreadable files)

    @functools.cached_property
    def _apply(self):
        """The actor's forward pass, jit-compiled once per observation shape."""
        return jax.jit(self.actor.apply)

    def _batched(self, obs):
        """(obs as [B, 32, 32, 1], whether it was one unbatched observation).

        ValueError for a wrong shape (reported as given), a non-float dtype (e.g. uint8 depth
        images: divide by the range first) or non-finite values (checked where the values are
        known, i.e. not under jit)."""
        shape = tuple(getattr(self.actor.config, "obs_shape", (32, 32, 1)))
        given = tuple(jnp.shape(obs))
        dims = "[" + ", ".join(map(str, shape)) + "]"
        if given[-3:] != shape or len(given) not in (3, 4):
            raise ValueError(f"obs: expected {dims} or [B, {dims[1:]}, got shape {given}")
        dtype = jnp.result_type(obs)
        if not jnp.issubdtype(dtype, jnp.floating):
            raise ValueError(f"obs: expected floating point values in [0, 1] (the env's "
                             f"normalised depth), got dtype {dtype}")
        obs = jnp.asarray(obs)
        if not isinstance(obs, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(obs))):
            raise ValueError(f"obs: {int(jnp.sum(~jnp.isfinite(obs)))} non-finite value(s) "
                             "(NaN or inf) in the observation")
        if obs.ndim == 3:
            return obs[None], True
        return obs, False

    def moments(self, obs):
        """(probs_mean [B, 3], probs_cov [B, 3, 3]) for obs [B, 32, 32, 1]; unbatched obs
        [32, 32, 1] gives ([3], [3, 3])."""
        batch, single = self._batched(obs)
        probs, cov = self._apply(self.actor_params, batch)
        return (probs[0], cov[0]) if single else (probs, cov)

    def act(self, key, obs, *, mode: str | None = None, uncertainty_override: bool | None = None,
            threshold: float | None = None):
        """(action, probs_mean, probs_cov) for obs [B, 32, 32, 1] or one obs [32, 32, 1].

        ``mode``: "sample" (draw from the mean probabilities, with ``key``) or "greedy"
        (argmax of the mean probabilities: what the evaluation does); default the run's
        ``agent.action_mode`` ("sample" unless the config says otherwise).
        ``uncertainty_override`` / ``threshold``: the authors' least-uncertain-action rule;
        default the run's ``agent.uncertainty_override`` / ``agent.override_threshold``."""
        a = self.config.agent
        batch, single = self._batched(obs)
        probs, cov = self._apply(self.actor_params, batch)
        action, _ = policy.select_action(
            key, probs, cov, mode=a.action_mode if mode is None else mode,
            uncertainty_override=(a.uncertainty_override if uncertainty_override is None
                                  else uncertainty_override),
            threshold=a.override_threshold if threshold is None else threshold)
        if single:
            return action[0], probs[0], cov[0]
        return action, probs, cov

    def make_env(self):
        """The environment this agent was trained on."""
        return build_env(self.config)


def load(run_dir: str | Path, step: int | None = None, *, quiet: bool = False) -> Agent:
    """Load the actor of a run directory: the newest intact checkpoint unless ``step`` is given.

    As ``train --resume`` does, a newest checkpoint that cannot be read (truncated, corrupt)
    is skipped, with a line on stderr (unless ``quiet``) and its reason in ``Agent.skipped``;
    CorruptCheckpoint only when none is readable, or when the given ``step`` is not."""
    d = Path(run_dir)
    if not d.is_dir():
        raise UserError(f"{d}: no such run directory")
    if not (d / "config.toml").is_file():
        raise UserError(f"{d}: not a run directory (no config.toml)")
    cfg = config_mod.load(d / "config.toml")
    if cfg.train.seeds > 1:
        subs = ", ".join(sorted(p.name for p in d.glob("seed-*")))
        raise UserError(f"{d}: holds {cfg.train.seeds} seeds; load one of its run directories "
                        f"({subs})")
    actor, _ = build_networks(cfg)
    template = actor.init(jax.random.PRNGKey(0))
    if step is not None:
        params, step = checkpoint.load_field(d / "checkpoints", template, "actor_params", step)
        return Agent(config=cfg, actor=actor, actor_params=params, step=step, run_dir=d)
    skipped: list[str] = []
    steps = checkpoint.list_steps(d / "checkpoints") or [None]  # None: the "no checkpoint" error
    for s in reversed(steps):
        try:
            params, got = checkpoint.load_field(d / "checkpoints", template, "actor_params", s)
        except checkpoint.CorruptCheckpoint as e:
            skipped.append(str(e))
            continue
        if skipped and not quiet:
            for reason in skipped:
                print(f"bac: skipping unreadable checkpoint: {reason}", file=sys.stderr)
            print(f"bac: loaded the newest intact checkpoint of {d}, update {got}",
                  file=sys.stderr)
        return Agent(config=cfg, actor=actor, actor_params=params, step=got, run_dir=d,
                     skipped=tuple(skipped))
    raise checkpoint.CorruptCheckpoint(f"{d}: no intact checkpoint ({len(skipped)} unreadable; "
                                       f"newest: {skipped[0]})")
