"""bac.eval: first-episode masking, metrics against references, outputs and CLI errors.

The protocol tests use a tiny stand-in env whose episode lengths are known from its own rules and
a linear-softmax actor (fast to compile). The end-to-end test builds two tiny checkpoints through
the trainer's API (config + checkpoint.save, no training) and runs `python -m bac eval-noise` in a
subprocess on the real MJX env.
"""

import csv
import dataclasses
import json
import math
from pathlib import Path
from typing import NamedTuple

import _eval_run
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac import eval as ev
from bac import report as rp
from bac.commands import eval_noise as eval_cli
from bac.eval import sweep
from bac.report import stats
from envs.contract import EnvContract

ROOT = Path(__file__).resolve().parents[1]

# --------------------------------------------------------------------------- stand-in env/actor


class ToyState(NamedTuple):
    t: jax.Array
    limit: jax.Array
    episode: jax.Array
    key: jax.Array


class ToyEnv(EnvContract):
    """Episodes last `limit` ~ U{2..8} steps (drawn at each reset); reward 1 per step in the
    first episode and 1000 in later ones (so scoring an auto-reset episode is visible); the
    episode ends in a collision iff its limit is odd. Observations depend on t only."""

    num_actions = 3
    observation_shape = (4, 4, 1)

    @staticmethod
    def obs_at(t):
        g = jnp.arange(16, dtype=jnp.float32).reshape(4, 4, 1)
        return 0.5 + 0.3 * jnp.sin(0.7 * t + 0.1 * g)

    def reset(self, key, pose=None):
        k1, k2 = jax.random.split(key)
        limit = jax.random.randint(k1, (), 2, 9)
        return ToyState(jnp.int32(0), limit, jnp.int32(0), k2), self.obs_at(0)

    def step(self, state, action):
        t = state.t + 1
        done = t >= state.limit
        collision = done & (state.limit % 2 == 1)
        reward = jnp.where(state.episode == 0, 1.0, 1000.0)
        k1, k2 = jax.random.split(state.key)
        new = ToyState(
            jnp.where(done, 0, t),
            jnp.where(done, jax.random.randint(k1, (), 2, 9), state.limit),
            state.episode + done,
            k2,
        )
        return new, self.obs_at(new.t), reward, done, {"collision": collision}


class ToyMapEnv(ToyEnv):
    """ToyEnv with the map metrics in info, from the step just ended (before auto-reset):
    after step t of the first episode explored_fraction = t / 10 and map_accuracy = 1 - t / 20,
    in later episodes 0.99 and 0.01 (so a value taken after the first episode is visible)."""

    def step(self, state, action):
        new, obs, reward, done, info = super().step(state, action)
        t = (state.t + 1).astype(jnp.float32)
        first = state.episode == 0
        info["explored_fraction"] = jnp.where(first, t / 10, 0.99)
        info["map_accuracy"] = jnp.where(first, 1 - t / 20, 0.01)
        return new, obs, reward, done, info


W = np.random.default_rng(0).normal(size=(16, 3)).astype(np.float32)


def toy_apply(params, obs):
    """Linear softmax 'actor' with covariance scale * (diag p - p p^T); no batch coupling."""
    p = jax.nn.softmax(obs.reshape(obs.shape[0], -1) @ params["w"])
    cov = params["scale"] * (jax.vmap(jnp.diag)(p) - p[:, :, None] * p[:, None, :])
    return p, cov


def toy_select(key, pm, pc, threshold=0.1):
    """Greedy with the authors' least-uncertain override."""
    a = jnp.argmax(pm, -1)
    var = jnp.diagonal(pc, axis1=-2, axis2=-1)
    chosen = jnp.take_along_axis(var, a[:, None], 1)[:, 0]
    over = (chosen > threshold) & (jnp.min(var, -1) < threshold)
    return jnp.where(over, jnp.argmin(var, -1), a).astype(jnp.int32), over


def toy_model(name="bayes", scale=1.0):
    return ev.Model(name, toy_apply, {"w": jnp.asarray(W), "scale": jnp.float32(scale)}, toy_select)


SETTINGS = ev.EvalSettings(
    episodes=12, max_steps=50, seeds=(0, 1, 2), gaussian_sigmas=(0.0, 0.05, 0.5),
    fgsm_epsilons=(0.2,), pgd_epsilons=(0.2,), pgd_steps=3, clip=False,
    noise_space="normalised",
)


# The fixture's tests are one xdist group: the slow figures test, scheduled first, would
# otherwise compute it on one worker and the others again on theirs.
ON_TOY = pytest.mark.xdist_group("evaluate-toy-results")


@pytest.fixture(scope="module")
def toy_results():
    """Results of both stand-in models; bayes with a covariance large enough to override."""
    env = ToyEnv()
    return ev.evaluate_model(env, toy_model("bayes", 1.0), SETTINGS) + ev.evaluate_model(
        env, toy_model("det", 0.0), SETTINGS
    )


def _get(results, model, pert, level):
    (r,) = [r for r in results if (r.model, r.perturbation, r.level) == (model, pert, level)]
    return r


# --------------------------------------------------------------------------------- protocol


@ON_TOY
def test_only_first_episode_counts(toy_results):
    for r in toy_results:
        assert r.length.shape == (12,)
        # rewards of auto-reset episodes are 1000 each: none may leak into the score
        np.testing.assert_array_equal(r.episode_return, r.length)
        assert r.length.min() >= 2 and r.length.max() <= 8
        np.testing.assert_array_equal(r.collided, r.length % 2 == 1)
        assert not r.truncated.any()


