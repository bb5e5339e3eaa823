"""Every column of the summary rows, gate parts 1 and 5, and the verdict's sentences, against
numpy / scipy written out here (issue 42's mutation check of bac.report.verdict). The results
are built by hand: two training seeds (or one), a clean and a noisy Gaussian level, per-step
scores with unscored (NaN) steps, action counts and map values."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats as sps

from bac.eval.levels import LevelResult
from bac.report import stats
from bac.report.gate import PARTS, Check
from bac.report.verdict import (
    compare_models,
    fmt,
    fmt2,
    fmt_level,
    fmt_p,
    sanity_checks,
    summarise,
    verdict,
)

E, T = 6, 4


def run(model, level, seed, shift=0.0, var=True, maps=True, dither=None, pert="gaussian"):
    """A LevelResult with random but fixed per-episode and per-step numbers."""
    r = np.random.default_rng(1000 * seed + int(100 * level) + (model == "det"))
    length = r.integers(1, T + 1, E)
    steps = np.where(np.arange(T)[None] < length[:, None], 1.0, np.nan)
    scores = lambda lo, hi: np.round(r.uniform(lo, hi, (E, T)), 1) * steps  # noqa: E731
    counts = np.stack([r.multinomial(n, [0.6, 0.3, 0.1]) for n in length])
    counts[0] = [length[0], 0, 0]  # one episode forward only
    return LevelResult(
        model=model, perturbation=pert, level=level, seed_index=np.arange(E) % 3,
        episode_return=np.round(r.normal(10 - shift, 2, E), 2), length=length,
        collided=r.random(E) < 0.3 + 0.5 * level * (model == "bayes"),
        truncated=r.random(E) < 0.3,
        action_var_sum=r.uniform(0, 1, E), override_count=r.integers(0, 3, E),
        signal_sq=r.uniform(5, 6, E), noise_sq=r.uniform(0, 1, E) * level,
        frame=np.zeros((2, 2)),
        explored_fraction=r.uniform(0, 1, E) if maps else None,
        map_accuracy=r.uniform(0, 1, E) if maps else None,
        change_count=r.integers(0, 2, E), prob_shift_sum=r.uniform(0, 1, E),
        var_steps=scores(0.2, 0.9) if var else None,
        clean_var_steps=scores(0.1, 0.6) if var else None,
        action_counts=counts, dither_rate=dither,
        ent_steps=scores(0.5, 1.0), clean_ent_steps=scores(0.4, 1.0),
        train_seed=seed, level_space="metres")


def _results(seeds=(0, 1)):
    return [run(m, lv, s, shift=2.0 * lv) for s in seeds for m in ("bayes", "det")
            for lv in (0.0, 0.5)]


def _pooled_auroc(a, b):
    """AUROC of a against b from scipy's Mann-Whitney U."""
    return sps.mannwhitneyu(a, b).statistic / (a.size * b.size)


def _paired(a, b):
    d = a - b
    return np.mean(d > 0) + 0.5 * np.mean(d == 0)


