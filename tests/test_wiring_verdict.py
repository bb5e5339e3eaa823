"""The wiring behind the verdict, against independent references (issue 42): scipy's tests,
hand-counted discordant pairs and action counts, and the gate's CSV recomputed from the
episodes. Each case is built so that the plausible wrong wirings give a different answer:
the two arms swapped, raw p < alpha instead of Holm, concordant pairs in McNemar, another rule
for "only forward", Student's degrees of freedom in place of Welch's."""

from __future__ import annotations

import csv
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as sps

from bac.eval.levels import LevelResult
from bac.report import gate, results, stats
from bac.report.verdict import compare_models, summarise, verdict
from envs.contract import EnvContract

E = 6  # episodes per level and training seed


def result(model, pert, level, returns, collided=None, seed=0, counts=None, length=None):
    """A LevelResult of E episodes with the given returns (and collisions / action counts)."""
    returns = np.asarray(returns, np.float64)
    n = returns.size
    collided = np.zeros(n, bool) if collided is None else np.asarray(collided, bool)
    length = np.full(n, 20) if length is None else np.asarray(length)
    z = np.zeros(n)
    return LevelResult(
        model=model, perturbation=pert, level=level, seed_index=np.arange(n) % 2,
        episode_return=returns, length=length, collided=collided, truncated=~collided,
        action_var_sum=z, override_count=z.astype(int), signal_sq=np.ones(n), noise_sq=z,
        frame=np.zeros((2, 2)), train_seed=seed,
        action_counts=None if counts is None else np.asarray(counts))


# A zero-mean pattern over the episodes: the per-seed mean drop is exactly the one designed.
WOBBLE = np.array([0.3, -0.2, 0.1, -0.3, 0.2, -0.1])
CLEAN = np.array([10.0, 12.0, 9.0, 11.0, 10.5, 8.5])
# Per-seed reward drops (3 training seeds) of each arm at each perturbed Gaussian level.
# Level 0.1: Bayes clearly lower (scipy p ~ 2e-4); 0.2 and 0.3: p ~ 0.037 and ~ 0.041, below
# 0.05 on their own but not after Holm (0.037 > 0.05 / 3 stops the step-down); 0.4: Bayes
# higher (the sign flips; p ~ 0.15).
DROPS = {
    0.1: ([1.0, 1.2, 0.8], [3.0, 3.3, 2.9]),
    0.2: ([1.0, 2.0, 1.5], [2.4, 3.4, 2.6]),
    0.3: ([0.5, 1.5, 1.0], [1.8, 2.6, 2.0]),
    0.4: ([3.0, 4.5, 2.0], [1.0, 2.5, 1.1]),
}


def _seed_results():
    out = []
    for seed in range(3):
        for i, model in enumerate(("bayes", "det")):
            clean = CLEAN + seed
            out.append(result(model, "gaussian", 0.0, clean, seed=seed))
            for level, drops in DROPS.items():
                out.append(result(model, "gaussian", level,
                                  clean - drops[i][seed] + WOBBLE, seed=seed))
    return out


def _holm(p, alpha=0.05):
    """Holm's step-down, written out from its definition."""
    order = np.argsort(p)
    reject = np.zeros(len(p), bool)
    for k, i in enumerate(order):
        if p[i] > alpha / (len(p) - k):
            break
        reject[i] = True
    return reject.tolist()


def test_compare_models_over_seeds_matches_scipy_welch_and_holm():
    comps = {c["level"]: c for c in compare_models(_seed_results())}
    assert sorted(comps) == sorted(DROPS)  # the clean level is no comparison
    ps = []
    for level, (b, d) in DROPS.items():
        c = comps[level]
        ref = sps.ttest_ind(b, d, equal_var=False)
        ci = ref.confidence_interval(0.95)
        assert c["test"] == "Welch t over training seeds"
        # Bayes minus DET: negative where Bayes lost less
        assert c["diff"] == pytest.approx(np.mean(b) - np.mean(d), abs=1e-9)
        assert np.sign(c["diff"]) == np.sign(np.mean(b) - np.mean(d)) != 0
        assert c["p_value"] == pytest.approx(ref.pvalue, rel=1e-6)
        assert c["ci95"] == pytest.approx((ci.high - ci.low) / 2, rel=1e-6)
        ps.append(ref.pvalue)
    raw = [p < 0.05 for p in ps]
    holm = _holm(np.array(ps))
    assert raw != holm  # the case tells the two apart: three raw rejections, one after Holm
    assert holm == [True, False, False, False] and sum(raw) == 3
    assert [comps[lv]["significant"] for lv in DROPS] == holm
    assert comps[0.4]["diff"] > 0 and comps[0.1]["diff"] < 0


