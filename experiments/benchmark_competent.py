"""Issue 38: on agents that pass the competence gate, does any use of uncertainty (detection,
the authors' override, a cautious fallback) drive better than plain DET, data augmentation or
an ensemble under a faulty depth sensor? One command runs every stage, each skipped when done:

  python experiments/benchmark_competent.py --out experiments/results/benchmark
  python experiments/benchmark_competent.py --out runs/benchmark-toy --toy   # the rehearsal

1. train: the new arms on the default recipe (experiments/default.toml), 5 seeds each (seeds
   0-4, as cpu-5seeds): ``dropout`` (DET, agent.dropout = 0.1) and ``augmented`` (DET,
   agent.train_noise_sigma_max = 1 m); into --runs (default runs/competent).
2. gate: each new arm's competence gate (eval-noise on clean images only: 20 greedy 500-step
   episodes per seed, as cpu-5seeds' gate.csv) into OUT/gate-<arm>/.
3. main: ``python -m bac benchmark`` over cpu-5seeds' Bayes and DET agents and the new arms,
   every method (det, bayes-moments, bayes-sampling, ensemble, mc-dropout, det-augmented), the
   packaged benchmark.toml's corruptions (Gaussian 1 and 4 m, dropped pixels, range noise, row
   blur, occlusion, FGSM) into OUT/main/.
4. uses: the same benchmark for the methods with an uncertainty, once per rule and quantile:
   the override (eval.uncertainty_override, eval.override_quantile = q) and the cautious
   fallback (eval.fallback_quantile = q), q in 0.5, 0.8, 0.9, 0.95, 0.99, into
   OUT/uses/<rule>-q<q>/.
5. report: OUT/gates.csv (every agent's gate), OUT/uses.csv (per method, rule, q and
   corruption: reward and survival against the same method without a rule) and OUT/uses.md
   (the best q per method and rule).

Every benchmark runs the same episodes (same starts, same noise keys per level), so the rows
are paired by episode across methods and runs. ``--dry-run`` prints the commands.
"""

from __future__ import annotations

import argparse
import csv
import shlex
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bac.side_by_side import Job, run_queue  # noqa: E402  (the repo root on sys.path)

BASE = REPO / "experiments/default.toml"
CPU5 = REPO / "experiments/results/cpu-5seeds"
ARMS = {"dropout": ["agent.kind=det", "agent.dropout=0.1"],
        "augmented": ["agent.kind=det", "agent.train_noise_sigma_max=1.0"]}
FLAG = {"dropout": "--dropout", "augmented": "--augmented"}
METHODS = ("det", "bayes-moments", "bayes-sampling", "ensemble", "mc-dropout", "det-augmented")
UNCERTAIN = ("bayes-moments", "bayes-sampling", "ensemble", "mc-dropout")
QUANTILES = (0.5, 0.8, 0.9, 0.95, 0.99)
RULES = ("override", "fallback")
GATE = ["eval.episodes=20", "eval.max_steps=500", "eval.seeds=5", "eval.gaussian_sigmas=[0.0]",
        "eval.fgsm_epsilons=[]", "eval.pgd_epsilons=[]", "eval.dither=false"]
# The rehearsal: 2 seeds of 2 updates, 2 episodes of 6 steps per level, one level per family.
TOY_TRAIN = ["train.seeds=2", "train.total_env_steps=256", "train.checkpoint_every_updates=2",
             "log.every_updates=1", "log.segment_updates=2"]
TOY_EVAL = ["eval.episodes=2", "eval.seeds=1", "eval.max_steps=6",
            "eval.gaussian_sigmas=[0.0,1.0]", "eval.fgsm_epsilons=[0.05]",
            "eval.dropped_pixels_levels=[0.1]", "eval.range_noise_levels=[0.02]",
            "eval.row_blur_levels=[4.0]", "eval.occlusion_levels=[0.25]",
            "eval.levels_per_batch=1", "benchmark.samples=2", "benchmark.cost_batch=4",
            "benchmark.cost_repeats=2"]
TOY_GATE = ["eval.episodes=2", "eval.max_steps=6", "eval.seeds=1", "eval.gaussian_sigmas=[0.0]",
            "eval.fgsm_epsilons=[]", "eval.pgd_epsilons=[]", "eval.dither=false"]


def _sets(keys) -> list[str]:
    return [a for k in keys for a in ("--set", k)]


def _bac(*args) -> list[str]:
    return [sys.executable, "-m", "bac", *args]


