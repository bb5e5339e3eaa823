"""Checkpoints: a pytree saved as ``.npz`` (no pickles) plus a JSON metadata file.

Files in ``run_dir/checkpoints/``: ``ckpt-00000200.npz`` and ``ckpt-00000200.json``. The JSON is
written last (atomically), so a checkpoint exists only once its metadata does; a run killed while
writing leaves at most an orphan ``.npz.tmp``. Leaves are stored under their pytree path
(``jax.tree_util.keystr``); typed PRNG keys are stored as their raw key data.
"""

from __future__ import annotations

import json
import os
import platform
import re
import zipfile
import zlib
from pathlib import Path

import jax
import numpy as np

from bac.base.errors import UserError

_NAME = re.compile(r"^ckpt-(\d{8})\.json$")
# What reading a truncated or overwritten .npz / .json raises (JSONDecodeError is a ValueError).
_READ_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)


class CorruptCheckpoint(UserError):
    """A checkpoint file that exists but cannot be read (truncated, overwritten, not ours)."""


def _reason(e: Exception) -> str:
    text = str(e).splitlines()[0] if str(e) else ""
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def package_versions() -> dict:
    """Versions of the packages a checkpoint's numbers depend on."""
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("bac", "jax", "jaxlib", "numpy", "optax", "mujoco", "mujoco-mjx"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "missing"
    return out


def _is_key(leaf) -> bool:
    return hasattr(leaf, "dtype") and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def flatten(tree) -> dict[str, np.ndarray]:
    """{keystr(path): host numpy array} for every leaf (typed keys -> raw uint32 data)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    out = {}
    for path, leaf in leaves:
        if _is_key(leaf):
            leaf = jax.random.key_data(leaf)
        out[jax.tree_util.keystr(path)] = np.asarray(leaf)
    return out


def unflatten(template, arrays: dict[str, np.ndarray]):
    """Rebuild ``template``'s structure from ``arrays``; shapes and dtypes must match."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    if set(arrays) != {jax.tree_util.keystr(p) for p, _ in paths}:
        raise UserError("checkpoint: its arrays do not match this config's state (other config?)")
    leaves = []
    for path, ref in paths:
        name = jax.tree_util.keystr(path)
        a = arrays[name]
        if _is_key(ref):
            want = jax.random.key_data(ref)
            if a.shape != want.shape or a.dtype != want.dtype:
                raise UserError(f"checkpoint: {name} has shape {a.shape}, expected {want.shape}")
            leaves.append(jax.random.wrap_key_data(a, impl=jax.random.key_impl(ref)))
            continue
        ref_shape = np.shape(ref)
        ref_dtype = np.dtype(ref.dtype) if hasattr(ref, "dtype") else np.asarray(ref).dtype
        if a.dtype.kind == "V" and a.dtype.itemsize == ref_dtype.itemsize:
            a = a.view(ref_dtype)  # npz stores ml_dtypes (bfloat16, ...) as raw void bytes
        if a.shape != tuple(ref_shape) or a.dtype != ref_dtype:
            raise UserError(f"checkpoint: {name} is {a.dtype}{list(a.shape)}, "
                            f"expected {ref_dtype}{list(ref_shape)}")
        leaves.append(jax.numpy.asarray(a))
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _atomic_write_bytes(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save(ckpt_dir: str | Path, step: int, tree, meta: dict, keep: int | None = None) -> Path:
    """Write ``ckpt-<step>.npz`` + ``.json`` (meta + step + versions); prune old periodic ones.

    ``keep``: number of most recent checkpoints to keep (None keeps all).
    Returns the path of the JSON file.
    """
    d = Path(ckpt_dir)
    d.mkdir(parents=True, exist_ok=True)
    stem = f"ckpt-{step:08d}"
    arrays = flatten(tree)
    _atomic_write_bytes(d / f"{stem}.npz", lambda f: np.savez(f, **arrays))
    info = {"step": int(step), **meta, "versions": package_versions(), "arrays": sorted(arrays)}
    text = json.dumps(info, indent=1, sort_keys=True).encode()
    _atomic_write_bytes(d / f"{stem}.json", lambda f: f.write(text))
    if keep is not None:
        for old in list_steps(d)[:-keep]:
            for ext in (".npz", ".json"):
                (d / f"ckpt-{old:08d}{ext}").unlink(missing_ok=True)
    return d / f"{stem}.json"


def list_steps(ckpt_dir: str | Path) -> list[int]:
    """Steps of the complete checkpoints in ``ckpt_dir``, ascending."""
    d = Path(ckpt_dir)
    if not d.is_dir():
        return []
    steps = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m and (d / f"ckpt-{m.group(1)}.npz").is_file():
            steps.append(int(m.group(1)))
    return sorted(steps)


def read_meta(ckpt_dir: str | Path, step: int) -> dict:
    """The JSON metadata of checkpoint ``step``; CorruptCheckpoint when it cannot be read."""
    path = Path(ckpt_dir) / f"ckpt-{step:08d}.json"
    try:
        meta = json.loads(path.read_text())
    except _READ_ERRORS as e:
        raise CorruptCheckpoint(f"{path}: corrupt or truncated checkpoint ({_reason(e)})") \
            from None
    if not isinstance(meta, dict) or meta.get("step") != step:
        raise CorruptCheckpoint(f"{path}: corrupt checkpoint metadata (no matching step)")
    return meta


def read_arrays(ckpt_dir: str | Path, step: int, prefix: str = "") -> dict[str, np.ndarray]:
    """Every array of checkpoint ``step`` whose name starts with ``prefix`` (prefix removed).

    Raises CorruptCheckpoint (one line, naming the file) when the ``.npz`` cannot be read.
    """
    path = Path(ckpt_dir) / f"ckpt-{step:08d}.npz"
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k[len(prefix):]: z[k] for k in z.files if k.startswith(prefix)}
    except _READ_ERRORS as e:
        raise CorruptCheckpoint(f"{path}: corrupt or truncated checkpoint ({_reason(e)})") \
            from None


def _pick_step(d: Path, step: int | None, where: str) -> int:
    """``step`` (default: the latest) among the complete checkpoints of ``d``; UserError
    naming ``where`` when there is none or not that one."""
    steps = list_steps(d)
    if not steps:
        raise UserError(f"{where}: no checkpoint {'found' if where == str(d) else f'in {d}'}")
    step = steps[-1] if step is None else step
    if step not in steps:
        raise UserError(f"{where}: no checkpoint at step {step} (have {steps})")
    return step


def load(ckpt_dir: str | Path, template, step: int | None = None):
    """Load the checkpoint at ``step`` (default: latest) into ``template``'s structure.

    Returns (tree, meta). Raises UserError when there is none or it does not fit, and
    CorruptCheckpoint when its files cannot be read.
    """
    d = Path(ckpt_dir)
    step = _pick_step(d, step, str(d))
    meta = read_meta(d, step)
    return unflatten(template, read_arrays(d, step)), meta


def load_field(ckpt_dir: str | Path, template, field: str, step: int | None = None):
    """One field of a saved NamedTuple / dict (e.g. a TrainState's ``actor_params``) into
    ``template``'s structure, without reading the rest; returns (tree, step).

    Errors name the run directory (the parent of ``ckpt_dir``), as ``bac.load`` reports them.
    """
    d = Path(ckpt_dir)
    step = _pick_step(d, step, str(d.parent))
    read_meta(d, step)  # a corrupt checkpoint is one line, not a traceback
    return unflatten(template, read_arrays(d, step, f"[{field!r}]")), step