def test_verdict_reads_holm_not_raw_p():
    results = _seed_results()
    rows = summarise(results)
    comps = compare_models(results)
    text = verdict(rows, comps)
    # raw p < 0.05 would count 3 of 4 levels as "significantly smaller"; Holm counts 1
    assert text.startswith("The evidence does not show that Bayes degrades less than DET")
    assert "significantly smaller at 1 of 4" in text and "significantly larger at 0" in text
    # the drops it quotes are those of the largest level, Bayes and DET in that order
    b, d = DROPS[0.4]
    assert f"Bayes dropped by {np.mean(b):.2f}" in text and f"DET by {np.mean(d):.2f}" in text


def test_compare_models_one_seed_is_the_paired_normal_test():
    """One training seed: the episodes' drop differences, paired; normal approximation."""
    clean = CLEAN
    b_noisy = clean - np.array([1.0, 0.5, 1.5, 0.0, 1.2, 0.8])
    d_noisy = clean - np.array([2.0, 1.5, 1.0, 2.5, 1.0, 2.2])
    res = [result("bayes", "gaussian", 0.0, clean), result("det", "gaussian", 0.0, clean),
           result("bayes", "gaussian", 0.5, b_noisy), result("det", "gaussian", 0.5, d_noisy)]
    (c,) = compare_models(res)
    x = (clean - b_noisy) - (clean - d_noisy)
    se = x.std(ddof=1) / np.sqrt(x.size)
    assert c["test"] == "paired normal over episodes"
    assert c["diff"] == pytest.approx(x.mean())
    assert c["ci95"] == pytest.approx(sps.norm.ppf(0.975) * se, rel=1e-9)
    assert c["p_value"] == pytest.approx(2 * sps.norm.sf(abs(x.mean()) / se), rel=1e-9)


# Collisions per training seed (6 episodes each): clean, then at sigma 0.5.
SURVIVAL = {
    0: ([0, 0, 0, 1, 0, 0], [1, 1, 0, 1, 0, 0]),
    1: ([0, 1, 0, 0, 0, 0], [1, 0, 1, 0, 1, 0]),
    2: ([0, 0, 1, 1, 0, 0], [0, 0, 1, 1, 0, 0]),
}


def test_survival_mcnemar_counts_the_discordant_pairs():
    res = []
    for seed, (clean, noisy) in SURVIVAL.items():
        for model in ("bayes", "det"):
            res.append(result(model, "gaussian", 0.0, CLEAN, clean, seed=seed))
            # DET crashes the clean way at sigma 0.5 (no discordant pair)
            res.append(result(model, "gaussian", 0.5, CLEAN - 1,
                              noisy if model == "bayes" else clean, seed=seed))
    rows = {(r["model"], r["level"]): r for r in summarise(res)}
    # by hand, survived clean and crashed noisy (b) / crashed clean and survived noisy (c):
    # seed 0: episodes 0, 1 -> b = 2; seed 1: episodes 0, 2, 4 -> b = 3, episode 1 -> c = 1;
    # seed 2: none. The concordant pairs (9 survived both, 3 crashed both) do not enter.
    b, c = 5, 1
    want = sps.binomtest(min(b, c), b + c, 0.5).pvalue  # exact two-sided: 14/64
    assert want == pytest.approx(14 / 64)
    assert rows[("bayes", 0.5)]["survival_mcnemar_p"] == pytest.approx(want, rel=1e-9)
    assert rows[("det", 0.5)]["survival_mcnemar_p"] == 1.0  # no discordant pair
    assert rows[("bayes", 0.0)]["survival_mcnemar_p"] is None
    surv = [1 - np.mean(noisy) for _, noisy in SURVIVAL.values()]
    assert rows[("bayes", 0.5)]["survival_rate"] == pytest.approx(np.mean(surv))
    # the survival comparison over seeds: Welch on the per-seed survival drops
    (comp,) = compare_models(res)
    sb = [np.mean(noisy) - np.mean(clean) for clean, noisy in SURVIVAL.values()]
    assert sb == pytest.approx([1 / 3, 1 / 3, 0.0])
    assert comp["survival_drop_diff"] == pytest.approx(np.mean(sb))  # DET's drops are all 0
    # Welch with one zero-variance side is the one-sample t-test of the other (n - 1 df)
    assert comp["survival_p_value"] == pytest.approx(sps.ttest_1samp(sb, 0.0).pvalue, rel=1e-9)


