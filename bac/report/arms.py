"""Several trained arms, each swept alone by ``eval-noise``, compared with one baseline arm.

An arm is a run directory of training seeds (``train.seeds``) and the eval-noise folder that swept
it (results.csv, episodes.csv, gate.csv, mechanism.csv). Every arm's sweep uses the same eval
seeds, so episode j of eval seed s starts in the same state for every arm and level.

The endpoint of a training seed is its mean reward drop over a fixed list of Gaussian sigmas:
mean over sigma of (mean clean reward − mean reward at sigma), both over the seed's episodes.
Each arm is compared with the baseline by Welch's t over training seeds; significance is
Holm's, over the arms compared.
"""

from __future__ import annotations

import csv
import gzip
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from bac.report import gate, stats


def read_csv(path: Path) -> list[dict]:
    """The rows of a CSV file, or of ``path`` + ".gz" when only that exists; [] if neither."""
    if path.is_file():
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    gz = Path(str(path) + ".gz")
    if gz.is_file():
        with gzip.open(gz, "rt", newline="") as f:
            return list(csv.DictReader(f))
    return []


def seed_drops(episodes: Sequence[dict], sigmas: Sequence[float], model: str | None = None
               ) -> dict[int, dict[float, float]]:
    """{train_seed: {sigma: mean clean reward − mean reward at sigma}} (Gaussian rows)."""
    by: dict = {}
    for e in episodes:
        if e["perturbation"] != "gaussian" or (model and e["model"] != model):
            continue
        if e["model"] == "constant":
            continue
        by.setdefault(int(e["train_seed"]), {}).setdefault(float(e["level"]), []).append(
            float(e["episode_return"]))
    out = {}
    for seed, levels in by.items():
        clean = np.mean(levels[0.0])
        out[seed] = {s: float(clean - np.mean(levels[s])) for s in sigmas if s in levels}
    return out


def endpoint(drops: dict[int, dict[float, float]], sigmas: Sequence[float]) -> np.ndarray:
    """[seeds] the per-seed mean drop over ``sigmas`` (seeds lacking a sigma are left out)."""
    return np.array([np.mean([d[s] for s in sigmas]) for _, d in sorted(drops.items())
                     if all(s in d for s in sigmas)])


def _f(row: dict, key: str) -> float:
    v = row.get(key, "")
    return float(v) if v not in ("", None) else float("nan")


def gate_outcome(eval_dir: Path, thresholds: dict) -> tuple[str, int, int]:
    """("passes" | the failing parts, seeds passing parts 2-4, seeds) of one arm's sweep:
    part 1 by a one-sided t over seeds against the best fixed action's clean reward
    (results.csv's constant row), parts 2-4 by ``gate.gate_checks`` on gate.csv."""
    rows = read_csv(eval_dir / "gate.csv")
    if not rows:
        return "no gate.csv", 0, 0
    model = rows[0]["model"]
    num = [{k: (float(v) if k not in ("model",) else v) for k, v in r.items() if v != ""}
           for r in rows]
    for r in num:
        r["train_seed"] = int(r["train_seed"])
    checks = gate.gate_checks(num, thresholds, models=(model,))
    results = read_csv(eval_dir / "results.csv")
    const = [r for r in results if r["model"] == "constant"]
    fails = [c.name for c in checks if not c.passed]
    if const:
        beats = gate.beats_fixed(np.array([r["reward"] for r in num]), _f(const[0],
                                                                          "mean_reward"))
        if not beats["beats"]:
            fails.insert(0, gate.PARTS[0])
    ok = sum(all(gate.passes(r, thresholds).values()) for r in num)
    return ("passes" if not fails else "fails: " + "; ".join(fails)), ok, len(num)


