"""The sweep's mechanism records (clean margins, flips, flip matrices) and the flip-matrix
dither, against numpy recomputations and binomial statistics."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac import eval as ev
from bac.eval import sweep
from bac.report import mechanism

H = W = 32
LENGTH = 40
PIX = H * W


class S(NamedTuple):
    t: jax.Array


def _image(t):
    """A deterministic image per step t: two sinusoids whose phases move with t."""
    x = jnp.arange(PIX, dtype=jnp.float32)
    t = jnp.asarray(t, jnp.float32)
    img = 0.5 + 0.2 * jnp.sin(0.05 * x + 0.7 * t) + 0.2 * jnp.cos(0.013 * x * (1 + t % 3))
    return img.reshape(H, W, 1)


class WaveEnv:
    """Episodes of exactly LENGTH steps, no collision, reward 1 per step; the image at step t
    is ``_image(t)`` whatever the action."""

    num_actions = 3
    observation_shape = (H, W, 1)
    max_depth = 8.0
    spawn_table = 0
    control_dt = 0.1

    def reset(self, key, pose=None):
        return S(jnp.int32(0)), _image(0)

    def step(self, state, action):
        t = state.t + 1
        done = t >= LENGTH
        t = jnp.where(done, 0, t)
        return S(t), _image(t), jnp.float32(1.0), done, {"collision": jnp.bool_(False)}


_W = np.random.default_rng(1).normal(size=(PIX, 3)) * 0.02
WEIGHTS = (_W - _W.mean(0)).astype(np.float32)  # no response to the image's mean: every
# action is the greedy one at some steps (18 / 12 / 10 of the 40)


def apply(params, obs):
    p = jax.nn.softmax(obs.reshape(obs.shape[0], -1) @ params)
    return p, jnp.zeros(p.shape + p.shape[-1:])


def select(key, pm, pc):
    return jnp.argmax(pm, -1).astype(jnp.int32), jnp.zeros(pm.shape[:1], bool)


SIGMA = 0.15
SETTINGS = ev.EvalSettings(
    episodes=64, seeds=(0, 1), max_steps=LENGTH, gaussian_sigmas=(0.0, SIGMA),
    fgsm_epsilons=(), pgd_epsilons=(), dither=True, noise_space="normalised", clip=False,
    levels_per_batch=2)


@pytest.fixture(scope="module")
def swept():
    model = ev.Model("m", apply, jnp.asarray(WEIGHTS), select)
    out = ev.evaluate_model(WaveEnv(), model, SETTINGS)
    return {(r.perturbation, r.level): r for r in out}


def _np_probs(t):
    z = np.asarray(_image(t), np.float64).reshape(-1) @ WEIGHTS.astype(np.float64)
    e = np.exp(z - z.max())
    return e / e.sum()


def test_clean_margins_are_numpy_margins(swept):
    r = swept[("gaussian", 0.0)]
    want = []
    for t in range(LENGTH):
        p = np.sort(_np_probs(t))[::-1]
        want.append((p[0] - p[1], np.log(p[0]) - np.log(p[1])))
    want = np.array(want)
    np.testing.assert_allclose(r.margin_steps[0], want[:, 0], rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(r.gap_steps[0], want[:, 1], rtol=1e-3, atol=1e-5)
    assert np.all(r.change_steps == 0.0)  # the clean run changes nothing
    np.testing.assert_array_equal(np.trace(r.flip_counts.sum(0)), LENGTH * SETTINGS.episodes)


def test_flip_records_agree_with_the_counts(swept):
    r = swept[("gaussian", SIGMA)]
    flips = r.flip_counts.sum(0)
    assert flips.sum() == r.length.sum()  # every scored step once
    off = flips.sum() - np.trace(flips)
    assert off == r.change_count.sum() > 0  # the noise flips some actions
    np.testing.assert_allclose(np.nansum(r.change_steps), off)
    # the clean greedy action of each step is the row: its row sums are the clean run's shares
    want_rows = np.bincount([int(np.argmax(_np_probs(t))) for t in range(LENGTH)],
                            minlength=3) * SETTINGS.episodes
    np.testing.assert_array_equal(flips.sum(1), want_rows)


def test_change_by_margin_decile_recomputed_in_numpy(swept):
    rows = mechanism.mechanism_rows(list(swept.values()))
    row = next(x for x in rows if x["perturbation"] == "gaussian" and x["level"] == SIGMA)
    clean = swept[("gaussian", 0.0)].margin_steps
    edges = np.quantile(clean[np.isfinite(clean)], np.linspace(0.1, 0.9, 9))
    r = swept[("gaussian", SIGMA)]
    m, c = r.margin_steps.reshape(-1), r.change_steps.reshape(-1)
    for d in range(10):
        lo = -np.inf if d == 0 else edges[d - 1]
        hi = np.inf if d == 9 else edges[d]
        sel = (m >= lo) & (m < hi)
        want = c[sel].mean() if sel.any() else np.nan
        np.testing.assert_allclose(row[f"change_rate_d{d}"], want, equal_nan=True)
    assert row["flip_0_1"] + row["flip_0_2"] + row["flip_1_0"] >= 0
    np.testing.assert_allclose(row["margin_median"], np.median(m[np.isfinite(m)]))


def test_flip_matrix_dither_copies_the_measured_matrix(swept):
    """The dither at SIGMA draws the new action from the Gaussian level's own flip matrix:
    per clean action a, the dithered P(b | a) is within 4 binomial standard errors of it."""
    g, d = swept[("gaussian", SIGMA)], swept[("dither", SIGMA)]
    want = g.flip_counts.sum(0) / g.flip_counts.sum(0).sum(1, keepdims=True)
    np.testing.assert_allclose(d.dither_matrix, want, rtol=1e-6)
    got_counts = d.flip_counts.sum(0)
    n = got_counts.sum(1, keepdims=True)
    got = got_counts / n
    se = np.sqrt(want * (1 - want) / n) + 1e-9
    assert np.all(np.abs(got - want) <= 4 * se + 1e-9), (got, want)
    # the change rate matches too (the quantity the uniform dither matched alone)
    np.testing.assert_allclose(d.change_count.sum() / d.length.sum(),
                               g.change_count.sum() / g.length.sum(), atol=0.03)


def test_dither_matrix_draws_follow_the_rows():
    """sweep.dither_matrix on 1e5 draws: frequencies within 4 standard errors of each row, and
    an all-identity matrix changes nothing."""
    t = jnp.asarray([[0.7, 0.2, 0.1], [0.0, 1.0, 0.0], [0.5, 0.0, 0.5]], jnp.float32)
    for a in range(3):
        act = jnp.full((100_000,), a, jnp.int32)
        new = np.asarray(sweep.dither_matrix(jax.random.PRNGKey(a), act, t))
        freq = np.bincount(new, minlength=3) / new.size
        se = np.sqrt(np.asarray(t[a]) * (1 - np.asarray(t[a])) / new.size)
        assert np.all(np.abs(freq - np.asarray(t[a])) <= 4 * se + 1e-12)
    same = sweep.dither_matrix(jax.random.PRNGKey(9), jnp.arange(3), jnp.eye(3))
    np.testing.assert_array_equal(np.asarray(same), np.arange(3))
