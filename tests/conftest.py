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

Shared fixtures (session scope; each is computed once per suite, on first use). Under
pytest-xdist every worker is its own process, so :func:`_once_per_suite` keeps the result in the
base temporary folder that the workers share: the first worker to take the lock computes it, the
others wait and read it.

- ``short_run``: the run directory of ``_trainer_run.SHORT_RUN`` (a 20-update Bayes run with
  MCAP logs and checkpoints). Read it; never write into it.
- ``tiny_eval``: ``(out, runs, proc)`` of ``_eval_run.TINY_SWEEP``: the ``eval-noise`` output
  folder, ``{"bayes": run_dir, "det": run_dir}`` (random-init checkpoints) and the finished
  process. Read only.
- ``cache_env``: ``os.environ`` plus the cache variables, for ``subprocess`` calls.
"""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(REPO / ".pytest_cache" / "jax"))
# Programs faster to compile than this are not worth a disk write and a read.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# No size bound: JAX needs the `filelock` package for one, and without it every cache read
# fails with a warning on stderr (which the CLI tests read). `make clean` empties the folder.
Path(os.environ["JAX_COMPILATION_CACHE_DIR"]).mkdir(parents=True, exist_ok=True)
# LLVM at -O1 for the tests' programs: most of a test's time is XLA:CPU compiling programs it
# runs for a few steps, and at -O1 they compile about 2x faster (the benchmark CLI's eval sweep:
# 73 -> 37 s). XLA's own graph passes (fusion, layout) still run; only the machine code is less
# tuned. Not -O0 (4x faster still): its code rounds the same image's forward pass differently in
# two fusions, and the sweep's sigma = 0 rows must equal the clean ones bit for bit
# (test_evaluate's noise-detection AUROC of 1/2). BAC_TEST_XLA_OPT=1 runs the suite at XLA's
# default level, the one users run.
# A level the caller's XLA_FLAGS already names is kept (the project's own flag merge).
if os.environ.get("BAC_TEST_XLA_OPT", "0").strip() != "1":
    from bac.base import xla_flags

    os.environ["XLA_FLAGS"] = xla_flags.with_defaults(
        os.environ.get("XLA_FLAGS", ""), ("--xla_backend_optimization_level=1",))


def pytest_configure(config):
    # If a plugin imported JAX before this file was read, its config did not see the variables.
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


SHARED_RUNS = ("short_run", "tiny_eval")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Order and group the tests for pytest-xdist (`make test` runs 2 workers).

    The slow tests go first, then the heavy ones, so that the short ones fill the workers' idle
    ends instead of one long test running alone at the end (a stable sort: the order is
    otherwise unchanged). The tests of one shared run form one xdist group (``--dist
    loadgroup``): one worker computes the run and uses it, while the others go on with other
    tests instead of waiting for it.
    A test that needs a shared run is end to end, so it is marked slow too (``make check``
    leaves it out; ``make test`` and CI run it).
    """
    for item in items:
        for name in SHARED_RUNS:
            if name in getattr(item, "fixturenames", ()):
                item.add_marker(pytest.mark.xdist_group(name))
                item.add_marker(pytest.mark.slow)
                break
    items.sort(key=lambda item: (item.get_closest_marker("slow") is None,
                                 item.get_closest_marker("heavy") is None))


