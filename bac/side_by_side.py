"""Several ``bac train`` runs at once, one process each (eval-noise's two agents on a CPU), and
a queue of child processes a few at a time (the experiment scripts' stages).

On the 2-core CPU box one training process kept 1.3 cores busy (user 409 s over 305 s wall for
120 updates of default.toml, Bayes), and Bayes and DET side by side took 317 s: about the time
of the Bayes run alone (2026-12-17). A GPU is better served by one run at a time, so callers use
this on the CPU backend only.

Each child is ``python -m bac train --config <resolved TOML> --out DIR --quiet`` in its own
session, with its output in ``DIR.log``. SIGINT/SIGTERM sent to this process are passed on to
every child, which saves its checkpoint and stops (exit 130/143) as a lone ``bac train`` does.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NamedTuple

from bac.base import config as config_mod
from bac.base.config import Config


class RunsStopped(Exception):  # noqa: N818 - an outcome with an exit status, not a crash
    """A child run did not finish; ``status`` is the exit status to return, str(e) the line."""

    def __init__(self, message: str, status: int):
        super().__init__(message)
        self.status = status


def log_path(run_dir: Path) -> Path:
    """Where a child's output goes: ``<run_dir>.log`` beside the run directory."""
    return run_dir.with_name(run_dir.name + ".log")


@contextlib.contextmanager
def _forward_signals(procs: dict[str, subprocess.Popen]) -> Iterator[list[int]]:
    """While open, SIGINT/SIGTERM go to every running child; yields the signals received."""
    got: list[int] = []

    def forward(signum, frame):
        got.append(signum)
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield got
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _last_line(path: Path, prefix: str = "") -> str:
    lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines()
             if ln.strip().startswith(prefix)]
    return lines[-1] if lines else ""


class Ran(NamedTuple):
    """What ``run_all`` saw: each child's exit status and wall time (s), the signals received."""

    status: dict[str, int]
    wall_s: dict[str, float]
    signals: list[int]


def child_env(extra: dict | None = None, defaults: dict | None = None) -> dict:
    """The environment of a child process (a ``python -m bac`` run, a script): this process's,
    with ``extra`` set, ``defaults`` set where unset, and PYTHONPATH leading with this package's
    root (so the children of a plain checkout import this tree)."""
    package_root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, **(extra or {})}
    for k, v in (defaults or {}).items():
        env.setdefault(k, v)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH", "")) if p)
    return env


def run_all(cmds: dict[str, list[str]], logs: dict[str, Path], *, env: dict | None = None,
            deadline_s: float | None = None, cwd: Path | None = None) -> Ran:
    """Run every command at once, one process each, output appended to ``logs[name]`` after a
    ``$ command`` line. SIGINT/SIGTERM are forwarded to every child; ``deadline_s`` seconds
    after the start the children still running get SIGTERM (a `bac train` then saves its
    checkpoint and exits), and any still running 300 s later is killed. ``env``: variables
    added to this process's environment (``child_env``)."""
    env = child_env(env)
    procs: dict[str, subprocess.Popen] = {}
    start, wall = time.monotonic(), {}
    with _forward_signals(procs) as got:
        for name, cmd in cmds.items():
            with open(logs[name], "a") as log:
                log.write(f"$ {' '.join(cmd)}\n")
                log.flush()
                procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                               env=env, cwd=cwd, start_new_session=True)
        while any(p.poll() is None for p in procs.values()):
            wall.update({n: time.monotonic() - start for n, p in procs.items()
                         if n not in wall and p.poll() is not None})
            if deadline_s is not None and time.monotonic() - start > deadline_s:
                for p in procs.values():
                    if p.poll() is None:
                        p.send_signal(signal.SIGTERM)
                break
            time.sleep(0.2)
        status = {}
        for name, p in procs.items():
            try:
                status[name] = p.wait(timeout=300)
            except subprocess.TimeoutExpired:
                p.kill()
                status[name] = p.wait()
            wall.setdefault(name, time.monotonic() - start)
    return Ran(status, wall, list(got))


class Job(NamedTuple):
    """One child process of ``run_queue``.

    ``skip``: the job is skipped when this path exists (its output is already there).
    ``marker``: written (``{"wall_s": ...}``) only when the job succeeds; usually ``skip`` too.
    ``alone``: the job starts only after every job before it ended, and no later job starts
    before it ends (a stage that needs the stage before it).
    """

    name: str
    cmd: list[str]
    log: Path
    skip: Path | None = None
    marker: Path | None = None
    alone: bool = False


