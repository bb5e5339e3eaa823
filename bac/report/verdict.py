"""Statistics of the sweep and the verdict: summary rows per model x perturbation x level,
paired Bayes-vs-DET comparisons, gate parts 1 and 5 and the one-line verdict.

Training seeds are the statistical unit (``summarise`` / ``compare_models``); the competence
gate (``bac.report.gate.PARTS``: ``sanity_checks`` here, ``gate.gate_checks``) gates the
verdict. Pure host-side numpy (``bac.report.stats``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from bac.eval.levels import LevelResult
from bac.eval.settings import LEVEL_UNITS, MAP_COLUMNS, MODELS
from bac.report import stats
from bac.report.gate import (  # noqa: F401 - gate_checks, gate_thresholds: re-exported
    MIN_ACTION_CHANGE,
    PARTS,
    Check,
    failing,
    gate_checks,
    gate_thresholds,
)

# Statistical tests of the verdict (one-sided / family-wise level).
ALPHA = 0.05


def _paired_drop(noisy: LevelResult, clean: LevelResult) -> np.ndarray:
    """Per-episode reward drop clean - noisy [E] (episodes are paired by their env key)."""
    return clean.episode_return.astype(np.float64) - noisy.episode_return


def _groups(results: Sequence[LevelResult]) -> dict[tuple, list[LevelResult]]:
    """(model, perturbation, level) -> its LevelResults, one per training seed, in order."""
    out: dict[tuple, list[LevelResult]] = {}
    for r in results:
        out.setdefault((r.model, r.perturbation, r.level), []).append(r)
    return out


def _clean_of(results: Sequence[LevelResult]) -> dict[tuple, LevelResult]:
    """(model, train_seed) -> that run's clean (gaussian, sigma = 0) result."""
    return {(r.model, r.train_seed): r for r in results
            if r.perturbation == "gaussian" and r.level == 0.0}


def _seed_ci(per_seed: Sequence[float], episodes: np.ndarray) -> tuple[float, float, float]:
    """(mean, ci95, episode_ci95): the mean over training seeds of their means and the t CI
    over seeds when there are several; with one seed the episode CI serves as ci95."""
    ep_mean, ep_ci = stats.mean_ci95(episodes)
    if len(per_seed) >= 2:
        mean, ci = stats.mean_ci95_t(np.asarray(per_seed))
        return mean, ci, ep_ci
    return ep_mean, ep_ci, ep_ci


def _per_step(runs: Sequence[LevelResult], name: str) -> np.ndarray:
    """The scored per-step values [n] of field `name` ([E, T], NaN = unscored) over runs."""
    parts = [getattr(r, name) for r in runs if getattr(r, name) is not None]
    if not parts:
        return np.zeros(0)
    x = np.concatenate([p.reshape(-1) for p in parts]).astype(np.float64)
    return x[~np.isnan(x)]


def _paired_steps(runs: Sequence[LevelResult], name: str) -> tuple[np.ndarray, np.ndarray]:
    """(perturbed, clean) per-step values [n] of `name` / `clean_name` over runs, kept where
    both are scored (the same states, step by step)."""
    a = np.concatenate([getattr(r, name).reshape(-1) for r in runs]).astype(np.float64)
    b = np.concatenate([getattr(r, f"clean_{name}").reshape(-1) for r in runs]).astype(
        np.float64)
    ok = ~(np.isnan(a) | np.isnan(b))
    return a[ok], b[ok]


def _detection_auroc(runs: Sequence[LevelResult], name: str = "var_steps",
                     paired: bool = True) -> float | None:
    """Mean over training seeds of the AUROC of a per-step score (`name`: "var_steps", the
    chosen action's variance, or "ent_steps", the entropy of the mean probabilities) telling
    perturbed from clean images of the same states. paired (the default): every state is
    compared with itself, P(perturbed > clean) + P(tie)/2 (``stats.paired_auroc``); else the
    pooled AUROC over all perturbed vs all clean steps. None where the model has no such score
    (variance: det and constant predict none) or no per-step data."""
    if name == "var_steps" and runs[0].model in ("det", "constant"):
        return None
    if getattr(runs[0], name) is None or getattr(runs[0], f"clean_{name}") is None:
        return None
    score = stats.paired_auroc if paired else stats.auroc
    vals = [score(*_paired_steps([r], name)) for r in runs]
    vals = [v for v in vals if not math.isnan(v)]
    return float(np.mean(vals)) if vals else None


