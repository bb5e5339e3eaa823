"""experiments/device_job.sh: a detached job survives the device's fresh copy of the tree."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "experiments/device_job.sh"

# the toy job: waits until the caller has replaced the tree, then reads a file of ITS copy
# (relative path: its working directory must still exist) and writes into $JOB_OUT
JOB = ("while [ ! -f \"$JOB_OUT/../go\" ]; do sleep 0.2; done; "
       "cat payload.txt > \"$JOB_OUT/result.txt\"; pwd > \"$JOB_OUT/cwd.txt\"")


def _tree(path: Path, payload: str) -> None:
    path.mkdir(parents=True)
    (path / "experiments").mkdir()
    shutil.copy(SCRIPT, path / "experiments/device_job.sh")
    (path / "payload.txt").write_text(payload)


def _call(tree: Path, root: Path, poll: int, out: Path | None = None):
    env = {**os.environ, "BAC_JOB_ROOT": str(root), "SKIP_INSTALL": "1"}
    env.pop("OUT", None)
    if out is not None:
        env["OUT"] = str(out)
    return subprocess.run(["bash", "experiments/device_job.sh", "toy", str(poll), JOB],
                          cwd=tree, env=env, capture_output=True, text=True, timeout=60)


def test_job_finishes_after_the_tree_is_replaced(tmp_path):
    tree, root = tmp_path / "checkout", tmp_path / "jobs"
    _tree(tree, "first copy")
    first = _call(tree, root, 0)
    assert "job toy started" in first.stdout, first.stdout + first.stderr
    # the next device call: the checkout is deleted and sent afresh (other contents)
    shutil.rmtree(tree)
    _tree(tree, "second copy")
    (root / "toy" / "go").write_text("")
    out = tmp_path / "returned"
    out.mkdir()
    second = _call(tree, root, 30, out)
    assert "JOB DONE rc=0" in second.stdout, second.stdout + second.stderr
    assert "started" not in second.stdout  # one job: the second call only polled
    result = root / "toy" / "out" / "result.txt"
    assert result.read_text() == "first copy"  # the job read its own copy, not the new tree
    assert (root / "toy" / "out" / "cwd.txt").read_text().strip() == str(root / "toy" / "src")
    parts = sorted(out.glob("toy.tgz.part-*"))
    assert parts and (out / "toy.log").is_file()
    unpacked = tmp_path / "unpacked"
    unpacked.mkdir()
    subprocess.run(f"cat {' '.join(map(str, parts))} | tar xzf - -C {unpacked}", shell=True,
                   check=True)
    assert (unpacked / "result.txt").read_text() == "first copy"
    # a finished job is not started again
    third = _call(tree, root, 0)
    assert "started" not in third.stdout and "JOB DONE rc=0" in third.stdout
