"""Environments for the subprocesses tests launch (``python -m bac ...``)."""

from __future__ import annotations

import os

# What a subprocess must not lose (set up in conftest.py): the compilation cache, without which
# every launch compiles its programs from scratch, and the tests' XLA flags, without which it
# would compile other programs than the test process (slower, and not bit for bit the same).
SESSION_VARS = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
                "XLA_FLAGS")


def clean_env(**extra: str) -> dict[str, str]:
    """A minimal environment (CPU JAX, a bare PATH: what a user's shell gives at least) plus the
    compilation-cache and XLA-flag variables of this test session and ``extra``."""
    env = {"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"}
    env.update({k: os.environ[k] for k in SESSION_VARS if k in os.environ})
    env.update(extra)
    return env
