"""A trained agent loaded from a run directory: ``bac.load(run_dir).act(key, obs)``."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import numpy as np

from bac import checkpoint, policy
from bac import config as config_mod
from bac.config import Config
from bac.errors import UserError

_PREFIX = "['actor_params']"


@dataclasses.dataclass(frozen=True)
class Agent:
    """Actor network + parameters + the run's config.

    ``act(key, obs)`` with obs [B, 32, 32, 1] float32 in [0, 1] returns
    (action [B] int32, probs_mean [B, 3], probs_cov [B, 3, 3]). Action selection follows
    ``config.agent`` (action_mode, uncertainty_override, override_threshold) unless overridden.
    """

    config: Config
    actor: Any
    actor_params: Any
    step: int
    run_dir: Path

    def moments(self, obs):
        """(probs_mean [B, 3], probs_cov [B, 3, 3]) for obs [B, 32, 32, 1]."""
        return self.actor.apply(self.actor_params, obs)

    def act(self, key, obs, *, mode: str | None = None, uncertainty_override: bool | None = None,
            threshold: float | None = None):
        a = self.config.agent
        probs, cov = self.moments(obs)
        action, _ = policy.select_action(
            key, probs, cov, mode=a.action_mode if mode is None else mode,
            uncertainty_override=(a.uncertainty_override if uncertainty_override is None
                                  else uncertainty_override),
            threshold=a.override_threshold if threshold is None else threshold)
        return action, probs, cov

    def make_env(self):
        """The environment this agent was trained on."""
        from bac.runner import build_env

        return build_env(self.config)


def load(run_dir: str | Path, step: int | None = None) -> Agent:
    """Load the actor of a run directory (latest checkpoint unless ``step`` is given)."""
    from bac.runner import build_networks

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
    ckpt = d / "checkpoints"
    steps = checkpoint.list_steps(ckpt)
    if not steps:
        raise UserError(f"{d}: no checkpoint in {ckpt}")
    step = steps[-1] if step is None else step
    if step not in steps:
        raise UserError(f"{d}: no checkpoint at step {step} (have {steps})")
    template = actor.init(jax.random.PRNGKey(0))
    with np.load(ckpt / f"ckpt-{step:08d}.npz", allow_pickle=False) as z:
        arrays = {k[len(_PREFIX):]: z[k] for k in z.files if k.startswith(_PREFIX)}
    params = checkpoint.unflatten(template, arrays)
    return Agent(config=cfg, actor=actor, actor_params=params, step=step, run_dir=d)
