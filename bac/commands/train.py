"""``python -m bac train``: train (or resume, or extend) a Bayesian or deterministic A2C run."""

from __future__ import annotations

import argparse
from pathlib import Path

from bac.base.errors import UserError
from bac.commands import flags

TRAIN_EPILOG = """\
examples:
  python -m bac train --config experiments/default.toml
  python -m bac train --config experiments/paper_bayes.toml --out runs/bayes --set train.seeds=4
  python -m bac train --config experiments/default.toml --set agent.kind=det \\
      --set agent.learning_rate=3e-4 --set eval.gaussian_sigmas=[0.0,0.3]
  python -m bac train --resume runs/bayes          # continue from the latest checkpoint
  python -m bac train --resume runs/bayes --set train.total_env_steps=400000   # extend it

A run directory holds config.toml (resolved), checkpoints/, metrics.csv and train-NNN.mcap
(open in Foxglove with experiments/foxglove_layout.json). SIGINT/SIGTERM stop after the
current chunk, save a checkpoint, finish the MCAP files and exit with status 130 / 143;
while the first chunk compiles they stop at once (a fresh run's directory is removed again).
--resume continues from the newest intact checkpoint (a truncated one is skipped, with a
message); with --resume only train.total_env_steps and log.* keys may be --set.
Exit status: 0 done, 2 bad input (one line on stderr, nothing on disk changed), 130/143
stopped by SIGINT/SIGTERM.

Where the defaults come from: every key a --config file leaves out takes the built-in
default listed below (bac/base/config.py). --config default names the packaged copy of
experiments/default.toml (the CPU-friendly Bayes run, from any directory), which sets:
{changes}

config keys (section.key = built-in default  [allowed values]  meaning), settable in the
TOML file or with --set:
"""

# The packaged configs a --config may name instead of a file.
PACKAGED = {"default": "default.toml"}


def add_parser(sub) -> None:
    """Register `train` on the CLI's subparsers; dispatches to run(args)."""
    from bac.base.config import describe_fields

    p = sub.add_parser(
        "train", help="train a Bayesian or deterministic A2C agent",
        description="Train an A2C agent (Bayesian moment-propagating or deterministic) on an "
                    "MJX robot environment; N envs and S seeds run in one jit-compiled program.",
        epilog=TRAIN_EPILOG.format(changes=_default_toml_changes()) + describe_fields(),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", help="TOML config (see experiments/*.toml), or "
                   "'default' for the packaged experiments/default.toml; required unless "
                   "--resume is given")
    flags.add_out(p, "run directory to create (must not exist or be empty; default "
                  "runs/<kind>-<env>-<timestamp>)")
    flags.add_set(p, flags.SET_HELP + ", e.g. --set train.num_envs=64")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its newest "
                   "intact checkpoint (its own config.toml is used; --set may only change "
                   "train.total_env_steps and log.*)")
    flags.add_quiet(p)
    flags.add_verbose(p)
    p.set_defaults(func=run)


def _default_toml_changes() -> str:
    """The keys the packaged default.toml sets to other values than the built-in defaults,
    as indented ``key = value`` lines (for train --help)."""
    from bac.base import config as config_mod
    from bac.io.rundir import packaged_config

    def flat(cfg):
        out = {}
        for section, table in config_mod.to_dict(cfg).items():
            for k, v in table.items():
                out[f"{section}.{k}"] = v
        return out

    builtin, packaged = flat(config_mod.Config()), flat(config_mod.load(
        packaged_config("default.toml")))
    keys = [k for k in packaged if builtin.get(k) != packaged[k]]
    items = [f"{k} = {config_mod._toml_value(packaged[k])}" for k in keys]
    lines, line = [], " "
    for item in items:  # wrapped at 95 columns
        if len(line) + len(item) + 2 > 95:
            lines.append(line.rstrip(","))
            line = " "
        line += f" {item},"
    lines.append(line.rstrip(","))
    return "\n".join(lines)


def config_path(text: str) -> Path:
    """A --config argument: a TOML file, or the name of a packaged config ('default')."""
    if text in PACKAGED and not Path(text).exists():
        from bac.io.rundir import packaged_config  # lazy: keeps jax out of --help's start

        return packaged_config(PACKAGED[text])
    return Path(text)


def _train_config(args):
    from bac.base import config as config_mod
    from bac.io import rundir

    if args.resume is None:
        if args.config is None:
            raise UserError("train: --config FILE is required (or --resume DIR; --config "
                            "default names the packaged experiments/default.toml)")
        return config_mod.load(config_path(args.config), args.overrides), args.out, False
    if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
        raise UserError("--out: not allowed with --resume (the run continues in its own "
                        "directory)")
    if args.config is not None:
        from bac.runner import as_run

        given = as_run(config_mod.load(config_path(args.config)))  # the values a run records
        if config_mod.config_hash(given) != config_mod.config_hash(
                rundir.resume_config(Path(args.resume))):
            raise UserError(f"--config {args.config}: differs from {args.resume}/config.toml; "
                            "omit --config to resume")
    cfg = rundir.resume_config(Path(args.resume), args.overrides)
    return cfg, args.resume, True


def run(args) -> int:
    """``train``: the run ends with a one-line summary (or says it was already finished)."""
    from bac import runner

    cfg, out, resume = _train_config(args)
    runner.train(cfg, out, resume=resume, quiet=args.quiet)
    return 0
