"""`python -m bac benchmark` end to end at toy scale (ONE subprocess for the file: each method
compiles its own sweep), its table logic on constructed results, and bad inputs (one-line
errors, exit 2, before anything compiles)."""

import csv
import functools
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _subproc import clean_env

from bac.eval.levels import LevelResult
from bac.report import benchmark, stats

ROOT = Path(__file__).resolve().parents[1]
CHANNELS = "[4,4,4,4,8,8,8,8,8,8]"
TOY = ["--set", "eval.episodes=2", "--set", "eval.seeds=1", "--set", "eval.max_steps=6",
       "--set", "eval.gaussian_sigmas=[0.0,1.0]", "--set", "eval.fgsm_epsilons=[0.05]",
       "--set", "eval.dropped_pixels_levels=[0.1]", "--set", "eval.range_noise_levels=[0.02]",
       "--set", "eval.row_blur_levels=[4.0]", "--set", "eval.occlusion_levels=[0.25]",
       "--set", "eval.levels_per_batch=1", "--set", "benchmark.samples=2",
       "--set", "benchmark.cost_batch=4", "--set", "benchmark.cost_repeats=2", "--quiet"]


def make_seeds(root: Path, kind: str, n: int) -> Path:
    """A train.seeds = n run: seed-<i>/ with config.toml and a random actor checkpoint each
    (weights drawn in numpy: actor.init's random ops compile slowly on a CPU)."""
    from bac.base import config
    from bac.build import build_networks
    from bac.io import checkpoint

    run = root / f"train-{kind}"
    for i in range(n):
        cfg = config.load(None, [f"agent.kind={kind}", f"agent.actor_channels={CHANNELS}",
                                 "env.name=empty", "env.lidar_beams=16", "env.physics=kinematic",
                                 f"train.seed={i}"])
        d = run / f"seed-{i}"
        d.mkdir(parents=True)
        (d / "config.toml").write_text(config.to_toml(cfg))
        actor, _ = build_networks(cfg)
        rng = np.random.default_rng(i)
        params = jax.tree.map(lambda x, r=rng: jnp.asarray(0.2 * r.normal(size=x.shape), x.dtype),
                              jax.eval_shape(actor.init, jax.random.PRNGKey(0)))
        if kind == "bayes":
            params = {k: {**v, "rho": jnp.full_like(v["rho"], -4.0)} for k, v in params.items()}
        checkpoint.save(d / "checkpoints", 0, {"actor_params": params}, {"kind": kind})
    return run


