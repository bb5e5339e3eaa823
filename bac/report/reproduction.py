"""The report of a paper reproduction (the ``report`` stage of experiments/reproduce.py): one
folder with everything a reader needs.

``write(out, dest, arms, evals)`` copies the sweeps' results (results.md/csv, episodes.csv,
figures), every seed's metrics.csv and each arm's resolved config, draws the learning curves
(mean and 95% t-interval over seeds of the moving-average reward against env steps, every seed
thin) and writes ``SUMMARY.md`` with the card, the wall time of each stage and the learning
outcome per arm, all read from those files.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np

from bac.report import stats

RESULT_FILES = ("results.md", "results.csv", "episodes.csv", "timing.json", "config.toml")


def read_curves(run: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{seed dir name: (env_steps [U], moving_average_reward [U])} of a (multi-seed) run."""
    out = {}
    for metrics in sorted(run.glob("seed-*/metrics.csv")) or sorted(run.glob("metrics.csv")):
        with open(metrics) as f:
            rows = list(csv.DictReader(f))
        if rows:
            out[metrics.parent.name] = (np.array([float(r["env_steps"]) for r in rows]),
                                        np.array([float(r["moving_average_reward"])
                                                  for r in rows]))
    return out


def curve_band(curves: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, half-width of the 95% t-interval over seeds) on the common steps."""
    n = min(len(s) for s, _ in curves.values())
    steps = next(iter(curves.values()))[0][:n]
    ys = np.stack([y[:n] for _, y in curves.values()])
    band = [stats.mean_ci95_t(ys[:, i]) for i in range(n)]
    return steps, np.array([m for m, _ in band]), np.array([h for _, h in band])


def learning_curves(arm_curves: dict[str, dict], path: Path) -> bool:
    from bac.report import figures

    if not figures.available() or not arm_curves:
        return False
    plt = figures._pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    colours = {"train-bayes": "tab:green", "train-bayes-authors": "tab:blue",
               "train-det": "tab:red", "train-det-literal": "tab:orange"}
    for arm, curves in arm_curves.items():
        c = colours.get(arm, None)
        for steps, y in curves.values():
            ax.plot(steps, y, color=c, linewidth=0.6, alpha=0.35)
        steps, mean, half = curve_band(curves)
        ax.plot(steps, mean, color=c, linewidth=2.2,
                label=f"{arm.removeprefix('train-')} (mean of {len(curves)} seeds)")
        ax.fill_between(steps, mean - half, mean + half, color=c, alpha=0.18)
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel("moving-average episode reward")
    ax.grid(alpha=0.3)
    ax.legend(title="thin: each seed; band: 95% t-interval over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def _progress(out: Path, stage: str) -> dict:
    try:
        return json.loads((out / stage / "progress.json").read_text())
    except (OSError, ValueError):
        return {}


def write(out: Path, dest: Path, arms, evals) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    arm_curves = {}
    for arm in arms:
        run = out / arm
        (dest / "configs").mkdir(exist_ok=True)
        if (run / "config.toml").is_file():
            shutil.copy(run / "config.toml", dest / "configs" / f"{arm}.toml")
        for metrics in sorted(run.glob("seed-*/metrics.csv")):
            target = dest / "metrics" / arm / f"{metrics.parent.name}.csv"
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(metrics, target)
        curves = read_curves(run)
        if curves:
            arm_curves[arm] = curves
    learning_curves(arm_curves, dest / "learning_curves.png")
    for name in evals:
        src = out / "eval" / name
        if not src.is_dir():
            continue
        target = dest / name
        target.mkdir(exist_ok=True)
        for f in src.iterdir():
            if f.name in RESULT_FILES or f.suffix == ".png":
                shutil.copy(f, target / f.name)
    if (out / "card.txt").is_file():
        shutil.copy(out / "card.txt", dest / "card.txt")
    _summary(out, dest, arms, evals, arm_curves)
    names = list(evals)
    main_rows = read_rows(out / "eval" / names[0] / "results.csv") if names else []
    authors_rows = read_rows(out / "eval" / names[1] / "results.csv") if len(names) > 1 else []
    verdict = _verdict_of(out / "eval" / names[0] / "results.md") if names else ""
    lines = ["# Paper-scale reproduction: Bayes vs DET A2C under observation noise", "",
             "Every number below is read from eval-main/results.csv (Bayes, paper loss, and "
             "DET) and eval-authors/results.csv (Bayes, authors' loss); SUMMARY.md has the "
             "stages, card and wall times, learning_curves.png the training curves.", "",
             *answers(main_rows, authors_rows, verdict), ""]
    if len(names) > 2:
        lines += [", ".join(f"{n}/results.md" for n in names[2:]) + ": the same agents under "
                  "other evaluation settings (eval-override: with the authors' test-time "
                  "least-uncertain override, Gaussian levels).", ""]
    (dest / "results.md").write_text("\n".join(lines))
    for name in ("results.csv", "episodes.csv"):
        if names and (out / "eval" / names[0] / name).is_file():
            shutil.copy(out / "eval" / names[0] / name, dest / name)
    return dest


def _summary(out: Path, dest: Path, arms, evals, arm_curves) -> None:
    lines = ["# Reproduction: stages, wall times and learning", ""]
    if (out / "card.txt").is_file():
        lines += ["Card: " + " / ".join((out / "card.txt").read_text().split("\n")).strip(" /"),
                  ""]
    lines += ["| stage | done | device calls | wall time (s) |", "|---|---|---|---|"]
    for stage in (*arms, "eval"):
        p = _progress(out, stage)
        lines.append(f"| {stage} | {p.get('done', False)} | {len(p.get('calls', []))} | "
                     f"{p.get('wall_s_total', 0.0):.0f} |")
    lines += ["", "| arm | seeds | env steps per seed | final moving-average reward "
              "(mean ± 95% t-CI over seeds) |", "|---|---|---|---|"]
    for arm, curves in arm_curves.items():
        steps, mean, half = curve_band(curves)
        lines.append(f"| {arm.removeprefix('train-')} | {len(curves)} | {steps[-1]:.0f} | "
                     f"{mean[-1]:.1f} ± {half[-1]:.1f} |")
    lines += ["", "Learning curves: learning_curves.png. Noise sweeps: "
              + ", ".join(f"{n}/results.md" for n in evals) + "."]
    (dest / "SUMMARY.md").write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------------------------
# results.md of the reproduction: plain answers, each read from the sweeps' results.csv


def read_rows(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def _num(x) -> float | None:
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


def _row(rows, model, perturbation, level) -> dict | None:
    return next((r for r in rows if r["model"] == model and r["perturbation"] == perturbation
                 and abs(float(r["level"]) - level) < 1e-12), None)


def _pm(r: dict | None, key: str, ci: str) -> str:
    if r is None or _num(r.get(key)) is None:
        return "—"
    half = _num(r.get(ci))
    return f"{float(r[key]):.1f}" + (f" ± {half:.1f}" if half is not None else "")


def answers(main_rows: list[dict], authors_rows: list[dict], main_verdict: str) -> list[str]:
    """The reproduction's results.md body: one section per question, numbers from the CSVs."""
    models = {"Bayes (paper loss)": (main_rows, "bayes"), "DET": (main_rows, "det"),
              "Bayes (authors' loss)": (authors_rows, "bayes")}
    const = {name: _row(rows, "constant", "gaussian", 0.0) for name, (rows, _) in models.items()}
    lines = ["## 1. Did each arm learn the task?", "",
             "| arm | clean reward | best constant action | collision rate (clean) | "
             "episode length |", "|---|---|---|---|---|"]
    for name, (rows, model) in models.items():
        r = _row(rows, model, "gaussian", 0.0)
        lines.append(f"| {name} | {_pm(r, 'mean_reward', 'ci95')} | "
                     f"{_pm(const[name], 'mean_reward', 'ci95')} | "
                     f"{_pm(r, 'collision_rate', 'collision_ci95')} | "
                     f"{_pm(r, 'episode_length', 'nan')} |")
    lines += ["", "## 2. Does the Bayesian A2C keep its reward under Gaussian noise while DET "
              "drops?", "", main_verdict, "",
              "| σ (m) | Bayes drop | DET drop | Bayes action change | DET action change | "
              "Bayes AUROC |", "|---|---|---|---|---|---|"]
    sigmas = sorted({float(r["level"]) for r in main_rows if r["perturbation"] == "gaussian"})
    for s in sigmas:
        b, d = _row(main_rows, "bayes", "gaussian", s), _row(main_rows, "det", "gaussian", s)
        lines.append(f"| {s:g} | {_pm(b, 'drop', 'drop_ci95')} | {_pm(d, 'drop', 'drop_ci95')} "
                     f"| {_fmt_rate(b, 'action_change_rate')} | "
                     f"{_fmt_rate(d, 'action_change_rate')} | "
                     f"{_fmt_rate(b, 'noise_detection_auroc')} |")
    for pert in ("fgsm", "pgd"):
        eps = sorted({float(r["level"]) for r in main_rows if r["perturbation"] == pert})
        if not eps:
            continue
        lines += ["", f"{pert.upper()} (ε in normalised units):", "",
                  "| ε | Bayes drop | DET drop |", "|---|---|---|"]
        for e in eps:
            lines.append(f"| {e:g} | {_pm(_row(main_rows, 'bayes', pert, e), 'drop', 'drop_ci95')}"
                         f" | {_pm(_row(main_rows, 'det', pert, e), 'drop', 'drop_ci95')} |")
    lines += ["", "## 3. How large is the uncertainty signal?", "",
              "noise_detection_auroc of the chosen action's predicted variance (0.5 = no "
              "signal), Gaussian levels:", "",
              "| σ (m) | Bayes, paper loss | Bayes, authors' loss |", "|---|---|---|"]
    for s in sigmas:
        p, a = _row(main_rows, "bayes", "gaussian", s), _row(authors_rows, "bayes", "gaussian", s)
        lines.append(f"| {s:g} | {_fmt_rate(p, 'noise_detection_auroc')} | "
                     f"{_fmt_rate(a, 'noise_detection_auroc')} |")
    lines += ["", "## 4. The paper's loss against the authors' loss", "",
              "| σ (m) | paper loss: reward | drop | authors' loss: reward | drop |",
              "|---|---|---|---|---|"]
    for s in sigmas:
        p, a = _row(main_rows, "bayes", "gaussian", s), _row(authors_rows, "bayes", "gaussian", s)
        lines.append(f"| {s:g} | {_pm(p, 'mean_reward', 'ci95')} | {_pm(p, 'drop', 'drop_ci95')}"
                     f" | {_pm(a, 'mean_reward', 'ci95')} | {_pm(a, 'drop', 'drop_ci95')} |")
    return lines


def _fmt_rate(r: dict | None, key: str) -> str:
    v = None if r is None else _num(r.get(key))
    return "—" if v is None else f"{v:.3f}"


def _verdict_of(results_md: Path) -> str:
    """The verdict paragraph results.md opens with (the lines before its first table)."""
    if not results_md.is_file():
        return "(no sweep result)"
    body = []
    for line in results_md.read_text().splitlines()[1:]:
        if line.startswith("|"):
            break
        body.append(line)
    return "\n".join(body).strip()
