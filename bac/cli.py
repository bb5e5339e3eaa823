"""Command line: ``python -m bac train ...``, ``eval-noise ...``, ``benchmark ...``, ``render ...``.

Every bad input prints one line to stderr and exits with status 2; nothing on disk is touched
before the inputs are validated (an ``--out`` must be new or empty, and a command that fails
leaves no empty folder behind). A run stopped by SIGINT / SIGTERM saves its checkpoint and
exits with 130 / 143. ``--quiet`` means plain log lines instead of a progress bar, for every
subcommand. The commands themselves are ``bac.commands`` (one module each); this module parses
and dispatches, and turns a stop or a bad input into its exit status.
"""

from __future__ import annotations

import argparse
import os
import sys

from bac.base.errors import UserError

PROG = "bac"


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line (and exit status 2)."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def make_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Bayesian Actor-Critic for robust active SLAM on MuJoCo "
                "MJX, in pure JAX.")
    p.add_argument("--version", action="version", version=_version())
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    from bac.commands import benchmark, eval_noise, render, train  # lazy: keeps --help quick

    for command in (train, eval_noise, benchmark, render):
        command.add_parser(sub)
    return p


def _version() -> str:
    from bac import __version__

    return f"{PROG} {__version__}"


def stopped_status(e) -> int:
    """Print a stopped run's one line; its exit status is 128 + the signal (130, 143).

    Stopped while compiling: the compile is still running in a thread XLA will not let go of,
    so the process ends here at once (``os._exit``, after flushing) instead of waiting for it.
    """
    from bac.stopping import StoppedCompiling

    compiling = isinstance(e, StoppedCompiling)
    again = (f"continue with --resume {e.run_dir}" if not compiling or e.resume
             else "nothing to resume")
    print(f"{PROG}: {e}; {again}", file=sys.stderr)
    if compiling:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(128 + int(e.signum))
    return 128 + int(e.signum)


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
    from bac.stopping import Stopped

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