def test_every_summary_column_over_two_seeds():
    results = _results()
    rows = {(r["model"], r["level"]): r for r in summarise(results)}
    assert len(rows) == 4
    for (model, level), row in rows.items():
        runs = [r for r in results if (r.model, r.level) == (model, level)]
        cleans = [r for r in results if (r.model, r.level) == (model, 0.0)]
        ret = np.concatenate([r.episode_return for r in runs])
        seed_means = [r.episode_return.mean() for r in runs]
        t_ci = lambda x: sps.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x))  # noqa: E731,E501
        assert row["model"] == model and row["perturbation"] == "gaussian"
        assert row["level"] == level and row["level_space"] == "metres"
        assert row["train_seeds"] == 2 and row["episodes"] == E
        assert row["ci_method"] == "t over training seeds"
        assert row["mean_reward"] == pytest.approx(np.mean(seed_means))
        assert row["ci95"] == pytest.approx(t_ci(seed_means))
        assert row["episode_ci95"] == pytest.approx(sps.norm.ppf(0.975) * sps.sem(ret))
        assert row["reward_std"] == pytest.approx(np.std(ret, ddof=1))
        seed_std = [np.std([r.episode_return[r.seed_index == s].mean() for s in range(3)],
                           ddof=1) for r in runs]
        assert row["seed_std"] == pytest.approx(np.mean(seed_std))
        drops = [c.episode_return.mean() - r.episode_return.mean()
                 for r, c in zip(runs, cleans, strict=True)]
        assert row["drop"] == pytest.approx(np.mean(drops), rel=1e-9, abs=1e-12)
        assert row["drop_ci95"] == pytest.approx(t_ci(drops), rel=1e-9, abs=1e-12)
        coll = [r.collided.mean() for r in runs]
        assert row["collision_rate"] == pytest.approx(np.mean(coll))
        assert row["collision_ci95"] == pytest.approx(t_ci(coll))
        assert row["survival_rate"] == pytest.approx(1 - np.mean(coll))
        assert row["survival_ci95"] == pytest.approx(t_ci(coll))
        assert row["episode_length"] == pytest.approx(np.mean([r.length for r in runs]))
        assert row["truncated_rate"] == pytest.approx(np.mean([r.truncated for r in runs]))
        sig = sum(r.signal_sq.sum() for r in runs)
        noise = sum(r.noise_sq.sum() for r in runs)
        assert row["snr_db"] == (math.inf if level == 0 else pytest.approx(
            10 * np.log10(sig / noise)))

        def per_step(name, runs=runs):
            return np.mean([getattr(r, name).sum() / r.length.sum() for r in runs])

        assert row["action_variance"] == pytest.approx(per_step("action_var_sum"))
        assert row["override_rate"] == pytest.approx(per_step("override_count"))
        assert row["action_change_rate"] == pytest.approx(per_step("change_count"))
        assert row["prob_shift"] == pytest.approx(per_step("prob_shift_sum"))
        var = np.concatenate([r.var_steps.ravel() for r in runs])
        var = var[~np.isnan(var)]
        assert row["action_variance_median"] == pytest.approx(np.median(var))
        assert row["action_variance_p90"] == pytest.approx(np.quantile(var, 0.9))
        clean_var = np.concatenate([r.clean_var_steps.ravel() for r in runs])
        assert row["clean_variance_median"] == pytest.approx(np.nanmedian(clean_var))
        for name, col in (("var_steps", "noise_detection_auroc"),
                          ("ent_steps", "entropy_detection_auroc")):
            paired, pooled = [], []
            for r in runs:
                a, b = getattr(r, name).ravel(), getattr(r, f"clean_{name}").ravel()
                ok = ~np.isnan(a) & ~np.isnan(b)
                paired.append(_paired(a[ok], b[ok]))
                pooled.append(_pooled_auroc(a[ok], b[ok]))
            if name == "var_steps" and model == "det":  # DET predicts no variance
                assert row[col] is None and row[f"{col}_pooled"] is None
            else:
                assert row[col] == pytest.approx(np.mean(paired))
                assert row[f"{col}_pooled"] == pytest.approx(np.mean(pooled))
        fwd = [r.action_counts[:, 0].sum() / r.length.sum() for r in runs]
        assert row["forward_share"] == pytest.approx(np.mean(fwd))
        clones = [np.mean(r.action_counts[:, 0] == r.length) for r in runs]
        assert row["forward_clone_rate"] == pytest.approx(np.mean(clones))
        assert 0 < row["forward_clone_rate"] < 1
        assert row["dither_rate"] is None
        for col in ("explored_fraction", "map_accuracy"):
            assert row[col] == pytest.approx(np.mean([getattr(r, col) for r in runs]))


