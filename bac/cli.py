"""Command line: ``python -m bac train ...``, ``eval-noise ...``, ``benchmark ...``, ``render ...``.

Every bad input prints one line to stderr and exits with status 2; nothing on disk is touched
before the inputs are validated (an ``--out`` must be new or empty, and a command that fails
leaves no empty folder behind). A run stopped by SIGINT / SIGTERM saves its checkpoint and
exits with 130 / 143. ``--quiet`` means plain log lines instead of a progress bar, for every
subcommand.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from bac.base.errors import UserError
from bac.io.progress import QUIET_HELP

PROG = "bac"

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

VERBOSE_HELP = ("also show XLA's own log lines (e.g. its \"Very slow compile?\" alarm blocks), "
                "hidden by default")
# The packaged configs a --config may name instead of a file.
PACKAGED = {"default": "default.toml"}


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line (and exit status 2)."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _add_train(sub) -> None:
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
    p.add_argument("--out", metavar="DIR", help="run directory to create (must not exist or be "
                   "empty; default runs/<kind>-<env>-<timestamp>)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a config key, VALUE parsed as TOML (repeatable), "
                        "e.g. --set train.num_envs=64")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its newest "
                   "intact checkpoint (its own config.toml is used; --set may only change "
                   "train.total_env_steps and log.*)")
    p.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    p.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)
    p.set_defaults(func=run_train)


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


def _add_eval(sub) -> None:
    from bac.eval.cli import add_parser  # lazy: only when the parser is made

    add_parser(sub)


def _add_benchmark(sub) -> None:
    from bac.eval.benchmark import add_parser  # lazy: only when the parser is made

    add_parser(sub)


def make_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Bayesian Actor-Critic for robust active SLAM on MuJoCo "
                "MJX, in pure JAX.")
    p.add_argument("--version", action="version", version=_version())
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    _add_train(sub)
    _add_eval(sub)
    _add_benchmark(sub)
    for name in ("eval-noise", "benchmark"):
        sub.choices[name].add_argument("--verbose", action="store_true", help=VERBOSE_HELP)
    from bac import render  # `render RUN --out video.mp4`

    render.add_parser(sub)
    return p


def _version() -> str:
    from bac import __version__

    return f"{PROG} {__version__}"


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


def run_train(args) -> int:
    """``train``: the run ends with a one-line summary (or says it was already finished)."""
    from bac import runner

    cfg, out, resume = _train_config(args)
    runner.train(cfg, out, resume=resume, quiet=args.quiet)
    return 0


def stopped_status(e) -> int:
    """Print a stopped run's one line; its exit status is 128 + the signal (130, 143).

    Stopped while compiling: the compile is still running in a thread XLA will not let go of,
    so the process ends here at once (``os._exit``, after flushing) instead of waiting for it.
    """
    from bac.runner import StoppedCompiling

    compiling = isinstance(e, StoppedCompiling)
    again = (f"continue with --resume {e.run_dir}" if not compiling or e.resume
             else "nothing to resume")
    print(f"{PROG}: {e}; {again}", file=sys.stderr)
    if compiling:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(128 + int(e.signum))
    return 128 + int(e.signum)


# --------------------------------------------------------------------------------------------
# helpers shared by the subcommands (eval-noise's lives in bac.eval.cli)


def config_path(text: str) -> Path:
    """A --config argument: a TOML file, or the name of a packaged config ('default')."""
    if text in PACKAGED and not Path(text).exists():
        from bac.io.rundir import packaged_config  # lazy: keeps jax out of --help's start

        return packaged_config(PACKAGED[text])
    return Path(text)


def quiet_xla(argv) -> None:
    """Keep XLA's C++ log lines (the "Very slow compile?" alarm blocks of a loaded CPU, ...)
    out of the terminal unless --verbose: TF_CPP_MIN_LOG_LEVEL=3 keeps only fatal ones. Set
    before the backend starts (it is read once); a value the user set is kept. Errors still
    reach the user as Python exceptions."""
    if "--verbose" not in argv:
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def main(argv: list[str] | None = None) -> int:
    quiet_xla(sys.argv[1:] if argv is None else argv)
    parser = make_parser()
    args = parser.parse_args(argv)
    from bac.base import cache

    cache.enable()  # before anything compiles; children inherit BAC_CACHE_DIR (bac.base.cache)
    from bac.runner import Stopped

    try:
        return int(args.func(args) or 0)
    except Stopped as e:
        return stopped_status(e)
    except UserError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except OSError as e:
        if e.filename is None:
            raise
        print(f"{PROG}: error: {e.filename}: {e.strerror}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