def _rate(runs: Sequence[LevelResult], name: str) -> float | None:
    """Per-step rate of a per-episode count/sum field, pooled within a seed, mean over seeds."""
    if getattr(runs[0], name) is None:
        return None
    return float(np.mean([getattr(r, name).sum() / max(int(r.length.sum()), 1) for r in runs]))


def summarise(results: Sequence[LevelResult]) -> list[dict]:
    """One row per model x perturbation x level with the CSV_COLUMNS.

    The training seed is the unit: with several training seeds (LevelResult.train_seed) the
    per-seed mean is one data point and ci95 / drop_ci95 are t intervals over seeds
    (ci_method "t over training seeds"); with one seed they are over episodes (normal approx.,
    ci_method "normal over episodes"). episode_ci95: the CI over all pooled episodes.
    seed_std: std over the evaluation seeds of their mean reward (mean over training seeds).
    drop: clean (gaussian sigma = 0) mean reward minus this level's, paired per run.
    snr_db from the summed squares of the clean observations and of the applied perturbation
    over all scored steps (normalised units). action_variance, override_rate,
    action_change_rate and prob_shift are per-step means; action_variance_median / _p90 the
    quantiles of the chosen action's per-step variance; clean_variance_median: the median
    of the same steps' clean-image variance (the states this level visited, not the clean
    level's); noise_detection_auroc (paired) /
    _pooled and entropy_detection_auroc / _pooled see _detection_auroc. explored_fraction /
    map_accuracy: means over episodes; None without a map.
    """
    clean = _clean_of(results)
    rows = []
    for (model, pert, level), runs in _groups(results).items():
        returns = np.concatenate([r.episode_return for r in runs]).astype(np.float64)
        seed_means = [float(np.mean(r.episode_return)) for r in runs]
        mean, ci, ep_ci = _seed_ci(seed_means, returns)
        drops = [_paired_drop(r, clean[(model, r.train_seed)]) for r in runs]
        drop, drop_ci, _ = _seed_ci([float(d.mean()) for d in drops], np.concatenate(drops))
        collided = np.concatenate([r.collided for r in runs]).astype(np.float64)
        coll, coll_ci, _ = _seed_ci([float(r.collided.mean()) for r in runs], collided)
        lengths = np.concatenate([r.length for r in runs])
        eval_seed_std = []
        for r in runs:
            means = [r.episode_return[r.seed_index == s].mean() for s in np.unique(r.seed_index)]
            eval_seed_std.append(float(np.std(means, ddof=1)) if len(means) > 1 else 0.0)
        var = _per_step(runs, "var_steps")
        survived = [~r.collided for r in runs]
        surv, surv_ci, _ = _seed_ci([float(x.mean()) for x in survived],
                                    np.concatenate(survived).astype(np.float64))
        clean_var = _per_step(runs, "clean_var_steps")  # the clean images of the same states
        rows.append(
            {
                "model": model,
                "perturbation": pert,
                "level": level,
                "level_space": runs[0].level_space,
                "train_seeds": len(runs),
                "episodes": int(runs[0].episode_return.size),
                "mean_reward": mean,
                "ci95": ci,
                "ci_method": "t over training seeds" if len(runs) > 1
                else "normal over episodes",
                "episode_ci95": ep_ci,
                "reward_std": float(np.std(returns, ddof=1)) if returns.size > 1 else 0.0,
                "seed_std": float(np.mean(eval_seed_std)),
                "drop": drop,
                "drop_ci95": drop_ci,
                "collision_rate": coll,
                "collision_ci95": coll_ci,
                "episode_length": float(lengths.mean()),
                "truncated_rate": float(np.mean([r.truncated.mean() for r in runs])),
                "snr_db": stats.snr_db(float(sum(r.signal_sq.sum() for r in runs)),
                                       float(sum(r.noise_sq.sum() for r in runs))),
                "action_variance": _rate(runs, "action_var_sum"),
                "override_rate": _rate(runs, "override_count"),
                "action_variance_median": float(np.median(var)) if var.size else None,
                "action_variance_p90": float(np.quantile(var, 0.9)) if var.size else None,
                "clean_variance_median": (float(np.median(clean_var)) if clean_var.size
                                          else None),
                "action_change_rate": _rate(runs, "change_count"),
                "prob_shift": _rate(runs, "prob_shift_sum"),
                "noise_detection_auroc": _detection_auroc(runs),
                "survival_rate": surv,
                "survival_ci95": surv_ci,
                "survival_mcnemar_p": _survival_mcnemar(runs, clean),
                "forward_share": _forward_share(runs),
                "forward_clone_rate": _forward_clone_rate(runs),
                "dither_rate": (float(np.mean([r.dither_rate for r in runs]))
                                if runs[0].dither_rate is not None else None),
                "noise_detection_auroc_pooled": _detection_auroc(runs, paired=False),
                "entropy_detection_auroc": _detection_auroc(runs, "ent_steps"),
                "entropy_detection_auroc_pooled": _detection_auroc(runs, "ent_steps",
                                                                   paired=False),
                **{c: _mean_or_none(_cat(runs, c)) for c in MAP_COLUMNS},
            }
        )
    return rows


