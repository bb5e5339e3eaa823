"""Mutation testing of the modules behind the verdict (``make mutants``; outside CI: slow).

Each target below is one module (or the named functions of one) with the fast test files that
exercise it. For each, the source is copied into a work folder of its own (``--work``, default
``$TMPDIR/bac-mutants``; the repository is never written to), mutmut (the dev extra) is run there
with that target's tests only, and the outcome of every mutant is read back. The table printed
at the end gives, per target, the mutants, how many the tests killed, how many are listed in
``EQUIVALENT`` (mutants no test can kill: the program computes the same thing), and the kill
rate of the rest; ``--out DIR`` also writes ``DIR/<target>.json`` with the diff of every mutant
that was not killed. docs/mutation.md is the committed report.

    python tests/_mutants.py                   # every target (about an hour on 2 cores)
    python tests/_mutants.py stats verdict     # some
    python tests/_mutants.py --before stats    # with the tests as they were before issue 42

mutmut runs each mutant's tests in a process forked from a server that has imported JAX but
run nothing (``process_isolation = "forkserver"``): a process that has traced a function once
would reuse the trace from its jit cache and never run the mutant. Run it under ``nice``.
"""

from __future__ import annotations

import argparse
import ast
import fnmatch
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the test files issue 42 added; --before leaves them out (the kill rates before the issue)
WIRING_VERDICT, WIRING_RL = "tests/test_wiring_verdict.py", "tests/test_wiring_rl.py"
WIRING_STATS, WIRING_GATE = "tests/test_wiring_stats.py", "tests/test_wiring_gate.py"
WIRING_SUMMARY = "tests/test_wiring_summary.py"
WIRING_LOSSES, WIRING_TRAIN = "tests/test_wiring_losses.py", "tests/test_wiring_train.py"
NEW_TESTS = (WIRING_VERDICT, WIRING_RL, WIRING_STATS, WIRING_GATE, WIRING_SUMMARY, WIRING_LOSSES,
             WIRING_TRAIN)


@dataclass(frozen=True)
class Target:
    files: tuple[str, ...]  # the source files mutated
    tests: tuple[str, ...]  # the test files run against them
    names: tuple[str, ...] = ("*",)  # mutmut names (globs) of the mutants kept
    # (function, nested functions or line keywords): of that function's mutants only those on
    # the lines of these nested functions, or on its own lines holding one of the keywords
    lines_of: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = ()
    extra_args: tuple[str, ...] = field(default=())


_EVAL = "tests/test_evaluate.py"
TARGETS: dict[str, Target] = {
    "stats": Target(("bac/report/stats.py",),
                    ("tests/test_stats.py", "tests/test_gate.py", _EVAL, WIRING_VERDICT,
                     WIRING_STATS, WIRING_SUMMARY)),
    "verdict": Target(("bac/report/verdict.py",),
                      (_EVAL, "tests/test_gate.py", WIRING_VERDICT, WIRING_SUMMARY)),
    "gate": Target(("bac/report/gate.py",), ("tests/test_gate.py", WIRING_VERDICT, WIRING_GATE)),
    "losses": Target(("bac/rl/losses.py",),
                     ("tests/test_losses.py", "tests/test_ablation_losses.py", WIRING_RL,
                      WIRING_LOSSES)),
    "returns": Target(("bac/rl/returns.py",),
                      ("tests/test_returns.py", "tests/test_train.py", WIRING_RL)),
    "rollout": Target(("bac/rl/rollout.py",), ("tests/test_train.py", "tests/test_augment.py",
                                               WIRING_RL, WIRING_TRAIN)),
    "a2c_objective": Target(("bac/rl/a2c.py",),
                            ("tests/test_ablation_losses.py", "tests/test_train.py",
                             "tests/test_augment.py", WIRING_RL, WIRING_TRAIN),
                            names=("bac.rl.a2c.x_make_actor_objective__mutmut_*",
                                   "bac.rl.a2c.x_actor_moments__mutmut_*",
                                   "bac.rl.a2c.x__flat__mutmut_*")),
    # the sweep's dither and noise: the two dithers, the Gaussian noise functions it calls, and
    # the noise / dither lines of make_policy_step (not the attacks or corruptions)
    "sweep_noise": Target(("bac/eval/sweep.py", "bac/rl/perturb.py"),
                          (_EVAL, "tests/test_perturb.py", WIRING_RL),
                          names=("bac.eval.sweep.x_dither__mutmut_*",
                                 "bac.eval.sweep.x_dither_matrix__mutmut_*",
                                 "bac.rl.perturb.x_gaussian__mutmut_*",
                                 "bac.rl.perturb.x_gaussian_metres__mutmut_*",
                                 "bac.rl.perturb.x_depth_to_obs__mutmut_*",
                                 "bac.rl.perturb.x__per_sample__mutmut_*"),
                          lines_of=(("make_policy_step",
                                     ("known_var", "gaussian_branch", "dither_branch"),
                                     ("dither", "same", "noise_space")),)),
}

# Mutants no test can kill, with the reason: (mutmut's function key, the mutated line as the
# mutant has it, stripped) -> why it computes the same thing. Keyed by the line, not by the
# mutant's number, so an edit elsewhere in the module does not move the list; checked by hand
# against the diff (`mutmut show NAME` in the target's work folder).
_S = "bac.report.stats.x_"
_X32 = ("with x64 off (JAX's default) an unspecified dtype is float32 / int32, the one the "
        "line names")
