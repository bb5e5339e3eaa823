"""The XLA flags bac sets by default, in ``XLA_FLAGS``, before JAX starts its CPU backend.

- ``--xla_cpu_use_fusion_emitters=false``: XLA:CPU then generates its fused loops with the
  classic emitters instead of the newer MLIR fusion emitters. With the fusion emitters, the
  Bayes trainer's chunk of default.toml (the slowest program here) took 1.6x as long to compile
  and DET's eval sweep 1.5x; DET's chunk compiled about 1.1x faster with them, and training
  ran no faster (one run each: ``experiments/bench_xla_flags.py``, side by side).
  The flag is read by XLA:CPU only; a GPU backend ignores it.

``apply`` runs when ``bac`` is imported, so the CLI, the experiments scripts, the tests and a
``python -m bac`` subprocess (which inherits the variable) all compile the same programs. It
takes effect only if no JAX computation has run in the process yet: XLA reads the variable when
the backend starts. A flag that ``XLA_FLAGS`` already names is left as the user set it, and
``BAC_XLA_DEFAULTS=0`` turns the defaults off.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

DEFAULTS = ("--xla_cpu_use_fusion_emitters=false",)


def with_defaults(flags: str, defaults=DEFAULTS) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) plus every default whose flag name it lacks."""
    named = {f.split("=", 1)[0].lstrip("-") for f in flags.split()}
    extra = [d for d in defaults if d.split("=", 1)[0].lstrip("-") not in named]
    return " ".join([*flags.split(), *extra])


def apply(environ: MutableMapping[str, str] | None = None) -> None:
    """Add the defaults to ``environ["XLA_FLAGS"]`` (``os.environ`` by default), unless
    ``BAC_XLA_DEFAULTS=0``."""
    environ = os.environ if environ is None else environ
    if environ.get("BAC_XLA_DEFAULTS", "1").strip() == "0":
        return
    flags = with_defaults(environ.get("XLA_FLAGS", ""))
    if flags:
        environ["XLA_FLAGS"] = flags