def _survival_drop(noisy: LevelResult, clean: LevelResult) -> float:
    """Clean minus perturbed survival rate (no collision) of one run."""
    return float(np.mean(~clean.collided) - np.mean(~noisy.collided))


def _survival_mcnemar(runs: Sequence[LevelResult], clean: dict) -> float | None:
    """Exact McNemar p of survival (no collision) clean vs this level, over the paired
    episodes of every training seed; None for the clean level itself."""
    if runs[0].perturbation == "gaussian" and runs[0].level == 0.0:
        return None
    b = c = 0
    for r in runs:
        base = ~clean[(r.model, r.train_seed)].collided
        now = ~r.collided
        b += int(np.sum(base & ~now))
        c += int(np.sum(~base & now))
    return stats.mcnemar_exact(b, c)


def _forward_share(runs: Sequence[LevelResult]) -> float | None:
    """Share of scored steps spent on action 0 (forward), mean over training seeds."""
    if runs[0].action_counts is None:
        return None
    return float(np.mean([r.action_counts[:, 0].sum() / max(int(r.length.sum()), 1)
                          for r in runs]))


def _forward_clone_rate(runs: Sequence[LevelResult]) -> float | None:
    """Share of episodes that took only action 0: with deterministic dynamics their trajectory
    is the always-forward one from the same start. Mean over training seeds."""
    if runs[0].action_counts is None:
        return None
    return float(np.mean([np.mean(r.action_counts[:, 0] == r.length) for r in runs]))


def _cat(runs: Sequence[LevelResult], name: str) -> np.ndarray | None:
    parts = [getattr(r, name) for r in runs]
    return None if any(p is None for p in parts) else np.concatenate(parts)


def _mean_or_none(x: np.ndarray | None) -> float | None:
    return None if x is None else float(np.mean(x))