_UNUSED = "the argument is unused on this path"
_GATE_EQUIVALENT = (
    *(("gate_checks", "failing = [f\"seed {r['train_seed']}\" for r, g in zip(rows, good, "
       + tail, "good is built from rows: the lengths always match")
      for tail in ("strict=None)", ")", "strict=False)")),
    ("failing", "return [f\"{c.model}: {c.name}\" for c in sorted(checks, key=lambda c: "
     "order.get(c.name, 100))", "unknown parts sort after the known ones with 99 or 100 alike"),
    ("image_swap_change", 'return float("NAN")', "float('NAN') is float('nan')"),
    ("make_gate_rollout", "live = alive.astype(None)", _X32),
    ("make_gate_rollout", "zf, zi = jnp.zeros((e,), None), jnp.zeros((e,), jnp.int32)", _X32),
    ("make_gate_rollout", "zf, zi = jnp.zeros((e,), ), jnp.zeros((e,), jnp.int32)", _X32),
    ("make_gate_rollout", "snaps = jnp.zeros((n_snap, *obs.shape), None)", _X32),
    ("make_gate_rollout", "snaps = jnp.zeros((n_snap, *obs.shape), )", _X32),
    ("make_gate_rollout", "action = jnp.where(sample, drawn, jnp.argmax(probs, -1).astype(None))",
     _X32),
    ("make_gate_rollout", "action = jnp.where(sample, drawn, jnp.argmax(probs, +1).astype("
     "jnp.int32))", "probs is [E, A]: axis 1 is axis -1"),
    ("make_gate_rollout", "n_snap = max(2, -(-max_steps // snapshot_every))",
     "a second snapshot slot that no step fills stays masked out (snapshot_ok)"),
    ("make_gate_rollout", "run_key = split[0, 2]",
     "index 2 of an axis of 2 is clamped to 1 by JAX: the same key"),
    ("make_gate_rollout", "drawn, _ = policy.select_action(jax.random.fold_in(run_key, t), "
     "probs, None,", "sampling without the override reads no covariance"),
    ("make_gate_rollout", ")", "select_action's default mode is 'sample'"),
    ("make_gate_rollout", "max_steps = gate_steps(None, max_steps)",
     "the scan then runs to max_steps instead of the env's shorter limit: every episode has "
     "ended (done) by then and is masked, and no snapshot slot past it is kept"),
    ("seed_rows", "rollout = None", "gate_episodes builds the same rollout itself (slower)"),
    ("seed_rows", "greedy_eps = gate_episodes(None, model.apply, params, episodes=episodes,",
     "the greedy episodes give only their snapshots; env enters only through survived"),
    ("seed_rows", "greedy_eps = gate_episodes(env, None, params, episodes=episodes,", _UNUSED),
    ("seed_rows", "max_steps=max_steps, rule=\"greedy\", rollout=None)",
     "the same rollout rebuilt"),
    ("seed_rows", "max_steps=max_steps, rollout=rollout)", "the default rule is 'greedy'"),
    ("seed_rows", "max_steps=max_steps, rule=\"greedy\", )", "the same rollout rebuilt"),
    ("seed_rows", "sampled = gate_episodes(env, None, params, episodes=episodes,", _UNUSED),
    ("seed_rows", "max_steps=max_steps, rule=\"sample\", rollout=None)",
     "the same rollout rebuilt"),
    ("seed_rows", "max_steps=max_steps, rule=\"sample\", )", "the same rollout rebuilt"),
    ("seed_rows", "return jnp.argmax(model.apply(params, obs)[0], axis=+1)",
     "probs is [S, A]: axis 1 is axis -1"),
)
_ROLLOUT_EQUIVALENT = (
    ("episode_stats", "done = traj.done.astype(None)", _X32),
    ("make_rollout", "tr = Transition(obs=obs, action=action, reward=reward.astype(None),", _X32),
    ("make_rollout", "next_value = jnp.where(traj.truncated, v_trunc[None], 0.0).astype(None)",
     _X32),
    *(("make_rollout", line, "with the bootstrap after the scan, the next_value each step "
       "records is replaced by the one computed after it")
      for line in ("next_value = None", "next_value = jnp.zeros(action.shape, None)",
                   "next_value = jnp.zeros(action.shape, )")),
    ("make_rollout", "kept = (jnp.zeros_like(obs), jnp.zeros_like(obs)) if (after_scan) or True "
     "else ()", "two unused zero images carried through the scan"),
)
_ROWS = ("the function takes [T, A] rows (its docstring) and the rollout's flattened batch is "
         "that: axis 1 is axis -1 there")