@ON_TOY
def test_same_episodes_at_every_level(toy_results):
    # the toy env ignores actions, so common random numbers give identical episodes everywhere
    ref = _get(toy_results, "bayes", "gaussian", 0.0).length
    for r in toy_results:
        np.testing.assert_array_equal(r.length, ref)
    assert len(set(ref.tolist())) > 1  # and the episodes do differ from each other


def test_max_steps_truncates():
    short = ev.EvalSettings(**{**_fields(SETTINGS), "max_steps": 4, "fgsm_epsilons": (),
                               "pgd_epsilons": (), "gaussian_sigmas": (0.0,)})
    long = ev.EvalSettings(**{**_fields(short), "max_steps": 50})
    (s,) = ev.evaluate_model(ToyEnv(), toy_model(), short)
    (lo,) = ev.evaluate_model(ToyEnv(), toy_model(), long)
    np.testing.assert_array_equal(s.length, np.minimum(lo.length, 4))
    np.testing.assert_array_equal(s.truncated, lo.length > 4)
    np.testing.assert_array_equal(s.collided, lo.collided & (lo.length <= 4))


def _fields(settings):
    return {f: getattr(settings, f) for f in settings.__dataclass_fields__}


@ON_TOY
def test_action_variance_and_override_against_numpy(toy_results):
    # At sigma = 0 the observation at step t is obs_at(t); recompute the policy in numpy.
    r = _get(toy_results, "bayes", "gaussian", 0.0)
    var_sum = over_sum = 0.0
    for length in r.length:
        for t in range(length):
            x = np.asarray(ToyEnv.obs_at(t), np.float64).reshape(-1)
            logits = x @ W
            p = np.exp(logits - logits.max())
            p /= p.sum()
            var = p - p**2  # diagonal of diag(p) - p p^T
            a = int(np.argmax(p))
            over = var[a] > 0.1 and var.min() < 0.1
            var_sum += var[int(np.argmin(var))] if over else var[a]
            over_sum += over
    row = [x for x in rp.summarise(toy_results) if x["model"] == "bayes" and x["level"] == 0.0][0]
    assert row["action_variance"] == pytest.approx(var_sum / r.length.sum(), rel=1e-4)
    assert row["override_rate"] == pytest.approx(over_sum / r.length.sum(), abs=1e-9)
    assert 0 < row["override_rate"] < 1  # the override really is exercised
    det = [x for x in rp.summarise(toy_results) if x["model"] == "det"]
    assert all(x["action_variance"] == 0 and x["override_rate"] == 0 for x in det)


@ON_TOY
def test_snr_matches_unclipped_noise_power(toy_results):
    # E[sum n^2] = sigma^2 * pixels * steps; sum x^2 from the known clean observations.
    r = _get(toy_results, "det", "gaussian", 0.5)
    sig = sum(
        float(np.sum(np.asarray(ToyEnv.obs_at(t), np.float64) ** 2))
        for length in r.length
        for t in range(length)
    )
    assert r.signal_sq.sum() == pytest.approx(sig, rel=1e-5)
    expected = 10 * math.log10(sig / (0.5**2 * 16 * r.length.sum()))
    row = [x for x in rp.summarise(toy_results)
           if (x["model"], x["perturbation"], x["level"]) == ("det", "gaussian", 0.5)][0]
    assert row["snr_db"] == pytest.approx(expected, abs=0.5)
    clean = [x for x in rp.summarise(toy_results) if x["level"] == 0.0][0]
    assert clean["snr_db"] == math.inf


@ON_TOY
def test_attacks_stay_in_budget_and_no_nan(toy_results):
    for pert in ("fgsm", "pgd"):
        r = _get(toy_results, "bayes", pert, 0.2)
        clean = np.asarray(ToyEnv.obs_at(0))[:, :, 0]
        assert np.max(np.abs(r.frame - clean)) <= 0.2 + 1e-6
        assert np.all(np.isfinite(r.noise_sq)) and r.noise_sq.sum() > 0


# ------------------------------------------------------------------------------ map metrics

MAP_SETTINGS = ev.EvalSettings(
    episodes=12, max_steps=5, seeds=(0, 1, 2), gaussian_sigmas=(0.0,), fgsm_epsilons=(),
    pgd_epsilons=(), clip=False, noise_space="normalised",
)


def _metrics_messages(out: Path) -> list[dict]:
    """The /eval/metrics messages of out/eval-000.mcap, validated against their schema."""
    import jsonschema
    from mcap.reader import make_reader

    def no_nan(text):
        raise AssertionError(f"non-finite JSON constant {text}")

    msgs = []
    with open(out / "eval-000.mcap", "rb") as f:
        for schema, _, message in make_reader(f).iter_messages(topics=["/eval/metrics"]):
            spec = json.loads(schema.data)
            assert all("type" in v for v in spec["properties"].values())
            msg = json.loads(message.data, parse_constant=no_nan)
            jsonschema.validate(msg, spec)
            msgs.append(msg)
    return msgs


def _write_all(results, out: Path) -> tuple[list[dict], list[dict], str]:
    """summarise + every table and the MCAP; returns (results.csv rows, episodes.csv rows, md)."""
    out.mkdir()
    rows = rp.summarise(results)
    rp.write_csv(rows, out / "results.csv")
    rp.write_episodes_csv(results, out / "episodes.csv")
    rp.write_markdown(rows, rp.compare_models(results), SETTINGS, out / "results.md",
                      rp.sanity_checks(rows, results))
    rp.write_mcap(rows, results, "verdict", out)
    read = [list(csv.DictReader(open(out / n))) for n in ("results.csv", "episodes.csv")]
    return read[0], read[1], (out / "results.md").read_text()


