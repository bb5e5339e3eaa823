"""How a run stops early: SIGINT/SIGTERM set a flag the host loop reads between chunks (it
saves a checkpoint and raises ``Stopped``); during the first compile, which XLA does not
interrupt, they stop the run at once (``StoppedCompiling``)."""

from __future__ import annotations

import signal
import threading
from pathlib import Path


class Stopped(Exception):  # noqa: N818 - it is an outcome, not a failure
    """A run stopped by SIGINT/SIGTERM after saving its checkpoint; ``signum`` says which.

    The CLI turns it into exit status 128 + signum (130 for SIGINT, 143 for SIGTERM).
    """

    def __init__(self, signum: int, run_dir: Path, update: int):
        super().__init__(f"stopped by signal {signum} at update {update}; checkpoint saved in "
                         f"{run_dir}")
        self.signum, self.run_dir, self.update = signum, run_dir, update


class StoppedCompiling(Stopped):
    """SIGINT/SIGTERM while the first chunk compiled: the run stopped at once, before any
    update; a fresh run's directory is removed again (a resumed run keeps its files).

    The compile itself cannot be interrupted (it runs in XLA); it is left running in a daemon
    thread, so the CLI ends the process with ``os._exit`` after printing its line.
    """

    def __init__(self, signum: int, run_dir: Path, update: int, resume: bool):
        Exception.__init__(self, f"stopped by signal {signum} while compiling, before update "
                           f"{update + 1}; " + (f"{run_dir} is as it was" if resume else
                                                f"nothing written ({run_dir} removed)"))
        self.signum, self.run_dir, self.update, self.resume = signum, run_dir, update, resume


class StopFlag:
    """SIGINT/SIGTERM set a flag; the loop stops cleanly after the current chunk."""

    def __init__(self):
        self.signum = None
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread
                pass
        return self

    def _handle(self, signum, frame):
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # second Ctrl-C: stop now
        self.signum = signum

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False


def compile_interruptibly(chunks, n: int, ts, stop: StopFlag, out: Path, done: int,
                          resume: bool) -> None:
    """``chunks.compile(n, ts)`` in a thread, so the main thread keeps handling signals: a
    SIGINT/SIGTERM meanwhile raises StoppedCompiling at once (XLA does not return until a
    compile ends, which takes minutes on a loaded CPU)."""
    errors: list[BaseException] = []

    def target():
        try:
            chunks.compile(n, ts)
        except BaseException as e:  # re-raised in the main thread
            errors.append(e)

    thread = threading.Thread(target=target, name="bac-compile", daemon=True)
    thread.start()
    while thread.is_alive():
        thread.join(0.1)
        if stop.signum is not None:
            raise StoppedCompiling(stop.signum, out, done, resume)
    if errors:
        raise errors[0]
