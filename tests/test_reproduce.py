"""experiments/reproduce.py at CPU scale: stages, resume by extension, progress and the report.

One arm (DET) keeps it within CI's budget; the stages' code paths are the ones the GPU run takes.
"""

import importlib.util
import json
import tarfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, REPO / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def repro(monkeypatch):
    mod = _load("reproduce")
    monkeypatch.setattr(mod, "TRAIN_STAGES", ("train-det",))
    monkeypatch.setattr(mod, "STAGES", ("train-det", "eval", "report"))
    # no attacks: their gradient through the actor is the dearest part of the sweep to compile
    monkeypatch.setattr(mod, "EVALS", {"eval-main": {"--det": "train-det", "--set": [
        "eval.uncertainty_override=true", "eval.fgsm_epsilons=[]", "eval.pgd_epsilons=[]"]}})
    # 2 updates per seed first; a narrow critic and 16 lidar beams (the stages are plumbing)
    cpu = mod.SCALES["cpu"]
    scale = dict(cpu, steps_per_seed=4 * 16 * 2, train_sets=[
        *cpu["train_sets"], "agent.critic_channels=[4,4,4]", "agent.critic_hidden=[8]",
        "env.lidar_beams=16", "env.physics=kinematic"])
    monkeypatch.setitem(mod.SCALES, "cpu", scale)
    return mod


def _progress(out: Path, stage: str) -> dict:
    return json.loads((out / stage / "progress.json").read_text())


@pytest.mark.slow
def test_stages_resume_and_report(repro, tmp_path):
    out = tmp_path / "paper"
    # 1. a short first call: two updates per seed, both seeds
    assert repro.main(["train-det", str(out), "--scale", "cpu", "--pack", str(tmp_path / "p")]) == 0
    first = _progress(out, "train-det")
    assert first["done"] and first["updates_done"] == 2 and first["seeds"] == 2
    assert json.loads((out / "progress.json").read_text())["next_stage"] == "eval"
    # 2. a larger budget continues the same run with `bac train --resume` (no new directory)
    repro.SCALES["cpu"]["steps_per_seed"] = 4 * 16 * 4
    assert repro.main(["train-det", str(out), "--scale", "cpu"]) == 0
    second = _progress(out, "train-det")
    assert second["updates_done"] == 4 and len(second["calls"]) == 2
    assert "--resume" in second["calls"][-1]["cmd"]
    rows = (out / "train-det" / "seed-0" / "metrics.csv").read_text().strip().splitlines()
    # one row per update (bac.io.runlog): none lost, none twice
    assert [float(r.split(",")[1]) for r in rows[1:]] == [1.0, 2.0, 3.0, 4.0]
    assert not list(out.glob("train-det.partial-*"))
    # 3. a finished stage is a no-op
    assert repro.main(["train-det", str(out), "--scale", "cpu"]) == 0
    assert len(_progress(out, "train-det")["calls"]) == 2
    # 4. eval and report, then the summary says nothing is left
    assert repro.main(["all", str(out), "--scale", "cpu", "--pack", str(tmp_path / "p")]) == 0
    summary = json.loads((out / "progress.json").read_text())
    assert summary["next_stage"] is None, summary
    report = out / "report"
    assert (report / "eval-main" / "results.md").is_file()
    md = (report / "eval-main" / "results.md").read_text()
    assert "with the authors' least-uncertain override" in md
    assert (report / "learning_curves.png").stat().st_size > 10_000
    assert sorted(p.name for p in (report / "metrics" / "train-det").iterdir()) == \
        ["seed-0.csv", "seed-1.csv"]
    assert "train-det | True" in (report / "SUMMARY.md").read_text()
    with tarfile.open(tmp_path / "p" / "train-det.tar.gz") as tar:
        names = tar.getnames()
    ckpts = [n for n in names if "/checkpoints/" in n]
    assert ckpts and all("00000004" in n for n in ckpts), ckpts  # only the latest checkpoint
    assert not [n for n in names if n.endswith(".mcap")]