_LOSSES_EQUIVALENT = (
    *(("_stable_spd", line, "jnp.linalg.cholesky symmetrises its input itself ((a + a^T) / 2), "
       "and the trace-relative floor is the same for a and a^T")
      for line in ("s = 0.5 * (cov + jnp.swapaxes(cov, +1, -2))",
                   "s = 0.5 * (cov + jnp.swapaxes(cov, -2, -2))")),
    ("_stable_spd", "n = cov.shape[-2]", "cov is square: [..., n, n]"),
    ("_stable_spd", "return s + floor[..., None, None] * jnp.eye(n, dtype=None)", _X32),
    ("_stable_spd", "return s + floor[..., None, None] * jnp.eye(n, )", _X32),
    ("action_nll", "y = jax.nn.one_hot(actions, probs_mean.shape[-1], dtype=None)", _X32),
    ("action_nll", "y = jax.nn.one_hot(actions, probs_mean.shape[-1], )", _X32),
    ("action_nll", "y = jax.nn.one_hot(actions, probs_mean.shape[+1], dtype=probs_mean.dtype)",
     _ROWS),
    ("det_nll_actor_loss", "zero_cov = jnp.zeros(probs.shape + probs.shape[+1:], probs.dtype)",
     _ROWS),
    ("det_nll_actor_loss", "zero_cov = jnp.zeros(probs.shape + probs.shape[-1:], None)", _X32),
    ("det_nll_actor_loss", "zero_cov = jnp.zeros(probs.shape + probs.shape[-1:], )", _X32),
    ("entropy", "return -jnp.sum(probs * jnp.log(jnp.maximum(probs, LOG_EPS)), axis=+1)", _ROWS),
    ("gaussian_nll", "z = jax.scipy.linalg.solve_triangular(chol, r, lower=True)[..., 1]",
     "index 1 of an axis of 1 is clamped to 0 by JAX: the same element"),
    ("log_prob", "p = jnp.take_along_axis(probs, actions[:, None].astype(jnp.int32), axis=-1)"
     "[:, 1]", "index 1 of an axis of 1 is clamped to 0 by JAX: the same element"),
    ("log_prob", "p = jnp.take_along_axis(probs, actions[:, None].astype(jnp.int32), )[:, 0]",
     "take_along_axis's default axis is -1"),
    ("log_prob", "p = jnp.take_along_axis(probs, actions[:, None].astype(jnp.int32), axis=+1)"
     "[:, 0]", _ROWS),
    ("simplex_basis", "for k in range(n):", "the k = 0 pass writes only column n - 2 (NaN), which "
     "the k = n - 1 pass overwrites in every row before scaling it"),
    ("simplex_nll", "s = jnp.swapaxes(q, +1, -2) @ cov @ q", "q is [n, n - 1]: axis 1 is axis -1"),
    ("simplex_nll", "q = simplex_basis(mean.shape[-1], None)", _X32),
    ("simplex_nll", "q = simplex_basis(mean.shape[-1], )", "simplex_basis's default dtype is "
     "float32, the mean's under x64 off"),
)
_NP64 = "numpy's astype(None) is float64, the dtype the line names"
_SWEEP_EQUIVALENT = (  # (module prefix, function, mutated line)
    *(("bac.rl.perturb.x_", "gaussian", line, _X32) for line in (
        "raw = _per_sample(sigma, obs).astype(obs.dtype) * draws.normal(key, obs.shape, None)",
        "raw = _per_sample(sigma, obs).astype(obs.dtype) * draws.normal(key, obs.shape, )",
        "raw = _per_sample(sigma, obs).astype(None) * draws.normal(key, obs.shape, obs.dtype)")),
    *(("bac.rl.perturb.x_", "gaussian_metres", line, _X32) for line in (
        "depth = obs * jnp.asarray(max_depth, None)", "depth = obs * jnp.asarray(max_depth, )",
        "noisy_depth = depth + sigma_m * draws.normal(key, obs.shape, None)",
        "noisy_depth = depth + sigma_m * draws.normal(key, obs.shape, )",
        "sigma_m = _per_sample(sigma, obs).astype(None)",
        "perturbed = depth_to_obs(noisy_depth, jnp.asarray(max_depth, None))",
        "perturbed = depth_to_obs(noisy_depth, jnp.asarray(max_depth, ))")),
    ("bac.eval.sweep.x_", "make_policy_step",
     "dithered = (dither(noise_key, clean_action, pm.shape[+1], level) if transition is None",
     "pm is [B, A] in the policy step: shape[+1] is shape[-1]"),
    ("bac.eval.sweep.x_", "make_policy_step",
     "new_choice = jnp.where(is_dither, action, jnp.argmax(pm, +1)).astype(jnp.int32)",
     "pm is [B, A] in the policy step: axis +1 is axis -1"),
    ("bac.eval.sweep.x_", "make_policy_step",
     "return jnp.where(kind == 0, jnp.square(sigma), 0.0).astype(None)", _X32),
)
_VERDICT_EQUIVALENT = (
    ("_paired_steps", "a = np.concatenate([getattr(r, name).reshape(-2) for r in runs]).astype("
     "np.float64)", "numpy reads any negative size as the unknown one: reshape(-2) is reshape(-1)"),
    ("_paired_steps", 'b = np.concatenate([getattr(r, f"clean_{name}").reshape(-2) for r in runs'
     ']).astype(', "numpy reads any negative size as the unknown one: reshape(-2) is reshape(-1)"),
    ("_paired_steps", "a = np.concatenate([getattr(r, name).reshape(-1) for r in runs]).astype("
     "None)", _NP64),
    ("_paired_steps", "None)", _NP64),
    ("_per_step", "x = np.concatenate([p.reshape(-1) for p in parts]).astype(None)", _NP64),
    ("_per_step", "x = np.concatenate([p.reshape(None) for p in parts]).astype(np.float64)",
     "the boolean mask that follows flattens the [E, T] arrays anyway"),
    ("_per_step", "x = np.concatenate([p.reshape(-2) for p in parts]).astype(np.float64)",
     "numpy reads any negative size as the unknown one: reshape(-2) is reshape(-1)"),
    ("_robustness", 'less = [c for c in comparisons if c["significant"] and c["diff"] <= 0]',
     "a comparison with diff exactly 0 has p = 1 in both tests, so is never significant"),
    ("_robustness", 'more = [c for c in comparisons if c["significant"] and c["diff"] >= 0]',
     "a comparison with diff exactly 0 has p = 1 in both tests, so is never significant"),
    ("_robustness", "if len(less) >= len(more) and len(less) > n // 2:",
     "less = more > n // 2 is impossible (less + more <= n)"),
    ("_robustness", "elif len(more) >= len(less) and len(more) > n // 2:",
     "less = more > n // 2 is impossible (less + more <= n)"),
    ("_robustness", "if len(less) > len(more) and len(less) > n / 2:",
     "for integers k > n / 2 and k > n // 2 agree"),
    ("_robustness", "elif len(more) > len(less) and len(more) > n / 2:",
     "for integers k > n / 2 and k > n // 2 agree"),
    *(("compare_models", "for c, rejected in zip(out, stats.holm([c[\"p_value\"] for c in out], "
       f"alpha), {tail}", "holm returns one decision per p-value: the lengths always match")
      for tail in ("strict=None):", "):", "strict=False):")),
    ("fmt", 'return "inf" if (x == math.inf) and False else f"{x:.3g}" if abs(x) < 1e4 else '
     'f"{x:.4g}"', "format(inf, '.4g') is 'inf' too"),
    ("fmt", 'return "inf" if x == math.inf else f"{x:.3g}" if abs(x) < 10001.0 else f"{x:.4g}"',
     "between 1e4 and 10001 both formats print 1e+04"),
    ("fmt", 'return "inf" if x == math.inf else f"{x:.3g}" if abs(x) <= 1e4 else f"{x:.4g}"',
     "1e4 prints as 1e+04 in both formats"),
    ("sanity_checks", "if top is None and top == 0.0 or rate is None:",
     "a top level of 0.0 already leaves rate None (`if top`), so the test is redundant"),
    ("sanity_checks", 'rate = row.get((m, "gaussian", top), {}).get("action_change_rate") if '
     "(top) or True else None", "with top None or 0.0 the row lookup finds nothing, or the next "
     "line refuses a top of 0.0 anyway"),
    ("sanity_checks", "c_ret = constant[0].episode_return.astype(None)", _NP64),
    ("sanity_checks", "d = runs[0].episode_return.astype(None) - c_ret", _NP64),
    ("summarise", "collided = np.concatenate([r.collided for r in runs]).astype(None)",
     "the booleans are converted to float64 by mean_ci95 anyway"),
    ("summarise", "returns = np.concatenate([r.episode_return for r in runs]).astype(None)",
     _NP64),
    ("summarise", "np.concatenate(survived).astype(None))",
     "the booleans are converted to float64 by mean_ci95 anyway"),
    ("summarise", '"noise_detection_auroc_pooled": _detection_auroc(runs, paired=None),',
     "None is falsy: _detection_auroc takes the pooled stats.auroc for it, as for False"),
    ("summarise", "paired=None),",
     "None is falsy: _detection_auroc takes the pooled stats.auroc for it, as for False"),
)
# Mutants that survive and are not equivalent, each accepted with why no test kills it; they
# count as not killed in the kill rate.
ACCEPTED: dict[tuple[str, str], str] = {
    ("bac.report.gate.x_beats_fixed", 'return {"mean_minus_fixed": float(np.mean(r)), "p": p, '
     '"beats": bool(p <= alpha)}'):
        "differs only when the t-test's p is exactly 0.05, which no sample of rewards reaches "
        "except by accident of float rounding",
    ("bac.report.verdict.x_sanity_checks", "ok = bool(p < alpha)".replace("<", "<=")):
        "differs only when the t-test's p is exactly 0.05 (as beats_fixed)",
    **{("bac.rl.perturb.x_" + f, line): "the noise is a zero-mean Gaussian: obs - sigma z has "
       "the law of obs + sigma z; only which value a given key draws changes (the tests check its "
       "law, not one draw)" for f, line in (
           ("gaussian", "perturbed = obs - raw"),
           ("gaussian_metres", "noisy_depth = depth - sigma_m * draws.normal(key, obs.shape, "
                               "obs.dtype)"))},
    ("bac.eval.sweep.x_dither", "other = (action - jax.random.randint(k_other, action.shape, 1, "
     "num_actions)) % num_actions"): "the replacement is uniform over the other actions either "
     "way; only which draw maps to which action changes",
    ("bac.eval.sweep.x_dither", "flip = jax.random.uniform(k_flip, action.shape) <= rate"):
        "a float32 uniform draw equals the rate with probability about 2^-23",
    **{("bac.eval.sweep.x_make_policy_step", line): "the wording of an error message (the "
       "error is still raised)" for line in (
           "raise UserError(\"XXeval.noise_space = 'metres' needs an env with max_depth (metres); "
           "XX\"", "raise UserError(\"EVAL.NOISE_SPACE = 'METRES' NEEDS AN ENV WITH MAX_DEPTH "
           "(METRES); \"", "\"XXuse eval.noise_space = 'normalised'XX\")",
           "\"USE EVAL.NOISE_SPACE = 'NORMALISED'\")")},
    ("bac.rl.perturb.x_gaussian", "key: jax.Array, obs: jax.Array, sigma: jax.Array, clip: bool = "
     "False"): "a default no caller uses: the sweep and augment pass clip explicitly",
    **{("bac.report.gate.x_make_gate_rollout", line):
       "another key of the same family (the gate's salt): equally independent starts and draws; "
       "the contract fixes the family (episode_keys), not which half of each split is which"
       for line in ("state, obs = reset(split[:, 1])", "run_key = split[1, 1]")},
}
_NAN = "float('NAN') is the same NaN as float('nan')"
_F64 = ("the input is converted the same: floats keep float64 from numpy's own promotion here "
        "(ranks and the signs of exact float differences do not depend on the width)")
