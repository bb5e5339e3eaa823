"""The benchmark's tables and figures: benchmark.csv, benchmark.md and one drop-vs-level figure
per perturbation, from the sweep's LevelResults of every method (host-side numpy).

Every number comes from the evaluation's own statistics: reward drops and their CIs and the
paired noise-detection AUROC from ``bac.report.verdict.summarise`` (the same code as eval-noise's
results.csv), the survival change with the same rule for its CI: a t interval over training
seeds when a method has several, else over the paired evaluation episodes (normal
approximation), named in the ``ci_over`` column.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bac.eval.levels import LevelResult
from bac.eval.settings import LEVEL_UNITS
from bac.report import stats
from bac.report.verdict import fmt, fmt_level, summarise

# The table's perturbations, in order ("clean" is gaussian at level 0).
KINDS = ("gaussian", "dropped_pixels", "range_noise", "row_blur", "occlusion", "fgsm", "pgd")
CSV_COLUMNS = ("method", "corruption", "level", "level_space", "train_seeds", "episodes",
               "mean_reward", "reward_ci95", "drop", "drop_ci95", "ci_over", "survival_rate",
               "survival_change", "survival_change_ci95", "noise_detection_auroc",
               "action_change_rate", "override_rate", "cost_per_obs_s", "cost_vs_det")
# Methods whose covariance is zero (no uncertainty of their own): no detection AUROC.
NO_UNCERTAINTY = ("det", "det-augmented")


def _survival_change(runs: Sequence[LevelResult], clean: dict) -> tuple[float, float]:
    """(mean, ci95) of perturbed minus clean survival (no collision): per training seed, t CI
    over seeds with >= 2 of them; with one, per paired episode (normal approximation)."""
    diffs = [(~r.collided).astype(np.float64) - ~clean[r.train_seed].collided for r in runs]
    if len(runs) >= 2:
        return stats.mean_ci95_t(np.array([d.mean() for d in diffs]))
    return stats.mean_ci95(diffs[0])


def _ci_over(n_seeds: int, episodes: int) -> str:
    if n_seeds >= 2:
        return f"training seeds (t, n = {n_seeds})"
    return f"episodes (normal, paired, n = {episodes})"


def benchmark_rows(results: Sequence[LevelResult], methods: Sequence[str],
                   cost: dict[str, dict] | None = None) -> list[dict]:
    """One row per method x corruption x level (CSV_COLUMNS), in method and KINDS order;
    the clean level is corruption "clean". cost: {method: {"per_obs_s", "vs_det"}}."""
    summary = {(r["model"], r["perturbation"], r["level"]): r for r in summarise(results)}
    by_run: dict[tuple, list[LevelResult]] = {}
    for r in results:
        by_run.setdefault((r.model, r.perturbation, r.level), []).append(r)
    rows = []
    for method in methods:
        clean = {r.train_seed: r for r in results if r.model == method
                 and r.perturbation == "gaussian" and r.level == 0.0}
        keys = sorted((k for k in summary if k[0] == method and k[1] in KINDS),
                      key=lambda k: (KINDS.index(k[1]) if k[1:] != ("gaussian", 0.0) else -1,
                                     k[2]))
        for key in keys:
            s, runs = summary[key], by_run[key]
            is_clean = key[1:] == ("gaussian", 0.0)
            change, change_ci = (0.0, 0.0) if is_clean else _survival_change(runs, clean)
            c = (cost or {}).get(method, {})
            rows.append({
                "method": method, "corruption": "clean" if is_clean else key[1],
                "level": key[2], "level_space": s["level_space"],
                "train_seeds": s["train_seeds"], "episodes": s["episodes"],
                "mean_reward": s["mean_reward"], "reward_ci95": s["ci95"],
                "drop": s["drop"], "drop_ci95": s["drop_ci95"],
                "ci_over": _ci_over(s["train_seeds"], s["episodes"]),
                "survival_rate": s["survival_rate"], "survival_change": change,
                "survival_change_ci95": change_ci,
                # a clean image against itself: no detection to measure
                "noise_detection_auroc": (None if is_clean or method in NO_UNCERTAINTY
                                          else s["noise_detection_auroc"]),
                "action_change_rate": s["action_change_rate"],
                # the share of steps at which the action rule (override / fallback) fired
                "override_rate": s["override_rate"],
                "cost_per_obs_s": c.get("per_obs_s"), "cost_vs_det": c.get("vs_det"),
            })
    return rows


def write_csv(rows: Sequence[dict], path: Path) -> None:
    """benchmark.csv (CSV_COLUMNS; empty cells where a number does not exist: DET's AUROC)."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        w.writeheader()
        for row in rows:
            w.writerow({k: "" if row[k] is None else row[k] for k in CSV_COLUMNS})


def _pm(x, ci) -> str:
    return "—" if x is None else f"{fmt(x)} ± {fmt(ci)}"


def _at(rows, method, kind, level):
    return next((r for r in rows if (r["method"], r["corruption"], r["level"])
                 == (method, kind, level)), None)


def winners(rows: Sequence[dict], stated: dict[str, float],
            methods: Sequence[str]) -> list[str]:
    """Per perturbation at its stated level, computed from the rows: the method with the
    smallest reward drop and the one with the highest paired AUROC, each with the methods
    whose 95% intervals (drop) overlap the best one's."""
    lines = []
    for kind, level in stated.items():
        here = [r for m in methods if (r := _at(rows, m, kind, level)) is not None]
        if not here:
            continue
        best = min(here, key=lambda r: r["drop"])
        tied = [r["method"] for r in here if r is not best
                and r["drop"] - r["drop_ci95"] <= best["drop"] + best["drop_ci95"]]
        text = (f"- {kind} {fmt_level(level)} {LEVEL_UNITS.get(best['level_space'], '')}: "
                f"smallest drop {best['method']} ({_pm(best['drop'], best['drop_ci95'])}"
                + (f"; intervals overlap {', '.join(tied)}" if tied else
                   "; no other method's interval overlaps") + ")")
        scored = [r for r in here if r["noise_detection_auroc"] is not None]
        if scored:
            top = max(scored, key=lambda r: r["noise_detection_auroc"])
            text += (f"; highest AUROC {top['method']} ({fmt(top['noise_detection_auroc'])}; "
                     + ", ".join(f"{r['method']} {fmt(r['noise_detection_auroc'])}"
                                 for r in scored if r is not top) + ")")
        lines.append(text.rstrip("; ") if not scored else text)
    return lines


def write_markdown(rows: Sequence[dict], stated: dict[str, float], methods: Sequence[str],
                   path: Path, notes: Sequence[str] = ()) -> list[str]:
    """benchmark.md: one row per method, a column group (drop ± CI, survival change, AUROC)
    per perturbation at its stated level, the cost column; then the computed winners.
    Returns the winner lines."""
    kinds = [k for k in stated if any(r["corruption"] == k for r in rows)]
    head = ["method", "clean reward"]
    for k in kinds:
        unit = next(r["level_space"] for r in rows if r["corruption"] == k)
        label = f"{k} {fmt_level(stated[k])} {LEVEL_UNITS.get(unit, unit)}"
        head += [f"{label}: drop", "Δ survival", "AUROC"]
    head += ["cost × DET", "CI over"]
    lines = ["# Uncertainty methods under depth-sensor corruptions", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in methods:
        clean = _at(rows, m, "clean", 0.0)
        if clean is None:
            continue
        cells = [m, _pm(clean["mean_reward"], clean["reward_ci95"])]
        for k in kinds:
            r = _at(rows, m, k, stated[k])
            cells += (["—"] * 3 if r is None else
                      [_pm(r["drop"], r["drop_ci95"]),
                       _pm(r["survival_change"], r["survival_change_ci95"]),
                       "—" if r["noise_detection_auroc"] is None
                       else fmt(r["noise_detection_auroc"])])
        cost = clean["cost_vs_det"]
        cells += ["—" if cost is None else f"{cost:.2f}", clean["ci_over"]]
        lines.append("| " + " | ".join(cells) + " |")
    won = winners(rows, {k: stated[k] for k in kinds}, methods)
    lines += ["", "## Per perturbation (computed from the table)", "", *won, "",
              "drop: clean minus perturbed mean episode reward (positive = lost reward), "
              "paired by episode (every method runs the same episodes: same starts and, per "
              "level, the same noise keys), ± the 95% CI named in 'CI over'. Δ survival: "
              "perturbed minus clean share of episodes without a collision. AUROC: paired "
              "noise-detection AUROC of the chosen action's predicted variance, each state's "
              "perturbed image against its clean image (0.5 = no detection; — for DET and "
              "det-augmented, which predict no variance). cost × DET: median time of one "
              "compiled forward pass of the method over that of DET, same batch, measured "
              "side by side in this run.",
              *[ln for n in notes for ln in ("", n)], ""]
    path.write_text("\n".join(lines))
    return won


def write_figures(rows: Sequence[dict], methods: Sequence[str], out: Path) -> list[Path]:
    """drop_<kind>.png per perturbation: reward drop (± its CI) against level, one line per
    method (the clean level is drop 0). Nothing when matplotlib is missing."""
    from bac.report import figures

    if not figures.available():
        return []
    paths = []
    for kind in KINDS:
        if not any(r["corruption"] == kind for r in rows):
            continue
        path = out / f"drop_{kind}.png"
        figures.drop_vs_level(rows, kind, methods, path)
        paths.append(path)
    return paths
