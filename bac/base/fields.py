"""Field specs: the one way a setting declares its rule (type, range, choices, doc).

``spec(default, lo=..., hi=..., choices=..., doc=...)`` is a dataclass field whose metadata is
its rule; ``check_field`` applies the rule (a one-line ``UserError`` naming the key) and
``allowed`` renders it for ``--help``, so errors and help come from the same source. Every
config section (``bac.base.config``) and the evaluation settings use it; the env's overrides follow
the same metadata shape in ``envs.config`` (envs knows nothing of bac).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import field

from bac.base.errors import UserError


def spec(default, *, lo=None, hi=None, lo_open=False, choices=None, ints=False, words=False,
         doc=""):
    """A dataclass field carrying its validation rule (range / choices) as metadata.

    ``words``: a list field of strings, each one of ``choices``, none repeated."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices, "ints": ints,
            "words": words, "doc": doc}
    if isinstance(default, list | tuple):
        return field(default=tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


def _type_name(t) -> str:
    return {str: "a string", int: "an integer", float: "a number", bool: "true/false",
            tuple: "a list of numbers"}[t]


def _coerce(key: str, ftype, value, ints: bool = False, words: bool = False):
    """Check ``value`` against the field type; ints are accepted for floats."""
    if ftype is tuple and words:
        if not (isinstance(value, list | tuple) and all(isinstance(v, str) for v in value)):
            raise UserError(f"{key}: expected a list of names, got {value!r}")
        return tuple(value)
    if ftype is tuple and ints:
        ok = isinstance(value, list | tuple) and all(
            isinstance(v, int) and not isinstance(v, bool) for v in value)
        if not ok:
            raise UserError(f"{key}: expected a list of integers, got {value!r}")
        return tuple(value)
    if ftype is bool:
        ok = isinstance(value, bool)
    elif ftype is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif ftype is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif ftype is str:
        ok = isinstance(value, str)
    elif ftype is tuple:
        ok = isinstance(value, list | tuple) and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        value = tuple(float(v) for v in value) if ok else value
    else:  # pragma: no cover - programming error
        raise TypeError(ftype)
    if not ok:
        raise UserError(f"{key}: expected {_type_name(ftype)}, got {value!r}")
    return value


def _check_range(key: str, meta: dict, value) -> None:
    if meta.get("words"):
        for v in value:
            if v not in meta["choices"]:
                raise UserError(f"{key}: {v!r} is not one of {', '.join(meta['choices'])}"
                                f"{suggest(v, meta['choices'])}")
        if len(set(value)) != len(value):
            raise UserError(f"{key}: a name is given twice in {list(value)!r}")
        return
    items = value if isinstance(value, tuple) else (value,)
    for v in items:
        if isinstance(v, float) and not math.isfinite(v):
            raise UserError(f"{key}: must be finite, got {v!r}")
        lo, hi = meta.get("lo"), meta.get("hi")
        if lo is not None and (v <= lo if meta.get("lo_open") else v < lo):
            rel = ">" if meta.get("lo_open") else ">="
            raise UserError(f"{key}: must be {rel} {lo}, got {v!r}")
        if hi is not None and v > hi:
            raise UserError(f"{key}: must be <= {hi}, got {v!r}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise UserError(f"{key}: must be one of {', '.join(choices)}; got {value!r}")


_FIELD_TYPES = {"str": str, "int": int, "float": float, "bool": bool, "tuple": tuple}


def suggest(word: str, candidates, prefix: str = "") -> str:
    """" (did you mean <prefix><nearest>?)" for a misspelt ``word``, or "" when none is close."""
    close = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return f"; did you mean {prefix}{close[0]}?" if close else ""


def check_field(key: str, f: dataclasses.Field, value):
    """``value`` checked by the field's ``_spec`` rule: type, then range / choices."""
    ftype = _FIELD_TYPES[f.type] if isinstance(f.type, str) else f.type
    value = _coerce(key, ftype, value, f.metadata.get("ints", False),
                    f.metadata.get("words", False))
    _check_range(key, dict(f.metadata), value)
    return value


def allowed(f) -> str:
    """The values a field accepts, from its ``_spec`` metadata: "{a|b}", "[0, 1]", "> 0"."""
    m = f.metadata
    ftype = _FIELD_TYPES[f.type] if isinstance(f.type, str) else f.type
    if m.get("words"):
        return "list of {" + "|".join(m["choices"]) + "}"
    if m.get("choices"):
        return "{" + "|".join(m["choices"]) + "}"
    if ftype is bool:
        return "true|false"
    if ftype is str:
        return "string"
    lo, hi = m.get("lo"), m.get("hi")
    kind = "int" if ftype is int or m.get("ints") else "number"
    if lo is not None and hi is not None:
        rng = f"in {'(' if m.get('lo_open') else '['}{lo!r}, {hi!r}]"
    elif lo is not None:
        rng = f"{'>' if m.get('lo_open') else '>='} {lo!r}"
    elif hi is not None:
        rng = f"<= {hi!r}"
    else:
        rng = ""
    if ftype is tuple:
        return f"list of {kind}s {rng}".rstrip()
    return f"{kind} {rng}".rstrip()
