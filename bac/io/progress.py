"""Progress display: a tqdm bar, or plain log lines with ``quiet=True``.

``quiet`` means "plain lines, no progress bar" everywhere in the CLI (train and eval-noise);
``silent`` (the non-zero processes of a multi-host run) prints nothing.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time

from tqdm import tqdm

# the --quiet flag's help, the same for every subcommand
QUIET_HELP = "plain log lines instead of a progress bar (for logs and CI)"


def _fmt_rate(x: float) -> str:
    return f"{x / 1e3:.1f}k" if x >= 1e3 else f"{x:.0f}"


class Progress:
    """Shows updates done / total, env-steps/s, reward and ETA.

    ``compiling(n)`` around the first chunk's compile shows "compiling… (Ns)" with the elapsed
    time; ``advance(n_updates, env_steps_per_s, reward)`` after every host chunk. The ETA and
    the bar's rate start after the first chunk, so neither counts the compile or the first
    run's warm-up.
    """

    def __init__(self, total: int, initial: int, steps_per_update: int, quiet: bool,
                 every_s: float = 10.0, stream=None, silent: bool = False):
        self.total, self.done, self.quiet, self.silent = total, initial, quiet, silent
        self.steps_per_update = steps_per_update
        self.stream = stream or sys.stderr
        self.every_s = every_s
        self._t0 = self._last_print = time.monotonic()
        self._start = None  # updates done when the ETA clock started (after the first chunk)
        self.bar = None

    # -- compile
    def _live(self) -> bool:
        """Redraw one line in place (a terminal, no --quiet)?"""
        isatty = getattr(self.stream, "isatty", None)
        return not self.quiet and bool(isatty and isatty())

    @contextlib.contextmanager
    def compiling(self, n_updates: int, tick_s: float | None = None):
        """Show "compiling… (Ns)" while the body runs, then the compile time."""
        if self.silent:
            yield
            return
        live = self._live()
        tick = tick_s if tick_s is not None else (1.0 if live else self.every_s)
        t0 = time.monotonic()
        stop = threading.Event()
        what = f"compiling the training step ({n_updates} updates per chunk)…"

        def show():
            while not stop.wait(tick):
                msg = f"{what} ({time.monotonic() - t0:.0f}s)"
                if live:
                    self.stream.write("\r" + msg)
                    self.stream.flush()
                else:
                    print(msg, file=self.stream, flush=True)

        if live:
            self.stream.write(f"{what} (0s)")
            self.stream.flush()
        else:
            print(what, file=self.stream, flush=True)
        thread = threading.Thread(target=show, daemon=True)
        thread.start()
        ended = False
        try:
            yield
            ended = True
        finally:
            stop.set()
            thread.join()
            line = (f"compiled in {time.monotonic() - t0:.1f}s" if ended else
                    f"compile stopped after {time.monotonic() - t0:.1f}s")
            if live:
                self.stream.write("\r\x1b[2K" + line + "\n")
                self.stream.flush()
            else:
                print(line, file=self.stream, flush=True)

    # -- progress
    def advance(self, n: int, rate: float, reward: float) -> None:
        self.done += n
        if self.silent:
            return
        now = time.monotonic()
        if self._start is None:  # first chunk done: start the clocks now
            self._start, self._t0 = self.done, now
            if not self.quiet:
                self.bar = tqdm(total=self.total, initial=self.done, unit="upd",
                                dynamic_ncols=True, file=self.stream, smoothing=0.1)
        if self.bar is not None:
            self.bar.set_postfix_str(f"env-steps/s={_fmt_rate(rate)} reward={reward:.2f}",
                                     refresh=False)
            if self.done > self._start:
                self.bar.update(n)
            else:
                self.bar.refresh()
            return
        if now - self._last_print < self.every_s and self.done < self.total \
                and self.done != self._start:
            return
        self._last_print = now
        if self.done >= self.total:
            eta = ""  # the last line: nothing left to estimate
        elif self.done > self._start:
            per = (now - self._t0) / (self.done - self._start)
            eta = f"  eta {per * (self.total - self.done):.0f}s"
        else:
            eta = "  eta …"  # known after the second chunk
        print(f"update {self.done}/{self.total}  env_steps {self.done * self.steps_per_update}"
              f"  env-steps/s {_fmt_rate(rate)}  reward {reward:.3f}{eta}",
              file=self.stream, flush=True)

    def write(self, line: str) -> None:
        if self.silent:
            return
        if self.bar is not None:
            self.bar.write(line, file=self.stream)
        else:
            print(line, file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def start_ticker(what: str, stop: threading.Event, every_s: float = 10.0, stream=None,
                 first_s: float = 1.0) -> None:
    """Print ``what`` after ``first_s`` seconds and ``what (Ns)`` every ``every_s`` seconds,
    from a daemon thread, until ``stop`` is set (for a compile whose end is reported elsewhere,
    e.g. eval-noise's per-model "compiled in" lines). Plain lines, so other progress lines can
    interleave. The short first delay keeps a bad input found at once a one-line error."""
    stream = stream or sys.stderr
    t0 = time.monotonic()

    def show():
        if stop.wait(first_s):
            return
        print(what, file=stream, flush=True)
        while not stop.wait(every_s):
            print(f"{what} ({time.monotonic() - t0:.0f}s)", file=stream, flush=True)

    threading.Thread(target=show, daemon=True, name="bac-ticker").start()


class WorkEta:
    """The overall ETA of work split into calls of several kinds, each kind of a known relative
    cost, made by several threads (eval-noise's sweeps). ``calls``: the number of calls of each
    kind; ``cost``: each kind's cost (default 1). ``start()`` when the first call can run
    (after a compile); ``tick(kind)`` after each call returns "k/N calls, eta …"."""

    def __init__(self, calls: dict[str, int], cost: dict[str, float] | None = None):
        self.unit = dict(cost or {})
        self.total_calls = sum(calls.values())
        self.total_cost = sum(n * self.unit.get(k, 1.0) for k, n in calls.items())
        self.calls, self.cost, self.t0 = 0, 0.0, None
        self._lock = threading.Lock()

    def start(self) -> None:
        with self._lock:
            if self.t0 is None:
                self.t0 = time.monotonic()

    def tick(self, kind: str | None = None) -> str:
        with self._lock:
            self.calls += 1
            self.cost = min(self.total_cost, self.cost + self.unit.get(kind, 1.0))
            if self.t0 is None:
                self.t0 = time.monotonic()
            left = self.total_cost - self.cost
            eta = (time.monotonic() - self.t0) / self.cost * left if self.cost else 0.0
            what = f"{min(self.calls, self.total_calls)}/{self.total_calls} calls"
            return f"{what}, eta {_fmt_s(eta)}" if left > 1e-9 else f"{what}, done"


def _fmt_s(s: float) -> str:
    """Seconds as "45s" or "3 min 20s"."""
    s = int(round(s))
    return f"{s}s" if s < 60 else f"{s // 60} min {s % 60:02d}s"