def test_summary_over_one_seed_is_over_episodes():
    results = _results(seeds=(0,))
    rows = {(r["model"], r["level"]): r for r in summarise(results)}
    row = rows[("bayes", 0.5)]
    (noisy,) = [r for r in results if (r.model, r.level) == ("bayes", 0.5)]
    (clean,) = [r for r in results if (r.model, r.level) == ("bayes", 0.0)]
    assert row["ci_method"] == "normal over episodes" and row["train_seeds"] == 1
    assert row["mean_reward"] == pytest.approx(noisy.episode_return.mean())
    assert row["ci95"] == row["episode_ci95"] == pytest.approx(
        sps.norm.ppf(0.975) * sps.sem(noisy.episode_return))
    drop = clean.episode_return - noisy.episode_return
    assert row["drop"] == pytest.approx(drop.mean())
    assert row["drop_ci95"] == pytest.approx(sps.norm.ppf(0.975) * sps.sem(drop))
    coll = noisy.collided.astype(float)
    assert row["collision_ci95"] == pytest.approx(sps.norm.ppf(0.975) * sps.sem(coll))
    assert row["survival_ci95"] == pytest.approx(sps.norm.ppf(0.975) * sps.sem(1 - coll))
    assert row["collision_ci95"] > 0
    # the McNemar p of survival, from the discordant pairs counted here
    b = int(np.sum(~clean.collided & noisy.collided))
    c = int(np.sum(clean.collided & ~noisy.collided))
    want = 1.0 if b + c == 0 else sps.binomtest(min(b, c), b + c).pvalue
    assert row["survival_mcnemar_p"] == pytest.approx(want)


def test_summary_without_optional_fields():
    res = [run("det", lv, 0, var=False, maps=False, dither=0.2 if lv else None)
           for lv in (0.0, 0.5)]
    res = [res[0], dataclasses.replace(res[1], perturbation="dither")]
    rows = {r["perturbation"]: r for r in summarise(res)}
    clean, dither = rows["gaussian"], rows["dither"]
    for col in ("noise_detection_auroc", "noise_detection_auroc_pooled",
                "action_variance_median", "action_variance_p90", "clean_variance_median",
                "explored_fraction", "map_accuracy"):
        assert clean[col] is None, col
    assert dither["dither_rate"] == 0.2 and clean["dither_rate"] is None
    # a dither level is compared with the clean one (its own pairs), not skipped
    assert dither["survival_mcnemar_p"] is not None and clean["survival_mcnemar_p"] is None
    one = dataclasses.replace(res[0], episode_return=np.array([3.0]), length=np.array([2]),
                              seed_index=np.array([0]), collided=np.array([False]),
                              truncated=np.array([False]), action_counts=None,
                              change_count=None)
    (row,) = summarise([one])
    assert row["reward_std"] == 0.0 and row["seed_std"] == 0.0
    assert row["forward_share"] is None and row["forward_clone_rate"] is None
    assert row["action_change_rate"] is None
    # two episodes: the sample std (ddof 1); a one-step forward episode: forward share 1
    two = dataclasses.replace(one, episode_return=np.array([3.0, 5.0]), length=np.array([1, 3]),
                              seed_index=np.array([0, 0]), collided=np.array([False, False]),
                              truncated=np.array([False, False]))
    (row,) = summarise([two])
    assert row["reward_std"] == pytest.approx(np.std([3.0, 5.0], ddof=1))
    step = dataclasses.replace(one, length=np.array([1]), action_counts=np.array([[1, 0, 0]]))
    (row,) = summarise([step])
    assert row["forward_share"] == 1.0 and row["forward_clone_rate"] == 1.0