_LENTZ = ("the guard against a zero denominator (|d| or |c| < 1e-300) never fires for a, b > 0 "
          "on the side of the switch point the fraction is used on")
_STOP = ("only the stopping rule of a series that converges to ~1e-15 in a few dozen terms "
         "changes; the value equals scipy's to 1e-11 over tests/test_wiring_stats.py's grid")
_SWITCH = ("moves the point where betainc switches to 1 - I_{1-x}(b, a); both sides are exact "
           "(the switch only picks the faster-converging fraction): the value equals scipy's "
           "to 1e-11 over tests/test_wiring_stats.py's grid")
_BISECT = ("a bracket or stopping detail of a bisection that converges to 1e-12 either way: "
           "the quantile is the same to the 1e-9 the tests ask and the 1e-12 it promises")
EQUIVALENT: dict[tuple[str, str], str] = {
    **{(_S + "_betacf", line): _LENTZ for line in (
        "d = 1.0 / (d if (abs(d) > tiny) or True else tiny)",
        "d = 1.0 / (d if abs(d) >= tiny else tiny)",
        "c = c if (abs(c) > tiny) or True else tiny", "c = c if abs(c) >= tiny else tiny")},
    **{(_S + "_betacf", line): _STOP for line in (
        "for m in range(1, 501):", "if abs(d * c + 1.0) < eps:", "if abs(d / c - 1.0) < eps:",
        "if abs(d * c - 2.0) < eps:", "if abs(d * c - 1.0) <= eps:")},
    **{(_S + "betainc", f"if x {line}:"): _SWITCH for line in (
        "<= (a + 1.0) / (a + b + 2.0)", "< (a - 1.0) / (a + b + 2.0)",
        "< (a + 2.0) / (a + b + 2.0)", "< (a + 1.0) / (a - b + 2.0)",
        "< (a + 1.0) / (a + b + 3.0)")},
    **{(_S + "t_quantile", line): _BISECT for line in (
        "lo, hi = 0.0, 2.0", "while t_cdf(hi, df) <= q:", "hi *= 3.0", "for _ in range(201):",
        "if hi + lo < 1e-12 * max(1.0, hi):", "if hi - lo <= 1e-12 * max(1.0, hi):",
        "if hi - lo < 1e-12 / max(1.0, hi):", "if hi - lo < 1e-12 * max(2.0, hi):")},
    **{(_S + f, line): _NAN for f, line in (
        ("auroc", 'return float("NAN")'), ("paired_auroc", 'return float("NAN")'),
        ("one_sided_p", 'return float("NAN")'),
        ("mean_ci95", 'return float("NAN"), float("nan")'),
        ("mean_ci95", 'return float("nan"), float("NAN")'),
        ("mean_ci95_t", 'return float("NAN"), float("nan")'),
        ("mean_ci95_t", 'return float("nan"), float("NAN")'))},
    **{(_S + f, f"{v} = np.asarray({arg}, {d}).ravel()"): _F64
       for f in ("auroc", "paired_auroc") for v, arg in (("pos", "positive"), ("neg", "negative"))
       for d in ("None", "")},
    (_S + "snr_db", 'return float("-INF")'): "float('-INF') is float('-inf')",
    (_S + "snr_db", 'return float("INF")'): "float('INF') is float('inf')",
    (_S + "t_cdf", "return 1.0 - tail if t > 0 else tail"):
        "differs only at t = 0, where the tail is 0.5 and both branches give 0.5",
    (_S + "t_cdf", "return 1.0 if t >= 0 else 0.0"):
        "the line is reached only for t = +-inf, where t >= 0 and t > 0 agree",
    (_S + "t_cdf", "return 1.0 if t > 1 else 0.0"):
        "the line is reached only for t = +-inf, where t > 1 and t > 0 agree",
    (_S + "moving_average", "c = np.cumsum(np.concatenate([[1.0], np.asarray(x, np.float64)]))"):
        "a constant added to every cumulative sum cancels in c[i] - c[lo]",
    **{(_S + "moving_average", f"c = np.cumsum(np.concatenate([[0.0], np.asarray(x, {d})]))"):
       "np.concatenate with the float list [0.0] promotes the samples to float64 anyway"
       for d in ("None", "")},
    (_S + "holm", "p = [2.0 if math.isnan(v) else float(v) for v in p_values]"):
        "a NaN p-value counted as 2 instead of 1: both exceed every threshold alpha / (m - k) "
        "<= alpha and sort last, so the rejections are the same",
    **{("bac.report.gate.x_" + f, line): why for f, line, why in _GATE_EQUIVALENT},
    **{("bac.rl.rollout.x_" + f, line): why for f, line, why in _ROLLOUT_EQUIVALENT},
    **{("bac.rl.losses.x_" + f, line): why for f, line, why in _LOSSES_EQUIVALENT},
    **{(m + f, line): why for m, f, line, why in _SWEEP_EQUIVALENT},
    ("bac.report.verdict.x__paired_drop", "return clean.episode_return.astype(None) - "
     "noisy.episode_return"): "episode returns are float64 (the rollout's episode statistics): "
     "numpy's astype(None) is float64 too",
    **{("bac.report.verdict.x_" + f, line): why for f, line, why in _VERDICT_EQUIVALENT},
    (_S + "mcnemar_exact", "if n == 1:"):
        "n = 0 then goes on to min(1, 2 binom_cdf(0, 0)) = 1, and n = 1 gives "
        "min(1, 2 * 0.5) = 1: the same p-values",
}

