"""The depth-sensor corruptions as perturbation kinds of the evaluator (bac.eval.sweep): each
family changes what the policy sees as bac.eval.corrupt defines it (numpy references and
statistics), and every kind runs through the one compilation of a model."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac import eval as ev
from bac.eval import settings as es
from bac.eval import sweep

H = W = 32
LENGTH = 5  # steps of every episode
MAX_DEPTH = 8.0


class S(NamedTuple):
    t: jax.Array


class RampEnv:
    """Episodes of exactly LENGTH steps, no collision; the image is a left-to-right ramp of
    normalised depth 0.3 .. 0.7 (never 0 or 1), shifted by 0.01 per step."""

    num_actions = 3
    observation_shape = (H, W, 1)
    max_depth = MAX_DEPTH
    spawn_table = 0
    control_dt = 0.1

    @staticmethod
    def obs_at(t):
        ramp = 0.3 + 0.4 * jnp.arange(W, dtype=jnp.float32) / (W - 1)
        return jnp.broadcast_to(ramp[None, :, None], (H, W, 1)) + 0.01 * t

    def reset(self, key, pose=None):
        return S(jnp.int32(0)), self.obs_at(0)

    def step(self, state, action):
        t = state.t + 1
        done = t >= LENGTH
        t = jnp.where(done, 0, t)
        return S(t), self.obs_at(t), jnp.float32(1.0), done, {"collision": jnp.bool_(False)}


TRACES = []
WEIGHTS = np.random.default_rng(1).normal(size=(H * W, 3)).astype(np.float32) * 0.01


def apply(params, obs):
    TRACES.append(1)  # one entry per trace of the actor (tracing only: never in compiled code)
    p = jax.nn.softmax(obs.reshape(obs.shape[0], -1) @ params)
    return p, jnp.zeros(p.shape + p.shape[-1:])


def select(key, pm, pc):
    return jnp.argmax(pm, -1).astype(jnp.int32), jnp.zeros(pm.shape[:1], bool)


LEVELS = {"dropped_pixels": 0.2, "range_noise": 0.01, "row_blur": 4.0, "occlusion": 0.25}
SETTINGS = ev.EvalSettings(
    episodes=4, seeds=(0, 1), max_steps=LENGTH, gaussian_sigmas=(0.0,), fgsm_epsilons=(),
    pgd_epsilons=(), dither=False, noise_space="normalised", levels_per_batch=1,
    **{f"{k}_levels": (v,) for k, v in LEVELS.items()},
)


@pytest.fixture(scope="module")
def swept():
    model = ev.Model("m", apply, jnp.asarray(WEIGHTS), select)
    TRACES.clear()
    results = ev.evaluate_model(RampEnv(), model, SETTINGS)
    n_run = len(TRACES)
    TRACES.clear()  # the traces of lowering the evaluator once, for comparison
    env_keys, group_keys = ev.episode_keys(SETTINGS)
    sweep.make_evaluator(RampEnv(), model, SETTINGS).lower(
        model.params, jnp.int32(0), jnp.zeros(2, jnp.float32), env_keys, group_keys)
    return {r.perturbation: r for r in results}, n_run, len(TRACES)


def _clean_frames() -> np.ndarray:
    """[LENGTH, H, W] the clean images of one episode (numpy)."""
    return np.stack([np.asarray(RampEnv.obs_at(t))[..., 0] for t in range(LENGTH)])


def test_every_kind_in_one_compilation(swept):
    results, n_run, n_lower = swept
    assert set(results) == {"gaussian", *LEVELS}
    assert n_run == n_lower  # the whole sweep traced the actor as often as ONE lowering does
    assert es.PERTURBATIONS[4:] == tuple(LEVELS) and SETTINGS.batch_levels == 1
    for name, unit in es.CORRUPTION_UNITS.items():
        assert results[name].level_space == unit == SETTINGS.level_space(name)


def test_clean_level_has_no_noise(swept):
    assert float(swept[0]["gaussian"].noise_sq.sum()) == 0.0


def test_dropped_pixels_fraction_and_power(swept):
    r, x, q = swept[0]["dropped_pixels"], _clean_frames(), LEVELS["dropped_pixels"]
    # the sweep renders the clean frame in its own program: equal to x within float rounding
    dropped = ~np.isclose(r.frame, x[0], rtol=1e-5, atol=1e-6)
    assert set(np.unique(r.frame[dropped])) <= {0.0, 1.0}
    assert abs(dropped.mean() - q) < 4 * np.sqrt(q * (1 - q) / dropped.size)
    # E[noise^2] per pixel: q (x^2 + (1 - x)^2) / 2, summed over an episode's steps
    want = q * 0.5 * np.sum(x**2 + (1 - x) ** 2)
    np.testing.assert_allclose(r.noise_sq, want, rtol=0.08)
    assert np.all(r.length == LENGTH)


def test_range_noise_power_follows_k_d_squared(swept):
    r, x, k = swept[0]["range_noise"], _clean_frames(), LEVELS["range_noise"]
    sigma_norm = k * (x * MAX_DEPTH) ** 2 / MAX_DEPTH  # σ = k d² metres, then / max_depth
    want = np.sum(sigma_norm**2)  # clipping is negligible: x + 4σ < 1 everywhere
    assert np.all(x + 4 * sigma_norm < 1)
    np.testing.assert_allclose(r.noise_sq.mean(), want, rtol=0.03)


def test_row_blur_is_the_causal_box_mean(swept):
    r, x0, n = swept[0]["row_blur"], _clean_frames()[0], int(LEVELS["row_blur"])
    want = np.stack([x0[:, max(0, j - n + 1): j + 1].mean(axis=1) for j in range(W)], axis=1)
    np.testing.assert_allclose(r.frame, want, rtol=1e-5, atol=1e-6)


def test_occlusion_zeroes_the_centred_patch(swept):
    r, x0 = swept[0]["occlusion"], _clean_frames()[0]
    side = int(round(LEVELS["occlusion"] * W))  # 8 px: rows and cols 12..19
    mask = np.zeros((H, W), bool)
    lo = (W - side) // 2
    mask[lo:lo + side, lo:lo + side] = True
    np.testing.assert_array_equal(r.frame[mask], 0.0)
    np.testing.assert_allclose(r.frame[~mask], x0[~mask], rtol=1e-6)


def test_corruption_levels_are_checked():
    with pytest.raises(ValueError, match="eval.dropped_pixels_levels"):
        ev.EvalSettings(dropped_pixels_levels=(1.5,))
    with pytest.raises(ValueError, match="eval.occlusion_levels"):
        ev.EvalSettings(occlusion_levels=(-0.1,))
    assert ev.EvalSettings().levels("row_blur") == ()  # off by default


def test_kinds_without_levels_are_not_compiled_and_give_nan_images():
    """Settings with no corruption (and no attack) levels leave those branches out of the
    program: a Gaussian level gives what the full program gives, and a corruption kind run
    anyway sees NaN images, never silently the clean ones."""
    model = ev.Model("m", apply, jnp.asarray(WEIGHTS), select)
    pruned = ev.EvalSettings(**{**{f: getattr(SETTINGS, f) for f in (
        "episodes", "seeds", "max_steps", "gaussian_sigmas", "fgsm_epsilons", "pgd_epsilons",
        "dither", "noise_space", "levels_per_batch")}, "gaussian_sigmas": (0.0, 0.1)})
    env_keys, group_keys = ev.episode_keys(pruned)
    sigma = jnp.full(2, 0.1, jnp.float32)
    out = {name: sweep.make_evaluator(RampEnv(), model, s)(
        model.params, jnp.int32(0), sigma, env_keys, group_keys)
        for name, s in (("full", SETTINGS), ("pruned", pruned))}
    np.testing.assert_allclose(out["pruned"].first_frame, out["full"].first_frame, rtol=1e-6)
    np.testing.assert_allclose(out["pruned"].noise_sq, out["full"].noise_sq, rtol=1e-5)
    corrupted = sweep.make_evaluator(RampEnv(), model, pruned)(
        model.params, jnp.int32(es.PERTURBATIONS.index("occlusion")), jnp.full(2, 0.25),
        env_keys, group_keys)
    assert np.all(np.isnan(np.asarray(corrupted.first_frame)))
