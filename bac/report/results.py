"""Report writers of the evaluation: results CSV, per-episode CSV, gate CSV, results.md and the
figures (``bac.report.figures``); the eval MCAP is ``bac.report.replay`` (``write_mcap`` and
``EVAL_TOPICS`` are importable from here too, with the other writers)."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bac.eval.levels import LevelResult
from bac.eval.settings import (
    CORRUPTION_UNITS,
    MAP_COLUMNS,
    MODELS,
    EvalSettings,
)
from bac.report.columns import CSV_COLUMNS
from bac.report.gate import part_lines, too_few
from bac.report.replay import EVAL_TOPICS, write_mcap  # noqa: F401  (the writers in one place)
from bac.report.stats import mean_ci95_t
from bac.report.verdict import ALPHA, Check, fmt, fmt_level, fmt_p, summarise, verdict


def _cell(x: float | None) -> float | str:
    """A CSV cell: the number, or empty where the metric does not exist (no map)."""
    return "" if x is None else x


def write_csv(rows: Sequence[dict], path: Path) -> None:
    """results.csv with CSV_COLUMNS (floats in repr precision; inf SNR written as 'inf'; the
    map columns empty when the env has no map)."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        w.writeheader()
        for row in rows:
            w.writerow({k: _cell(row[k]) for k in CSV_COLUMNS})


def write_episodes_csv(results: Sequence[LevelResult], path: Path) -> None:
    """episodes.csv: one row per scored episode (for re-analysis); map columns empty without
    a map."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "perturbation", "level", "level_space", "train_seed", "seed_index",
                    "episode", "episode_return", "length", "collided", "truncated",
                    *MAP_COLUMNS])
        for r in results:
            maps = [getattr(r, c) for c in MAP_COLUMNS]
            for j in range(r.episode_return.size):
                w.writerow([r.model, r.perturbation, r.level, r.level_space, r.train_seed,
                            int(r.seed_index[j]), j,
                            float(r.episode_return[j]), int(r.length[j]), int(r.collided[j]),
                            int(r.truncated[j]), *("" if m is None else float(m[j]) for m in maps)])


GATE_COLUMNS = ("model", "train_seed", "reward", "survival", "forward_clone_rate",
                "image_swap_change", "max_action_share", "action_share_0", "action_share_1",
                "action_share_2", "sampled_reward", "sampled_survival", "swap_states")


def write_gate_csv(gate_rows: Sequence[dict], path: Path) -> None:
    """gate.csv: the competence gate's columns, one row per model and training seed."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=GATE_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in gate_rows:
            w.writerow({k: r.get(k, "") for k in GATE_COLUMNS})


