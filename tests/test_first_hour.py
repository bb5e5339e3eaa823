"""The first hour of a new user (issue 39): the CLI's progress lines, render's output check,
the Gymnasium ids, and the repository standing alone. Fast: no training, no compile."""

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
    from bac.eval.cli import sweep_eta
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
