"""JAX's persistent compilation cache for the command line (on by default).

A trainer or evaluator program takes tens of seconds to compile on a small CPU; the cache keeps
each compiled program on disk, so a second identical command on the same machine loads it
instead of compiling again. Where it lives:

- ``BAC_CACHE_DIR`` unset: ``$XDG_CACHE_HOME/bac/jax`` (``~/.cache/bac/jax`` when XDG_CACHE_HOME
  is unset); but a JAX_COMPILATION_CACHE_DIR the user set is then left to JAX, which reads it;
- ``BAC_CACHE_DIR=/some/dir``: that folder;
- ``BAC_CACHE_DIR=""``: off.

``enable()`` writes the folder it chose back into ``os.environ["BAC_CACHE_DIR"]`` ("" when
off), so every subprocess the CLI starts (``bac.side_by_side``) uses the same folder.
"""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping
from pathlib import Path

ENV_VAR = "BAC_CACHE_DIR"
MIN_COMPILE_S = 1.0  # programs that compile faster than this are not worth a disk entry


def default_dir(environ: MutableMapping[str, str]) -> Path:
    """``$XDG_CACHE_HOME/bac/jax``, or ``~/.cache/bac/jax``."""
    base = environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "bac" / "jax"


def resolve(environ: MutableMapping[str, str]) -> Path | None:
    """The cache folder the CLI uses under ``environ`` (None: cache off, or left to JAX's own
    JAX_COMPILATION_CACHE_DIR)."""
    value = environ.get(ENV_VAR)
    if value is None:
        return None if environ.get("JAX_COMPILATION_CACHE_DIR") else default_dir(environ)
    return Path(value).expanduser() if value.strip() else None


def enable(environ: MutableMapping[str, str] | None = None) -> Path | None:
    """Turn the persistent cache on in the folder ``resolve`` picks; returns it (None: off).

    A folder that cannot be created leaves the cache off with a one-line warning (a cache is
    never a reason for a command to fail).
    """
    environ = os.environ if environ is None else environ
    path = resolve(environ)
    if path is None:
        if environ.get(ENV_VAR) is None:  # JAX's own variable is set: JAX reads it
            return None
        environ[ENV_VAR] = ""
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"bac: warning: compilation cache off ({path}: {e.strerror})", file=sys.stderr)
        environ[ENV_VAR] = ""
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    environ[ENV_VAR] = str(path)
    return path
