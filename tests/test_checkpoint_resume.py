"""Checkpoints and resume: a run SIGKILLed after a checkpoint and resumed ends bit-identical to an
uninterrupted run (CPU, real env and networks, through the CLI in subprocesses)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.base.errors import UserError
from bac.io import checkpoint

REPO = Path(__file__).resolve().parents[1]
TINY = """
[env]
name = "empty"
max_steps = 20
physics = "kinematic"
[agent]
kind = "bayes"
actor_channels = [4, 4, 4, 4, 4, 4, 4, 4, 4, 4]
critic_channels = [4, 4, 4]   # narrow: resume is plumbing, and the authors' critic compiles slowly
critic_hidden = [8]
rollout_steps = 4
[train]
num_envs = 2
total_env_steps = 192   # 24 updates of 2 envs x 4 steps
checkpoint_every_updates = 4
keep_checkpoints = 10
[log]
every_updates = 2
segment_updates = 8
"""
TOTAL_UPDATES = 24


def _cli(args, env, **kw):
    return subprocess.Popen([sys.executable, "-m", "bac", "train", "--quiet", *args], cwd=REPO,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


@pytest.fixture(scope="module")
def cli_env(cache_env):
    """Subprocess environment with the suite's persistent XLA cache (the 3 runs compile once)."""
    return dict(cache_env, JAX_PLATFORMS="cpu")


def _final_arrays(run: Path) -> dict:
    ckpt = run / "checkpoints"
    step = checkpoint.list_steps(ckpt)[-1]
    assert step == TOTAL_UPDATES
    with np.load(ckpt / f"ckpt-{step:08d}.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.slow
def test_sigkill_then_resume_is_bit_identical(tmp_path, cli_env):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    full, killed = tmp_path / "full", tmp_path / "killed"

    p = _cli(["--config", str(cfg), "--out", str(full)], cli_env)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err.decode()[-2000:]
    lines = err.decode().strip().splitlines()
    # where it writes first, then the compile, then the chunks
    assert lines[0] == f"bac: training {TOTAL_UPDATES} updates; run directory {full}"
    assert lines[1].startswith("compiling") and any(ln.startswith("compiled in") for ln in lines)
    assert lines[-1].startswith(f"done: {TOTAL_UPDATES} updates, 192 env-steps in ")
    assert f"files in {full}" in lines[-1] and "moving-average reward" in lines[-1]
    assert b"Failed to import" not in out + err

    p = _cli(["--config", str(cfg), "--out", str(killed)], cli_env)
    deadline = time.monotonic() + 600
    while not checkpoint.list_steps(killed / "checkpoints"):
        assert p.poll() is None, p.stderr.read().decode()[-2000:]
        assert time.monotonic() < deadline
        time.sleep(0.02)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    steps = checkpoint.list_steps(killed / "checkpoints")
    assert steps[-1] < TOTAL_UPDATES, "run finished before it could be killed"

    p = _cli(["--resume", str(killed)], cli_env)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err.decode()[-2000:]
    # the resume says where it continues from (a SIGKILLed run may have left a newer, torn file)
    first = err.decode().strip().splitlines()[0]
    assert first.startswith(f"bac: resuming {killed} from ") and first.endswith(
        f" of {TOTAL_UPDATES}"), first

    a, b = _final_arrays(full), _final_arrays(killed)
    assert set(a) == set(b)
    assert any(k.startswith("['actor_params']") for k in a)
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k

    meta = json.loads((killed / "checkpoints" / f"ckpt-{TOTAL_UPDATES:08d}.json").read_text())
    assert meta["step"] == TOTAL_UPDATES and "jax" in meta["versions"] and meta["config_hash"]
    rows_a = (full / "metrics.csv").read_text().splitlines()
    rows_b = (killed / "metrics.csv").read_text().splitlines()
    assert len(rows_b) == len(rows_a) == TOTAL_UPDATES + 1  # rows after the checkpoint redone
    loss = rows_a[0].split(",").index("actor_loss")
    assert [r.split(",")[loss] for r in rows_a] == [r.split(",")[loss] for r in rows_b]


def test_checkpoint_roundtrip_without_pickle(tmp_path):
    tree = {"w": jnp.arange(6.0).reshape(2, 3), "n": jnp.int32(7),
            "key": jax.random.key(3), "raw": jax.random.PRNGKey(1),
            "nested": ({"b": jnp.ones(2, jnp.bfloat16)},)}
    checkpoint.save(tmp_path, 5, tree, {"note": "x"})
    back, meta = checkpoint.load(tmp_path, tree)
    assert meta["step"] == 5 and meta["note"] == "x" and "numpy" in meta["versions"]
    for x, y in zip(jax.tree.leaves(tree), jax.tree.leaves(back), strict=True):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert x.dtype == y.dtype and np.array_equal(np.asarray(x), np.asarray(y))
    with np.load(tmp_path / "ckpt-00000005.npz", allow_pickle=False) as z:
        assert len(z.files) == 5


def test_checkpoint_mismatch_and_pruning(tmp_path):
    tree = {"w": jnp.zeros(3)}
    for step in (1, 2, 3, 4):
        checkpoint.save(tmp_path, step, tree, {}, keep=2)
    assert checkpoint.list_steps(tmp_path) == [3, 4]
    with pytest.raises(UserError, match="checkpoint"):
        checkpoint.load(tmp_path, {"w": jnp.zeros(4)})
    with pytest.raises(UserError, match="no checkpoint"):
        checkpoint.load(tmp_path / "none", tree)
    (tmp_path / "ckpt-00000009.npz").write_bytes(b"partial")  # no JSON: not a checkpoint
    assert checkpoint.list_steps(tmp_path) == [3, 4]
