"""Figures of the noise evaluation (matplotlib, optional extra 'plot'; imported lazily).

Colours follow the paper's Fig. 3: Bayes green, DET red; dashed = clean, solid = perturbed.
All functions take host-side numbers (numpy arrays / the summary rows of bac.report.verdict)
and write one PNG each. Conventions, so that a reader can read them:

- every panel has a legend and axes with units (σ in metres on the raw depth or normalised, as
  the rows' ``level_space`` says; ε always normalised);
- levels that span decades get a symlog x axis (linear around 0, so σ = 0 stays on it);
- the models' points at one level are dodged sideways so their error bars do not overlap;
- rates (collision rate) get Wilson intervals when their CI is over episodes, else the t CI
  clipped to [0, 1];
- with several training seeds each seed is a thin line and the mean with its CI is bold;
- a panel with no data for any model is left out, and a model without a predictive variance
  (DET) is not drawn in the variance panels (its zeros are not measurements).
"""

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bac.report import stats

COLOURS = {"bayes": "tab:green", "det": "tab:red"}
WIDTHS = {"bayes": 2.2, "det": 2.2}
MARKERS = {"bayes": "o", "det": "s"}
LABELS = {"bayes": "Bayes", "det": "DET"}
PERTURBATION_TITLES = {"gaussian": "Gaussian noise", "fgsm": "FGSM attack", "pgd": "PGD attack",
                       "dropped_pixels": "Dropped pixels", "range_noise": "Range noise (σ = k·d²)",
                       "row_blur": "Row blur", "occlusion": "Occlusion (lens smudge)"}
# x-axis labels of the depth-sensor corruptions (bac.eval.corrupt), with their units.
CORRUPTION_LABELS = {"dropped_pixels": "dropped fraction of pixels (read 0 or max range)",
                     "range_noise": "k (1/m): σ = k·d² metres at depth d",
                     "row_blur": "blur length along rows (pixels)",
                     "occlusion": "occluded patch side (fraction of image width)"}
# Models whose action distribution has no variance: left out of the variance panels.
NO_VARIANCE = ("det",)
DODGE = 0.035  # sideways offset per model, in decades (symlog) or fractions of the x range
Z95 = 1.959963984540054


