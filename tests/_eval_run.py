"""One tiny `eval-noise` sweep shared by test_evaluate and test_foxglove (run once per suite):
two random-init checkpoints (no training) evaluated on the real MJX env."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import jax
from _subproc import clean_env

ROOT = Path(__file__).resolve().parents[1]
TINY_CHANNELS = "[4,4,4,4,8,8,8,8,8,8]"
TINY_SWEEP = [
    "--set", "eval.episodes=4", "--set", "eval.seeds=2", "--set", "eval.max_steps=12",
    "--set", "eval.gaussian_sigmas=[0.0,0.5]", "--set", "eval.fgsm_epsilons=[0.2]",
    "--set", "eval.pgd_epsilons=[0.2]", "--set", "eval.pgd_steps=2",
]


def make_run(root: Path, kind: str, channels: str = TINY_CHANNELS, ckpt_channels=None) -> Path:
    """A run directory with config.toml and a random-init actor checkpoint (no training)."""
    from bac.base import config
    from bac.build import build_networks
    from bac.io import checkpoint

    sets = [f"agent.kind={kind}", f"agent.actor_channels={channels}", "env.name=empty",
            "env.lidar_beams=16", "env.physics=kinematic"]
    cfg = config.load(None, sets)
    d = root / f"{kind}-{channels.count('4')}"
    d.mkdir(parents=True)
    (d / "config.toml").write_text(config.to_toml(cfg))
    build = cfg if ckpt_channels is None else config.load(
        None, [*sets[:1], f"agent.actor_channels={ckpt_channels}"])
    actor, _ = build_networks(build)
    params = actor.init(jax.random.PRNGKey(0))
    checkpoint.save(d / "checkpoints", 0, {"actor_params": params}, {"kind": kind})
    return d


def cli(*args, timeout=900):
    return subprocess.run(
        [sys.executable, "-m", "bac", "eval-noise", *args], cwd=ROOT, capture_output=True,
        text=True, timeout=timeout, env=clean_env(),
    )


def tiny_eval(root: Path) -> tuple[Path, dict[str, Path], subprocess.CompletedProcess]:
    """(output directory, {kind: run dir}, the finished process) of TINY_SWEEP, under root."""
    runs = {k: make_run(root / "runs", k) for k in ("bayes", "det")}
    out = root / "eval"
    proc = cli("--bayes", str(runs["bayes"]), "--det", str(runs["det"]), "--out", str(out),
               "--quiet", *TINY_SWEEP)
    return out, runs, proc