def test_map_metrics_at_end_of_first_episode(tmp_path):
    (r,) = ev.evaluate_model(ToyMapEnv(), toy_model(), MAP_SETTINGS)
    assert r.truncated.any() and not r.truncated.all()
    # the value of the episode's last step: its done step, or step max_steps if cut there
    # (lengths are checked against the env's rules in test_only_first_episode_counts)
    steps = r.length
    np.testing.assert_allclose(r.explored_fraction, steps / 10, rtol=1e-6)
    np.testing.assert_allclose(r.map_accuracy, 1 - steps / 20, rtol=1e-6)
    rows, episodes, md = _write_all([r], tmp_path / "out")
    assert tuple(rows[0]) == rp.CSV_COLUMNS
    assert float(rows[0]["explored_fraction"]) == pytest.approx(np.mean(steps / 10))
    assert float(rows[0]["map_accuracy"]) == pytest.approx(np.mean(1 - steps / 20))
    for e in episodes:
        assert 0 <= float(e["explored_fraction"]) <= 1 and 0 <= float(e["map_accuracy"]) <= 1
    full = md.split("## Full table")[1]  # the summary table above has rows for bayes too
    (line,) = [ln for ln in full.splitlines() if ln.startswith("| bayes |")]
    assert "| explored_fraction | map_accuracy |" in md
    assert "—" not in "".join(line.split("|")[-3:-1])  # the map cells (last two) are filled
    (msg,) = _metrics_messages(tmp_path / "out")
    assert msg["explored_fraction"] == pytest.approx(float(rows[0]["explored_fraction"]))


@ON_TOY
def test_map_metrics_empty_without_map(toy_results, tmp_path):
    # ToyEnv's info has no map metrics (as an env made with mapping=False)
    assert all(r.explored_fraction is None and r.map_accuracy is None for r in toy_results)
    rows, episodes, md = _write_all(toy_results, tmp_path / "out")
    for row in rows + episodes:
        assert row["explored_fraction"] == "" and row["map_accuracy"] == ""
    table = [ln for ln in md.split("## Full table")[1].splitlines()
             if ln.startswith("| bayes |")]
    assert table and all(ln.endswith("| — | — |") for ln in table)
    msgs = _metrics_messages(tmp_path / "out")
    assert len(msgs) == len(rows) and not any("explored_fraction" in m for m in msgs)


# ------------------------------------------------------------------------------ statistics


@ON_TOY
def test_summary_ci_and_curves_against_numpy(toy_results):
    rows = rp.summarise(toy_results)
    r = _get(toy_results, "bayes", "fgsm", 0.2)
    row = [x for x in rows if (x["model"], x["perturbation"]) == ("bayes", "fgsm")][0]
    x = r.episode_return.astype(np.float64)
    assert row["mean_reward"] == pytest.approx(x.mean())
    assert row["ci95"] == pytest.approx(1.959964 * x.std(ddof=1) / np.sqrt(x.size), rel=1e-5)
    seeds = [x[r.seed_index == s].mean() for s in range(3)]
    assert row["seed_std"] == pytest.approx(np.std(seeds, ddof=1))
    y = np.array([3.0, 1.0, 4.0, 1.0, 5.0])
    np.testing.assert_allclose(stats.moving_average(y, 2), [3, 2, 2.5, 2.5, 3])
    np.testing.assert_allclose(stats.moving_average(y, 10), np.cumsum(y) / np.arange(1, 6))


def _fake(model, pert, level, returns):
    n = len(returns)
    z = np.zeros(n)
    return ev.LevelResult(model, pert, level, np.zeros(n, int), np.asarray(returns, float),
                          np.ones(n, int), z.astype(bool), z.astype(bool), z, z, z + 1, z,
                          np.zeros((4, 4)))


def test_verdict_follows_the_numbers():
    base = np.linspace(10, 20, 40)
    res = [_fake("bayes", "gaussian", 0.0, base), _fake("det", "gaussian", 0.0, base),
           _fake("bayes", "gaussian", 0.5, base - 1), _fake("det", "gaussian", 0.5, base - 8)]
    rows, comp = rp.summarise(res), rp.compare_models(res)
    assert rp.verdict(rows, comp).startswith("Bayes degrades less than DET")
    res[3] = _fake("det", "gaussian", 0.5, base - 1 + np.sin(np.arange(40)))
    assert rp.verdict(rp.summarise(res), rp.compare_models(res)).startswith(
        "The evidence does not show")
    assert "raised" not in rp.verdict(rows, comp)
    # DET gains 8 under noise (a negative drop), Bayes does not move: the verdict says so
    res[3] = _fake("det", "gaussian", 0.5, base + 8)
    text = rp.verdict(rp.summarise(res), rp.compare_models(res))
    assert text.startswith("Bayes degrades more than DET")
    assert "raised DET's mean reward" in text and "Bayes and" not in text


