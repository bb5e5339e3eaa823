"""The flags the subcommands share (``--bayes/--det``, ``--out``, ``--set``, ``--quiet``,
``--verbose``) and their log helpers; each command passes its own help text where it differs."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from bac.base.errors import UserError
from bac.io.progress import QUIET_HELP

VERBOSE_HELP = ("also show XLA's own log lines (e.g. its \"Very slow compile?\" alarm blocks), "
                "hidden by default")
SET_HELP = "override a config key, VALUE parsed as TOML (repeatable)"


def add_runs(p: argparse.ArgumentParser, bayes_help: str, det_help: str) -> None:
    """--bayes / --det RUN_DIR...: the run directories of the two agents."""
    p.add_argument("--bayes", metavar="RUN_DIR", nargs="+", help=bayes_help)
    p.add_argument("--det", metavar="RUN_DIR", nargs="+", help=det_help)


def add_out(p: argparse.ArgumentParser, help: str, metavar: str = "DIR", **kw) -> None:
    p.add_argument("--out", metavar=metavar, help=help, **kw)


def add_set(p: argparse.ArgumentParser, help: str = SET_HELP) -> None:
    """--set KEY=VALUE (repeatable), collected in ``args.overrides``."""
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help=help)


def add_quiet(p: argparse.ArgumentParser, help: str = QUIET_HELP) -> None:
    p.add_argument("--quiet", action="store_true", help=help)


def add_verbose(p: argparse.ArgumentParser) -> None:
    p.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)


def logger(command: str) -> Callable[[str], None]:
    """Progress lines on stderr, each headed ``<command>: `` (always plain lines)."""

    def say(msg: str) -> None:
        print(f"{command}: {msg}", file=sys.stderr, flush=True)

    return say


def error(e: UserError) -> int:
    """The one-line error of a bad input; returns the exit status 2."""
    print(f"bac: error: {e}", file=sys.stderr)
    return 2
