"""The first hour of a new user (issue 39): eval-noise's overall ETA, make demo, and the
repository standing alone (no file names a path outside it). Fast: no training, no compile."""

from __future__ import annotations

import time

from bac.io.progress import WorkEta


def test_work_eta_weighs_calls_by_their_cost():
    eta = WorkEta({"gaussian": 2, "fgsm": 1}, {"fgsm": 2.0})  # 4 cost units in 3 calls
    assert (eta.total_calls, eta.total_cost) == (3, 4.0)
    eta.start()
    time.sleep(0.05)
    first = eta.tick("gaussian")  # 1 of 4 units in ~0.05 s: ~0.15 s left
    assert first.startswith("1/3 calls, eta ") and first.endswith("s")
    assert eta.tick("fgsm").startswith("2/3 calls, eta ")
    assert eta.tick("gaussian") == "3/3 calls, done"


def test_sweep_eta_counts_every_call_of_every_run():
    from bac.commands.eval_noise import sweep_eta
    from bac.eval.settings import settings_from

    s = settings_from({"gaussian_sigmas": [0.0, 0.5, 1.0], "fgsm_epsilons": [0.1],
                       "pgd_epsilons": [], "levels_per_batch": 2, "dither": True})
    eta = sweep_eta(s, n_runs=3)  # per run: gaussian 2 calls, fgsm 1, dither 1 (2 levels)
    assert eta.total_calls == 3 * 4 and eta.total_cost == 3 * (2 + 2.0 + 1)


def test_make_demo_trains_a_small_run_into_a_new_folder():
    import subprocess
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run(["make", "-n", "demo"], cwd=repo, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    cmd = " ".join(out.stdout.replace("\\\n", " ").split())
    assert "-m bac train --config experiments/default.toml --out runs/demo-" in cmd
    assert "--set train.total_env_steps=2048" in cmd  # 16 updates: about a minute cold


# Spelled in pieces, so that this file does not match itself.
OUTSIDE = ("../" + "shared", "/" + "shared/", "/" + "work/")
BINARY = (".gz", ".npz", ".png", ".mp4", ".mcap", ".gif")


def _repository_files(repo):
    """Every file of the checkout that git tracks or would add (not ignored)."""
    import subprocess

    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                         cwd=repo, capture_output=True, timeout=60)
    if out.returncode != 0:  # not a git checkout: every file but the ignored folders
        skip = {".git", ".venv", "runs", ".pytest_cache", ".ruff_cache", "__pycache__"}
        return [p for p in repo.rglob("*") if p.is_file()
                and not skip & set(p.relative_to(repo).parts)]
    return [repo / n for n in out.stdout.decode().split("\0") if n]


def test_no_file_refers_to_a_path_outside_the_repository():
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    found = []
    for path in _repository_files(repo):
        if path.suffix in BINARY or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue
        for n, line in enumerate(data.decode("utf-8", "replace").splitlines(), 1):
            if any(o in line for o in OUTSIDE):
                found.append(f"{path.relative_to(repo)}:{n}: {line.strip()[:120]}")
    assert not found, "paths outside the repository:\n" + "\n".join(found)


def test_eval_record_names_a_run_inside_the_working_directory_relatively(tmp_path,
                                                                          monkeypatch):
    from bac.eval.record import shown_path

    (tmp_path / "runs" / "a").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    assert shown_path("runs/a") == "runs/a" == shown_path(tmp_path / "runs" / "a")
    outside = tmp_path.parent
    assert shown_path(outside) == str(outside.resolve())
