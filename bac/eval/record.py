"""What an evaluation ran with, next to its outputs: config.toml and run-<model>*.toml."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def shown_path(path) -> str:
    """``path`` as a record shows it: relative to the working directory when inside it (so a
    committed result names no folder outside the repository), else absolute."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def write_eval_record(out: Path, cfg, agents: dict, sections: Sequence[str] = ("eval",),
                      command: str = "eval-noise") -> None:
    """What an evaluation ran with: ``config.toml`` holds the ``sections`` the command reads
    (eval-noise: ``[eval]`` only), and ``run-<model>.toml`` each evaluated run's own resolved
    config, headed by its directory (``shown_path``), checkpoint step and config hash.
    ``agents``: {model: agent or [agent per training seed]}; several runs of one model are
    ``run-<model>-<i>.toml`` in the given order."""
    from bac.base import config as config_mod

    (out / "config.toml").write_text(
        f"# {command} settings; each evaluated run's own config is in run-<model>*.toml\n"
        + config_mod.to_toml(cfg, sections=tuple(sections)))
    for name, runs in agents.items():
        runs = list(runs) if isinstance(runs, list | tuple) else [runs]
        for i, agent in enumerate(runs):
            header = (f"# evaluated as {name}: run directory {shown_path(agent.run_dir)}, "
                      f"checkpoint step {agent.step}, config_hash "
                      f"{config_mod.config_hash(agent.config)}\n")
            stem = f"run-{name}" if len(runs) == 1 else f"run-{name}-{i}"
            (out / f"{stem}.toml").write_text(header + config_mod.to_toml(agent.config))