def metrics_summary(run_dir: Path, clip: float) -> dict:
    """Over an arm's training seeds (seed-*/metrics.csv[.gz]): the final training entropy, the
    median actor gradient norm, the clip fraction (updates whose actor gradient norm exceeded
    ``clip``) and σ² of the actor's Bayes layers at the first and the last update (the median
    over layers of each layer's median σ²)."""
    seeds = sorted(run_dir.glob("seed-*")) or [run_dir]
    ent, gnorm, clipped, s2_first, s2_last = [], [], [], [], []
    for d in seeds:
        m = read_csv(d / "metrics.csv")
        if not m:
            continue
        ent.append(_f(m[-1], "entropy"))
        g = np.array([_f(r, "actor_grad_norm") for r in m])
        gnorm.append(float(np.median(g)))
        clipped.append(float(np.mean(g > clip)) if clip > 0 else 0.0)
        cols = [k for k in m[0] if k.startswith("sigma2_") and k.endswith("_median")]
        if cols:
            s2_first.append(float(np.median([_f(m[0], k) for k in cols])))
            s2_last.append(float(np.median([_f(m[-1], k) for k in cols])))
    nan = float("nan")
    return {"final_entropy": float(np.mean(ent)) if ent else nan,
            "actor_grad_norm_median": float(np.mean(gnorm)) if gnorm else nan,
            "clip_fraction": float(np.mean(clipped)) if clipped else nan,
            "sigma2_first": float(np.mean(s2_first)) if s2_first else nan,
            "sigma2_last": float(np.mean(s2_last)) if s2_last else nan}


def training_rows(arm: str, run_dir: Path, clip: float) -> list[dict]:
    """One row per training seed: its final training entropy and moving-average reward, the
    median actor gradient norm, the clip fraction, and per Bayes layer the median σ² after the
    first and after the last update (metrics.csv's sigma2_<layer>_median)."""
    rows = []
    for d in sorted(run_dir.glob("seed-*")) or [run_dir]:
        m = read_csv(d / "metrics.csv")
        if not m:
            continue
        g = np.array([_f(r, "actor_grad_norm") for r in m])
        row = {"arm": arm, "seed": d.name.removeprefix("seed-"), "updates": len(m),
               "final_entropy": _f(m[-1], "entropy"),
               "final_moving_average_reward": _f(m[-1], "moving_average_reward"),
               "actor_grad_norm_median": float(np.median(g)),
               "clip_fraction": float(np.mean(g > clip)) if clip > 0 else 0.0}
        for k in m[0]:
            if k.startswith("sigma2_") and k.endswith("_median"):
                layer = k.removeprefix("sigma2_").removesuffix("_median")
                row[f"sigma2_{layer}_first"] = _f(m[0], k)
                row[f"sigma2_{layer}_last"] = _f(m[-1], k)
        rows.append(row)
    return rows


def arm_row(name: str, eval_dir: Path, run_dir: Path, sigmas: Sequence[float], clip: float,
            thresholds: dict) -> dict:
    """One arm's table row (its seeds' endpoint values are under "_endpoint")."""
    results = read_csv(eval_dir / "results.csv")
    clean = next((r for r in results if r["perturbation"] == "gaussian"
                  and float(r["level"]) == 0.0 and r["model"] != "constant"), {})
    episodes = read_csv(eval_dir / "episodes.csv")
    ep = endpoint(seed_drops(episodes, sigmas), sigmas)
    mean, half = stats.mean_ci95_t(ep) if len(ep) > 1 else (float(np.mean(ep)), float("nan"))
    mech = read_csv(eval_dir / "mechanism.csv")

    def mech_mean(pert, level, col):
        v = [_f(r, col) for r in mech if r["perturbation"] == pert
             and float(r["level"]) == level]
        return float(np.nanmean(v)) if v else float("nan")

    def drop_at(pert, level):
        r = next((r for r in results if r["perturbation"] == pert
                  and float(r["level"]) == level and r["model"] != "constant"), None)
        return _f(r, "drop") if r else float("nan")

    verdict, ok, n = gate_outcome(eval_dir, thresholds)
    return {"arm": name, "seeds": len(ep), "clean_reward": _f(clean, "mean_reward"),
            "clean_reward_ci95": _f(clean, "ci95"), "clean_survival": _f(clean, "survival_rate"),
            "gate": verdict, "gate_seeds_passing": f"{ok}/{n}",
            "endpoint": mean, "endpoint_ci95": half,
            "margin_median": mech_mean("gaussian", 0.0, "margin_median"),
            "gap_median": mech_mean("gaussian", 0.0, "gap_median"),
            "flip_rate_0.5m": mech_mean("gaussian", 0.5, "change_rate"),
            "flip_rate_1m": mech_mean("gaussian", 1.0, "change_rate"),
            "gaussian_drop_1m": drop_at("gaussian", 1.0),
            "dither_drop_1m": drop_at("dither", 1.0),
            "survival_1m": next((_f(r, "survival_rate") for r in results
                                 if r["perturbation"] == "gaussian"
                                 and float(r["level"]) == 1.0 and r["model"] != "constant"),
                                float("nan")),
            **metrics_summary(run_dir, clip), "_endpoint": ep}


