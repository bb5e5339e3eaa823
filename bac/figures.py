"""Figures of the noise evaluation (matplotlib, optional extra 'plot'; imported lazily).

Colours follow the paper's Fig. 3: Bayes green, DET red; dashed = clean, solid = perturbed.
All functions take host-side numbers (numpy arrays / the summary rows of bac.evaluate) and write
one PNG each.
"""

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bac import stats

COLOURS = {"bayes": "tab:green", "det": "tab:red"}
# Bayes drawn wider so it stays visible where the curves coincide.
WIDTHS = {"bayes": 2.6, "det": 1.4}
LABELS = {"bayes": "Bayes", "det": "DET"}
PERTURBATION_TITLES = {"gaussian": "Gaussian noise (σ)", "fgsm": "FGSM (ε)", "pgd": "PGD (ε)"}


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


def fig3(
    curves: dict[tuple[str, str], np.ndarray],
    noisy_label: str,
    path_ma: Path,
    path_cum: Path,
    window: int,
) -> None:
    """Paper-style Fig. 3: moving-average and cumulative episode reward vs episode.

    curves maps (model, "clean" | "noisy") -> episode rewards [E] in episode order.
    """
    plt = _pyplot()
    for path, transform, ylabel in (
        (path_ma, lambda r: stats.moving_average(r, window), f"moving-average reward ({window})"),
        (path_cum, np.cumsum, "cumulative reward"),
    ):
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        for (model, cond), rewards in sorted(curves.items()):
            ax.plot(
                np.arange(1, len(rewards) + 1),
                transform(np.asarray(rewards, np.float64)),
                color=COLOURS[model],
                linewidth=WIDTHS[model],
                linestyle="--" if cond == "clean" else "-",
                label=f"{LABELS[model]} {'clean' if cond == 'clean' else noisy_label}",
            )
        ax.set_xlabel("episode")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)


def _level_axes(plt, perturbations: Sequence[str], nrows: int):
    fig, axes = plt.subplots(
        nrows, len(perturbations), figsize=(4.2 * len(perturbations), 3.2 * nrows), squeeze=False
    )
    return fig, axes


def _set_level_scale(ax, levels: np.ndarray) -> None:
    """Log-like x axis that still shows level 0 (symlog, linear below the smallest level)."""
    positive = levels[levels > 0]
    if positive.size:
        ax.set_xscale("symlog", linthresh=float(positive.min()))


def per_level(
    rows: Sequence[dict],
    panels: Sequence[tuple[str, str | None, str]],
    path: Path,
) -> None:
    """One column per perturbation, one row per metric; mean (± CI column if given) vs level.

    Attack panels also show each model's clean (sigma = 0) value as a dashed line.

    panels: (metric column, CI column or None, y label) per row.
    """
    plt = _pyplot()
    perturbations = [p for p in PERTURBATION_TITLES if any(r["perturbation"] == p for r in rows)]
    fig, axes = _level_axes(plt, perturbations, len(panels))
    for j, pert in enumerate(perturbations):
        for i, (metric, ci_col, ylabel) in enumerate(panels):
            ax = axes[i, j]
            for model in COLOURS:
                sel = [r for r in rows if r["model"] == model and r["perturbation"] == pert]
                if not sel:
                    continue
                sel.sort(key=lambda r: r["level"])
                x = np.array([r["level"] for r in sel])
                y = np.array([r[metric] for r in sel], np.float64)
                err = np.array([r[ci_col] for r in sel]) if ci_col else None
                ax.errorbar(x, y, yerr=err, color=COLOURS[model], lw=WIDTHS[model], marker="o",
                            ms=3, capsize=3, label=LABELS[model])
                _set_level_scale(ax, x)
                clean = [r for r in rows if (r["model"], r["perturbation"], r["level"])
                         == (model, "gaussian", 0.0)]
                if pert != "gaussian" and clean:  # the clean baseline, dashed as in Fig. 3
                    ax.axhline(clean[0][metric], color=COLOURS[model], ls="--", lw=1.0)
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(PERTURBATION_TITLES[pert])
            if i == len(panels) - 1:
                ax.set_xlabel("level")
    axes[0, 0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def robustness_vs_level(rows: Sequence[dict], path: Path) -> None:
    """Mean episode reward (± 95% CI) and collision rate vs perturbation level."""
    per_level(
        rows,
        [("mean_reward", "ci95", "mean episode reward"),
         ("collision_rate", "collision_ci95", "collision rate")],
        path,
    )


def uncertainty_vs_level(rows: Sequence[dict], path: Path) -> None:
    """Mean variance of the chosen action, uncertainty-override rate and the rate at which the
    greedy action differs from the clean image's vs level."""
    per_level(
        rows,
        [("action_variance", None, "chosen-action variance"),
         ("override_rate", None, "override rate"),
         ("action_change_rate", None, "greedy-action change rate")],
        path,
    )
