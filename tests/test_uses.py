"""Issue 38's evaluation side: the cautious fallback on hand-made probabilities and
covariances, the override / fallback at a quantile threshold (bac.eval.uses), MC-dropout's
moments against numpy over the same K masked networks, and the bad inputs of the new options
(one line, exit 2, before anything compiles)."""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.agent import Agent
from bac.base import config
from bac.build import build_networks
from bac.eval import methods, uses
from bac.eval.settings import settings_from
from bac.eval.sweep import Model
from bac.rl import policy

CHANNELS = "[4,4,4,4,8,8,8,8,8,8]"
OBS = jax.random.uniform(jax.random.PRNGKey(3), (6, 32, 32, 1))


def _cov(var):
    return jax.vmap(jnp.diag)(jnp.asarray(var, jnp.float32))


# ------------------------------------------------------------------------ the fallback rule


def test_fallback_turns_where_forward_is_too_uncertain():
    """Threshold 0.3, action 0 forward: only a forward choice above the threshold is replaced,
    by the more probable turn (ties: left); a turn keeps its action however uncertain."""
    p = jnp.array([[0.6, 0.3, 0.1],    # forward, var 0.5 > 0.3 -> left (0.3 > 0.1)
                   [0.6, 0.1, 0.3],    # forward, var 0.5 -> right
                   [0.6, 0.2, 0.2],    # forward, var 0.5, a tie -> left
                   [0.6, 0.3, 0.1],    # forward, var 0.3 = threshold: not above -> keep
                   [0.6, 0.3, 0.1],    # forward, var 0.1 -> keep
                   [0.2, 0.7, 0.1],    # left chosen, var 0.9 -> keep left
                   [0.1, 0.2, 0.7]])   # right chosen, var 0.9 -> keep right
    var = [[0.5, 0.0, 0.0], [0.5, 0.9, 0.9], [0.5, 0.0, 0.0], [0.3, 0.0, 0.0],
           [0.1, 0.9, 0.9], [0.0, 0.9, 0.0], [0.0, 0.0, 0.9]]
    a, fired = policy.select_action(None, p, _cov(var), mode="greedy", threshold=0.3,
                                    fallback=True)
    np.testing.assert_array_equal(np.asarray(a), [1, 2, 1, 0, 0, 1, 2])
    np.testing.assert_array_equal(np.asarray(fired), [1, 1, 1, 0, 0, 0, 0])
    assert a.dtype == jnp.int32 and fired.dtype == jnp.bool_
    # the same rule, jitted, on sampled actions: whatever was drawn, forward above -> a turn
    n = 4000
    pp = jnp.tile(jnp.array([[0.5, 0.2, 0.3]]), (n, 1))
    cc = _cov(np.tile([[0.4, 0.0, 0.0]], (n, 1)))
    f = jax.jit(functools.partial(policy.select_action, mode="sample", threshold=0.3,
                                  fallback=True))
    a, fired = (np.asarray(x) for x in f(jax.random.PRNGKey(0), pp, cc))
    plain = np.asarray(policy.select_action(jax.random.PRNGKey(0), pp, cc)[0])
    np.testing.assert_array_equal(fired, plain == 0)
    np.testing.assert_array_equal(a[fired], 2)  # right (0.3) over left (0.2)
    np.testing.assert_array_equal(a[~fired], plain[~fired])
    with pytest.raises(ValueError, match="fallback"):
        policy.select_action(None, p, _cov(var), mode="greedy", uncertainty_override=True,
                             fallback=True)


def _stand_in_model(scale):
    """probs fixed at [0.5, 0.3, 0.2] (forward greedy); each state's variance = scale x its
    first pixel (U(0, 1) images: the variances are U(0, scale))."""

    def apply(params, obs):
        v = params * obs[:, 0, 0, 0]
        return (jnp.tile(jnp.array([0.5, 0.3, 0.2]), (obs.shape[0], 1)),
                jax.vmap(jnp.diag)(jnp.stack([v, 0.2 * v, 0.1 * v], -1)))

    return Model("stand-in", apply, jnp.float32(scale), None)