def run_queue(jobs: list[Job], parallel: int, *, stop_on_failure: bool = False,
              env: dict | None = None, env_defaults: dict | None = None,
              cwd: Path | None = None,
              on_done: Callable[[Job, int], None] | None = None,
              say: Callable[[str], None] = print) -> int:
    """Run ``jobs`` in order, at most ``parallel`` at a time, each in its own session with its
    output appended to its log after a ``$ command`` line; SIGINT/SIGTERM are passed on to the
    running children. After a failure, ``stop_on_failure`` starts no further job. ``on_done``
    is called with each finished job and its exit status. Returns 0 if every job that ran
    succeeded, else 1 (128 + the signal when one stopped the queue). ``env``, ``env_defaults``:
    the children's variables set and set where unset (``child_env``)."""
    env = child_env(env, env_defaults)
    todo = [j for j in jobs if j.skip is None or not j.skip.exists()]
    running: dict[str, tuple[Job, subprocess.Popen, float]] = {}
    procs: dict[str, subprocess.Popen] = {}
    failed, t0 = False, time.monotonic()
    with _forward_signals(procs) as got:
        while (todo and not got and not (failed and stop_on_failure)) or running:
            while (todo and len(running) < parallel and not got
                   and not (failed and stop_on_failure)
                   and not (running and (todo[0].alone
                                         or any(j.alone for j, _, _ in running.values())))):
                job = todo.pop(0)
                job.log.parent.mkdir(parents=True, exist_ok=True)
                with open(job.log, "a") as log:
                    log.write(f"$ {' '.join(map(str, job.cmd))}\n")
                    log.flush()
                    proc = subprocess.Popen(job.cmd, stdout=log, stderr=subprocess.STDOUT,
                                            env=env, cwd=cwd, start_new_session=True)
                running[job.name], procs[job.name] = (job, proc, time.monotonic()), proc
                say(f"[{time.monotonic() - t0:6.0f}s] started {job.name} (log {job.log})")
            for name, (job, proc, start) in list(running.items()):
                if proc.poll() is None:
                    continue
                del running[name], procs[name]
                wall = time.monotonic() - start
                say(f"[{time.monotonic() - t0:6.0f}s] {name} rc={proc.returncode} "
                    f"({wall:.0f}s)")
                if proc.returncode == 0 and job.marker is not None:
                    job.marker.parent.mkdir(parents=True, exist_ok=True)
                    job.marker.write_text(f'{{"wall_s": {round(wall, 1)}}}\n')
                failed |= proc.returncode != 0
                if on_done is not None:
                    on_done(job, proc.returncode)
            time.sleep(0.2)
    if got:
        return 128 + got[0]
    return 1 if failed else 0


def train_all(cfgs: dict[str, Config], dirs: dict[str, Path],
              say: Callable[[str], None]) -> dict[str, Path]:
    """Train ``cfgs[name]`` into ``dirs[name]`` for every name at once; returns ``dirs``.

    Raises RunsStopped (status 128 + signal) when a signal stopped the runs (their checkpoints
    are saved), or (status 2, the child's own error line; 1 for any other failure) when one
    failed; the others are let finish first, so nothing half-written is left behind.
    """
    with tempfile.TemporaryDirectory() as tmp:
        cmds = {}
        for name, cfg in cfgs.items():
            toml = Path(tmp) / f"{name}.toml"
            toml.write_text(config_mod.to_toml(cfg))
            cmds[name] = [sys.executable, "-m", "bac", "train", "--config", str(toml),
                          "--out", str(dirs[name]), "--quiet"]
        ran = run_all(cmds, {name: log_path(d) for name, d in dirs.items()})
    status, got = ran.status, ran.signals
    for name, rc in status.items():
        if rc == 0:
            say(f"{name}: {_last_line(log_path(dirs[name]), 'done:')}")
    if got or any(rc in (128 + signal.SIGINT, 128 + signal.SIGTERM) for rc in status.values()):
        signum = got[0] if got else next(rc - 128 for rc in status.values() if rc > 128)
        runs = " ".join(str(dirs[n]) for n in cfgs)
        raise RunsStopped(f"training stopped by signal {signum}, checkpoints saved; continue "
                          f"each of {runs} with `python -m bac train --resume DIR`",
                          128 + signum)
    for name, rc in status.items():
        if rc == 2:
            line = _last_line(log_path(dirs[name]), "bac: error:")
            raise RunsStopped(f"training {name}: {line.removeprefix('bac: error: ')}", 2)
        if rc != 0:
            raise RunsStopped(f"training {name} exited with status {rc}; its output is in "
                              f"{log_path(dirs[name])}", 1)
    return dirs