def test_settings_reject_bad_values():
    with pytest.raises(ValueError, match="eval.gaussian_sigmas"):
        ev.EvalSettings(gaussian_sigmas=(0.1, -0.2))
    with pytest.raises(ValueError, match="eval.episodes"):
        ev.EvalSettings(episodes=7, seeds=(0, 1))
    with pytest.raises(ValueError, match="eval.attack_loss"):
        ev.EvalSettings(attack_loss="kl")
    assert ev.EvalSettings(gaussian_sigmas=(0.3,)).levels("gaussian") == (0.0, 0.3)


# ------------------------------------------------------------ does the policy use its input


def _row(rows, model, pert, level):
    (r,) = [x for x in rows if (x["model"], x["perturbation"], x["level"]) == (model, pert, level)]
    return r


@ON_TOY
def test_no_action_change_or_shift_when_clean(toy_results):
    rows = rp.summarise(toy_results)
    for m in ("bayes", "det"):
        clean = _row(rows, m, "gaussian", 0.0)
        assert clean["action_change_rate"] == 0.0 and clean["prob_shift"] == 0.0
        noisy = _row(rows, m, "gaussian", 0.5)
        assert 0.0 <= noisy["action_change_rate"] <= 1.0 and noisy["prob_shift"] > 0.0
    # perturbed vs clean scores of the same states are identical at sigma = 0: AUROC 1/2
    assert _row(rows, "bayes", "gaussian", 0.0)["noise_detection_auroc"] == pytest.approx(0.5)
    assert all(r["noise_detection_auroc"] is None for r in rows if r["model"] == "det")


@ON_TOY
def test_variance_quantiles_against_numpy(toy_results):
    # At sigma = 0 the chosen action's variance of every scored step is known (numpy policy);
    # the median / p90 columns are its quantiles.
    r = _get(toy_results, "bayes", "gaussian", 0.0)
    vals = _numpy_chosen_vars(W.astype(np.float64), r.length)
    row = _row(rp.summarise(toy_results), "bayes", "gaussian", 0.0)
    assert row["action_variance_median"] == pytest.approx(np.median(vals), rel=1e-4)
    assert row["action_variance_p90"] == pytest.approx(np.quantile(vals, 0.9), rel=1e-4)


@ON_TOY
def test_each_level_draws_its_own_noise(toy_results):
    """Same episodes, independent noise: the level-0.5 noise is not the level-0.05 noise
    scaled (a single draw scaled across levels would make the levels one event)."""
    clean = _get(toy_results, "bayes", "gaussian", 0.0).frame
    z_small = (_get(toy_results, "bayes", "gaussian", 0.05).frame - clean) / 0.05
    z_big = (_get(toy_results, "bayes", "gaussian", 0.5).frame - clean) / 0.5
    assert np.std(z_small) == pytest.approx(1.0, abs=0.5)  # standard normal draws...
    assert np.std(z_big) == pytest.approx(1.0, abs=0.5)
    assert abs(np.corrcoef(z_small.ravel(), z_big.ravel())[0, 1]) < 0.8  # ...not the same one
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    g, _ = sweep.level_keys(keys, keys[:, None], jnp.int32(0), jnp.asarray([0.1, 0.1]))
    g2, _ = sweep.level_keys(keys, keys[:, None], jnp.int32(1), jnp.asarray([0.1, 0.1]))
    assert not np.array_equal(np.asarray(g), np.asarray(g2))  # the kind matters too


@ON_TOY
def test_dither_control_changes_actions_at_the_measured_rate(toy_results):
    """The dither rows mirror each perturbed Gaussian level: clean images (no noise), and the
    greedy action replaced by another at that level's measured change rate."""
    for model in ("bayes", "det"):
        for sigma in (0.05, 0.5):
            g = _get(toy_results, model, "gaussian", sigma)
            d = _get(toy_results, model, "dither", sigma)
            rate = g.change_count.sum() / g.length.sum()
            assert d.dither_rate == pytest.approx(rate)
            assert d.noise_sq.sum() == 0.0  # the image is the clean one
            n = d.length.sum()
            got = d.change_count.sum() / n
            assert abs(got - rate) <= 4 * math.sqrt(max(rate * (1 - rate), 1e-3) / n) + 1e-9
            np.testing.assert_array_equal(d.action_counts.sum(1), d.length)


class ToyDepthEnv(ToyEnv):
    """ToyEnv whose observations are depth / 8 m (so metres noise applies); the episode ends
    by the env's own truncation (info["truncated"]) iff its limit is even."""

    max_depth = 8.0

    def step(self, state, action):
        new, obs, reward, done, info = super().step(state, action)
        info["truncated"] = done & ~info["collision"]
        return new, obs, reward, done, info


def test_metres_noise_in_evaluator_and_env_truncations():
    settings = ev.EvalSettings(**{**_fields(SETTINGS), "noise_space": "metres", "clip": True,
                                  "gaussian_sigmas": (0.0, 0.8), "fgsm_epsilons": (),
                                  "pgd_epsilons": (), "dither": False})
    clean, noisy = ev.evaluate_model(ToyDepthEnv(), toy_model("det", 0.0), settings)
    # applied noise power: (0.8 m / 8 m)^2 per pixel and step, unclipped
    pixels = 16 * noisy.length.sum()
    assert noisy.noise_sq.sum() / pixels == pytest.approx(0.1**2, rel=0.1)
    assert noisy.level_space == "metres"
    # every episode ends before the step cap: truncated exactly where the env truncated
    assert noisy.length.max() < settings.max_steps
    np.testing.assert_array_equal(clean.truncated, ~clean.collided)
    assert clean.truncated.any() and not clean.truncated.all()
    row = rp.summarise([clean, noisy])[0]
    assert row["truncated_rate"] == pytest.approx(np.mean(~clean.collided))
    with pytest.raises(ValueError, match="noise_space"):
        ev.evaluate_model(ToyEnv(), toy_model("det", 0.0), settings)  # no max_depth


