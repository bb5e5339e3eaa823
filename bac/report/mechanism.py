"""What makes a policy's action flip under a perturbation: per-step margins and flip matrices.

For every model x training seed x perturbation x level, from the sweep's per-step records
(``LevelResult.margin_steps`` etc.):
- the clean greedy margin p_max - p_second (and the logit gap log p_max - log p_second) over the
  scored steps: median and deciles. At level 0 these are the states the clean policy visits,
  i.e. the gate's episodes;
- the change rate in each decile of the clean margin, the decile edges being those of the same
  seed's clean run (so "decile 0" is the same set of margins at every level);
- the flip matrix: scored steps with clean greedy action a and perturbed greedy action b
  (for the dither, the dithered action).

``mechanism.csv`` holds one row per such group; ``margin_flip_curve`` pools it per model.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np

DECILES = np.linspace(0.1, 0.9, 9)


def _scored(x: np.ndarray | None) -> np.ndarray:
    return np.empty(0) if x is None else x[np.isfinite(x)]


def _clean_edges(results: Sequence, model: str, train_seed: int) -> np.ndarray | None:
    """The 9 inner decile edges of the clean run's margins of one model's training seed."""
    clean = [r for r in results if r.model == model and r.train_seed == train_seed
             and r.perturbation == "gaussian" and r.level == 0.0]
    m = _scored(clean[0].margin_steps) if clean else np.empty(0)
    return np.quantile(m, DECILES) if m.size else None


def change_by_decile(margins: np.ndarray, changes: np.ndarray, edges: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(change rate [10], steps [10]) per margin decile bin (bins split at ``edges``; a bin with
    no steps has rate NaN). margins, changes: the scored steps, flattened, same order."""
    bins = np.searchsorted(edges, margins, side="right")
    steps = np.bincount(bins, minlength=10)[:10]
    flips = np.bincount(bins, weights=changes, minlength=10)[:10]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(steps > 0, flips / np.maximum(steps, 1), np.nan), steps


def mechanism_rows(results: Sequence) -> list[dict]:
    """One dict per LevelResult that has per-step margins (see the module docstring)."""
    rows = []
    edges_of: dict = {}
    for r in results:
        if r.margin_steps is None or r.change_steps is None:
            continue
        key = (r.model, r.train_seed)
        if key not in edges_of:
            edges_of[key] = _clean_edges(results, *key)
        ok = np.isfinite(r.margin_steps) & np.isfinite(r.change_steps)
        margin, gap, change = r.margin_steps[ok], r.gap_steps[ok], r.change_steps[ok]
        row = {"model": r.model, "train_seed": r.train_seed, "perturbation": r.perturbation,
               "level": r.level, "steps": int(margin.size),
               "change_rate": float(change.mean()) if change.size else float("nan")}
        q = np.quantile(margin, DECILES) if margin.size else np.full(9, np.nan)
        row.update({f"margin_p{int(round(p * 100))}": float(v) for p, v in zip(DECILES, q,
                                                                               strict=True)})
        row["margin_median"] = row["margin_p50"]
        row["gap_median"] = float(np.median(gap)) if gap.size else float("nan")
        edges = edges_of[key]
        rates = (change_by_decile(margin, change, edges)[0] if edges is not None
                 else np.full(10, np.nan))
        row.update({f"change_rate_d{i}": float(v) for i, v in enumerate(rates)})
        flips = r.flip_counts.sum(0) if r.flip_counts is not None else None
        if flips is not None:
            a = flips.shape[0]
            row.update({f"flip_{i}_{j}": int(flips[i, j]) for i in range(a) for j in range(a)})
        rows.append(row)
    return rows


def write_mechanism_csv(results: Sequence, path: Path) -> list[dict]:
    """mechanism.csv (``mechanism_rows``); returns the rows (none: no file is written)."""
    rows = mechanism_rows(results)
    if not rows:
        return rows
    cols = list(dict.fromkeys(k for row in rows for k in row))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, restval="")
        w.writeheader()
        w.writerows(rows)
    return rows


def margin_flip_curve(rows: Sequence[dict], model: str, perturbation: str, level: float
                      ) -> np.ndarray:
    """[10] mean over training seeds of the change rate per clean-margin decile."""
    sel = [r for r in rows if r["model"] == model and r["perturbation"] == perturbation
           and float(r["level"]) == level]
    if not sel:
        return np.full(10, np.nan)
    vals = np.array([[float(r[f"change_rate_d{i}"]) for i in range(10)] for r in sel])
    return np.nanmean(vals, axis=0)