def test_compare_models_skips_what_it_cannot_compare():
    res = _results()
    dith = [dataclasses.replace(r, perturbation="dither") for r in res if r.level]
    comps = compare_models(res + dith)
    assert [(c["perturbation"], c["level"]) for c in comps] == [("gaussian", 0.5)]
    assert compare_models([r for r in res if r.model == "bayes"]) == []
    (c,) = comps
    b = [c0.episode_return.mean() - r.episode_return.mean() for r, c0 in
         zip(*[[x for x in res if (x.model, x.level) == ("bayes", lv)] for lv in (0.5, 0.0)],
             strict=True)]
    d = [c0.episode_return.mean() - r.episode_return.mean() for r, c0 in
         zip(*[[x for x in res if (x.model, x.level) == ("det", lv)] for lv in (0.5, 0.0)],
             strict=True)]
    assert c["diff"] == pytest.approx(np.mean(b) - np.mean(d))
    assert c["p_value"] == pytest.approx(sps.ttest_ind(b, d, equal_var=False).pvalue)
    sb = [r.collided.mean() - c0.collided.mean() for r, c0 in
          zip(*[[x for x in res if (x.model, x.level) == ("bayes", lv)] for lv in (0.5, 0.0)],
              strict=True)]
    sd = [r.collided.mean() - c0.collided.mean() for r, c0 in
          zip(*[[x for x in res if (x.model, x.level) == ("det", lv)] for lv in (0.5, 0.0)],
              strict=True)]
    assert c["survival_drop_diff"] == pytest.approx(np.mean(sb) - np.mean(sd))
    assert abs(c["survival_drop_diff"]) > 0.1  # the case has a survival difference to find
    # with one seed per model there is no survival comparison over seeds
    (c1,) = compare_models(_results(seeds=(0,)))
    assert c1["survival_drop_diff"] is None and c1["survival_p_value"] is None


def _constant(returns):
    return dataclasses.replace(run("constant", 0.0, 0), episode_return=np.asarray(returns, float))


def test_sanity_checks_parts_1_and_5_against_scipy():
    res = _results()
    const = _constant(np.full(E, 7.0))
    rows = summarise(res + [const])
    checks = {(c.model, c.name): c for c in sanity_checks(rows, res + [const])}
    for model in ("bayes", "det"):
        clean = [r for r in res if (r.model, r.level) == (model, 0.0)]
        d = [r.episode_return.mean() - 7.0 for r in clean]
        p = sps.ttest_1samp(d, 0.0, alternative="greater").pvalue
        c = checks[(model, PARTS[0])]
        assert c.passed == (p < 0.05)
        assert c.text == (f"{np.mean([r.episode_return.mean() for r in clean]):.2f} vs 7.00, "
                          f"p = {p:.2g}, one-sided t-test over 2 training seeds")
        rate = {(r["model"], r["level"]): r for r in rows}[(model, 0.5)]["action_change_rate"]
        c5 = checks[(model, PARTS[4])]
        assert c5.passed == (rate > 0.01)
        assert c5.text == f"action_change_rate {rate:.2%} at σ = 0.5"
    # one seed: the per-episode differences, paired
    one = _results(seeds=(0,))
    const = _constant(np.linspace(9.0, 12.0, E))
    (c,) = [c for c in sanity_checks(summarise(one + [const]), one + [const])
            if c.model == "bayes" and c.name == PARTS[0]]
    (clean,) = [r for r in one if (r.model, r.level) == ("bayes", 0.0)]
    p = sps.ttest_1samp(clean.episode_return - const.episode_return, 0.0,
                        alternative="greater").pvalue
    assert c.passed == (p < 0.05)
    assert c.text.endswith(f"p = {fmt_p(p)}, one-sided paired t-test over {E} episodes, "
                           "one training seed")