def test_rules_fire_above_the_clean_quantile_threshold():
    """uses.apply_rule: each method's threshold is the q-quantile of its own clean variances
    (U(0, s): q s); the fallback then fires on the states above it and turns left, the
    override picks the least uncertain action (right, variance 0.1 v)."""
    from _stand_in import NoiseEnv

    built = {"a": (_stand_in_model(1.0), [jnp.float32(1.0)]),
             "b": (_stand_in_model(4.0), [jnp.float32(4.0)])}
    for rule, sets in (("fallback", ["eval.fallback_quantile=0.8"]),
                       ("override", ["eval.uncertainty_override=true",
                                     "eval.override_quantile=0.8"])):
        settings = settings_from(config.load(None, sets).eval)
        assert uses.rule_of(settings) == (rule, 0.8)
        said = []
        out, thr = uses.apply_rule(NoiseEnv(), built, settings, said.append)
        assert abs(thr["a"] - 0.8) < 0.06 and abs(thr["b"] - 3.2) < 0.24, thr
        assert len(said) == 2 and rule in said[0]
        model, params = out["b"][0], out["b"][1][0]
        obs = jax.random.uniform(jax.random.PRNGKey(1), (2000, 32, 32, 1))
        pm, pc = model.apply(params, obs)
        a, fired = (np.asarray(x) for x in model.select(None, pm, pc))
        above = np.asarray(4.0 * obs[:, 0, 0, 0]) > thr["b"]
        np.testing.assert_array_equal(fired, above)
        np.testing.assert_array_equal(a, np.where(above, 1 if rule == "fallback" else 2, 0))
        assert abs(fired.mean() - 0.2) < 0.04
        assert "the 0.8 quantile" in uses.note(settings, thr)
    none = settings_from(config.load(None).eval)
    assert uses.rule_of(none) is None and uses.apply_rule(None, built, none) == (built, {})


# ------------------------------------------------------------------------------ mc-dropout


def _agent(seed: int, dropout: float) -> Agent:
    cfg = config.load(None, ["agent.kind=det", f"agent.actor_channels={CHANNELS}",
                             "agent.actor_batch_norm=false", f"agent.dropout={dropout}"])
    actor, _ = build_networks(cfg)
    rng = np.random.default_rng(seed)
    params = jax.tree.map(lambda x: jnp.asarray(0.3 * rng.normal(size=x.shape), x.dtype),
                          jax.eval_shape(actor.init, jax.random.PRNGKey(0)))
    return Agent(cfg, actor, params, 0, Path(f"/runs/mcd-{seed}"))


def test_mc_dropout_moments_against_numpy_over_the_same_masked_networks():
    """Policy = the mean of the K masked networks' softmaxes, uncertainty = their unbiased
    covariance (numpy, float64, each masked network run on its own from the K fixed keys);
    the same masks at every call (common random numbers)."""
    a = _agent(1, 0.3)
    k = 8
    model = methods.mc_dropout(a, samples=k)
    pm, pc = (np.asarray(x, np.float64) for x in jax.jit(model.apply)(model.params, OBS))
    keys = jax.random.split(jax.random.PRNGKey(methods.MC_DROPOUT_KEY), k)
    one = jax.jit(lambda key: a.actor.apply(a.actor_params, OBS, key=key, train=True)[0])
    probs = np.stack([np.asarray(one(kk), np.float64) for kk in keys])  # [K, B, A]
    np.testing.assert_allclose(pm, probs.mean(0), rtol=1e-5, atol=1e-7)
    want = np.stack([np.cov(probs[:, b, :], rowvar=False, ddof=1) for b in range(OBS.shape[0])])
    assert want.max() > 1e-5  # the masks do spread the probabilities
    np.testing.assert_allclose(pc, want, rtol=1e-3, atol=1e-9)
    again = np.asarray(jax.jit(model.apply)(model.params, OBS)[0], np.float64)
    np.testing.assert_array_equal(again, pm)
    plain = np.asarray(a.actor.apply(a.actor_params, OBS)[0])
    assert np.abs(pm - plain).max() > 1e-4  # not the unmasked network


