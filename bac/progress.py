"""Progress display: a tqdm bar, or plain log lines with ``quiet=True``."""

from __future__ import annotations

import sys
import time

from tqdm import tqdm


def _fmt_rate(x: float) -> str:
    return f"{x / 1e3:.1f}k" if x >= 1e3 else f"{x:.0f}"


class Progress:
    """Shows updates done / total, env-steps/s, reward and ETA.

    ``advance(n_updates, env_steps_per_s, reward)`` after every host chunk.
    """

    def __init__(self, total: int, initial: int, steps_per_update: int, quiet: bool,
                 every_s: float = 10.0, stream=None):
        self.total, self.done, self.quiet = total, initial, quiet
        self.steps_per_update = steps_per_update
        self.stream = stream or sys.stderr
        self.every_s = every_s
        self._t0 = self._last_print = time.monotonic()
        self._start = initial
        self.bar = None if quiet else tqdm(total=total, initial=initial, unit="upd",
                                           dynamic_ncols=True, file=self.stream,
                                           smoothing=0.1)

    def advance(self, n: int, rate: float, reward: float) -> None:
        self.done += n
        if self.bar is not None:
            self.bar.set_postfix_str(f"env-steps/s={_fmt_rate(rate)} reward={reward:.2f}",
                                     refresh=False)
            self.bar.update(n)
            return
        now = time.monotonic()
        if now - self._last_print < self.every_s and self.done < self.total:
            return
        self._last_print = now
        elapsed = now - self._t0
        per = elapsed / max(1, self.done - self._start)
        eta = per * (self.total - self.done)
        print(f"update {self.done}/{self.total}  env_steps {self.done * self.steps_per_update}"
              f"  env-steps/s {_fmt_rate(rate)}  reward {reward:.3f}  eta {eta:.0f}s",
              file=self.stream, flush=True)

    def write(self, line: str) -> None:
        if self.bar is not None:
            self.bar.write(line, file=self.stream)
        else:
            print(line, file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