def jobs(out: Path, runs: Path, toy: bool, quantiles, rules, bayes: Path, det: Path):
    """Every stage in order, as run_queue's jobs (each skipped once its marker is written)."""
    train_keys = TOY_TRAIN if toy else []
    eval_keys = TOY_EVAL if toy else []
    out_jobs = []
    for arm, keys in ARMS.items():
        cmd = _bac("train", "--quiet", "--config", str(BASE), "--out", str(runs / f"train-{arm}"),
                   *_sets([*keys, "train.seed=0", "train.seeds=5", "log.mcap=false",
                           *train_keys]))
        out_jobs.append(Job(f"train {arm}", cmd, runs / f"train-{arm}.log",
                            *[runs / f"train-{arm}.done"] * 2))
    for arm in ARMS:
        cmd = _bac("eval-noise", "--quiet", "--det", str(runs / f"train-{arm}"),
                   "--out", str(out / f"gate-{arm}"), *_sets(TOY_GATE if toy else GATE))
        out_jobs.append(Job(f"gate {arm}", cmd, out / f"gate-{arm}.log",
                            *[out / f"gate-{arm}.done"] * 2, alone=True))
    agents = ["--bayes", str(bayes), "--det", str(det),  # --augmented last (uses: not read)
              *[a for arm in ARMS for a in (FLAG[arm], str(runs / f"train-{arm}"))]]
    methods = "benchmark.methods=[" + ",".join(f'"{m}"' for m in METHODS) + "]"
    cmd = _bac("benchmark", "--quiet", *agents, "--out", str(out / "main"),
               *_sets([methods, *eval_keys]))
    out_jobs.append(Job("benchmark main", cmd, out / "main.log", *[out / "main.done"] * 2,
                        alone=True))
    uncertain = "benchmark.methods=[" + ",".join(f'"{m}"' for m in UNCERTAIN) + "]"
    for rule in rules:
        for q in quantiles:
            keys = (["eval.uncertainty_override=true", f"eval.override_quantile={q}"]
                    if rule == "override" else [f"eval.fallback_quantile={q}"])
            name = f"{rule}-q{q:g}"
            cmd = _bac("benchmark", "--quiet", *agents[:-2], "--out", str(out / "uses" / name),
                       *_sets([uncertain, *keys, *eval_keys]))
            out_jobs.append(Job(f"benchmark {name}", cmd, out / "uses" / f"{name}.log",
                                *[out / "uses" / f"{name}.done"] * 2, alone=True))
    return out_jobs


def run_jobs(todo: list[Job], parallel: int) -> int:
    """The stages in order: the trainings ``parallel`` at a time, every later stage alone (it
    needs the ones before it); a done stage is skipped, the first failure stops the queue."""
    return run_queue(todo, parallel, stop_on_failure=True, cwd=REPO,
                     env={"PYTHONUNBUFFERED": "1"}, say=lambda line: print(line, flush=True))


# ------------------------------------------------------------------------------ the report


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _num(x: str) -> float | None:
    return None if x in ("", None) else float(x)


def stated_levels(run: Path) -> dict[str, float]:
    """{corruption: the level benchmark.md states} from a benchmark's config.toml."""
    bench = tomllib.loads((run / "config.toml").read_text())["benchmark"]
    return {k.removesuffix("_level"): float(v) for k, v in bench.items() if k.endswith("_level")}


def uses_rows(out: Path) -> list[dict]:
    """Per method x rule x q x (clean and every stated corruption): reward, survival and the
    rule's firing rate, against the same method without a rule (OUT/main). The difference's
    CI is sqrt(ci_rule^2 + ci_none^2): conservative, the runs being paired by episode."""
    main = _rows(out / "main" / "benchmark.csv")
    stated = stated_levels(out / "main")

    def at(rows, m, corruption):
        level = 0.0 if corruption == "clean" else stated.get(corruption)
        return next((r for r in rows if r["method"] == m and r["corruption"] == corruption
                     and float(r["level"]) == level), None)

    corruptions = ["clean", *[k for k in stated if any(r["corruption"] == k for r in main)]]
    rows = []
    for run in sorted((out / "uses").glob("*-q*/benchmark.csv")):
        rule, _, q = run.parent.name.partition("-q")
        here = _rows(run)
        for m in UNCERTAIN:
            for c in corruptions:
                r, base = at(here, m, c), at(main, m, c)
                if r is None or base is None:
                    continue
                rw, rb = float(r["mean_reward"]), float(base["mean_reward"])
                sw, sb = float(r["survival_rate"]), float(base["survival_rate"])
                rows.append({
                    "method": m, "rule": rule, "quantile": float(q), "corruption": c,
                    "level": float(r["level"]), "mean_reward": rw,
                    "reward_ci95": float(r["reward_ci95"]), "reward_none": rb,
                    "reward_gain": rw - rb,
                    "reward_gain_ci95": (float(r["reward_ci95"]) ** 2
                                         + float(base["reward_ci95"]) ** 2) ** 0.5,
                    "survival_rate": sw, "survival_none": sb, "survival_gain": sw - sb,
                    "rule_rate": _num(r["override_rate"]), "train_seeds": r["train_seeds"]})
    return rows


def best_q(rows: list[dict]) -> list[dict]:
    """Per method and rule: the q of the highest mean reward over the clean row and every
    stated corruption (chosen on the same episodes it is reported on: optimistic)."""
    out = []
    for m in UNCERTAIN:
        for rule in RULES:
            mine = [r for r in rows if r["method"] == m and r["rule"] == rule]
            if not mine:
                continue
            qs = sorted({r["quantile"] for r in mine})

            def score(q, mine=mine):
                return sum(r["mean_reward"] for r in mine if r["quantile"] == q) / sum(
                    1 for r in mine if r["quantile"] == q)

            q = max(qs, key=score)
            out += [r for r in mine if r["quantile"] == q]
    return out