def test_welch_unequal_samples_against_scipy_and_tables():
    """Unequal sizes and variances, where Student's pooled df (4) and Welch's differ."""
    a, b = [1.0, 2.0, 3.0, 10.0], [3.0, 4.0]
    diff, ci, p = stats.welch(a, b)
    ref = sps.ttest_ind(a, b, equal_var=False)
    assert ref.df == pytest.approx(3.3348, abs=1e-4)
    assert diff == 0.5
    assert p == pytest.approx(0.82583, abs=1e-5) and p == pytest.approx(ref.pvalue, rel=1e-9)
    assert ci == pytest.approx(6.3239, abs=1e-4)
    ci_ref = ref.confidence_interval(0.95)
    assert ci == pytest.approx((ci_ref.high - ci_ref.low) / 2, rel=1e-9)
    # with Student's df = 4 the half-width would be 2.776 * se = 5.26
    student = sps.ttest_ind(a, b, equal_var=True)
    assert abs(student.pvalue - p) > 1e-3


def test_one_sided_p_and_ci_against_scipy():
    x = np.array([0.3, 1.1, -0.2, 0.8, 0.5])
    assert stats.one_sided_p(x) == pytest.approx(
        sps.ttest_1samp(x, 0.0, alternative="greater").pvalue, rel=1e-9)
    assert stats.one_sided_p(x, t_dist=False) == pytest.approx(
        sps.norm.sf(x.mean() / (x.std(ddof=1) / np.sqrt(x.size))), rel=1e-9)
    mean, ci = stats.mean_ci95_t(x)
    lo, hi = sps.t.interval(0.95, x.size - 1, loc=x.mean(), scale=sps.sem(x))
    assert mean == pytest.approx(x.mean()) and ci == pytest.approx((hi - lo) / 2, rel=1e-9)
    mean, ci = stats.mean_ci95(x)
    assert ci == pytest.approx(sps.norm.ppf(0.975) * sps.sem(x), rel=1e-9)
    for df in (1.5, 3.3348, 7.0, 40.0):
        for t in (-2.5, -0.3, 0.0, 1.7, 6.0):
            assert stats.t_cdf(t, df) == pytest.approx(sps.t.cdf(t, df), abs=1e-10)
        for q in (0.01, 0.3, 0.975):
            assert stats.t_quantile(q, df) == pytest.approx(sps.t.ppf(q, df), abs=1e-8)
    for a_, b_, x_ in ((0.5, 0.5, 0.2), (2.0, 3.0, 0.9), (5.0, 1.5, 0.05)):
        assert stats.betainc(a_, b_, x_) == pytest.approx(sps.beta.cdf(x_, a_, b_), abs=1e-10)
    for k, n in ((0, 5), (3, 10), (9, 20)):
        assert stats.binom_cdf(k, n, 0.3) == pytest.approx(sps.binom.cdf(k, n, 0.3), rel=1e-9)


# ------------------------------------------------------------------------- the gate's columns

# Action counts [E, 3] of the clean episodes of two training seeds, each episode 20 steps:
# an all-forward episode (a clone) next to one that turns once (19/20 forward: no clone).
COUNTS = {
    0: [[20, 0, 0], [19, 1, 0], [20, 0, 0], [12, 4, 4], [19, 0, 1], [0, 10, 10]],
    1: [[19, 1, 0], [20, 0, 0], [5, 5, 10], [18, 1, 1], [19, 1, 0], [10, 10, 0]],
}
CLONES = {0: 2 / 6, 1: 1 / 6}  # counted by hand: episodes with 20 of 20 steps forward


class ClockState(NamedTuple):
    t: jax.Array