def test_sanity_checks_without_constant_or_noise():
    res = [r for r in _results() if r.level == 0.0]
    rows = summarise(res)
    checks = sanity_checks(rows, res)
    assert [(c.model, c.name, c.passed, c.text) for c in checks] == [
        (m, part, False, text) for m in ("bayes", "det")
        for part, text in ((PARTS[0], "no constant baseline evaluated"),
                           (PARTS[4], "no perturbed Gaussian level"))]
    # a change rate of exactly 1% does not pass ("more than 1%")
    full = _results()
    rows = [{**r, "action_change_rate": 0.01} if r["level"] == 0.5 else r
            for r in summarise(full)]
    part5 = [c for c in sanity_checks(rows, full) if c.name == PARTS[4]]
    assert [c.passed for c in part5] == [False, False]
    rows = [{**r, "action_change_rate": None} if r["level"] == 0.5 else r for r in rows]
    assert all(c.text == "no perturbed Gaussian level"
               for c in sanity_checks(rows, full) if c.name == PARTS[4])


def _row(model, level, drop, drop_ci, mean=5.0, ci=0.5, space="metres"):
    return {"model": model, "perturbation": "gaussian", "level": level, "drop": drop,
            "drop_ci95": drop_ci, "mean_reward": mean, "ci95": ci, "level_space": space}


def _comp(level, diff, significant, test="Welch t over training seeds"):
    return {"perturbation": "gaussian", "level": level, "diff": diff,
            "significant": significant, "test": test}


def test_robustness_sentences():
    rows = [_row(m, lv, 1.0 + lv, 0.25) for m in ("bayes", "det") for lv in (0.1, 0.2, 0.3)]
    less = [_comp(0.1, -1.0, True), _comp(0.2, -0.5, True), _comp(0.3, 0.2, False)]
    assert verdict(rows, less) == (
        "Bayes degrades less than DET: its reward drop from clean is significantly smaller at "
        "2 of 3 perturbed levels, significantly larger at 0, and not distinguishable at 1 "
        "(Welch t over training seeds, Holm-corrected across levels at 0.05); at gaussian 0.3 "
        "m Bayes dropped by 1.30 ± 0.25 and DET by 1.30 ± 0.25 (mean reward 5.00 ± 0.50 vs "
        "5.00 ± 0.50).")
    more = [_comp(0.1, 1.0, True), _comp(0.2, 0.5, True), _comp(0.3, -0.2, False)]
    assert verdict(rows, more).startswith("Bayes degrades more than DET: its reward drop from "
                                          "clean is significantly smaller at 0 of 3 perturbed "
                                          "levels, significantly larger at 2, and not "
                                          "distinguishable at 1")
    # a majority is more than half: 2 of 4 is none
    half = [*less[:2], _comp(0.3, 0.1, False), _comp(0.05, 0.1, False)]
    rows4 = rows + [_row(m, 0.05, 0.1, 0.1) for m in ("bayes", "det")]
    assert verdict(rows4, half).startswith("The evidence does not show that Bayes degrades "
                                           "less than DET: its reward drop from clean is "
                                           "significantly smaller at 2 of 4")
    assert verdict(rows, [_comp(0.1, -1.0, True), _comp(0.2, 1.0, True),
                          _comp(0.3, 0.0, False)]).startswith("The evidence does not show")
    assert verdict(rows, []) == ("Only one model or no perturbed level was evaluated, so no "
                                 "comparison is made.")
    # the worst level is the largest Gaussian one, whatever the order
    assert "at gaussian 0.3 m" in verdict(rows, less[::-1])


def test_gain_note_names_who_gained():
    comps = [_comp(0.3, 0.0, False)]
    for b, d, note in ((-1.0, 1.0, "raised Bayes's mean reward"),
                       (1.0, -1.0, "raised DET's mean reward"),
                       (-1.0, -1.0, "raised Bayes and DET's mean reward")):
        rows = [_row("bayes", 0.3, b, 0.5), _row("det", 0.3, d, 0.5)]
        text = verdict(rows, comps)
        assert text.endswith(f"; there the perturbation {note} (a negative drop is a gain).")
    rows = [_row("bayes", 0.3, -0.5, 0.5), _row("det", 0.3, 0.0, 0.5, space="normalised")]
    assert "drop is a gain" not in verdict(rows, comps)  # drop + CI = 0 is no gain
    assert "0.3 m Bayes" in verdict(rows, comps)
    rows = [_row("bayes", 0.3, 1.0, 0.5, space="normalised"), _row("det", 0.3, 1.0, 0.5)]
    assert "0.3 (normalised) Bayes" in verdict(rows, comps)
    rows = [_row("bayes", 0.3, 1.0, 0.5, space=None), _row("det", 0.3, 1.0, 0.5)]
    assert "0.3 (normalised) Bayes" in verdict(rows, comps)


