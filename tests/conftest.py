"""Suite-wide setup: the persistent XLA compilation cache, and the expensive runs shared by
every test that needs them (session-scoped fixtures).

Compilation cache. XLA:CPU compiles the trainer in tens of seconds; the cache stores each
compiled program on disk, keyed by its HLO, the flags and the JAX version, so an identical
program compiled again (another test, a resumed run, a ``python -m bac`` subprocess) is read
back instead. It is on for the whole suite, in ``.pytest_cache/jax`` of this checkout (cold in a
fresh clone; ``make clean`` removes it) unless ``JAX_COMPILATION_CACHE_DIR`` is set. The
variables are set in ``os.environ`` before JAX is imported, so subprocesses that inherit the
environment use the same cache; tests that launch a subprocess with a clean environment build
it with :func:`_subproc.clean_env`, which keeps the cache variables.

Shared fixtures (session scope; each is computed once, on first use):

- ``short_run``: the run directory of ``_trainer_run.SHORT_RUN`` (a 20-update Bayes run with
  MCAP logs and checkpoints). Read it; never write into it.
- ``tiny_eval``: ``(out, runs, proc)`` of ``_eval_run.TINY_SWEEP``: the ``eval-noise`` output
  folder, ``{"bayes": run_dir, "det": run_dir}`` (random-init checkpoints) and the finished
  process. Read only.
- ``cache_env``: ``os.environ`` plus the cache variables, for ``subprocess`` calls.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(REPO / ".pytest_cache" / "jax"))
# Programs faster to compile than this are not worth a disk write and a read.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# No size bound: JAX needs the `filelock` package for one, and without it every cache read
# fails with a warning on stderr (which the CLI tests read). `make clean` empties the folder.
Path(os.environ["JAX_COMPILATION_CACHE_DIR"]).mkdir(parents=True, exist_ok=True)


def pytest_configure(config):
    # If a plugin imported JAX before this file was read, its config did not see the variables.
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


@pytest.fixture(scope="session")
def short_run() -> Path:
    from _trainer_run import short_run as train_once

    return train_once()


@pytest.fixture(scope="session")
def tiny_eval():
    from _eval_run import tiny_eval as eval_once

    return eval_once()


@pytest.fixture(scope="session")
def cache_env() -> dict[str, str]:
    return dict(os.environ)
