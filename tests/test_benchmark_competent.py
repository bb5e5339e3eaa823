"""experiments/benchmark_competent.py (issue 38): every command it would run is a valid one
(its keys load, nothing runs), and its report on constructed benchmark tables against values
computed here by hand."""

from __future__ import annotations

import csv
import importlib.util
import shlex
from pathlib import Path

import pytest

from bac.base import config
from bac.eval.settings import settings_from
from bac.io.rundir import packaged_config
from bac.report.benchmark import CSV_COLUMNS

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("benchmark_competent",
                                                  REPO / "experiments/benchmark_competent.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _sets(cmd: list[str]) -> list[str]:
    return [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"]


@pytest.mark.parametrize("toy", [False, True])
def test_every_command_is_valid(script, tmp_path, toy):
    out, runs = tmp_path / "out", tmp_path / "runs"
    q = (0.9,) if toy else script.QUANTILES
    jobs = script.jobs(out, runs, toy, q, script.RULES, script.CPU5 / "train-bayes",
                       script.CPU5 / "train-det")
    names = [j.name for j in jobs]
    assert names[:5] == ["train dropout", "train augmented", "gate dropout", "gate augmented",
                         "benchmark main"]
    assert len(names) == 5 + 2 * len(q)
    for name, cmd, log, done, skip, alone in ((j.name, j.cmd, j.log, j.marker, j.skip, j.alone)
                                              for j in jobs):
        assert log.parent in (out, runs, out / "uses") and done.suffix == ".done"
        # a stage is skipped once done; the trainings run side by side, every later stage alone
        assert skip == done and alone == (not name.startswith("train"))
        sets = _sets(cmd)
        if name.startswith("train"):
            cfg = config.load(script.BASE, sets)
            assert cfg.agent.kind == "det" and cfg.train.seeds == (2 if toy else 5)
            assert (cfg.agent.dropout, cfg.agent.train_noise_sigma_max) == (
                (0.1, 0.0) if name.endswith("dropout") else (0.0, 1.0))
        elif name.startswith("benchmark"):
            cfg = config.load(packaged_config("benchmark.toml"), sets)
            rule = name.split()[1]
            settings = settings_from(cfg.eval)
            if rule == "main":
                assert cfg.benchmark.methods == script.METHODS
                assert "--augmented" in cmd and "--dropout" in cmd
            else:
                assert cfg.benchmark.methods == script.UNCERTAIN
                assert "--augmented" not in cmd
                kind, _, qq = rule.partition("-q")
                got = (settings.override_quantile if kind == "override"
                       else settings.fallback_quantile)
                assert got == float(qq) and settings.uncertainty_override == (kind == "override")
        else:
            assert cmd[3] == "eval-noise" and "--det" in cmd
        shlex.join(cmd)


def _write(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in CSV_COLUMNS})


def _row(method, corruption, level, reward, ci, survival, rate=""):
    return {"method": method, "corruption": corruption, "level": level, "train_seeds": 5,
            "mean_reward": reward, "reward_ci95": ci, "survival_rate": survival,
            "override_rate": rate}


def test_report_against_hand_computed_gains_and_best_q(script, tmp_path):
    out = tmp_path / "bench"
    _write(out / "main" / "benchmark.csv", [
        _row("bayes-moments", "clean", 0.0, 200.0, 30.0, 0.5),
        _row("bayes-moments", "gaussian", 1.0, 100.0, 40.0, 0.3),
        _row("bayes-moments", "gaussian", 4.0, 50.0, 40.0, 0.1),  # not the stated level
        _row("det", "clean", 0.0, 210.0, 20.0, 0.5)])
    (out / "main" / "config.toml").write_text("[benchmark]\ngaussian_level = 1.0\n"
                                              "occlusion_level = 0.25\n")
    _write(out / "uses" / "fallback-q0.5" / "benchmark.csv", [
        _row("bayes-moments", "clean", 0.0, 150.0, 30.0, 0.6, 0.5),
        _row("bayes-moments", "gaussian", 1.0, 120.0, 40.0, 0.4, 0.6)])
    _write(out / "uses" / "fallback-q0.9" / "benchmark.csv", [
        _row("bayes-moments", "clean", 0.0, 195.0, 30.0, 0.5, 0.1),
        _row("bayes-moments", "gaussian", 1.0, 110.0, 40.0, 0.35, 0.2)])
    rows = script.uses_rows(out)
    assert len(rows) == 4  # 2 q x (clean, gaussian 1 m); no occlusion row anywhere
    r = next(x for x in rows if x["quantile"] == 0.5 and x["corruption"] == "gaussian")
    assert r["rule"] == "fallback" and r["level"] == 1.0
    assert r["reward_gain"] == pytest.approx(20.0)
    assert r["reward_gain_ci95"] == pytest.approx((40.0**2 + 40.0**2) ** 0.5)
    assert r["survival_gain"] == pytest.approx(0.1) and r["rule_rate"] == 0.6
    best = script.best_q(rows)  # q 0.5: (150 + 120) / 2 = 135; q 0.9: (195 + 110) / 2 = 152.5
    assert {x["quantile"] for x in best} == {0.9} and len(best) == 2
    written = script.report(out, tmp_path / "cpu5" / "train-bayes", tmp_path / "cpu5" / "x")
    assert out / "uses.md" in written
    md = (out / "uses.md").read_text()
    assert "| bayes-moments | fallback | 0.9 | gaussian | 110.0 ± 40.0 | +10.0 ± 56.6 |" in md