def test_verdict_with_the_gate():
    rows = [_row(m, 0.3, 1.0, 0.5) for m in ("bayes", "det")]
    comps = [_comp(0.3, -1.0, True)]
    robust = verdict(rows, comps)
    ok = [Check(p, m, True, "") for m in ("bayes", "det") for p in PARTS]
    assert verdict(rows, comps, ok) == f"Both agents pass the competence gate. {robust}"
    bad = ok[:1] + [Check(PARTS[2], "det", False, ""), Check(PARTS[1], "det", False, "")]
    none = "so these results make no claim about robustness either way"
    assert verdict(rows, comps, bad) == (
        f"The competence gate fails (det: uses its eyes; det: not a straight-line driver), "
        f"{none}: an agent that does not drive, or does not react to its input, shows no drop "
        f"under noise whatever its design.")
    assert verdict(rows, comps, []).startswith("The competence gate fails (no agent "
                                               "evaluated), ")
    assert verdict(rows, comps, ok, too_few="too few episodes for the gate (x)") == (
        f"Too few episodes for the gate (x), {none}.")


def test_number_formats():
    assert fmt2(-0.004) == "0.00" and fmt2(1.236) == "1.24" and fmt2(-1.5) == "-1.50"
    assert fmt_level(0.5) == "0.5" and fmt_level(2.0) == "2"
    assert fmt(math.inf) == "inf" and fmt(1234.5) == "1.23e+03" and fmt(12345.6) == "1.235e+04"
    assert fmt(9999.4) == "1e+04" and fmt(0.012345) == "0.0123"
    assert fmt_p(math.nan) == "nan" and fmt_p(0.01234) == "0.012"
    assert fmt_p(1e-4) == "0.0001" and fmt_p(9e-5) == "< 1e-4"
    assert stats.Z95 == pytest.approx(sps.norm.ppf(0.975), rel=1e-15)


def test_summary_edges_of_the_per_step_scores_and_seeds():
    """The detection AUROC of a model with no variance (constant, like DET), of a result with
    one side of the scores missing, or with every step unscored, is None; a step scored on
    one image only is left out of both AUROCs; the eval-seed spread with two eval seeds."""
    base = run("bayes", 0.5, 0)
    const = dataclasses.replace(base, model="constant")
    half = dataclasses.replace(base, clean_var_steps=None)
    blank = dataclasses.replace(base, var_steps=np.full((E, T), np.nan))
    for r in (const, half, blank):
        (row,) = summarise([dataclasses.replace(r, level=0.0), r])[1:]
        assert row["noise_detection_auroc"] is None and row["noise_detection_auroc_pooled"] is None
    one_side = base.clean_var_steps.copy()
    one_side[:, 0] = np.nan  # the first step scored on the perturbed image only
    r = dataclasses.replace(base, clean_var_steps=one_side)
    (row,) = summarise([dataclasses.replace(r, level=0.0), r])[1:]
    a, b = r.var_steps.ravel(), one_side.ravel()
    ok = ~np.isnan(a) & ~np.isnan(b)
    assert row["noise_detection_auroc_pooled"] == pytest.approx(_pooled_auroc(a[ok], b[ok]))
    assert row["noise_detection_auroc"] == pytest.approx(_paired(a[ok], b[ok]))
    two = dataclasses.replace(base, level=0.0, seed_index=np.arange(E) % 2)
    (row,) = summarise([two])
    means = [two.episode_return[two.seed_index == s].mean() for s in (0, 1)]
    assert row["seed_std"] == pytest.approx(np.std(means, ddof=1))
    # one episode of one step: the per-step rates divide by that one step
    tiny = dataclasses.replace(base, level=0.0, episode_return=np.array([1.0]),
                               length=np.array([1]),
                               seed_index=np.array([0]), collided=np.array([False]),
                               truncated=np.array([False]), change_count=np.array([1]),
                               action_var_sum=np.array([0.5]), override_count=np.array([1]),
                               prob_shift_sum=np.array([0.25]), signal_sq=np.array([1.0]),
                               noise_sq=np.array([0.1]), action_counts=np.array([[1, 0, 0]]),
                               var_steps=None, clean_var_steps=None, ent_steps=None,
                               clean_ent_steps=None, explored_fraction=None, map_accuracy=None)
    (row,) = summarise([tiny])
    assert row["action_change_rate"] == 1.0 and row["action_variance"] == 0.5
    assert row["override_rate"] == 1.0 and row["prob_shift"] == 0.25


