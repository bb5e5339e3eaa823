"""bac.side_by_side: `bac train` runs in parallel processes (eval-noise's two agents on a CPU).

The reference is the same config trained in this process by bac.train: the side-by-side run
must give the same metrics and parameters. Exit statuses and signal forwarding are checked with
stand-in children (no training)."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import bac
from bac import side_by_side
from bac.base import config

TINY = ["env.name=empty", "env.lidar_beams=16", "env.max_steps=30", "env.physics=kinematic",
        "agent.actor_channels=[4,4,4,4,4,4,4,4,4,4]", "agent.critic_channels=[4,4,4]",
        "agent.critic_hidden=[8]", "agent.rollout_steps=4", "train.num_envs=2",
        "train.total_env_steps=24", "log.mcap=false", "log.every_updates=1"]


def _metrics(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in r.items() if k != "steps_per_second"} for r in rows]


@pytest.mark.slow
def test_side_by_side_equals_training_in_process(tmp_path):
    # two DET runs (its compile is the cheaper one); bit-identical Bayes checkpoints of the
    # default config, side by side and in turn, are in experiments/results/pilot-cpu/README.md
    cfgs = {name: config.load(None, [*TINY, "agent.kind=det", f"train.seed={seed}"])
            for name, seed in (("a", 0), ("b", 1))}
    dirs = {name: tmp_path / f"train-{name}" for name in cfgs}
    said = []
    assert side_by_side.train_all(cfgs, dirs, said.append) == dirs
    assert [s.split(":")[0] for s in said] == ["a", "b"]  # each run's "done:" line
    assert all("done: 3 updates" in s for s in said), said
    for d in dirs.values():
        assert "done: 3 updates" in side_by_side.log_path(d).read_text()
    ref = bac.train(cfgs["a"], tmp_path / "in-process", quiet=True)
    assert _metrics(dirs["a"] / "metrics.csv") == _metrics(ref / "metrics.csv")
    assert _metrics(dirs["a"] / "metrics.csv") != _metrics(dirs["b"] / "metrics.csv")
    for a, b in zip(jax.tree.leaves(bac.load(dirs["a"]).actor_params),
                    jax.tree.leaves(bac.load(ref).actor_params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _stand_in(script):
    """A Popen replacement whose child runs `sh -c script` instead of `bac train`."""
    real = subprocess.Popen

    def popen(cmd, **kw):
        return real(["sh", "-c", script], **kw)

    return popen


@pytest.mark.parametrize("script, status, words", [
    ("echo 'bac: error: bad value for env override x'; exit 2", 2,
     "training bayes: bad value for env override x"),
    ("exit 143", 143, "stopped by signal 15, checkpoints saved"),
    ("exit 130", 130, "stopped by signal 2, checkpoints saved"),
    ("echo Traceback; exit 1", 1, "training bayes exited with status 1; its output is in"),
])
def test_exit_status_of_the_children(tmp_path, monkeypatch, script, status, words):
    monkeypatch.setattr(side_by_side.subprocess, "Popen", _stand_in(script))
    cfg = config.load(None, TINY)
    dirs = {k: tmp_path / f"train-{k}" for k in ("bayes", "det")}
    with pytest.raises(side_by_side.RunsStopped) as e:
        side_by_side.train_all({k: cfg for k in dirs}, dirs, lambda s: None)
    assert e.value.status == status and words in str(e.value), str(e.value)
    assert "\n" not in str(e.value)
    if status in (130, 143):
        assert "--resume" in str(e.value) and str(dirs["det"]) in str(e.value)


def test_signals_reach_every_child():
    procs = {k: subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"],
                                 start_new_session=True) for k in ("a", "b")}
    try:
        with side_by_side._forward_signals(procs) as got:
            os.kill(os.getpid(), signal.SIGTERM)
            t0 = time.monotonic()
            while any(p.poll() is None for p in procs.values()) and time.monotonic() - t0 < 20:
                time.sleep(0.05)
        assert got == [signal.SIGTERM]
        assert [p.returncode for p in procs.values()] == [-signal.SIGTERM] * 2
    finally:
        for p in procs.values():
            p.kill()
            p.wait()
    assert signal.getsignal(signal.SIGTERM) is not None  # the old handler is back


def test_run_all_stops_children_at_the_deadline_and_passes_env(tmp_path):
    """A child past deadline_s gets SIGTERM (the status says so, long before its 60 s sleep);
    one that finishes first keeps its own status; each log starts with its command line and
    sees the added environment variable."""
    import signal
    import time

    sleep = [sys.executable, "-c", "import time; time.sleep(60)"]
    echo = [sys.executable, "-c", "import os; print(os.environ['BAC_T'])"]
    logs = {"sleep": tmp_path / "sleep.log", "echo": tmp_path / "echo.log"}
    t0 = time.monotonic()
    ran = side_by_side.run_all({"sleep": sleep, "echo": echo}, logs, env={"BAC_T": "42"},
                               deadline_s=1.0)
    assert time.monotonic() - t0 < 30
    assert ran.status == {"sleep": -signal.SIGTERM, "echo": 0} and ran.signals == []
    assert ran.wall_s["echo"] <= ran.wall_s["sleep"]
    assert logs["echo"].read_text().splitlines() == [f"$ {' '.join(echo)}", "42"]
    assert logs["sleep"].read_text().startswith("$ ")