def _once_per_suite(tmp_path_factory, name: str, compute):
    """``compute(folder)``'s JSON-able result, computed once for the whole suite."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the folder every worker's base temp lives in
    folder, done = root / name, root / f"{name}.json"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not done.exists():
            folder.mkdir(exist_ok=True)
            done.write_text(json.dumps(compute(folder)))
        return json.loads(done.read_text())


@pytest.fixture(autouse=True)
def _module_rng_fixed_per_test(request):
    """A module's `RNG` generator restarts from a seed of the test's name before each test.

    Under xdist a worker runs its tests in an order that changes from run to run, so a generator
    shared by a module would hand a test different inputs each run (a tolerance met by one draw and
    missed by the next is a flaky test). Seeded by name, a test draws the same inputs however run.
    """
    if isinstance(getattr(request.module, "RNG", None), np.random.Generator):
        request.module.RNG = np.random.default_rng(zlib.crc32(request.node.name.encode()))


@pytest.fixture(scope="session")
def short_run(tmp_path_factory) -> Path:
    from _trainer_run import short_run as train_once

    return Path(_once_per_suite(tmp_path_factory, "short-run",
                                lambda d: str(train_once(d))))


@pytest.fixture(scope="session")
def tiny_eval(tmp_path_factory):
    from _eval_run import tiny_eval as eval_once

    def compute(d):
        out, runs, proc = eval_once(d)
        return [str(out), {k: str(v) for k, v in runs.items()},
                [proc.args, proc.returncode, proc.stdout, proc.stderr]]

    out, runs, proc = _once_per_suite(tmp_path_factory, "tiny-eval", compute)
    return Path(out), {k: Path(v) for k, v in runs.items()}, subprocess.CompletedProcess(*proc)


@pytest.fixture(scope="session")
def cache_env() -> dict[str, str]:
    return dict(os.environ)


# --------------------------------------------------------------------------------------------
# CPU-time ledger. On 2 cores the suite's wall time is bound by its total CPU work, not by its
# longest test, so the end of the run lists the tests that cost the most CPU seconds (this
# process and the subprocesses it waited for; a shared run is charged to the test whose setup
# computed it). A load on the machine moves these figures far less than --durations (about
# 10 % between runs, against 2x for wall times).

def _cpu_seconds() -> float:
    import resource

    own, kids = (resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    start = item.stash.get(_CPU_START, None)
    if start is not None:
        report.user_properties.append(("cpu_s", _cpu_seconds() - start))
    _fail_skip_in_ci(report)


def _mark_start(item):
    item.stash[_CPU_START] = _cpu_seconds()


_CPU_START = pytest.StashKey[float]()
pytest_runtest_setup = pytest_runtest_call = pytest_runtest_teardown = _mark_start


def pytest_terminal_summary(terminalreporter):
    _accepted_skips_summary(terminalreporter)
    rows = [(dict(r.user_properties).get("cpu_s", 0.0), r.when, r.nodeid)
            for reports in terminalreporter.stats.values() for r in reports
            if getattr(r, "when", None) and getattr(r, "user_properties", None)]
    if not rows:
        return
    rows.sort(reverse=True)
    tr = terminalreporter
    tr.write_sep("=", f"most CPU seconds (total {sum(r[0] for r in rows):.0f} s)")
    for cpu, when, nodeid in rows[:25]:
        tr.write_line(f"{cpu:8.1f}s {when:<8} {nodeid}")


# --------------------------------------------------------------------------------------------
# No silent skips in CI. `make test` installs the dev, plot and render extras and .ci/run sets
# BAC_CI=1, so there a test that skips for a missing dependency means a broken install, not a
# pass: under BAC_CI=1 every skip (at collection, setup or call) is reported as a failure,
# except the skips that `_accepted_in_ci` names, each for a dependency that neither the extras
# nor .ci/run provide; those are listed at the end of the run. Without BAC_CI (make check on a
# machine without the extras) skips stay skips.

CI = os.environ.get("BAC_CI") == "1"


def _skip_reason(report) -> str:
    longrepr = report.longrepr
    text = str(longrepr[2]) if isinstance(longrepr, tuple) else str(longrepr)
    return text.removeprefix("Skipped: ")


def _accepted_in_ci(reason: str) -> str | None:
    """Why CI accepts a skip with this reason, or None: it fails."""
    no_egl = os.environ.get("BAC_CI_NO_EGL")
    if no_egl and "MUJOCO_GL" in reason:  # the renderer's own one-line error
        return f"no headless GL, and .ci/run could not install it: {no_egl}"
    if reason.startswith("BAC_FOXGLOVE_CHECK is unset"):
        return ("the Foxglove Studio checker is not part of the project (CONTRIBUTING.md); "
                "CI runs it where BAC_FOXGLOVE_CHECK names one, and fails if it is missing or "
                "cannot be set up")
    return None


def _fail_skip_in_ci(report) -> None:
    if not (CI and report.skipped) or hasattr(report, "wasxfail"):
        return
    reason = _skip_reason(report)
    if _accepted_in_ci(reason) is None:
        report.outcome = "failed"
        report.longrepr = (f"BAC_CI=1: a skip fails in CI ({reason}). `make test` installs the "
                           f"dev, plot and render extras, so what this test needs should be "
                           f"there; tests/conftest.py lists the skips CI accepts.")


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_skip_in_ci(outcome.get_result())  # a module-level importorskip


def _accepted_skips_summary(tr) -> None:
    if not CI:
        return
    skipped = [r for r in tr.stats.get("skipped", []) if getattr(r, "longrepr", None)]
    if skipped:
        tr.write_sep("=", "skips CI accepted (BAC_CI=1)")
        for r in skipped:
            reason = _skip_reason(r)
            tr.write_line(f"{r.nodeid}: {reason} -- {_accepted_in_ci(reason)}")