def _pyplot():
    """matplotlib.pyplot with the non-interactive Agg backend (works headless)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def available() -> bool:
    """Whether matplotlib is installed (the 'plot' extra)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def wilson(successes: np.ndarray, n: np.ndarray, z: float = Z95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval (lower, upper) of a binomial rate successes / n (arrays alike);
    always inside [0, 1], also at 0 and n successes."""
    k = np.asarray(successes, np.float64)
    n = np.maximum(np.asarray(n, np.float64), 1.0)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


def level_label(perturbation: str, level_space: str) -> str:
    """x-axis label with units: σ in metres on the raw depth or normalised, ε normalised,
    the corruptions' own units (CORRUPTION_LABELS)."""
    if perturbation in CORRUPTION_LABELS:
        return CORRUPTION_LABELS[perturbation]
    if perturbation == "gaussian":
        return ("noise σ (m, added to the raw depth)" if level_space == "metres"
                else "noise σ (normalised depth, 1 = max_depth)")
    return "attack budget ε (normalised depth, L∞)"


def spans_decades(levels: np.ndarray) -> bool:
    """Whether the positive levels span more than one decade (then the axis is symlog)."""
    pos = np.asarray(levels, np.float64)
    pos = pos[pos > 0]
    return pos.size >= 2 and pos.max() / pos.min() > 10.0


def dodge(x: np.ndarray, k: int, n: int, log: bool, span: float) -> np.ndarray:
    """x positions of model k of n side by side: multiplicative in decades on a log axis
    (additive around 0, inside symlog's linear part), additive fractions of span otherwise."""
    x = np.asarray(x, np.float64)
    shift = (k - (n - 1) / 2) * DODGE
    if not log:
        return x + shift * span
    pos = x[x > 0]
    linthresh = pos.min() if pos.size else 1.0
    return np.where(x > 0, x * 10.0 ** shift, x + shift * 10 * linthresh)


def _finite(v) -> bool:
    return v is not None and v != "" and np.isfinite(float(v))


def fig3(
    curves: dict[tuple[str, str], Sequence[np.ndarray] | np.ndarray],
    noisy_label: str,
    path_ma: Path,
    path_cum: Path,
    window: int,
) -> None:
    """Paper-style Fig. 3, one panel per model: moving-average and cumulative episode reward
    vs episode, clean (dashed) and perturbed (solid).

    curves maps (model, "clean" | "noisy") -> episode rewards: one array [E] or a list of
    arrays, one per run (training seed x evaluation seed), each in its own episode order. Runs
    are never chained: each is a thin line from episode 1, the mean over runs is bold with a
    95% band (normal approximation over runs). A noisy curve equal to the clean one says so.
    """
    plt = _pyplot()
    runs = {k: [np.asarray(v, np.float64)] if np.ndim(v) == 1 else
            [np.asarray(a, np.float64) for a in v] for k, v in curves.items()}
    models = [m for m in COLOURS if any(k[0] == m for k in runs)]
    if not models:
        models = sorted({k[0] for k in runs})
    # a window longer than the episodes shown would average over episodes that are not there
    shown = min((len(a) for series in runs.values() for a in series), default=window)
    window = max(1, min(window, shown))
    for path, transform, ylabel in (
        (path_ma, lambda r: stats.moving_average(r, window),
         f"moving-average episode reward (window {window})"),
        (path_cum, np.cumsum, "cumulative episode reward"),
    ):
        fig, axes = plt.subplots(1, len(models), figsize=(5.2 * len(models), 3.8),
                                 squeeze=False, sharey=True)
        for ax, model in zip(axes[0], models, strict=True):
            clean = runs.get((model, "clean"))
            for cond in ("clean", "noisy"):
                series = runs.get((model, cond))
                if not series:
                    continue
                n = min(len(s) for s in series)
                ys = np.stack([transform(s[:n]) for s in series])
                x = np.arange(1, n + 1)
                colour = COLOURS.get(model, "tab:blue")
                ls = "--" if cond == "clean" else "-"
                same = cond == "noisy" and clean is not None and len(clean) == len(series) \
                    and all(np.array_equal(a, b) for a, b in zip(clean, series, strict=True))
                label = "clean" if cond == "clean" else noisy_label
                if same:
                    label += " (identical to clean)"
                if len(ys) > 1:
                    for y in ys:
                        ax.plot(x, y, color=colour, lw=0.6, alpha=0.35, ls=ls)
                    mean = ys.mean(0)
                    half = Z95 * ys.std(0, ddof=1) / np.sqrt(len(ys))
                    ax.fill_between(x, mean - half, mean + half, color=colour, alpha=0.15,
                                    lw=0)
                    label += f" (mean ± 95% CI, {len(ys)} runs)"
                else:
                    mean = ys[0]
                ax.plot(x, mean, color=colour if cond == "clean" else "black" if same
                        else colour, lw=2.4 if cond == "clean" else 1.4, ls=ls,
                        marker=None if not same else "|", markevery=max(n // 10, 1),
                        label=label)
            ax.set_title(LABELS.get(model, model))
            ax.set_xlabel("evaluation episode (per run)")
            ax.xaxis.set_major_locator(plt.MaxNLocator(integer=True))  # episodes are whole
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        axes[0, 0].set_ylabel(ylabel)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)


def _level_axes(plt, perturbations: Sequence[str], nrows: int):
    # the Gaussian column is wider: its levels cluster at the top decade (0.1 .. 0.5 m)
    ratios = [1.6 if p == "gaussian" else 1.0 for p in perturbations]
    fig, axes = plt.subplots(
        nrows, len(perturbations), figsize=(4.6 * sum(ratios), 3.3 * nrows), squeeze=False,
        gridspec_kw={"width_ratios": ratios},
    )
    return fig, axes


def _set_level_scale(ax, levels: np.ndarray) -> bool:
    """symlog x axis (linear below the smallest positive level) when levels span decades;
    returns whether it did."""
    if not spans_decades(levels):
        return False
    positive = levels[levels > 0]
    ax.set_xscale("symlog", linthresh=float(positive.min()), linscale=0.6)
    return True


def _interval(sel: Sequence[dict], metric: str, ci_col: str | None, rate: bool):
    """(lower, upper) error-bar lengths of the rows' metric, or None without a CI."""
    y = np.array([float(r[metric]) for r in sel])
    if ci_col is None:  # per-step rates and variances: no interval in the rows
        return None
    if rate:
        n = np.array([float(r.get("episodes", 0) or 0) for r in sel])
        seeds = np.array([float(r.get("train_seeds", 1) or 1) for r in sel])
        if np.all(seeds <= 1) and np.all(n > 0):  # over episodes: Wilson
            lo, hi = wilson(np.round(y * n), n)
        else:  # t over seeds: clipped to [0, 1]
            ci = np.array([float(r[ci_col]) if _finite(r.get(ci_col)) else 0.0 for r in sel])
            lo, hi = np.clip(y - ci, 0, 1), np.clip(y + ci, 0, 1)
        return np.stack([np.maximum(y - lo, 0), np.maximum(hi - y, 0)])
    ci = np.array([float(r[ci_col]) if _finite(r.get(ci_col)) else 0.0 for r in sel])
    return np.stack([ci, ci])


def _panel_models(rows, pert, metric, variance) -> list[str]:
    """Models with at least one finite value of metric under pert (variance metrics: only
    models with a predictive variance)."""
    out = []
    for model in COLOURS:
        if variance and model in NO_VARIANCE:
            continue
        if any(r["model"] == model and r["perturbation"] == pert and _finite(r.get(metric))
               for r in rows):
            out.append(model)
    return out


def per_level(
    rows: Sequence[dict],
    panels: Sequence[tuple],
    path: Path,
    seed_rows: Sequence[dict] | None = None,
) -> list[str]:
    """One column per perturbation, one row per metric; mean (± CI) vs level.

    panels: (metric column, CI column or None, y label[, options]) per row; options a set of
    "rate" (a rate in [0, 1]: Wilson / clipped intervals) and "variance" (left out for models
    without a predictive variance). Attack panels also show each model's clean (σ = 0) value
    as a dashed line. seed_rows: the same rows per training seed (key ``train_seed``), drawn
    thin. Rows (a metric) without data in any panel are left out; returns the metrics drawn
    (empty, and nothing written, when no panel has data).
    """
    plt = _pyplot()
    rows = [r for r in rows if r["model"] in COLOURS]
    perturbations = [p for p in PERTURBATION_TITLES if any(r["perturbation"] == p for r in rows)]
    specs = []
    for spec in panels:
        metric, ci_col, ylabel = spec[:3]
        opts = set(spec[3]) if len(spec) > 3 else set()
        if any(_panel_models(rows, p, metric, "variance" in opts) for p in perturbations):
            specs.append((metric, ci_col, ylabel, opts))
    if not specs or not perturbations:
        return []
    fig, axes = _level_axes(plt, perturbations, len(specs))
    for j, pert in enumerate(perturbations):
        levels = np.array(sorted({float(r["level"]) for r in rows if r["perturbation"] == pert}))
        space = next((r.get("level_space") for r in rows if r["perturbation"] == pert
                      and r.get("level_space")), "metres" if pert == "gaussian" else "normalised")
        span = float(levels.max() - levels.min()) if levels.size else 1.0
        span = span or float(np.max(np.abs(levels), initial=0.0)) or 1.0  # one level
        for i, (metric, ci_col, ylabel, opts) in enumerate(specs):
            ax = axes[i, j]
            log = _set_level_scale(ax, levels)
            models = _panel_models(rows, pert, metric, "variance" in opts)
            for k, model in enumerate(models):
                sel = sorted((r for r in rows if r["model"] == model and r["perturbation"] == pert
                              and _finite(r.get(metric))), key=lambda r: float(r["level"]))
                x = np.array([float(r["level"]) for r in sel])
                y = np.array([float(r[metric]) for r in sel])
                xd = dodge(x, k, len(models), log, span)
                colour = COLOURS[model]
                for s in sorted({r.get("train_seed") for r in seed_rows or ()} - {None}):
                    ss = sorted((r for r in seed_rows if r.get("train_seed") == s
                                 and r["model"] == model and r["perturbation"] == pert
                                 and _finite(r.get(metric))), key=lambda r: float(r["level"]))
                    if ss:
                        ax.plot(dodge(np.array([float(r["level"]) for r in ss]), k,
                                      len(models), log, span),
                                [float(r[metric]) for r in ss], color=colour, lw=0.7,
                                alpha=0.4, label=f"{LABELS[model]} per training seed"
                                if s == min(r.get("train_seed") for r in seed_rows) else None)
                err = _interval(sel, metric, ci_col, "rate" in opts)
                zero = ", 0 at every level" if np.all(y == 0) else ""
                ci_name = ("Wilson 95%" if "rate" in opts and all(
                    float(r.get("train_seeds", 1) or 1) <= 1 for r in sel) else "95% CI")
                ax.errorbar(xd, y, yerr=err, color=colour, lw=WIDTHS[model],
                            marker=MARKERS[model], ms=4, capsize=3,
                            clip_on="rate" not in opts,  # a rate of 0 or 1 stays whole
                            label=LABELS[model] + (f" (± {ci_name})" if err is not None else "")
                            + zero)
                clean = [r for r in rows if (r["model"], r["perturbation"], float(r["level"]))
                         == (model, "gaussian", 0.0) and _finite(r.get(metric))]
                if pert != "gaussian" and clean:  # the clean baseline, dashed as in Fig. 3
                    ax.axhline(float(clean[0][metric]), color=colour, ls="--", lw=1.0,
                               label=f"{LABELS[model]} clean (σ = 0)")
            if levels.size == 1:  # one level: centred, with room for the dodged points
                ax.set_xlim(levels[0] - 0.5 * span, levels[0] + 0.5 * span)
            if "rate" in opts:
                ax.set_ylim(0.0, min(1.0, max(ax.get_ylim()[1], 0.05)))  # a rate is in [0, 1]
            if "variance" in opts and any(m in NO_VARIANCE for m in COLOURS):
                ax.plot([], [], " ", label="DET: no predictive variance (not drawn)")
            ax.set_ylabel(ylabel)
            ax.set_xlabel(level_label(pert, space))
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="best")
            if i == 0:
                ax.set_title(PERTURBATION_TITLES[pert])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return [spec[0] for spec in specs]