class ToyActionEnv(ToyEnv):
    """Rewards depend on the action: reward (action + 1) per step; action 0 ends the episode
    at once in a collision. Fixed actions thus score 1, 2 L, 3 L (L = the episode's limit)."""

    def step(self, state, action):
        new, obs, reward, done, info = super().step(state, action)
        crash = action == 0
        done = done | crash
        reward = reward * (action + 1).astype(jnp.float32)
        limit = jnp.where(crash, jax.random.randint(state.key, (), 2, 9), new.limit)
        new = new._replace(t=jnp.where(crash, 0, new.t), limit=limit,
                           episode=state.episode + done)
        return new, self.obs_at(new.t), reward, done, {"collision": info["collision"] | crash}


@pytest.mark.parametrize("propagate", [False, True], ids=["plain", "propagate_noise"])
def test_constant_baseline_equals_direct_rollout(propagate):
    env = ToyActionEnv()
    settings = ev.EvalSettings(**{**_fields(SETTINGS), "gaussian_sigmas": (0.0,),
                                  "propagate_noise": propagate})
    best, fixed = ev.evaluate_constant(env, settings)
    env_keys, _ = ev.episode_keys(settings)
    reset = ev.make_eval_reset(env)
    step = jax.jit(env.step)
    for action, res in enumerate(fixed):
        want = []
        for key in env_keys.reshape(-1, *env_keys.shape[2:]):
            state, _ = reset(jax.random.split(key)[0])
            total, done, t = 0.0, False, 0
            while not done and t < settings.max_steps:
                state, _, reward, done, _ = step(state, jnp.int32(action))
                total, t = total + float(reward), t + 1
            want.append(total)
        np.testing.assert_allclose(res.episode_return, want, rtol=1e-6)
    assert best.model == "constant" and best.perturbation == "gaussian" and best.level == 0.0
    np.testing.assert_array_equal(best.episode_return, fixed[2].episode_return)


def _fake_run(model, level, returns, change=0.0, seed=0):
    n = len(returns)
    z = np.zeros(n)
    return ev.LevelResult(model, "gaussian", level, np.zeros(n, int), np.asarray(returns, float),
                          np.ones(n, int), z.astype(bool), z.astype(bool), z, z, z + 1, z,
                          np.zeros((4, 4)), change_count=z + change, prob_shift_sum=z,
                          train_seed=seed)


def _verdict_of(results):
    rows = rp.summarise(results)
    return rp.verdict(rows, rp.compare_models(results), rp.sanity_checks(rows, results))


def test_verdict_checks_in_order():
    base = np.linspace(10, 20, 40)
    const = _fake_run("constant", 0.0, base - 5)
    ok = [_fake_run("bayes", 0.0, base), _fake_run("det", 0.0, base),
          _fake_run("bayes", 0.5, base - 1, change=0.5), _fake_run("det", 0.5, base - 8, 0.5),
          const]
    text = _verdict_of(ok)
    assert text.startswith("Both agents pass the competence gate. Bayes degrades less")
    assert "FAILS" not in text and "no claim" not in text and "\n" not in text
    # det no better than the constant action: part 1 fails, no robustness claim either way
    bad1 = [*ok[:4], _fake_run("constant", 0.0, base + 0.1)]
    text = _verdict_of(bad1)
    assert ("bayes: beats the best fixed action; det: beats the best fixed action" in text
            and "no claim about robustness" in text and "degrades" not in text)
    # det's greedy action never changes at the largest sigma (0.5% of steps): part 5 fails
    bad2 = [*ok[:3], _fake_run("det", 0.5, base - 8, change=0.005), const]
    text = _verdict_of(bad2)
    assert "(det: reacts to the noise)" in text and "bayes:" not in text
    assert "no claim about robustness" in text and "degrades less" not in text
    # too few episodes: the gate says so instead of failing anyone
    rows = rp.summarise(bad2)
    text = rp.verdict(rows, rp.compare_models(bad2), rp.sanity_checks(rows, bad2),
                      too_few="too few episodes for the gate (eval.episodes = 4 < 20)")
    assert text.startswith("Too few episodes for the gate (eval.episodes = 4 < 20), so these")
    assert "FAILS" not in text and "det:" not in text


def test_seed_is_the_unit():
    # two training seeds per model: ci95 is the t interval over the two seed means
    base = np.linspace(10, 20, 40)
    res = [_fake_run("bayes", 0.0, base, seed=0), _fake_run("bayes", 0.0, base + 2, seed=1),
           _fake_run("bayes", 0.5, base - 1, seed=0), _fake_run("bayes", 0.5, base - 2, seed=1)]
    rows = rp.summarise(res)
    clean, noisy = _row(rows, "bayes", "gaussian", 0.0), _row(rows, "bayes", "gaussian", 0.5)
    assert clean["train_seeds"] == 2 and clean["ci_method"] == "t over training seeds"
    assert clean["mean_reward"] == pytest.approx(16.0)
    assert clean["ci95"] == pytest.approx(12.706 * np.std([15, 17], ddof=1) / np.sqrt(2),
                                          rel=1e-4)
    assert noisy["drop"] == pytest.approx(2.5)  # drops 1 and 4, paired within each seed
    assert noisy["drop_ci95"] == pytest.approx(12.706 * np.std([1, 4], ddof=1) / np.sqrt(2),
                                               rel=1e-4)
    x = np.concatenate([base, base + 2])
    assert clean["episode_ci95"] == pytest.approx(1.959964 * x.std(ddof=1) / np.sqrt(80))