def _gate_lines(gate_rows: Sequence[dict], checks: Sequence[Check],
                few: str | None = None) -> list[str]:
    """results.md's competence-gate section: one row per model and training seed, the mean ±
    t-CI over seeds per model, then each part (``gate.PARTS``) with every agent's outcome."""
    if not gate_rows and not checks:
        return []
    cols = ("reward", "survival", "forward_clone_rate", "image_swap_change", "max_action_share",
            "sampled_reward", "sampled_survival")
    lines = ["## Competence gate (clean images; greedy unless named sampled)", ""]
    if gate_rows:
        lines += ["| model | seed | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
        lines += [f"| {r['model']} | {r['train_seed']} | "
                  + " | ".join(fmt(r[c]) for c in cols) + " |" for r in gate_rows]
    for m in MODELS:
        mine = [r for r in gate_rows if r["model"] == m]
        if len(mine) >= 2:
            cells = []
            for c in cols:
                mean, ci = mean_ci95_t(np.asarray([r[c] for r in mine], np.float64))
                cells.append(f"{fmt(mean)} ± {fmt(ci)}")
            lines.append(f"| {m} | mean ± t-CI | " + " | ".join(cells) + " |")
    if few is not None:
        lines += [*([""] if lines[-1] else []),
                  f"{few[0].upper()}{few[1:]}: the parts below are shown, not judged."]
    return [*lines, *([""] if lines[-1] else []), *part_lines(checks), ""]


SUMMARY_COLUMNS = ("model", "perturbation", "level", "mean_reward", "drop", "survival_rate",
                   "action_change_rate", "noise_detection_auroc")


def _summary_lines(rows: Sequence[dict]) -> list[str]:
    """The short table: reward, drop, survival, action change and detection AUROC per model
    and level (the controls and the full table follow)."""
    def cell(r, c):
        if c in ("mean_reward", "drop", "survival_rate"):
            ci = r.get({"mean_reward": "ci95", "drop": "drop_ci95",
                        "survival_rate": "survival_ci95"}[c])
            return f"{fmt(r[c])} ± {fmt(ci)}"
        return _md_cell(r[c])
    lines = ["## Summary", "", "| " + " | ".join(SUMMARY_COLUMNS) + " |",
             "|" + "---|" * len(SUMMARY_COLUMNS)]
    lines += ["| " + " | ".join(cell(r, c) for c in SUMMARY_COLUMNS) + " |"
              for r in rows if r["perturbation"] != "dither"]
    return [*lines, ""]


def _control_lines(rows: Sequence[dict]) -> list[str]:
    """The controls: the forward-action share per Gaussian level (the turning bias) and the
    random-dither control beside the Gaussian level it mirrors."""
    by = {(r["model"], r["perturbation"], r["level"]): r for r in rows}
    gauss = [r for r in rows if r["perturbation"] == "gaussian" and r["model"] in MODELS]
    if not gauss:
        return []
    lines = ["## Controls", "",
             "forward_share: share of steps on action 0 (forward). dither: clean images with "
             "the greedy action replaced by a random other action at the rate the Gaussian "
             "level changed it (dither_rate); a reward change that the dither reproduces is no "
             "robustness effect.", "",
             "| model | σ | forward_share | gaussian drop | gaussian survival McNemar p | "
             "dither_rate | dither drop | dither survival McNemar p |",
             "|---|---|---|---|---|---|---|---|"]
    for r in gauss:
        d = by.get((r["model"], "dither", r["level"]))
        dcells = (["—"] * 3 if d is None else
                  [fmt(d["dither_rate"]), f"{fmt(d['drop'])} ± {fmt(d['drop_ci95'])}",
                   _md_cell(d["survival_mcnemar_p"])])
        lines.append(f"| {r['model']} | {fmt_level(r['level'])} | {_md_cell(r['forward_share'])}"
                     f" | {fmt(r['drop'])} ± {fmt(r['drop_ci95'])} | "
                     f"{_md_cell(r['survival_mcnemar_p'])} | " + " | ".join(dcells) + " |")
    return [*lines, ""]


MD_COLUMNS = ("model", "perturbation", "level", "level_space", "mean_reward", "ci95",
              "episode_ci95", "drop", "drop_ci95", "collision_rate", "episode_length",
              "truncated_rate", "snr_db", "action_variance", "action_variance_median",
              "action_variance_p90", "clean_variance_median", "override_rate",
              "action_change_rate", "prob_shift",
              "noise_detection_auroc", "noise_detection_auroc_pooled", "entropy_detection_auroc",
              "survival_rate", "survival_mcnemar_p", "forward_share", "forward_clone_rate",
              "dither_rate", *MAP_COLUMNS)


def _md_cell(x: Any) -> str:
    return x if isinstance(x, str) else "—" if x is None else fmt(x)


_MOMENTS_TEXT = {
    "mean_field": "mean-field softmax moments of the propagated logits (each variance "
                  "≤ p̄(1 − p̄) ≤ 0.25)",
    "mc": "Monte Carlo over {n} posterior weight samples per step (batch norm frozen at the "
          "mean pass)",
    "taylor": "the first-order (Taylor) softmax moments (unbounded: not a probability's "
              "variance)",
}


def _moments_sentence(settings) -> str:
    """Which moments every uncertainty number (action_variance*, AUROCs, override) used."""
    text = _MOMENTS_TEXT[settings.uncertainty_moments].format(n=settings.mc_samples)
    noise = (" The Gaussian levels' noise variance (σ / max_depth)² was given to the actor as "
             "a known input variance (eval.propagate_noise)." if settings.propagate_noise
             else "")
    return (f"Uncertainty moments (eval.uncertainty_moments = "
            f"{settings.uncertainty_moments}): {text}; the actions use the actor's own mean "
            f"probabilities.{noise}")


def _corruption_sentence(rows: Sequence[dict]) -> str:
    """How the depth-sensor corruption rows were made (empty when there are none)."""
    if not any(r["perturbation"] in CORRUPTION_UNITS for r in rows):
        return ""
    return (" Depth-sensor corruptions (bac.eval.corrupt, on the [0, 1] image, clipped): "
            "dropped_pixels: that fraction of pixels reads 0 or max range (half each); "
            "range_noise: N(0, (k·d²)²) metres at depth d, level = k in 1/m; row_blur: causal "
            "box mean of that many pixels along each row; occlusion: a centred square whose "
            "side is that fraction of the image width reads 0.")


def write_markdown(
    rows: Sequence[dict], comparisons: Sequence[dict], settings: EvalSettings, path: Path,
    checks: Sequence[Check] | None = None, notes: Sequence[str] = (),
    gate_rows: Sequence[dict] = (),
) -> str:
    """results.md: one line, the verdict (``verdict``); the competence gate's table and parts;
    the tables, the model comparison and how the numbers were made. Returns the verdict."""
    override = (", with the authors' least-uncertain override (eval.uncertainty_override)"
                if settings.uncertainty_override else ", no override")
    few = too_few(settings.episodes, settings.max_steps) if checks is not None else None
    sentence = verdict(rows, comparisons, checks, few)
    cols = MD_COLUMNS
    lines = ["# Bayes vs DET under observation noise", "", f"**Verdict:** {sentence}", "",
             *_gate_lines(gate_rows, [c for c in checks or ()], few),
             *_summary_lines(rows), *_control_lines(rows), "## Full table", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_md_cell(r[c]) for c in cols) + " |" for r in rows]
    if comparisons:
        lines += ["", "Bayes drop minus DET drop (negative: Bayes lost less); significant = "
                  f"rejected by Holm's correction across all {len(comparisons)} levels at "
                  f"family-wise {ALPHA}:", "",
                  "| perturbation | level | level_space | diff | ci95 | p_value | test | "
                  "significant | survival_drop_diff | survival p (Welch over seeds) |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {c['perturbation']} | {fmt_level(c['level'])} | "
                  f"{settings.level_space(c['perturbation'])} | {fmt(c['diff'])} | "
                  f"{fmt(c['ci95'])} | {fmt_p(c['p_value'])} | {c['test']} | "
                  f"{'yes' if c['significant'] else 'no'} | "
                  f"{_md_cell(c.get('survival_drop_diff'))} | "
                  f"{'—' if c.get('survival_p_value') is None else fmt_p(c['survival_p_value'])}"
                  " |" for c in comparisons]
    seeds = ", ".join(str(s) for s in settings.seeds)
    n_train = max((r["train_seeds"] for r in rows if r["model"] in MODELS), default=1)
    if n_train > 1:
        unit = (f"The training seed is the unit: each model's {n_train} training seeds give one "
                "data point each (its mean over the episodes); ci95 and drop_ci95 are 95% "
                "t-distribution intervals over training seeds (t quantile computed "
                "numerically from the regularised incomplete beta); episode_ci95 is the "
                "secondary CI over all pooled episodes (normal approximation).")
    else:
        unit = ("Only one training seed per model: training variance is NOT covered; ci95 "
                "and drop_ci95 are over episodes (1.96·std/√n, normal approximation) and "
                "say nothing about how another training run would do.")
    if settings.noise_space == "metres":
        noise = ("Gaussian σ is in metres (level_space = metres): N(0, σ²) added to the raw "
                 "depth image, which then goes through the env's own normalisation "
                 "(depth / 8 m) with no clipping, as the authors did")
    else:
        noise = ("Gaussian σ is in normalised units (level_space = normalised): N(0, σ²) "
                 "added to depth / 8 m, " + ("then clipped to [0, 1]" if settings.clip
                                              else "unclipped"))
    lines += [
        "",
        unit,
        "",
        f"{settings.episodes} episodes per level and training seed over evaluation seeds "
        f"{seeds} (first episode of each env only, at most {settings.max_steps} steps; starts "
        f"drawn from an evaluation spawn table whose key differs from training's). {noise}. "
        f"FGSM / PGD ε are in normalised units (L-inf on the [0, 1] observation, projected to "
        f"[0, 1]; ε = 0.1 is 0.8 m of depth). SNR (dB) uses the applied perturbation, in "
        f"normalised units. Attacks maximise the actor's loss `{settings.attack_loss}` for "
        f"the action it selects on the clean image (white-box, through the full forward "
        f"pass); PGD: {settings.pgd_steps} steps of {settings.pgd_step_size}·ε"
        f"{', random start' if settings.pgd_random_start else ''}. Batch-norm statistics: "
        f"{settings.batch_stats}. Action: greedy{override}. {_moments_sentence(settings)}"
        + _corruption_sentence(rows),
        "",
        "survival_rate: share of episodes with no collision within the step cap (an "
        "episode either crashes or survives, so a reward drop is mostly a survival change). "
        "survival_mcnemar_p: two-sided exact McNemar test of the paired crash/survive "
        "outcomes, clean vs this level, over the same episodes of every training seed. "
        "Bayes vs DET: reward drops by the test named in the comparison table (Welch t over "
        "training seeds when each model has several), survival drops by Welch t over seeds. "
        "Each level draws its own noise (same episodes and starts, independent draws), so the "
        "levels are separate events. forward_share / forward_clone_rate: share of steps on "
        "action 0 / of episodes that only drove forward (their trajectory is the "
        "always-forward one).",
        "",
        "action_change_rate: fraction of scored steps whose greedy action (argmax of the mean "
        "probabilities) on the perturbed image differs from that on the clean image of the "
        "same state, both computed in the same step. prob_shift: mean total-variation distance "
        "between the clean and perturbed action probabilities. noise_detection_auroc: paired "
        "AUROC of the chosen action's predicted variance, each state against itself: "
        "P(perturbed > clean) + P(tie)/2 over the scored steps of a level (mean over training "
        "seeds; — for DET and constant, which predict no variance; 0.5 = no detection). "
        "noise_detection_auroc_pooled: the unpaired AUROC of all perturbed vs all clean steps "
        "(the spread between states enters it). entropy_detection_auroc / _pooled: the same "
        "for the entropy of the mean action probabilities (every model has one). "
        "action_variance_median / _p90: quantiles of the chosen action's per-step variance; "
        "clean_variance_median: the median clean-image variance of the same states (those "
        "this level's episodes visited). "
        "constant: the best single fixed action on clean images in the same episodes. "
        "truncated_rate counts the env's own max_steps truncations and the evaluator's cap. "
        "explored_fraction and map_accuracy: the env map's values at the end of each "
        "episode, mean over episodes (— when the env keeps no map).",
        *[ln for n in notes for ln in ("", n)],
        "",
    ]
    path.write_text("\n".join(lines))
    return sentence


