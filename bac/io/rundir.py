"""Run directories: their layout (one per seed), the fresh-output check, the config a resumed
run continues with, and every seed's checkpoints saved and loaded together.

Host-side only; a train state is whatever pytree the trainer stacks over seeds (axis 0).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.resources
import os
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bac.base import config as config_mod
from bac.base import parallel
from bac.base.config import Config
from bac.base.errors import UserError
from bac.io import checkpoint


def seed_dirs(cfg: Config, out: Path) -> list[Path]:
    if cfg.train.seeds == 1:
        return [out]
    return [out / f"seed-{cfg.train.seed + i}" for i in range(cfg.train.seeds)]


def default_out_dir(cfg: Config, root: str | Path = "runs") -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(root) / f"{cfg.agent.kind}-{cfg.env.name}-{stamp}"


def check_fresh_out(out: Path,
                    hint: str = "use --resume to continue it, or pick another --out") -> None:
    """``out`` is absent or an empty directory (nothing in it would be overwritten)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        raise UserError(f"--out {out}: directory exists and is not empty ({hint})")


RESUME_KEYS = "train.total_env_steps and log.* keys"


def _resume_settable(section: str, key: str) -> bool:
    """Keys a resumed run may change: its length and how it logs, not what it computes."""
    return section == "log" or (section, key) == ("train", "total_env_steps")


def resume_config(run_dir: Path, overrides=()) -> Config:
    """The resolved config a run directory was started with, with ``overrides`` applied.

    ``overrides`` (``--set`` texts) may only touch ``train.total_env_steps`` (extend the run)
    and ``log.*``; anything else, or a length below the updates already done, is a UserError.
    Nothing is written here.
    """
    if not run_dir.is_dir():
        raise UserError(f"--resume {run_dir}: no such run directory")
    path = run_dir / "config.toml"
    if not path.is_file():
        raise UserError(f"--resume {run_dir}: not a run directory (no config.toml)")
    cfg = config_mod.load(path)
    dirs = seed_dirs(cfg, run_dir)
    for d in dirs:
        if not checkpoint.list_steps(d / "checkpoints"):
            raise UserError(f"--resume {run_dir}: no checkpoint in {d / 'checkpoints'}")
    if not overrides:
        return cfg
    for text in overrides:
        (section, key), _ = config_mod.parse_override(text)
        if not _resume_settable(section, key):
            raise UserError(f"--set {section}.{key}: not allowed with --resume (a resumed run "
                            f"keeps its config; only {RESUME_KEYS} may change)")
    new = config_mod.load(path, list(overrides))
    if new.train.total_env_steps != cfg.train.total_env_steps:
        if cfg.agent.lr_schedule != "constant":
            raise UserError(f"train.total_env_steps: cannot change the length of a run with "
                            f"agent.lr_schedule = {cfg.agent.lr_schedule!r} (its decay is fixed "
                            f"by the length it started with)")
        done = min(max(checkpoint.list_steps(d / "checkpoints")) for d in dirs)
        if new.num_updates < done:
            raise UserError(f"train.total_env_steps: {new.train.total_env_steps} is less than "
                            f"the {done * cfg.steps_per_update} env steps ({done} updates) "
                            f"{run_dir} has done")
    return new


def resume_hash(cfg: Config) -> str:
    """Config hash without the keys a resume may change (run length, logging, placement)."""
    length = config_mod.TrainConfig.total_env_steps
    neutral = dataclasses.replace(cfg, log=config_mod.LogConfig(),
                                  train=dataclasses.replace(cfg.train, total_env_steps=length))
    return config_mod.config_hash(neutral)


def seed_slice(tree, i: int):
    """Seed ``i``'s slice of a tree stacked over seeds (axis 0)."""
    return jax.tree.map(lambda x: x[i], tree)


def seed_cfg(cfg: Config, i: int) -> Config:
    """The config of seed ``i``'s run directory (its own config.toml)."""
    return cfg if cfg.train.seeds == 1 else config_mod.with_seed(cfg, cfg.train.seed + i)


def _seed_hash(cfg: Config, i: int) -> str:
    """Config hash of seed ``i``'s run directory (its own config.toml)."""
    return config_mod.config_hash(seed_cfg(cfg, i))


def save_all(cfg: Config, dirs: list[Path], ts, meta: dict) -> None:
    host = parallel.to_host(ts)  # every process joins the gather; only process 0 writes
    if not parallel.is_main_process():
        return
    step = int(np.asarray(host.update)[0])
    for i, d in enumerate(dirs):
        m = {**meta, "seed": cfg.train.seed + i, "config_hash": _seed_hash(cfg, i),
             "resume_hash": resume_hash(seed_cfg(cfg, i))}
        checkpoint.save(d / "checkpoints", step, seed_slice(host, i)._asdict(), m,
                        keep=cfg.train.keep_checkpoints)


def _check_meta(cfg: Config, i: int, d: Path, meta: dict) -> None:
    """The checkpoint was written by this run (up to the keys a resume may change)."""
    if "resume_hash" in meta:
        ok, have, want = (meta["resume_hash"] == resume_hash(seed_cfg(cfg, i)),
                          meta["resume_hash"], resume_hash(seed_cfg(cfg, i)))
    else:  # written before resume hashes existed: the full hash must match
        ok, have, want = (meta.get("config_hash") == _seed_hash(cfg, i),
                          meta.get("config_hash"), _seed_hash(cfg, i))
    if not ok:
        raise UserError(f"--resume: {d / 'checkpoints'} was written with another config "
                        f"(hash {have}, config.toml {want})")