# --------------------------------------------------------------------------- bad inputs


def _err(capsys, argv, *needles):
    from bac.cli import main

    capsys.readouterr()
    code = main(argv)
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1, (code, lines)
    for n in needles:
        assert n in lines[0], lines[0]


def test_benchmark_refuses_runs_without_the_training_path_before_compiling(tmp_path, capsys):
    """mc-dropout on a run trained without dropout, det-augmented on one trained without
    noise: exit 2, one line naming the run and the key; nothing written."""
    from test_benchmark import make_seeds

    det = make_seeds(tmp_path, "det", 2)
    out = tmp_path / "out"
    err = functools.partial(_err, capsys)
    err(["benchmark", "--dropout", str(det), "--out", str(out),
         "--set", 'benchmark.methods=["mc-dropout"]'],
        "mc-dropout", str(det / "seed-0"), "agent.dropout = 0")
    err(["benchmark", "--augmented", str(det), "--out", str(out),
         "--set", 'benchmark.methods=["det-augmented"]'],
        "det-augmented", str(det / "seed-0"), "agent.train_noise_sigma_max = 0")
    err(["benchmark", "--det", str(det), "--out", str(out),
         "--set", 'benchmark.methods=["det","det-augmented"]'],
        "--augmented", "required", "det-augmented")
    err(["benchmark", "--det", str(det), "--out", str(out), "--set", "eval.fallback_quantile=0.9",
         "--set", "eval.uncertainty_override=true"], "eval.fallback_quantile", "one action rule")
    err(["benchmark", "--det", str(det), "--out", str(out), "--set", "eval.fallback_quantile=2"],
        "eval.fallback_quantile", "<= 1")
    bayes = make_seeds(tmp_path, "bayes", 1)
    err(["benchmark", "--dropout", str(bayes), "--out", str(out),
         "--set", 'benchmark.methods=["mc-dropout"]'], "--dropout", "'bayes'", "expected 'det'")
    err(["eval-noise", "--det", str(det), "--out", str(out), "--set",
         "eval.fallback_quantile=0.9"], "eval.fallback_quantile", "bac benchmark")
    err(["train", "--config", "default", "--set", "agent.dropout=1.0"], "agent.dropout",
        "<= 0.9")
    assert not out.exists()


def test_benchmark_rows_give_no_auroc_without_uncertainty_and_the_rule_rate():
    """det-augmented (zero covariance, as det) has no AUROC while a method with variances has
    the paired one (hand-counted: 3 of 4 states more uncertain when noisy); override_rate is
    the rule's firing share (fired steps / steps)."""
    from bac.eval.levels import LevelResult
    from bac.report import benchmark

    def res(model, pert, level, var, clean_var, fired):
        n = 2
        z = np.zeros(n)
        return LevelResult(model, pert, level, np.zeros(n, int), np.array([5.0, 3.0]),
                           np.full(n, 2), np.zeros(n, bool), np.zeros(n, bool), z,
                           np.asarray(fired, float), z, z, np.zeros((2, 2)),
                           var_steps=np.asarray(var, float),
                           clean_var_steps=np.asarray(clean_var, float))

    clean = [[0.1, 0.2], [0.3, 0.4]]
    out = []
    for m in ("bayes-moments", "det-augmented"):
        out += [res(m, "gaussian", 0.0, clean, clean, [1, 0]),
                res(m, "gaussian", 1.0, [[0.2, 0.1], [0.5, 0.6]], clean, [2, 1])]
    rows = {(r["method"], r["corruption"]): r
            for r in benchmark.benchmark_rows(out, ["bayes-moments", "det-augmented"])}
    assert rows[("bayes-moments", "gaussian")]["noise_detection_auroc"] == pytest.approx(0.75)
    assert rows[("det-augmented", "gaussian")]["noise_detection_auroc"] is None
    assert rows[("bayes-moments", "gaussian")]["override_rate"] == pytest.approx(3 / 4)
    assert rows[("bayes-moments", "clean")]["override_rate"] == pytest.approx(1 / 4)