def robustness_vs_level(rows: Sequence[dict], path: Path,
                        seed_rows: Sequence[dict] | None = None) -> list[str]:
    """Mean episode reward (± 95% CI) and collision rate (Wilson / clipped) vs level."""
    return per_level(
        rows,
        [("mean_reward", "ci95", "mean episode reward"),
         ("collision_rate", "collision_ci95", "collision rate (per episode)", {"rate"})],
        path, seed_rows,
    )


def uncertainty_vs_level(rows: Sequence[dict], path: Path,
                         seed_rows: Sequence[dict] | None = None) -> list[str]:
    """Mean variance of the chosen action, uncertainty-override rate and the rate at which the
    greedy action differs from the clean image's vs level (panels without data left out)."""
    return per_level(
        rows,
        [("action_variance", None, "chosen-action variance", {"variance"}),
         ("override_rate", None, "override rate (per step)", {"variance", "rate"}),
         ("action_change_rate", None, "greedy-action change rate (per step)", {"rate"})],
        path, seed_rows,
    )


METHOD_COLOURS = {"det": "tab:red", "bayes-moments": "tab:green", "bayes-sampling": "tab:blue",
                  "ensemble": "tab:purple"}


def drop_vs_level(rows: Sequence[dict], kind: str, methods: Sequence[str], path: Path) -> None:
    """The benchmark's figure of one perturbation: reward drop (± the row's 95% CI) against
    level, one line per method, starting from the clean level (drop 0). rows: benchmark rows
    (bac.report.benchmark.CSV_COLUMNS)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    sel_all = [r for r in rows if r["corruption"] == kind]
    levels = np.array(sorted({0.0, *(float(r["level"]) for r in sel_all)}))
    log = _set_level_scale(ax, levels)
    span = float(levels.max() - levels.min()) or 1.0
    drawn = [m for m in methods if any(r["method"] == m for r in sel_all)]
    for k, m in enumerate(drawn):
        sel = sorted((r for r in sel_all if r["method"] == m), key=lambda r: float(r["level"]))
        x = np.array([0.0] + [float(r["level"]) for r in sel])
        y = np.array([0.0] + [float(r["drop"]) for r in sel])
        ci = np.array([0.0] + [float(r["drop_ci95"]) for r in sel])
        ax.errorbar(dodge(x, k, len(drawn), log, span), y, yerr=ci, marker="o", ms=4,
                    capsize=3, lw=1.8, color=METHOD_COLOURS.get(m),
                    label=f"{m} (± 95% CI over {sel[0]['ci_over'].split(' (')[0]})")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel(level_label(kind, sel_all[0]["level_space"] if sel_all else "normalised"))
    ax.set_ylabel("reward drop from clean")
    ax.set_title(PERTURBATION_TITLES.get(kind, kind))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