def _numpy_chosen_vars(w, lengths):
    """Chosen-action variance at every step of clean toy episodes (numpy policy, override)."""
    vals = []
    for length in lengths:
        for t in range(length):
            x = np.asarray(ToyEnv.obs_at(t), np.float64).reshape(-1)
            p = np.exp(x @ w - (x @ w).max())
            p /= p.sum()
            var = p - p**2
            a = int(np.argmax(p))
            over = var[a] > 0.1 and var.min() < 0.1
            vals.append(var[int(np.argmin(var))] if over else var[a])
    return np.asarray(vals)


def test_several_training_seeds_in_one_compilation():
    w2 = W[::-1].copy()
    model = toy_model("bayes", 1.0)
    settings = ev.EvalSettings(**{**_fields(SETTINGS), "gaussian_sigmas": (0.0,),
                                  "fgsm_epsilons": (), "pgd_epsilons": ()})
    params2 = {"w": jnp.asarray(w2), "scale": jnp.float32(1.0)}
    first, second = ev.evaluate_model(ToyEnv(), model, settings,
                                      seed_params=[model.params, params2])
    assert (first.train_seed, second.train_seed) == (0, 1)
    for r, w in ((first, W), (second, w2)):
        want = _numpy_chosen_vars(w.astype(np.float64), r.length)
        assert r.action_var_sum.sum() == pytest.approx(want.sum(), rel=1e-4)
    assert abs(first.action_var_sum.sum() - second.action_var_sum.sum()) > 1e-3


def test_expand_run_dirs(tmp_path):
    for s in (10, 2):
        (tmp_path / "multi" / f"seed-{s}" / "checkpoints").mkdir(parents=True)
    (tmp_path / "single" / "checkpoints").mkdir(parents=True)
    got = eval_cli.expand_run_dirs("bayes", [str(tmp_path / "multi"), str(tmp_path / "single")])
    assert got == [tmp_path / "multi" / "seed-2", tmp_path / "multi" / "seed-10",
                   tmp_path / "single"]
    with pytest.raises(ValueError, match="twice"):
        eval_cli.expand_run_dirs("det", [str(tmp_path / "single")] * 2)


def test_eval_starts_differ_from_training_starts():
    import envs

    env = envs.make("empty", spawn_table=8, lidar_beams=16, mapping=False)
    train_poses = np.asarray(env._spawns[0])  # what training's resets draw from (key 0)
    eval_poses = np.asarray(ev.eval_spawn_poses(env))
    assert eval_poses.shape == train_poses.shape
    dist = np.abs(eval_poses[:, None, :] - train_poses[None, :, :]).max(-1)
    assert dist.min() > 1e-3  # no evaluation start is a training start
    # an evaluation reset (the evaluator's first key of seed 0) starts at an evaluation pose
    env_keys, _ = ev.episode_keys(ev.EvalSettings(episodes=2, seeds=(0, 1)))
    state, _ = jax.jit(ev.make_eval_reset(env))(jax.random.split(env_keys[0, 0])[0])
    assert np.abs(eval_poses - np.asarray(state.qpos)).max(-1).min() < 1e-5


# ----------------------------------------------------------------------- end to end (CLI)

TINY_CHANNELS = _eval_run.TINY_CHANNELS
_make_run = _eval_run.make_run


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    return {k: _make_run(root, k) for k in ("bayes", "det")}


_cli = _eval_run.cli
TINY_SWEEP = _eval_run.TINY_SWEEP