def cli(*args, timeout=1500):
    return subprocess.run([sys.executable, "-m", "bac", "benchmark", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, env=clean_env())


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench-runs")
    return {"bayes": make_seeds(root, "bayes", 2), "det": make_seeds(root, "det", 2)}


@pytest.fixture(scope="module")
def toy(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "out"
    proc = cli("--bayes", str(runs["bayes"]), "--det", str(runs["det"]), "--out", str(out),
               *TOY)
    return out, proc


@pytest.mark.slow
def test_cli_writes_the_table_figures_and_records(toy):
    out, proc = toy
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("benchmark.csv", "benchmark.md", "config.toml", "timing.json",
                 "run-bayes-0.toml", "run-det-1.toml"):
        assert (out / name).is_file(), name
    kinds = ("gaussian", "dropped_pixels", "range_noise", "row_blur", "occlusion", "fgsm")
    for k in kinds:
        assert (out / f"drop_{k}.png").stat().st_size > 5_000, k
    rows = list(csv.DictReader((out / "benchmark.csv").open()))
    methods = ("det", "bayes-moments", "bayes-sampling", "ensemble")
    assert [r["method"] for r in rows] == [m for m in methods for _ in range(1 + len(kinds))]
    assert {r["corruption"] for r in rows} == {"clean", *kinds}
    for r in rows:
        assert r["episodes"] == "2"
        seeds = 1 if r["method"] == "ensemble" else 2
        assert r["train_seeds"] == str(seeds)
        assert r["ci_over"].startswith("episodes" if seeds == 1 else "training seeds")
        assert (r["noise_detection_auroc"] == "") == (r["method"] == "det"
                                                      or r["corruption"] == "clean")
        if r["corruption"] == "clean":
            assert float(r["drop"]) == 0.0
    cost = {r["method"]: float(r["cost_vs_det"]) for r in rows if r["corruption"] == "clean"}
    assert cost["det"] == 1.0 and all(c > 0 for c in cost.values())
    md = (out / "benchmark.md").read_text()
    assert md.count("\n| ") == 1 + len(methods)  # header + one row per method
    assert "smallest drop" in md and "highest AUROC" in md
    assert "[benchmark]" in (out / "config.toml").read_text()


def _result(model, pert, level, returns, collided, seed=0):
    n = len(returns)
    z = np.zeros(n)
    return LevelResult(model, pert, level, np.zeros(n, int), np.asarray(returns, float),
                       np.full(n, 5), np.asarray(collided, bool), np.zeros(n, bool), z, z, z, z,
                       np.zeros((2, 2)), train_seed=seed)


def test_rows_drop_survival_and_ci_against_hand_computed_values():
    clean = [[10.0, 8.0, 6.0], [12.0, 10.0, 8.0]]
    noisy = [[7.0, 8.0, 3.0], [12.0, 4.0, 8.0]]  # drops per seed: 2 and 2
    res = []
    for s in (0, 1):
        res.append(_result("two", "gaussian", 0.0, clean[s], [0, 0, 1], s))
        res.append(_result("two", "occlusion", 0.25, noisy[s], [1, 0, 1] if s else [0, 1, 1], s))
    res += [_result("one", "gaussian", 0.0, clean[0], [0, 0, 0]),
            _result("one", "occlusion", 0.25, [7.0, 8.0, 5.0], [1, 0, 0])]
    rows = benchmark.benchmark_rows(res, ["two", "one"])
    two = {r["corruption"]: r for r in rows if r["method"] == "two"}
    assert two["occlusion"]["drop"] == pytest.approx(2.0)
    assert two["occlusion"]["drop_ci95"] == pytest.approx(0.0)  # both seeds dropped 2
    # survival: seed 0 2/3 -> 1/3, seed 1 2/3 -> 1/3: change -1/3 on both seeds
    assert two["occlusion"]["survival_change"] == pytest.approx(-1 / 3)
    assert two["occlusion"]["ci_over"] == "training seeds (t, n = 2)"
    one = {r["corruption"]: r for r in rows if r["method"] == "one"}
    d = np.array([3.0, 0.0, 1.0])  # paired episode drops
    assert one["occlusion"]["drop"] == pytest.approx(d.mean())
    assert one["occlusion"]["drop_ci95"] == pytest.approx(1.959964 * d.std(ddof=1) / np.sqrt(3),
                                                          rel=1e-5)
    s = np.array([-1.0, 0.0, 0.0])
    assert one["occlusion"]["survival_change_ci95"] == pytest.approx(stats.mean_ci95(s)[1])
    assert one["occlusion"]["ci_over"].startswith("episodes")
    won = benchmark.winners(rows, {"occlusion": 0.25}, ["two", "one"])
    assert len(won) == 1 and "smallest drop one" in won[0]  # 1.33 vs 2
    assert "intervals overlap two" in won[0]  # 1.33 ± 2.9 reaches 2


def _one_line_error(capsys, argv, *needles):
    """``bac benchmark argv`` in this process (no compile happens before these errors):
    exit 2 and one line on stderr naming the needles."""
    from bac.cli import main

    capsys.readouterr()
    code = main(["benchmark", *argv])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1, (code, lines)
    for n in needles:
        assert n in lines[0], lines[0]


def test_bad_inputs_fail_before_compiling(runs, tmp_path, capsys):
    b, d = str(runs["bayes"]), str(runs["det"])
    err = functools.partial(_one_line_error, capsys)
    err(["--bayes", b, "--det", str(tmp_path / "nope")], "--det", "no such run directory")
    err(["--bayes", b], "--det", "required", "ensemble")
    err(["--bayes", d, "--det", d], "--bayes", "'det'")
    err(["--bayes", b, "--det", d, "--set", "benchmark.occlusion_level=0.3"],
        "benchmark.occlusion_level", "eval.occlusion_levels")
    err(["--bayes", b, "--det", d, "--set", 'benchmark.methods=["det","mc-dropout"]'],
        "--dropout", "required", "mc-dropout")
    one_det = make_seeds(tmp_path, "det", 1)  # a one-seed DET run: no ensemble
    err(["--det", str(one_det), "--set", 'benchmark.methods=["ensemble"]'],
        "ensemble", "at least 2")
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    err(["--bayes", b, "--det", d, "--out", str(full)], "--out", "not empty")
    assert (full / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full", "train-det"]  # no new folder


def test_benchmark_section_checked_and_not_part_of_a_run():
    from bac.base import config

    with pytest.raises(ValueError, match="given twice"):
        config.load(None, ['benchmark.methods=["det","det"]'])
    with pytest.raises(ValueError, match="did you mean bayes-sampling"):
        config.load(None, ['benchmark.methods=["bayes-sampler"]'])
    base = config.load(None)
    other = config.load(None, ["benchmark.samples=32", 'benchmark.methods=["ensemble"]'])
    assert other.benchmark.methods == ("ensemble",)
    assert config.config_hash(base) == config.config_hash(other)  # steers no training run
    assert config.config_hash(base) != config.config_hash(config.load(None, ["train.seed=3"]))