class ClockEnv(EnvContract):
    """Episodes of 20 steps whatever the actions, never a collision; the image shows t / 20."""

    num_actions = 3
    observation_shape = (2, 2, 1)

    def reset(self, key, pose=None):
        return ClockState(jnp.int32(0)), jnp.zeros((2, 2, 1), jnp.float32)

    def step(self, state, action):
        t = state.t + 1
        done = t >= 20
        new = ClockState(jnp.where(done, 0, t))
        obs = jnp.full((2, 2, 1), new.t / 20.0, jnp.float32)
        return new, obs, jnp.float32(1.0), done, {"collision": jnp.bool_(False)}


def turns_once(params, obs):
    """Forward, except that the odd rows of the batch turn (action 1) at t = params["at"]."""
    t = jnp.round(obs[:, 0, 0, 0] * 20)
    odd = jnp.arange(obs.shape[0]) % 2 == 1
    p = jax.nn.one_hot(jnp.where(odd & (t == params["at"]), 1, 0), 3)
    return p, jnp.zeros(p.shape + (3,))


class _Model(NamedTuple):
    name: str
    apply: object


def test_gate_episodes_clone_rule_and_shares():
    eps = gate.gate_episodes(ClockEnv(), turns_once, {"at": 10}, episodes=4, max_steps=20)
    np.testing.assert_array_equal(eps.length, 20)
    np.testing.assert_array_equal(eps.action_counts, [[20, 0, 0], [19, 1, 0]] * 2)
    assert eps.forward_clone.tolist() == [True, False, True, False]
    assert eps.survived.all()
    row = gate.gate_row(eps, 0.5)
    assert row["forward_clone_rate"] == 0.5
    assert row["action_share_0"] == pytest.approx(78 / 80)
    assert row["action_share_1"] == pytest.approx(2 / 80) and row["action_share_2"] == 0.0
    assert row["max_action_share"] == pytest.approx(78 / 80)
    assert row["survival"] == 1.0 and row["reward"] == 20.0


def test_gate_csv_recomputed_from_episodes_csv(tmp_path):
    rets = {0: [20, 18, 20, 15, 19, 3], 1: [17, 20, 9, 16, 18, 12]}
    crashed = {0: [0, 1, 0, 0, 0, 1], 1: [1, 0, 1, 0, 0, 0]}
    clean = [result("bayes", "gaussian", 0.0, rets[s], crashed[s], seed=s, counts=COUNTS[s])
             for s in (0, 1)]
    rows = gate.seed_rows(ClockEnv(), _Model("bayes", turns_once), [{"at": 10}, {"at": 99}],
                          clean, episodes=4, max_steps=20)
    results.write_gate_csv(rows, tmp_path / "gate.csv")
    results.write_episodes_csv(clean, tmp_path / "episodes.csv")
    with open(tmp_path / "gate.csv") as f:
        gate_csv = {int(r["train_seed"]): r for r in csv.DictReader(f)}
    with open(tmp_path / "episodes.csv") as f:
        episodes = list(csv.DictReader(f))
    for s in (0, 1):
        mine = [r for r in episodes if r["train_seed"] == str(s) and r["model"] == "bayes"
                and r["perturbation"] == "gaussian" and float(r["level"]) == 0.0]
        assert len(mine) == E
        g = gate_csv[s]
        assert float(g["reward"]) == pytest.approx(np.mean([float(r["episode_return"])
                                                            for r in mine]))
        assert float(g["survival"]) == pytest.approx(np.mean([r["collided"] == "0"
                                                              for r in mine]))
        assert float(g["forward_clone_rate"]) == pytest.approx(CLONES[s])
        total = np.sum(COUNTS[s], 0)
        for a in range(3):
            assert float(g[f"action_share_{a}"]) == pytest.approx(total[a] / total.sum())
        assert float(g["max_action_share"]) == pytest.approx(total.max() / total.sum())
        assert g["model"] == "bayes"
        # the gate's own clean episodes (20 steps of reward 1, never a crash), whose 4 start
        # states (one every 25 steps) all show the same image: no swap changes an action
        assert float(g["sampled_survival"]) == 1.0 and float(g["sampled_reward"]) == 20.0
        assert int(g["swap_states"]) == 4 and float(g["image_swap_change"]) == 0.0
    # summarise's columns of the same episodes: the mean over the training seeds
    (row,) = summarise(clean)
    assert row["forward_clone_rate"] == pytest.approx(np.mean(list(CLONES.values())))
    fwd = [np.sum(np.asarray(COUNTS[s])[:, 0]) / (E * 20) for s in (0, 1)]
    assert row["forward_share"] == pytest.approx(np.mean(fwd))