@pytest.mark.slow
def test_cli_writes_every_output(tiny_eval):
    out, _, proc = tiny_eval  # shared with test_foxglove's eval-layout check
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("results.csv", "episodes.csv", "results.md", "fig3_moving_average.png",
                 "fig3_cumulative.png",
                 "robustness_vs_level.png", "uncertainty_vs_level.png", "eval-000.mcap",
                 "config.toml", "timing.json", "gate.csv"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0].keys()) == rp.CSV_COLUMNS
    keys = {(r["model"], r["perturbation"], float(r["level"])) for r in rows}
    assert keys == {(m, p, lv) for m in ("bayes", "det")
                    for p, lv in (("gaussian", 0.0), ("gaussian", 0.5), ("fgsm", 0.2),
                                  ("pgd", 0.2), ("dither", 0.5))} | {("constant", "gaussian", 0.0)}
    for r in rows:
        assert r["level_space"] == ("metres" if r["perturbation"] in ("gaussian", "dither")
                                    else "normalised")
        clean = r["perturbation"] == "gaussian" and float(r["level"]) == 0.0
        # defined only where they mean something: empty elsewhere
        assert (r["survival_mcnemar_p"] == "") == clean
        assert (r["dither_rate"] == "") == (r["perturbation"] != "dither")
        assert r["ci_method"] == "normal over episodes" and r["train_seeds"] == "1"
        for c in rp.CSV_COLUMNS[3:]:
            if c in rp.TEXT_COLUMNS:
                continue
            if c.startswith("noise_detection_auroc") and r["model"] != "bayes":
                assert r[c] == ""  # no predictive variance: no detection score
                continue
            if c in ("survival_mcnemar_p", "dither_rate") and r[c] == "":
                continue  # checked above
            if r[c] == "" and c in ("clean_variance_median", "entropy_detection_auroc",
                                    "entropy_detection_auroc_pooled") and r["model"] != "bayes":
                continue
            v = float(r[c])  # the map columns too: the empty world maps by default
            assert not math.isnan(v), (r["perturbation"], r["level"], c)
            assert math.isfinite(v) or (c == "snr_db" and (float(r["level"]) == 0.0 or
                                                           r["perturbation"] == "dither"))
        for c in ev.MAP_COLUMNS:
            assert 0.0 <= float(r[c]) <= 1.0, (r["perturbation"], r["level"], c)
        assert float(r["explored_fraction"]) > 0.0  # the lidar saw something by episode end
        assert int(r["episodes"]) == 4
    with open(out / "gate.csv") as f:
        gate_rows = list(csv.DictReader(f))
    assert [(g["model"], g["train_seed"]) for g in gate_rows] == [("bayes", "0"), ("det", "0")]
    md = (out / "results.md").read_text()
    assert "Bayes" in md and "| model |" in md and "## Competence gate" in md
    # one line, the verdict: 4 episodes of 12 steps are too few for the gate to judge
    lines = md.splitlines()
    assert lines[2].startswith("**Verdict:** Too few episodes for the gate (eval.episodes = 4")
    assert "eval.max_steps = 12 < 100" in lines[2] and lines[3] == ""
    assert lines[4].startswith("## Competence gate") and "| model | seed |" in lines[6]
    assert "1. **beats the best fixed action**" in md and "5. **reacts to the noise**" in md
    assert "Too few episodes" in proc.stderr and "Check 1" not in md
    assert "training variance is NOT covered" in md and "| constant |" in md
    json.loads((out / "timing.json").read_text())
    _check_mcap(out / "eval-000.mcap")


def _check_mcap(path: Path):
    """The eval MCAP replays one recorded episode per (model, perturbation, level) of training
    seed 0, one after another at control_dt per step from about now, each labelled; its
    messages validate against Foxglove's schemas; each episode's return matches episodes.csv."""
    import time

    import jsonschema
    from mcap.reader import make_reader

    published = {n: json.loads((ROOT / f"tests/schemas/{n}.json").read_text())
                 for n in ("RawImage", "FrameTransform", "SceneUpdate", "Log")}
    counts, labels, steps, tf_times = {}, [], [], []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            msg = json.loads(message.data)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            name = schema.name.removeprefix("foxglove.")
            if name in published:
                jsonschema.validate(msg, published[name])
            if channel.topic == "/eval/label":
                labels.append((message.log_time, msg))
            elif channel.topic == "/eval/step":
                steps.append((message.log_time, msg))
            elif channel.topic == "/tf":
                tf_times.append(message.log_time)
    assert counts["/eval/metrics"] == 11  # 8 levels, 2 dither controls, the constant baseline
    msgs = _metrics_messages(path.parent)
    assert all(0.0 <= m[c] <= 1.0 for m in msgs for c in ev.MAP_COLUMNS)
    keys = [(m["model"], m["perturbation"], m["level"]) for _, m in labels]
    assert len(keys) == 10 and len(set(keys)) == 10 and all(m["text"] for _, m in labels)
    # real-looking time: starts within the last hour, 0.1 s (control_dt) per step
    assert abs(labels[0][0] / 1e9 - time.time()) < 3600
    assert np.allclose(np.diff(tf_times)[np.diff(tf_times) < 5e8], 1e8)
    lengths = [m["length"] for _, m in labels]
    assert counts["/eval/depth"] == counts["/tf"] == len(steps) == sum(lengths) > 0
    with open(path.parent / "episodes.csv") as f:
        first = {(r["model"], r["perturbation"], float(r["level"])): r for r in csv.DictReader(f)
                 if r["train_seed"] == "0" and r["seed_index"] == "0" and r["episode"] == "0"}
    bounds = [t for t, _ in labels] + [float("inf")]
    for i, (_, m) in enumerate(labels):
        ep = [s for t, s in steps if bounds[i] <= t < bounds[i + 1]]
        ref = first[(m["model"], m["perturbation"], m["level"])]
        assert len(ep) == m["length"] == int(ref["length"])
        assert math.isclose(sum(s["reward"] for s in ep), float(ref["episode_return"]),
                            rel_tol=1e-4, abs_tol=1e-4)
        assert math.isclose(ep[-1]["episode_return"], float(ref["episode_return"]),
                            rel_tol=1e-4, abs_tol=1e-4)


# ---------------------------------------------------------------------------- bad inputs


def _assert_one_line_error(proc, *needles):
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.mark.heavy
def test_cli_missing_and_empty_run_dir(tmp_path, runs):
    _assert_one_line_error(
        _cli("--bayes", str(tmp_path / "nope"), "--det", str(runs["det"]), "--quiet"),
        "--bayes", "no such run directory")
    (tmp_path / "empty").mkdir()
    _assert_one_line_error(
        _cli("--bayes", str(runs["bayes"]), "--det", str(tmp_path / "empty"), "--quiet"),
        "--det", "empty")


@pytest.mark.heavy
def test_cli_wrong_architecture(tmp_path, runs):
    # a det checkpoint given as the Bayesian agent, and a checkpoint whose layers do not match
    # the architecture its config names
    _assert_one_line_error(_cli("--bayes", str(runs["det"]), "--quiet"), "--bayes", "'det'")
    odd = _make_run(tmp_path, "bayes", ckpt_channels="[4,4,4,4,8,8,8,8,8,16]")
    _assert_one_line_error(_cli("--bayes", str(odd), "--quiet"), "--bayes", "checkpoint")