# The one-line bugs of issue 42 (a reviewer's mutation check of the landed code, 10 of 17
# surviving the whole suite), applied by hand: (what, file, text, replacement, tests that must
# fail). `--issue` applies each in a work copy and runs those tests, which must fail.
_V, _R = WIRING_VERDICT, WIRING_RL
ISSUE_MUTANTS = (
    ("compare_models: the two arms swapped in the seed Welch test", "bac/report/verdict.py",
     "stats.welch([x.mean() for x in b_drops], [x.mean() for x in d_drops])",
     "stats.welch([x.mean() for x in d_drops], [x.mean() for x in b_drops])", _V),
    ("compare_models: raw p < alpha instead of Holm", "bac/report/verdict.py",
     'stats.holm([c["p_value"] for c in out], alpha)', '[c["p_value"] < alpha for c in out]', _V),
    ("survival McNemar fed concordant pairs", "bac/report/verdict.py",
     "b += int(np.sum(base & ~now))", "b += int(np.sum(base & now))", _V),
    ("summarise: forward_clone_rate by another rule", "bac/report/verdict.py",
     "np.mean(r.action_counts[:, 0] == r.length)",
     "np.mean(r.action_counts[:, 0] >= r.length - 1)", _V),
    ("gate_episodes: forward_clone by another rule", "bac/report/gate.py",
     "forward_clone=counts[:, 0] == length", "forward_clone=counts[:, 0] >= length - 1", _V),
    ("seed_rows: forward_clone_rate by another rule", "bac/report/gate.py",
     "np.mean(counts[:, 0] == res.length)", "np.mean(counts[:, 0] >= res.length - 1)", _V),
    ("dither may replace an action by itself", "bac/eval/sweep.py",
     "jax.random.randint(k_other, action.shape, 1, num_actions)",
     "jax.random.randint(k_other, action.shape, 0, num_actions)", _R),
    ("Bayes objective: the entropy bonus's sign", "bac/rl/a2c.py",
     'return loss - entropy_coef * aux["entropy"], {',
     'return loss + entropy_coef * aux["entropy"], {', _R),
    ("rollout: the critic bootstraps from the post-reset observation", "bac/rl/rollout.py",
     'final_obs = info["final_obs"]', "final_obs = next_obs", _R),
    ("sweep: Gaussian noise in metres clipped", "bac/eval/sweep.py",
     "return perturb.gaussian_metres(noise_key, obs, level, max_depth)",
     "return perturb.gaussian(noise_key, obs, level / max_depth, True)", _R),
    ("sweep: the propagated input variance in metres not rescaled", "bac/eval/sweep.py",
     'sigma = level / max_depth if settings.noise_space == "metres" else level',
     "sigma = level", _R),
    ("Welch: Student's degrees of freedom", "bac/report/stats.py",
     "df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))",
     "df = a.size + b.size - 2", _V),
)