class Intact(NamedTuple):
    """``newest_intact``'s answer: the checkpoint step, each seed's arrays and metadata, and
    ``skipped``, the one-line reasons newer checkpoints were passed over (truncated or corrupt
    files)."""

    step: int
    arrays: list
    metas: list
    skipped: list[str]


def newest_intact(cfg: Config, dirs: list[Path]) -> Intact:
    """The newest checkpoint step every seed has intact, with its arrays and metadata."""
    steps = [set(checkpoint.list_steps(d / "checkpoints")) for d in dirs]
    common = sorted(set.intersection(*steps), reverse=True)
    if not common:
        raise UserError("--resume: the seed directories share no checkpoint step")
    skipped = []
    for step in common:
        try:
            metas = [checkpoint.read_meta(d / "checkpoints", step) for d in dirs]
            arrays = [checkpoint.read_arrays(d / "checkpoints", step) for d in dirs]
        except checkpoint.CorruptCheckpoint as e:
            skipped.append(str(e))
            continue
        return Intact(step, arrays, metas, skipped)
    raise UserError(f"--resume: no intact checkpoint ({len(skipped)} unreadable; newest: "
                    f"{skipped[0]})")


def load_all(cfg: Config, dirs: list[Path], template, found: Intact | None = None):
    """Newest intact common checkpoint of every seed, stacked like ``template``.

    ``found``: a ``newest_intact`` result already read. Returns (ts, meta).
    """
    found = found if found is not None else newest_intact(cfg, dirs)
    trees = []
    for i, d in enumerate(dirs):
        _check_meta(cfg, i, d, found.metas[i])
        tree = checkpoint.unflatten(seed_slice(template, i)._asdict(), found.arrays[i])
        trees.append(type(template)(**tree))
    ts = jax.tree.map(lambda *xs: jnp.stack(xs), *trees)
    return ts, found.metas[0]


def packaged_config(name: str) -> Path:
    """A config shipped inside the package (``bac/configs/<name>``; ``experiments/<name>`` links
    to it), found from any working directory."""
    return Path(os.fspath(importlib.resources.files("bac") / "configs" / name))


@contextlib.contextmanager
def removed_if_left_empty(out: Path):
    """Create nothing, but on an error inside the block remove ``out`` and the parents the
    block created if they are still empty (a failed command leaves no empty folder behind)."""
    out = Path(out)
    missing = [p for p in (out, *out.parents) if not p.exists()]
    try:
        yield out
    except BaseException:
        for p in missing:  # deepest first
            try:
                p.rmdir()  # only succeeds when empty
            except OSError:
                break
        raise


@dataclasses.dataclass(frozen=True)
class Prepared:
    """A run directory checked for a fresh run or a resume (``prepare``); nothing written yet.

    cfg: the config to run (a resume given none: the run's own config.toml); found: when
    resuming, ``newest_intact``'s answer (``Intact``), else None."""

    out: Path
    cfg: Config
    found: Intact | None
    resume: bool

    def write(self, cfg: Config, dirs: list[Path], toml: str, step: int = 0) -> None:
        """Write config.toml (``toml``: ``to_toml(cfg)``) and each seed's; a resume rewrites
        them only when the config changed (extended or re-logged: the files say so) and cuts
        each metrics.csv back to the checkpoint's ``step``. Process 0 only."""
        from bac.io.runlog import truncate_csv

        if not self.resume or toml != (self.out / "config.toml").read_text():
            self.out.mkdir(parents=True, exist_ok=True)
            _write_text(self.out / "config.toml", toml)
            if cfg.train.seeds > 1:
                for i, d in enumerate(dirs):
                    d.mkdir(parents=True, exist_ok=True)
                    _write_text(d / "config.toml", config_mod.to_toml(seed_cfg(cfg, i)))
        if self.resume:
            for d in dirs:
                truncate_csv(d / "metrics.csv", step)


def prepare(cfg: Config | None, out: Path, resume: bool) -> Prepared:
    """The resume preamble: a fresh run needs ``out`` new or empty; a resume takes the run's
    own config (``cfg`` None) or ``cfg`` if it differs from it only in ``RESUME_KEYS``, and
    finds the newest intact checkpoint. Reads files only (UserError on a bad directory)."""
    out = Path(out)
    if not resume:
        check_fresh_out(out)
        return Prepared(out, cfg, None, False)
    on_disk = resume_config(out)
    if cfg is None:
        cfg = on_disk
    elif resume_hash(cfg) != resume_hash(on_disk):
        raise UserError(f"--resume {out}: the config differs from {out / 'config.toml'} in "
                        f"more than {RESUME_KEYS}")
    return Prepared(out, cfg, newest_intact(cfg, seed_dirs(cfg, out)), True)


def _write_text(path: Path, text: str) -> None:
    """Replace ``path`` atomically (a kill leaves the old file or the new one)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
