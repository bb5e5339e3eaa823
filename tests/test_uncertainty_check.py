"""experiments/check_uncertainty.py on the committed pilot checkpoint (small size), the
evaluation's moment choices and the propagated input noise, against independent references."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.core import gaussian
from bac.eval.harness import load_model

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "experiments/results/pilot-cpu"
sys.path.insert(0, str(ROOT / "experiments"))
import check_uncertainty  # noqa: E402


def test_spearman_against_scipy():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal(50), rng.standard_normal(50)
    b[:10] = a[:10]
    a[5:8] = 1.0  # ties
    assert check_uncertainty.spearman(a, b) == pytest.approx(stats.spearmanr(a, b)[0],
                                                             abs=1e-12)


@pytest.mark.slow
def test_check_runs_on_the_pilot_checkpoint(tmp_path):
    """Small size (8 spawn states, 100 weight samples): every row finite; mean-field
    variances bounded by 0.25 as a probability's must be (Taylor's need not be)."""
    out = tmp_path / "check.json"
    assert check_uncertainty.main(["--run", str(PILOT / "train-bayes"), "--samples", "100",
                                   "--chunk", "50", "--batch", "8", "--sigmas", "0,1",
                                   "--json", str(out)]) == 0
    rows = [r for r in json.loads(out.read_text()) if "method" in r]
    assert {(r["sigma_m"], r["method"]) for r in rows} == {
        (s, m) for s in (0.0, 1.0) for m in ("taylor", "mean_field")}
    for r in rows:
        assert all(np.isfinite(r[k]) for k in ("ratio_median", "ratio_p10", "ratio_p90",
                                               "var_median", "mc_var_median"))
        assert -1.0 <= r["spearman"] <= 1.0
        if r["method"] == "mean_field":
            assert r["var_median"] <= 0.25
    with pytest.raises(SystemExit, match="Bayes actor"):
        check_uncertainty.main(["--run", str(PILOT / "train-det"), "--samples", "100",
                                "--chunk", "100"])


@pytest.mark.heavy
def test_eval_moments_keep_the_acting_probabilities():
    """Every uncertainty_moments choice leaves the mean probabilities the actor acts on as they
    were; mean-field and MC variances are ≤ 1/4; MC (weight samples, an independent
    estimate) agrees with mean-field within a factor 2 at the median on these images."""
    obs = jax.random.uniform(jax.random.PRNGKey(0), (8, 32, 32, 1))
    got = {}
    for m in ("taylor", "mean_field", "mc"):
        model, agent = load_model("bayes", PILOT / "train-bayes", False, m, 256)
        pm, pc = model.apply(model.params, obs)
        own, _ = agent.actor.apply(agent.actor_params, obs)
        np.testing.assert_array_equal(np.asarray(pm), np.asarray(own))
        got[m] = (np.asarray(pm), np.diagonal(np.asarray(pc), axis1=1, axis2=2))
    for m in ("mean_field", "mc"):  # a [0, 1] variable's variance is at most 1/4
        assert np.all(got[m][1] <= 0.25 + 1e-6) and np.all(got[m][1] >= 0)
    ratio = np.median(got["mean_field"][1] / np.maximum(got["mc"][1], 1e-12))
    assert 0.5 < ratio < 2.0, ratio


def test_input_noise_variance_enters_the_first_conv():
    """A known pixel variance v adds v·Σ_g w_g² to a deterministic conv's output variance
    (hand formula: interior positions of a VALID conv), and the Bayes term v·σ_w² per input
    on top; a zero-variance image gives none."""
    rng = np.random.default_rng(0)
    w = jnp.asarray(rng.standard_normal((3, 3, 1, 2)), jnp.float32)
    x = jnp.asarray(rng.uniform(0, 1, (1, 6, 6, 1)), jnp.float32)
    v = 0.04
    _, var = gaussian.conv2d(x, jnp.full_like(x, v), w, None, 1, "VALID")
    want = v * np.sum(np.asarray(w) ** 2, axis=(0, 1, 2))
    np.testing.assert_allclose(np.asarray(var)[0], np.broadcast_to(want, (4, 4, 2)), rtol=1e-5)
    s2 = jnp.asarray([1e-2, 3e-2], jnp.float32)
    _, var_b = gaussian.conv2d(x, jnp.full_like(x, v), w, s2, 1, "VALID")
    box = np.asarray(gaussian.box_sum((x * x + v)[..., 0], (3, 3), (1, 1), "VALID"))[0]
    want_b = (v * np.sum(np.asarray(w) ** 2 + np.asarray(s2), axis=(0, 1, 2))
              + np.asarray(s2) * (box[..., None] - 9 * v))
    np.testing.assert_allclose(np.asarray(var_b)[0], want_b, rtol=1e-4)