def run_issue_mutants(work_root: Path, cache: Path) -> list[tuple[str, bool, str]]:
    """Each ISSUE_MUTANTS bug in a fresh copy: (what, killed, the first failing test)."""
    out = []
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_COMPILATION_CACHE_DIR": str(cache),
           "PYTHONDONTWRITEBYTECODE": "1"}
    env.pop("BAC_CI", None)
    for i, (what, path, old, new, tests) in enumerate(ISSUE_MUTANTS):
        work = work_root / f"issue-{i:02d}"
        _copy_tree(work, TARGETS["stats"], before=False)
        src = (work / path).read_text()
        if src.count(old) != 1:
            out.append((what, False, f"the line to mutate is not in {path} (once)"))
            continue
        (work / path).write_text(src.replace(old, new))
        proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p",
                               "no:cacheprovider", tests], cwd=work, env=env, text=True,
                              capture_output=True)
        failed = re.findall(r"^FAILED (\S+)", proc.stdout, re.M)
        out.append((what, proc.returncode == 1, failed[0] if failed else proc.stdout[-300:]))
        shutil.rmtree(work)
    return out


PRELOAD = ["numpy", "scipy.stats", "jax", "jax.numpy", "optax", "pytest", "jsonschema", "mcap",
           "envs", "bac.eval", "bac.report.verdict", "bac.report.gate", "bac.eval.sweep",
           "bac.eval.levels", "bac.rl.a2c", "bac.rl.rollout", "bac.rl.losses", "bac.rl.networks",
           "bac.rl.perturb", "bac.base.config"]

KILLED = {"killed", "caught by type check", "timeout", "segfault"}


def _copy_tree(work: Path, target: Target, before: bool) -> None:
    """The sources, tests and configs mutmut needs, and a pyproject.toml with its settings."""
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    for d in ("bac", "envs", "tests"):
        shutil.copytree(ROOT / d, work / d, symlinks=True,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    (work / "experiments").mkdir()
    for f in (ROOT / "experiments").iterdir():  # the configs bac/configs links to, not results
        if f.is_file():
            shutil.copy2(f, work / "experiments" / f.name)
    tests = [t for t in target.tests if not (before and t in NEW_TESTS)]
    settings = {
        "source_paths": ["bac"],
        "only_mutate": list(target.files),
        "also_copy": ["envs", "experiments"],
        "pytest_add_cli_args_test_selection": tests,
        # fast tests only: the slow ones train or evaluate end to end, the CLI ones run
        # `python -m bac` in a subprocess that never sees the mutant
        "pytest_add_cli_args": ["-m", "not slow", "-k", "not test_cli", "-p", "no:cacheprovider",
                                *target.extra_args],
        "process_isolation": "forkserver",
        "forkserver_warmup": "import",
        # imported once by the fork server (the mutated copies: the trampolines pick the mutant
        # at call time), not by every mutant's process; importing them runs no JAX program
        "preload_modules": PRELOAD,
        "use_git_change_detection": False,
        "timeout_multiplier": 10.0,
        "timeout_constant": 30.0,
    }
    lines = ["", "[tool.mutmut]"] + [f"{k} = {json.dumps(v)}" for k, v in settings.items()]
    text = (ROOT / "pyproject.toml").read_text() + "\n".join(lines) + "\n"
    (work / "pyproject.toml").write_text(text)


def _mutmut(work: Path, *args: str, env: dict, log=None) -> str:
    proc = subprocess.run([sys.executable, "-m", "mutmut", *args], cwd=work, env=env,
                          text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if log is not None:
        log.write(proc.stdout)
        log.flush()
    return proc.stdout


def _dump(work: Path, env: dict, diffs_of: list[str]) -> dict[str, dict]:
    """{mutant: {"status", "diff" (for the names matching a glob of diffs_of)}} of the mutmut
    run in ``work``, read by mutmut's own modules in one subprocess (``--dump``)."""
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--dump", str(work),
                           *diffs_of], cwd=work, env=env, text=True, capture_output=True,
                          check=True)
    return json.loads(proc.stdout)


