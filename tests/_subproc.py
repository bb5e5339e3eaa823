"""Environments for the subprocesses tests launch (``python -m bac ...``)."""

from __future__ import annotations

import os

# The compilation cache (set up in conftest.py) is what a subprocess must not lose: without it
# every launch compiles its programs from scratch.
CACHE_VARS = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")


def clean_env(**extra: str) -> dict[str, str]:
    """A minimal environment (CPU JAX, a bare PATH: what a user's shell gives at least) plus the
    compilation-cache variables of this test session and ``extra``."""
    env = {"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"}
    env.update({k: os.environ[k] for k in CACHE_VARS if k in os.environ})
    env.update(extra)
    return env