def test_cli_negative_sigma(runs):
    _assert_one_line_error(
        _cli("--bayes", str(runs["bayes"]), "--set", "eval.gaussian_sigmas=[0.1,-0.5]",
             "--quiet"), "eval.gaussian_sigmas")


# -------------------------------------------------------------------------------- figures


def _assert_readable_png(path: Path):
    """A PNG that exists, is not tiny and is not a single colour."""
    import matplotlib.image

    assert path.is_file() and path.stat().st_size > 10_000, path
    img = matplotlib.image.imread(path)[..., :3]
    assert img.ndim == 3 and len(np.unique(img.reshape(-1, 3), axis=0)) > 20, path


def test_wilson_interval_against_closed_form():
    from bac.report import figures

    z = figures.Z95
    lo, hi = figures.wilson(np.array([0, 10, 3]), np.array([10, 10, 10]))
    assert lo[0] == 0.0 and np.isclose(hi[0], z * z / (10 + z * z))  # k = 0: [0, z²/(n+z²)]
    assert np.isclose(hi[1], 1.0) and np.isclose(lo[1], 10 / (10 + z * z))  # k = n, mirrored
    p, n = 0.3, 10  # the textbook formula written out
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    assert np.allclose([lo[2], hi[2]], [c - h, c + h])


def test_dodge_and_level_axis():
    from bac.report import figures

    x = np.array([0.0, 1e-4, 0.1, 0.5])
    assert figures.spans_decades(x) and not figures.spans_decades(np.array([0.1, 0.5]))
    a, b = figures.dodge(x, 0, 2, True, 0.5), figures.dodge(x, 1, 2, True, 0.5)
    assert np.all(a < b) and np.all(a[1:] > 0)  # side by side, still on the log axis
    assert np.allclose(np.log10(b[1:] / a[1:]), figures.DODGE)  # a fixed width in decades
    assert "m" in figures.level_label("gaussian", "metres")
    assert "normalised" in figures.level_label("fgsm", "normalised")


@pytest.mark.slow
@ON_TOY
def test_figures_render_and_leave_out_empty_panels(toy_results, tmp_path):
    from bac.report import figures

    if not figures.available():
        pytest.skip("matplotlib (the 'plot' extra) is not installed")
    rows = rp.summarise(toy_results)
    two_seeds = [*toy_results, *(dataclasses.replace(r, train_seed=1) for r in toy_results)]
    paths = rp.write_figures(rp.summarise(two_seeds), two_seeds, SETTINGS, tmp_path)
    assert [p.name for p in paths] == ["fig3_moving_average.png", "fig3_cumulative.png",
                                       "robustness_vs_level.png", "uncertainty_vs_level.png"]
    for p in paths:
        _assert_readable_png(p)
    no_override = [{**r, "override_rate": None, "action_variance": None} for r in rows]
    drawn = figures.uncertainty_vs_level(no_override, tmp_path / "u.png")
    assert drawn == ["action_change_rate"]
    none = [{**r, "override_rate": None, "action_variance": None, "action_change_rate": None}
            for r in rows]
    assert figures.uncertainty_vs_level(none, tmp_path / "v.png") == []
    assert not (tmp_path / "v.png").exists()
    # DET has no predictive variance: only Bayes is drawn in the variance panels
    assert figures._panel_models(rows, "gaussian", "action_variance", True) == ["bayes"]


def _with_steps(res, noisy, clean, name="var_steps"):
    """res with per-step scores noisy / clean [E, T] for `name` (and clean_`name`)."""
    return dataclasses.replace(res, **{name: np.asarray(noisy, float),
                                       f"clean_{name}": np.asarray(clean, float)})


def test_paired_detection_auroc_on_constructed_cases():
    """Hand cases: a variance that rises on every noisy state gives paired AUROC 1 even when
    the spread between states swamps the rise (pooled ≈ 0.5); an unchanged one gives 0.5;
    NaN (unscored) steps are dropped pairwise. The entropy score gives DET a number."""
    rng = np.random.default_rng(0)
    clean = rng.lognormal(0.0, 3.0, (8, 50))  # states differ by orders of magnitude
    clean[:, 40:] = np.nan  # unscored steps
    base = np.linspace(10, 20, 8)
    clean_res = _fake("bayes", "gaussian", 0.0, base)
    rise = _with_steps(_fake("bayes", "gaussian", 0.5, base), clean * 1.05, clean)
    same = _with_steps(_fake("bayes", "gaussian", 1.0, base), clean, clean)
    det = _with_steps(_with_steps(_fake("det", "gaussian", 0.5, base), clean, clean),
                      clean + 1.0, clean, "ent_steps")
    rows = rp.summarise([clean_res, _fake("det", "gaussian", 0.0, base), rise, same, det])
    r = _row(rows, "bayes", "gaussian", 0.5)
    assert r["noise_detection_auroc"] == 1.0
    assert abs(r["noise_detection_auroc_pooled"] - 0.5) < 0.05
    assert _row(rows, "bayes", "gaussian", 1.0)["noise_detection_auroc"] == 0.5
    d = _row(rows, "det", "gaussian", 0.5)
    assert d["noise_detection_auroc"] is None and d["entropy_detection_auroc"] == 1.0