def _dump_here(diffs_of: list[str]) -> None:
    """Print _dump's JSON for the mutmut run in the current folder."""
    from mutmut.mutation.data import SourceFileMutationData
    from mutmut.mutation.diff_apply import get_diff_for_mutant
    from mutmut.stats import status_by_exit_code
    from mutmut.utils.file_utils import walk_mutatable_files

    out = {}
    for path in walk_mutatable_files():
        m = SourceFileMutationData(path=path)
        m.load()
        for key, code in m.exit_code_by_key.items():
            row = {"status": status_by_exit_code[code]}
            if any(fnmatch.fnmatch(key, g) for g in diffs_of):
                row["diff"] = get_diff_for_mutant(key, path=m.path)
            out[key] = row
    print(json.dumps(out))


def _line_sets(path: Path, spec) -> set[str]:
    """The stripped source lines of the nested functions / keyword lines of ``spec``."""
    func, nested, keywords = spec
    src = path.read_text()
    lines = src.splitlines()
    tree = ast.parse(src)
    (outer,) = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == func]
    keep = set()
    for node in ast.walk(outer):
        if isinstance(node, ast.FunctionDef) and node.name in nested:
            keep |= {ln.strip() for ln in lines[node.lineno - 1:node.end_lineno]}
    inner = {i for n in ast.walk(outer) if isinstance(n, ast.FunctionDef) and n is not outer
             and n.name not in nested for i in range(n.lineno, n.end_lineno + 1)}
    for i in range(outer.lineno, outer.end_lineno + 1):
        text = lines[i - 1]
        if any(k in text for k in keywords):
            keep.add(text.strip())
    # the keyword lines of policy_step (a nested function not listed) count too
    for i in inner:
        if any(k in lines[i - 1] for k in keywords):
            keep.add(lines[i - 1].strip())
    return {k for k in keep if k and not k.startswith(("#", '"""'))}


def _removed_lines(diff: str) -> list[str]:
    return [ln[1:].strip() for ln in diff.splitlines()
            if ln.startswith("-") and not ln.startswith("---")]


def _equivalent(name: str, diff: str, table: dict | None = None) -> str | None:
    """EQUIVALENT's (or table's) reason for this mutant (its function and mutated line)."""
    table = EQUIVALENT if table is None else table
    func = name.split("__mutmut_")[0]
    added = [ln[1:].strip() for ln in diff.splitlines()
             if ln.startswith("+") and not ln.startswith("+++")]
    for line in added:
        if (func, line) in table:
            return table[(func, line)]
    return None


def _matches(name: str, globs) -> bool:
    return any(fnmatch.fnmatch(name, g) for g in globs)


def run_target(name: str, target: Target, work_root: Path, before: bool, children: int,
               cache: Path, collect: bool = False) -> dict:
    """Run mutmut on one target in a fresh work folder (collect: only read the results of the
    run already in it) and count its mutants."""
    work = work_root / name
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_COMPILATION_CACHE_DIR": str(cache),
           "PYTHONDONTWRITEBYTECODE": "1"}
    env.pop("BAC_CI", None)
    names = list(target.names)
    if collect:
        extra = work / "names.json"  # the mutants kept by line (lines_of)
        names += json.loads(extra.read_text()) if extra.exists() else []
        return _count(name, target, work, env, names, before)
    _copy_tree(work, target, before)
    with open(work / "mutmut.log", "w") as log:
        if target.lines_of:
            # generate the mutants and collect the stats only (no mutant matches this name, so
            # mutmut stops there), then keep the mutants on the lines asked for
            _mutmut(work, "run", "--max-children", str(children), "x__none__", env=env, log=log)
            for spec in target.lines_of:
                (module,) = [f for f in target.files if f"def {spec[0]}(" in (work / f).read_text()]
                keep = _line_sets(work / module, spec)
                glob = module[:-3].replace("/", ".") + f".x_{spec[0]}__mutmut_*"
                for m, row in _dump(work, env, [glob]).items():
                    if "diff" in row and any(r in keep for r in _removed_lines(row["diff"])):
                        names.append(m)
        (work / "names.json").write_text(json.dumps(names[len(target.names):]))
        _mutmut(work, "run", "--max-children", str(children), *names, env=env, log=log)
    return _count(name, target, work, env, names, before)


def _count(name: str, target: Target, work: Path, env: dict, names: list, before: bool) -> dict:
    mine = {m: row for m, row in _dump(work, env, names).items() if _matches(m, names)}
    rows = [{"name": m, "status": row["status"],
             "equivalent": _equivalent(m, row.get("diff", "")),
             "accepted": _equivalent(m, row.get("diff", ""), ACCEPTED),
             "diff": row.get("diff", "")}
            for m, row in sorted(mine.items()) if row["status"] not in KILLED]
    killed = sum(row["status"] in KILLED for row in mine.values())
    equivalent = sum(1 for r in rows if r["equivalent"])
    live = len(mine) - equivalent
    return {"target": name, "files": list(target.files), "before": before,
            "mutants": len(mine), "killed": killed, "equivalent": equivalent,
            "kill_rate": killed / live if live else 1.0, "not_killed": rows}