def _nearest(levels: Sequence[float], want: float) -> float:
    return min(levels, key=lambda lv: abs(lv - want))


def write_figures(
    rows: Sequence[dict], results: Sequence[LevelResult], settings: EvalSettings, out_dir: Path
) -> list[Path]:
    """Fig. 3 (moving average, cumulative), robustness_vs_level, uncertainty_vs_level PNGs.

    Fig. 3's noisy curves use the Gaussian level nearest eval.fig3_sigma; each (training seed,
    evaluation seed) pair is its own run of episodes (never chained). With several training
    seeds the level figures draw each seed's summary thinly. Returns the paths written (none
    when matplotlib, the 'plot' extra, is missing; a level figure without data is skipped).
    """
    from bac.report import figures

    if not figures.available():
        return []
    gauss = [r for r in results if r.perturbation == "gaussian"]
    sigma = _nearest(sorted({r.level for r in gauss if r.level > 0} or {0.0}), settings.fig3_sigma)
    curves: dict[tuple[str, str], list[np.ndarray]] = {}
    for r in gauss:
        cond = "clean" if r.level == 0.0 else "noisy" if r.level == sigma else None
        if cond is None:
            continue
        for s in np.unique(r.seed_index):
            curves.setdefault((r.model, cond), []).append(r.episode_return[r.seed_index == s])
    seeds = sorted({r.train_seed for r in results})
    seed_rows = None
    if len(seeds) > 1:
        seed_rows = [{**row, "train_seed": s} for s in seeds
                     for row in summarise([r for r in results if r.train_seed == s])]
    space = gauss[0].level_space if gauss else "normalised"
    unit = " m" if space == "metres" else " (normalised)"
    paths = [out_dir / n for n in ("fig3_moving_average.png", "fig3_cumulative.png")]
    figures.fig3(curves, f"σ = {sigma:g}{unit}", paths[0], paths[1], settings.ma_window)
    for name, draw in (("robustness_vs_level.png", figures.robustness_vs_level),
                       ("uncertainty_vs_level.png", figures.uncertainty_vs_level)):
        if draw(rows, out_dir / name, seed_rows):
            paths.append(out_dir / name)
    return paths
