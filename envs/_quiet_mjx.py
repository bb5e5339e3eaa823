"""Import ``mujoco.mjx`` without its two notices about the optional Warp backend.

mujoco-mjx tries ``import warp`` on import and, when Warp is not installed, ``print``s
"Failed to import warp: No module named 'warp'" and "Failed to import mujoco_warp: ..." to
stdout. Warp is an optional backend this project does not use, so exactly those lines are
dropped when the cause is the missing ``warp`` module. Anything else printed during the import
(a Warp that is installed but broken, say) passes through unchanged, and exceptions propagate.
"""

from __future__ import annotations

import contextlib
import sys

_NOTICES = ("Failed to import warp: ", "Failed to import mujoco_warp: ")
_MISSING = "No module named 'warp'"


def is_missing_warp_notice(line: str) -> bool:
    """True for mujoco-mjx's "Failed to import (mujoco_)warp" line caused by no warp module."""
    return line.startswith(_NOTICES) and line.rstrip("\n").endswith(_MISSING)


class _LineFilter:
    """A write-only text stream forwarding whole lines to ``target`` except the notices."""

    def __init__(self, target):
        self.target, self.buf = target, ""

    def write(self, text: str) -> int:
        self.buf += text
        *lines, self.buf = self.buf.split("\n")
        for line in lines:
            if not is_missing_warp_notice(line):
                self.target.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        if self.buf:
            if not is_missing_warp_notice(self.buf):
                self.target.write(self.buf)
            self.buf = ""
        self.target.flush()


def import_mjx():
    """``mujoco.mjx``, imported once with the missing-Warp notices filtered from stdout."""
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    filt = _LineFilter(sys.stdout)
    try:
        with contextlib.redirect_stdout(filt):
            from mujoco import mjx
    finally:
        filt.flush()
    return mjx


import_mjx()