def gate_rows(out: Path, bayes: Path, det: Path) -> list[dict]:
    """Every agent's gate row: cpu-5seeds' gate.csv (its Bayes and DET runs) and each new
    arm's, tagged with the arm."""
    rows = []
    old = bayes.parent / "gate.csv"
    if old.is_file():
        rows += [{"arm": r["model"], **r} for r in _rows(old)]
    for arm in ARMS:
        path = out / f"gate-{arm}" / "gate.csv"
        if path.is_file():
            rows += [{"arm": arm, **r} for r in _rows(path)]
    return rows


def _write_csv(rows: list[dict], path: Path) -> None:
    if not rows:
        return
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def report(out: Path, bayes: Path, det: Path) -> list[Path]:
    written = []
    gates = gate_rows(out, bayes, det)
    if gates:
        _write_csv(gates, out / "gates.csv")
        written.append(out / "gates.csv")
    if not (out / "main" / "benchmark.csv").is_file():
        return written
    rows = uses_rows(out)
    if not rows:
        return written
    _write_csv(rows, out / "uses.csv")
    best = best_q(rows)
    lines = ["# Uses of uncertainty: the override and the fallback at each method's best q", "",
             "| method | rule | q | corruption | reward | Δ reward vs no rule | survival | "
             "Δ survival | rule fires (share of steps) |", "|" + "---|" * 9]
    for r in best:
        rate = "—" if r["rule_rate"] is None else f"{r['rule_rate']:.3f}"
        lines.append(f"| {r['method']} | {r['rule']} | {r['quantile']:g} | {r['corruption']} | "
                     f"{r['mean_reward']:.1f} ± {r['reward_ci95']:.1f} | "
                     f"{r['reward_gain']:+.1f} ± {r['reward_gain_ci95']:.1f} | "
                     f"{r['survival_rate']:.2f} | {r['survival_gain']:+.2f} | {rate} |")
    lines += ["", "Best q: per method and rule, the q with the highest mean reward over the "
              "clean row and every stated corruption; it is chosen on the episodes it is "
              "reported on, so its gain is optimistic. Δ: against the same method without a "
              "rule (main/benchmark.csv), ± sqrt(ci_rule² + ci_none²) (conservative: the runs "
              "share their episodes). Every q's rows are in uses.csv.", ""]
    (out / "uses.md").write_text("\n".join(lines))
    return [*written, out / "uses.csv", out / "uses.md"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="results folder (benchmarks, "
                   "gates, uses.csv / uses.md)")
    p.add_argument("--runs", type=Path, default=None, help="where the new arms train "
                   "(default runs/competent; --toy: OUT/runs)")
    p.add_argument("--bayes", type=Path, default=CPU5 / "train-bayes")
    p.add_argument("--det", type=Path, default=CPU5 / "train-det")
    p.add_argument("--toy", action="store_true", help="the rehearsal: 2 seeds x 2 updates, "
                   "2 episodes of 6 steps, q = 0.9 only")
    p.add_argument("--quantiles", default=None, help="comma-separated q (default "
                   f"{','.join(map(str, QUANTILES))})")
    p.add_argument("--rules", default=",".join(RULES), help="comma-separated: override,fallback")
    p.add_argument("--parallel", type=int, default=2, help="trainings at a time")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    p.add_argument("--report-only", action="store_true", help="only stage 5")
    args = p.parse_args(argv)
    try:
        quantiles = tuple(float(q) for q in (args.quantiles.split(",") if args.quantiles
                                             else (["0.9"] if args.toy else QUANTILES)))
    except ValueError:
        p.error(f"--quantiles: expected comma-separated numbers, got {args.quantiles!r}")
    if not all(0.0 < q <= 1.0 for q in quantiles):
        p.error(f"--quantiles: each q must be in (0, 1], got {quantiles}")
    rules = tuple(args.rules.split(","))
    if not set(rules) <= set(RULES):
        p.error(f"--rules: expected a subset of {','.join(RULES)}, got {args.rules!r}")
    if args.parallel < 1:
        p.error("--parallel: must be >= 1")
    for flag, path in (("--bayes", args.bayes), ("--det", args.det)):
        if not path.is_dir():
            p.error(f"{flag}: {path} is not a run directory")
    runs = args.runs or (args.out / "runs" if args.toy else REPO / "runs/competent")
    todo = jobs(args.out, runs, args.toy, quantiles, rules, args.bayes, args.det)
    if args.dry_run:
        for job in todo:
            print(f"# {job.name}{' (done)' if job.marker.exists() else ''}\n"
                  f"{shlex.join(job.cmd)}")
        return 0
    if not args.report_only:
        args.out.mkdir(parents=True, exist_ok=True)
        rc = run_jobs(todo, args.parallel)
        if rc:
            return rc
    for path in report(args.out, args.bayes, args.det):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