def compare_with(rows: list[dict], baseline: str) -> list[dict]:
    """rows with diff (arm − baseline endpoint), Welch p and Holm significance (over the arms
    other than the baseline) filled in."""
    base = next(r for r in rows if r["arm"] == baseline)["_endpoint"]
    others = [r for r in rows if r["arm"] != baseline]
    ps = []
    for r in others:
        a = r["_endpoint"]
        diff, half, p = (stats.welch(a, base) if len(a) > 1 and len(base) > 1
                         else (float("nan"),) * 3)
        r["diff_vs_" + baseline], r["diff_ci95"], r["p_vs_" + baseline] = diff, half, p
        ps.append(p if np.isfinite(p) else 1.0)
    for r, sig in zip(others, stats.holm(ps), strict=True):
        r["holm_significant"] = bool(sig)
    return rows


def write_table(rows: list[dict], out: Path) -> None:
    """ablation.csv (one row per arm) and endpoint.csv (one row per arm x training seed)."""
    cols = list(dict.fromkeys(k for r in rows for k in r if not k.startswith("_")))
    with open(out / "ablation.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, restval="")
        w.writeheader()
        w.writerows([{k: v for k, v in r.items() if not k.startswith("_")} for r in rows])
    with open(out / "endpoint.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["arm", "seed_rank", "endpoint"])
        for r in rows:
            w.writerows([r["arm"], i, float(v)] for i, v in enumerate(r["_endpoint"]))


def wall_seconds(marker: Path) -> float:
    """The wall seconds a finished stage wrote into its marker (NaN when absent)."""
    try:
        return float(json.loads(marker.read_text())["wall_s"])
    except (OSError, ValueError, KeyError):
        return float("nan")


def flip_figure(mech_of: dict[str, list[dict]], levels: Sequence[float], path: Path) -> bool:
    """Flip rate per clean-margin decile, one curve per arm, a panel per Gaussian level."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    from bac.report.mechanism import margin_flip_curve

    fig, axes = plt.subplots(1, len(levels), figsize=(5 * len(levels), 4), sharey=True)
    for ax, level in zip(np.atleast_1d(axes), levels, strict=True):
        for arm, mech in mech_of.items():
            if mech:
                model = mech[0]["model"]
                ax.plot(range(10), margin_flip_curve(mech, model, "gaussian", level),
                        marker="o", label=arm)
        ax.set_title(f"Gaussian σ = {level:g} m")
        ax.set_xlabel("clean greedy margin decile (0 = smallest p_max − p_second)")
    np.atleast_1d(axes)[0].set_ylabel("greedy action flip rate")
    np.atleast_1d(axes)[-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def report(out: Path, arms: dict[str, str], run_dir_of: Callable[[str], Path],
           sigmas: Sequence[float], clip_of: Callable[[Path], float], thresholds: dict,
           baseline: str = "det") -> list[dict]:
    """Rows of every arm with an eval folder (out/eval-<arm>), compared with ``baseline``;
    writes ablation.csv, endpoint.csv, training.csv and flip_vs_margin.png into ``out``."""
    rows, mech_of, train_rows = [], {}, []
    for arm in arms:
        ev = out / f"eval-{arm}"
        if not (ev / "results.csv").is_file():
            continue
        run = run_dir_of(arm)
        row = arm_row(arm, ev, run, sigmas, clip_of(run), thresholds)
        row["train_wall_s"] = wall_seconds(out / f"train-{arm}.done")
        row["eval_wall_s"] = wall_seconds(out / f"eval-{arm}.done")
        rows.append(row)
        mech_of[arm] = read_csv(ev / "mechanism.csv")
        train_rows += training_rows(arm, run, clip_of(run))
    if any(r["arm"] == baseline for r in rows):
        compare_with(rows, baseline)
    write_table(rows, out)
    if train_rows:
        cols = list(dict.fromkeys(k for r in train_rows for k in r))
        with open(out / "training.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols, restval="")
            w.writeheader()
            w.writerows(train_rows)
    flip_figure(mech_of, (0.5, 1.0), out / "flip_vs_margin.png")
    return rows