def test_compare_models_unequal_seeds_and_alpha():
    res = _results()
    one_det = [r for r in res if not (r.model == "det" and r.train_seed == 1)]
    (c,) = compare_models(one_det)  # 2 Bayes seeds, 1 DET seed: no Welch over seeds
    assert c["test"] == "paired normal over episodes" and c["survival_drop_diff"] is None
    p = compare_models(res)[0]["p_value"]
    assert compare_models(res, alpha=p * 1.01)[0]["significant"]
    assert not compare_models(res, alpha=p * 0.99)[0]["significant"]


def test_robustness_picks_the_largest_gaussian_level_and_needs_a_majority():
    rows = [_row(m, lv, 1.0, 0.25) for m in ("bayes", "det") for lv in (0.1, 0.5)]
    rows += [{**_row(m, 0.9, 2.0, 0.25), "perturbation": "fgsm"} for m in ("bayes", "det")]
    comps = [_comp(0.1, 0.5, False), _comp(0.5, 0.5, False),
             {**_comp(0.9, 0.5, False), "perturbation": "fgsm"}]
    text = verdict(rows, comps)
    assert "at gaussian 0.5 m" in text  # not fgsm 0.9, the larger level of another kind
    # "more" needs more than half of the levels: 1 of 4, or 2 of 4, is no majority
    rows4 = [_row(m, lv, 1.0, 0.25) for m in ("bayes", "det") for lv in (0.1, 0.2, 0.3, 0.4)]
    for k in (1, 2):
        comps4 = [_comp(lv, 1.0, i < k) for i, lv in enumerate((0.1, 0.2, 0.3, 0.4))]
        assert verdict(rows4, comps4).startswith("The evidence does not show"), k
    comps4 = [_comp(lv, 1.0, i < 3) for i, lv in enumerate((0.1, 0.2, 0.3, 0.4))]
    assert verdict(rows4, comps4).startswith("Bayes degrades more than DET")


def test_sanity_checks_at_a_top_level_of_one_and_missing_rows():
    res = [dataclasses.replace(r, level=1.0) if r.level else r for r in _results()]
    rows = summarise(res)
    part5 = {c.model: c for c in sanity_checks(rows, res) if c.name == PARTS[4]}
    assert part5["bayes"].text.endswith("at σ = 1")  # sigma 1 is a perturbed level
    # no summary rows at all, or none for one agent at the top level
    assert {c.text for c in sanity_checks([], res) if c.name == PARTS[4]} == {
        "no perturbed Gaussian level"}
    no_det_top = [r for r in rows if not (r["model"] == "det" and r["level"] == 1.0)]
    part5 = {c.model: c for c in sanity_checks(no_det_top, res) if c.name == PARTS[4]}
    assert part5["det"].text == "no perturbed Gaussian level" and not part5["det"].passed
    assert part5["bayes"].text.startswith("action_change_rate")