def compare_models(results: Sequence[LevelResult], alpha: float = ALPHA) -> list[dict]:
    """Per perturbed level: Bayes drop minus DET drop with its 95% CI and two-sided p-value.

    With >= 2 training seeds per model: Welch's t-test over seeds on the per-seed drops
    (test "Welch t over training seeds"); otherwise the episodes' drop differences, paired by
    env key (test "paired normal over episodes"; both runs see the same episodes).
    Negative diff = Bayes lost less reward than DET. significant: rejected by Holm's step-down
    correction at family-wise level alpha across all the compared levels.
    """
    groups = _groups(results)
    clean = _clean_of(results)
    out = []
    for (model, pert, level), bayes in groups.items():
        det = groups.get(("det", pert, level))
        if (model != "bayes" or det is None or (pert == "gaussian" and level == 0.0)
                or pert == "dither"):  # the dither rows are a control, not a comparison
            continue
        b_drops = [_paired_drop(r, clean[("bayes", r.train_seed)]) for r in bayes]
        d_drops = [_paired_drop(r, clean[("det", r.train_seed)]) for r in det]
        if len(bayes) >= 2 and len(det) >= 2:
            diff, ci, p = stats.welch([x.mean() for x in b_drops], [x.mean() for x in d_drops])
            test = "Welch t over training seeds"
        else:
            diff, ci, p = stats.paired_normal(np.mean(b_drops, 0) - np.mean(d_drops, 0))
            test = "paired normal over episodes"
        s_diff = s_p = None
        if len(bayes) >= 2 and len(det) >= 2:  # survival drops, the seed as the unit
            s_diff, _, s_p = stats.welch(
                [_survival_drop(r, clean[("bayes", r.train_seed)]) for r in bayes],
                [_survival_drop(r, clean[("det", r.train_seed)]) for r in det])
        out.append({"perturbation": pert, "level": level, "diff": diff, "ci95": ci,
                    "p_value": p, "test": test, "survival_drop_diff": s_diff,
                    "survival_p_value": s_p})
    for c, rejected in zip(out, stats.holm([c["p_value"] for c in out], alpha), strict=True):
        c["significant"] = rejected
    return out


def sanity_checks(rows: Sequence[dict], results: Sequence[LevelResult],
                  alpha: float = ALPHA) -> list[Check]:
    """Gate parts 1 and 5 (``gate.PARTS``) per agent; parts 2-4 are ``gate.gate_checks``:

    1. beats the best fixed action: the agent's clean mean reward exceeds the constant
       baseline's (the best fixed action, same episodes). With >= 2 training seeds: one-sided
       one-sample t-test on the per-seed differences (seed mean - constant mean; the
       constant's episodes are the same for every seed); with one seed: one-sided t-test on
       the per-episode differences, paired by env key. Passes when p < alpha. (Every agent
       must pass, an intersection-union test, so no multiplicity correction is needed.)
    5. reacts to the noise: action_change_rate at the largest Gaussian level >
       MIN_ACTION_CHANGE.

    Without a constant row, part 1 fails ("no constant baseline evaluated").
    """
    groups = _groups(results)
    constant = groups.get(("constant", "gaussian", 0.0))
    row = {(r["model"], r["perturbation"], r["level"]): r for r in rows}
    agents = [m for m in MODELS if (m, "gaussian", 0.0) in groups]
    sigmas = sorted({r["level"] for r in rows if r["perturbation"] == "gaussian"})
    checks = []
    for m in agents:
        runs = groups[(m, "gaussian", 0.0)]
        if constant is None:
            checks.append(Check(PARTS[0], m, False, "no constant baseline evaluated"))
        else:
            c_ret = constant[0].episode_return.astype(np.float64)
            if len(runs) >= 2:
                d = np.array([r.episode_return.mean() - c_ret.mean() for r in runs])
                how = f"one-sided t-test over {len(runs)} training seeds"
            else:
                d = runs[0].episode_return.astype(np.float64) - c_ret
                how = f"one-sided paired t-test over {d.size} episodes, one training seed"
            p = stats.one_sided_p(d)
            ok = bool(p < alpha)
            checks.append(Check(PARTS[0], m, ok,
                                f"{fmt2(float(np.mean([r.episode_return.mean() for r in runs])))}"
                                f" vs {fmt2(float(c_ret.mean()))}, p = {fmt_p(p)}, {how}"))
        top = sigmas[-1] if sigmas else None
        rate = row.get((m, "gaussian", top), {}).get("action_change_rate") if top else None
        if top is None or top == 0.0 or rate is None:
            checks.append(Check(PARTS[4], m, False, "no perturbed Gaussian level"))
        else:
            checks.append(Check(PARTS[4], m, rate > MIN_ACTION_CHANGE,
                                f"action_change_rate {rate:.2%} at σ = {fmt_level(top)}"))
    return checks