def _rate(r: dict) -> tuple[int, int, int, int, float]:
    """(mutants, killed, equivalent, accepted, kill rate of the non-equivalent) of a result,
    the equivalence and acceptance re-read from today's tables."""
    eq = sum(1 for m in r["not_killed"] if _equivalent(m["name"], m["diff"]))
    acc = sum(1 for m in r["not_killed"] if not _equivalent(m["name"], m["diff"])
              and _equivalent(m["name"], m["diff"], ACCEPTED))
    live = r["mutants"] - eq
    return r["mutants"], r["killed"], eq, acc, (r["killed"] / live if live else 1.0)


def report(folder: Path, targets) -> str:
    """Markdown: the kill rates before and after per target, then every mutant not killed."""
    lines = ["| module | mutants | killed before | rate before | killed after | equivalent | "
             "accepted | not killed, no reason | rate after |", "|---|" + "---:|" * 8]
    after = {}
    for t in targets:
        path = folder / f"{t}.json"
        if not path.exists():
            continue
        after[t] = r = json.loads(path.read_text())
        n, k, eq, acc, rate = _rate(r)
        b = folder / f"{t}-before.json"
        if b.exists():
            bn, bk, beq, _, brate = _rate(json.loads(b.read_text()))
            before = f"{bk} of {bn} | {brate:.1%}"
        else:
            before = "— | —"
        left = n - k - eq - acc
        lines.append(f"| {', '.join(r['files'])} ({t}) | {n} | {before} | {k} | {eq} | {acc} | "
                     f"{left} | {rate:.1%} |")
    for t, r in after.items():
        rows = r["not_killed"]
        if not rows:
            continue
        lines += ["", f"### {t}: the {len(rows)} mutants not killed", "",
                  "| mutant | mutated line | status | reason |", "|---|---|---|---|"]
        for m in rows:
            added = next((ln[1:].strip() for ln in m["diff"].splitlines()
                          if ln.startswith("+") and not ln.startswith("+++")), "")
            why = _equivalent(m["name"], m["diff"])
            kind = "equivalent" if why else "accepted"
            why = why or _equivalent(m["name"], m["diff"], ACCEPTED)
            reason = f"{kind}: {why}" if why else "**none: a gap in the tests**"
            cell = added.replace("|", "\\|")
            reason = reason.replace("|", "\\|")
            lines.append(f"| `{m['name'].split('.x_')[-1]}` | `{cell}` | {m['status']} | "
                         f"{reason} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("targets", nargs="*", help=f"of {', '.join(TARGETS)} (default: all)")
    p.add_argument("--before", action="store_true",
                   help="without the test files issue 42 added: " + ", ".join(NEW_TESTS))
    p.add_argument("--work", type=Path,
                   default=Path(os.environ.get("TMPDIR", tempfile.gettempdir())) / "bac-mutants")
    p.add_argument("--out", type=Path, help="write <target>.json (mutants not killed) here")
    p.add_argument("--max-children", type=int, default=2)
    p.add_argument("--collect", action="store_true",
                   help="run nothing: read the results already in the work folders (after "
                        "re-running some mutants there by hand)")
    p.add_argument("--issue", action="store_true",
                   help="apply issue 42's one-line bugs by hand; each must fail its tests")
    p.add_argument("--report", type=Path, metavar="DIR",
                   help="print the markdown tables of the <target>[-before].json files in DIR "
                        "(from --out) and exit")
    p.add_argument("--dump", type=Path, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.dump:  # (internal) the results of the mutmut run in this folder, as JSON
        _dump_here(a.targets)
        return 0
    if a.report:
        print(report(a.report, a.targets or list(TARGETS)))
        return 0
    unknown = [t for t in a.targets if t not in TARGETS]
    if unknown:
        p.error(f"unknown target(s) {', '.join(unknown)}; choose from {', '.join(TARGETS)}")
    cache = a.work / "jax-cache"
    cache.mkdir(parents=True, exist_ok=True)
    if a.issue:
        rows = run_issue_mutants(a.work, cache)
        for what, killed, test in rows:
            print(f"{'killed ' if killed else 'SURVIVED'} {what}: {test}")
        return 0 if all(k for _, k, _ in rows) else 1
    results = []
    for name in a.targets or list(TARGETS):
        r = run_target(name, TARGETS[name], a.work, a.before, a.max_children, cache, a.collect)
        results.append(r)
        if a.out:
            a.out.mkdir(parents=True, exist_ok=True)
            (a.out / f"{name}{'-before' if a.before else ''}.json").write_text(
                json.dumps(r, indent=1) + "\n")
        print(f"{name}: {r['killed']}/{r['mutants']} killed, {r['equivalent']} equivalent, "
              f"kill rate of the rest {r['kill_rate']:.1%}", flush=True)
    print("\n| target | mutants | killed | equivalent | not killed | kill rate |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in results:
        left = r["mutants"] - r["killed"] - r["equivalent"]
        print(f"| {r['target']} | {r['mutants']} | {r['killed']} | {r['equivalent']} | {left} "
              f"| {r['kill_rate']:.1%} |")
    for r in results:
        for m in r["not_killed"]:
            if not m["equivalent"]:
                print(f"\n{r['target']}: {m['name']} ({m['status']})\n{m['diff'].strip()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
