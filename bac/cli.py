"""Command line: ``python -m bac train ...`` and ``python -m bac eval-noise ...``.

Every bad input prints one line to stderr and exits with status 2; nothing on disk is touched
before the inputs are validated.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bac.errors import UserError

PROG = "bac"

TRAIN_EPILOG = """\
examples:
  python -m bac train --config experiments/default.toml
  python -m bac train --config experiments/paper_bayes.toml --out runs/bayes --set train.seeds=4
  python -m bac train --config experiments/default.toml --set agent.kind=det \\
      --set agent.learning_rate=3e-4 --set eval.gaussian_sigmas=[0.0,0.3]
  python -m bac train --resume runs/bayes          # continue from the latest checkpoint

A run directory holds config.toml (resolved), checkpoints/, metrics.csv and train-NNN.mcap
(open in Foxglove with experiments/foxglove_layout.json). SIGINT/SIGTERM stop after the
current chunk, save a checkpoint and finish the MCAP files.

config keys (section.key = default), settable in the TOML file or with --set:
"""


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line (and exit status 2)."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _add_train(sub) -> None:
    from bac.config import describe_fields

    p = sub.add_parser(
        "train", help="train a Bayesian or deterministic A2C agent",
        description="Train an A2C agent (Bayesian moment-propagating or deterministic) on an "
                    "MJX robot environment; N envs and S seeds run in one jit-compiled program.",
        epilog=TRAIN_EPILOG + describe_fields(),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", help="TOML config (see experiments/*.toml); "
                   "required unless --resume is given")
    p.add_argument("--out", metavar="DIR", help="run directory to create (must not exist or be "
                   "empty; default runs/<kind>-<env>-<timestamp>)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a config key, VALUE parsed as TOML (repeatable), "
                        "e.g. --set train.num_envs=64")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its latest "
                   "checkpoint (its own config.toml is used)")
    p.add_argument("--quiet", action="store_true", help="plain log lines instead of a progress "
                   "bar")
    p.set_defaults(func=run_train)


def _add_eval(sub) -> None:
    try:
        from bac import evaluate
    except ImportError as e:
        reason = str(e)
        p = sub.add_parser("eval-noise", help="(unavailable) noise-robustness evaluation",
                           add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(func=lambda args: _unavailable(reason))
        return
    evaluate.add_parser(sub)


def _unavailable(err: str) -> int:
    print(f"{PROG}: error: eval-noise is not available in this installation ({err})",
          file=sys.stderr)
    return 2


def make_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Bayesian Actor-Critic for robust active SLAM on MuJoCo "
                "MJX, in pure JAX.")
    p.add_argument("--version", action="version", version=_version())
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    _add_train(sub)
    _add_eval(sub)
    from bac import render  # `render RUN --out video.mp4`

    render.add_parser(sub)
    return p


def _version() -> str:
    from bac import __version__

    return f"{PROG} {__version__}"


def _train_config(args):
    from bac import config as config_mod
    from bac import runner

    if args.resume is None:
        if args.config is None:
            raise UserError("train: --config FILE is required (or --resume DIR)")
        return config_mod.load(args.config, args.overrides), args.out, False
    if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
        raise UserError("--out: not allowed with --resume (the run continues in its own "
                        "directory)")
    if args.overrides:
        raise UserError("--set: not allowed with --resume (a resumed run keeps its config)")
    cfg = runner.resume_config(Path(args.resume))
    if args.config is not None:
        given = config_mod.load(args.config)
        if config_mod.config_hash(given) != config_mod.config_hash(cfg):
            raise UserError(f"--config {args.config}: differs from {args.resume}/config.toml; "
                            "omit --config to resume")
    return cfg, args.resume, True


def run_train(args) -> int:
    from bac import runner

    cfg, out, resume = _train_config(args)
    run_dir = runner.train(cfg, out, resume=resume, quiet=args.quiet)
    print(f"run directory: {run_dir}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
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