def fmt_p(p: float) -> str:
    return "nan" if math.isnan(p) else f"{p:.2g}" if p >= 1e-4 else "< 1e-4"


def verdict(rows: Sequence[dict], comparisons: Sequence[dict],
            checks: Sequence[Check] | None = None, too_few: str | None = None) -> str:
    """The verdict in one line, computed from the numbers: with ``checks`` (the gate's parts)
    it first says whether both agents pass the gate, and only then whether Bayes degrades less
    than DET (Holm-corrected across levels); ``too_few`` (``gate.too_few``'s reason) means the
    gate cannot judge, and nothing is claimed. checks=None: the robustness sentence alone."""
    none = "so these results make no claim about robustness either way"
    if too_few is not None:
        return f"{too_few[0].upper()}{too_few[1:]}, {none}."
    if checks is None:
        return _robustness(rows, comparisons)
    bad = failing(checks)
    if bad or not checks:
        return (f"The competence gate fails ({'; '.join(bad) or 'no agent evaluated'}), {none}:"
                " an agent that does not drive, or does not react to its input, shows no drop "
                "under noise whatever its design.")
    return f"Both agents pass the competence gate. {_robustness(rows, comparisons)}"


def _robustness(rows: Sequence[dict], comparisons: Sequence[dict]) -> str:
    """One sentence on whether Bayes degrades less than DET."""
    if not comparisons:
        return "Only one model or no perturbed level was evaluated, so no comparison is made."
    less = [c for c in comparisons if c["significant"] and c["diff"] < 0]
    more = [c for c in comparisons if c["significant"] and c["diff"] > 0]
    n = len(comparisons)
    worst = max(comparisons, key=lambda c: (c["perturbation"] == "gaussian", c["level"]))
    row = {(r["model"], r["perturbation"], r["level"]): r for r in rows}
    b = row[("bayes", worst["perturbation"], worst["level"])]
    d = row[("det", worst["perturbation"], worst["level"])]
    if len(less) > len(more) and len(less) > n // 2:
        head = "Bayes degrades less than DET"
    elif len(more) > len(less) and len(more) > n // 2:
        head = "Bayes degrades more than DET"
    else:
        head = "The evidence does not show that Bayes degrades less than DET"
    f2 = fmt2
    unit = LEVEL_UNITS.get(b.get("level_space"), "(normalised)")
    return (
        f"{head}: its reward drop from clean is significantly smaller at {len(less)} of {n} "
        f"perturbed levels, significantly larger at {len(more)}, and not distinguishable at "
        f"{n - len(less) - len(more)} ({worst['test']}, Holm-corrected across levels at "
        f"{ALPHA}); at {worst['perturbation']} "
        f"{fmt_level(worst['level'])} {unit} Bayes dropped by {f2(b['drop'])} ± "
        f"{f2(b['drop_ci95'])} and DET by {f2(d['drop'])} ± {f2(d['drop_ci95'])} "
        f"(mean reward {f2(b['mean_reward'])} ± {f2(b['ci95'])} vs "
        f"{f2(d['mean_reward'])} ± {f2(d['ci95'])}){_gain_note(b, d)}."
    )


def _gain_note(b: dict, d: dict) -> str:
    """Flag a drop whose CI lies below zero: the perturbation raised that agent's reward, so
    "degrades more/less" compares gains there, not losses."""
    gained = [name for name, r in (("Bayes", b), ("DET", d)) if r["drop"] + r["drop_ci95"] < 0]
    if not gained:
        return ""
    return (f"; there the perturbation raised {' and '.join(gained)}'s mean reward (a negative "
            f"drop is a gain)")


def fmt2(x: float) -> str:
    text = f"{x:.2f}"
    return "0.00" if text == "-0.00" else text


def fmt_level(level: float) -> str:
    return f"{level:g}"


def fmt(x: float) -> str:
    return "inf" if x == math.inf else f"{x:.3g}" if abs(x) < 1e4 else f"{x:.4g}"
