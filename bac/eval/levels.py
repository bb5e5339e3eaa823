"""Every perturbation and level of one model through the sweep, as ``LevelResult`` per level.

Keys: episode j of seed s uses the same env key at every level and for both models, so start
states and noise draws are common random numbers and clean-vs-noisy differences are paired.
Several levels run side by side in one call (``levels_per_batch``); several training seeds of
one model share one compilation (parameters swapped). A ``constant`` baseline (the best fixed
action, same episodes) is evaluated here too.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bac.base.errors import UserError
from bac.eval.settings import EVAL_SALT, PERTURBATIONS, EvalSettings
from bac.eval.sweep import EpisodeStats, Model, make_eval_reset, make_evaluator
from bac.rl.policy import chosen_variance


def episode_keys(settings: EvalSettings) -> tuple[jax.Array, jax.Array]:
    """Env keys [S, M] (M = episodes / seeds) and group keys [S], one row per seed.

    Episode j of seed s: fold_in(root_s, j) with root_s = fold_in(PRNGKey(seed_s), salt); the
    group key of seed s is fold_in(root_s, 2^31 - 1). The same keys serve every level.
    """
    m = settings.episodes // len(settings.seeds)
    roots = jnp.stack(
        [jax.random.fold_in(jax.random.PRNGKey(s), EVAL_SALT) for s in settings.seeds]
    )
    env_keys = jax.vmap(lambda r: jax.vmap(lambda j: jax.random.fold_in(r, j))(jnp.arange(m)))(
        roots
    )
    group_keys = jax.vmap(lambda r: jax.random.fold_in(r, 2**31 - 1))(roots)
    return env_keys, group_keys


def lower_sweep(env: Any, model: Model, settings: EvalSettings, params: Any = None):
    """The sweep program of ``model`` under ``settings``, lowered (``jax.jit(...).lower``) at the
    shapes of every call of ``evaluate_model``: ``batch_levels`` levels x eval seeds groups of
    episodes / seeds envs, and, with ``eval.dither_rule`` "flip_matrix", one flip matrix per
    group. params: the actor parameters (default ``model.params``; a ``jax.ShapeDtypeStruct``
    tree is enough). ``.compile()`` of the result is the one compilation a model's sweep uses.
    """
    env_keys, group_keys = episode_keys(settings)
    n_seeds, c = env_keys.shape[0], settings.batch_levels
    groups = c * n_seeds
    transitions = (jnp.broadcast_to(jnp.eye(int(env.num_actions), dtype=jnp.float32),
                                    (groups, int(env.num_actions), int(env.num_actions)))
                   if settings.dither_rule == "flip_matrix" else None)
    return make_evaluator(env, model, settings).lower(
        model.params if params is None else params, jnp.int32(0),
        jnp.zeros(groups, jnp.float32), jnp.tile(env_keys, (c, 1, 1)),
        jnp.tile(group_keys, (c, 1)), transitions)


class SweepEvent(NamedTuple):
    """What ``evaluate_model`` tells its ``on_event`` callback as it goes: "compiled" once the
    model's sweep program has compiled (``seconds``: its compile time), "call" after each call
    (one chunk of a perturbation's levels for one training seed; ``seconds``: its run time).
    ``message`` is the progress line said for it."""

    kind: str  # "compiled" | "call"
    model: str
    perturbation: str | None
    seconds: float
    message: str


@dataclasses.dataclass(frozen=True)
class LevelResult:
    """Per-episode numpy results of one model x perturbation x level."""

    model: str
    perturbation: str
    level: float
    seed_index: np.ndarray  # [E]
    episode_return: np.ndarray  # [E]
    length: np.ndarray  # [E]
    collided: np.ndarray  # [E] bool
    truncated: np.ndarray  # [E] bool
    action_var_sum: np.ndarray  # [E]
    override_count: np.ndarray  # [E]
    signal_sq: np.ndarray  # [E]
    noise_sq: np.ndarray  # [E]
    frame: np.ndarray  # [H, W] perturbed observation of the level's first episode at step 0
    explored_fraction: np.ndarray | None = None  # [E] at the episode's end; None: no map
    map_accuracy: np.ndarray | None = None  # [E] at the episode's end; None: no map
    change_count: np.ndarray | None = None  # [E] steps whose greedy action changed
    prob_shift_sum: np.ndarray | None = None  # [E] summed clean-vs-perturbed TV distance
    var_steps: np.ndarray | None = None  # [E, T] chosen-action variance per step, NaN: unscored
    clean_var_steps: np.ndarray | None = None  # [E, T] the same on the clean images
    action_counts: np.ndarray | None = None  # [E, A] steps of each episode on each action
    # the random-dither control (perturbation "dither", level = the Gaussian sigma it mirrors):
    # the probability with which the greedy action was replaced by a random other action
    dither_rate: float | None = None
    ent_steps: np.ndarray | None = None  # [E, T] entropy of the mean probabilities, NaN: unscored
    clean_ent_steps: np.ndarray | None = None  # [E, T] the same on the clean images
    margin_steps: np.ndarray | None = None  # [E, T] clean p_max - p_second per step, NaN
    gap_steps: np.ndarray | None = None  # [E, T] clean log p_max - log p_second per step, NaN
    change_steps: np.ndarray | None = None  # [E, T] 1: greedy action changed, 0, NaN: unscored
    flip_counts: np.ndarray | None = None  # [E, A, A] steps with clean greedy a, new choice b
    # the dither's flip matrix P(b | a) (eval.dither_rule "flip_matrix"), None otherwise
    dither_matrix: np.ndarray | None = None
    train_seed: int = 0  # index of the training run (seed directory) the model came from
    level_space: str = "normalised"  # units of `level`: "metres" or "normalised"
    # env 0 of eval seed 0, its first episode step by step (see Recording): pose [n, 3],
    # frame [n, H, W] uint8, action [n], reward [n], walls [K, 5]; None: env without a pose
    recording: dict | None = None


def evaluate_model(
    env: Any,
    model: Model,
    settings: EvalSettings,
    progress: Callable[[str], None] | None = None,
    timing: dict | None = None,
    seed_params: Sequence[Any] | None = None,
    perturbations: Sequence[str] = PERTURBATIONS,
    on_event: Callable[[SweepEvent], None] | None = None,
) -> list[LevelResult]:
    """Run every perturbation and level for one model; returns one LevelResult per level.

    seed_params: the actor parameters of each training seed of the model (same architecture;
    default [model.params]); every seed runs the same sweep through the one compilation, and
    its results carry train_seed = its index. perturbations: which of PERTURBATIONS to run.

    Each call evaluates `batch_levels` levels x seeds groups of episodes/seeds envs; the last
    chunk of a perturbation is padded with copies of its last level (results dropped) so that
    every call has the same shapes and reuses the one compilation (``lower_sweep``, compiled
    ahead of time; its seconds go to timing["compile_s"], each perturbation's run seconds to
    timing[name + "_s"]). progress gets one line per event; on_event the event itself
    (``SweepEvent``: the compile, then each call).
    """
    env_keys, group_keys = episode_keys(settings)
    n_seeds, m = env_keys.shape[:2]
    seed_index = np.repeat(np.arange(n_seeds), m)
    c = settings.batch_levels
    all_env_keys, all_group_keys = jnp.tile(env_keys, (c, 1, 1)), jnp.tile(group_keys, (c, 1))
    timing = {} if timing is None else timing

    def levels_array(chunk):
        padded = list(chunk) + [chunk[-1]] * (c - len(chunk))
        return jnp.repeat(jnp.asarray(padded, jnp.float32), n_seeds)

    num_actions = int(env.num_actions)
    by_matrix = settings.dither_rule == "flip_matrix"

    def transitions_array(mats):
        """[G, A, A]: each level's matrix repeated over the eval seeds (padded like levels);
        None for the uniform dither (the level is then its rate)."""
        if not by_matrix:
            return None
        mats = list(mats) + [mats[-1]] * (c - len(mats))
        return jnp.repeat(jnp.asarray(np.stack(mats), jnp.float32), n_seeds, axis=0)

    t0 = time.perf_counter()
    seed_params = [model.params] if seed_params is None else list(seed_params)
    ref_tree = jax.tree.structure(model.params)
    for i, params in enumerate(seed_params):
        if jax.tree.structure(params) != ref_tree or any(
            a.shape != b.shape for a, b in zip(jax.tree.leaves(params),
                                               jax.tree.leaves(model.params), strict=True)):
            raise UserError(f"{model.name}: training seed {i} has a different architecture "
                              "from the first seed")
    evaluate = lower_sweep(env, model, settings).compile()
    timing["compile_s"] = time.perf_counter() - t0

    def tell(kind: str, perturbation: str | None, seconds: float, message: str) -> None:
        if on_event:
            on_event(SweepEvent(kind, model.name, perturbation, seconds, message))
        if progress:
            progress(message)

    tell("compiled", None, timing["compile_s"],
         f"{model.name}: compiled in {timing['compile_s']:.1f}s "
         f"({c} levels x {n_seeds} seeds x {m} envs per call)")
    results = []
    for kind, name in enumerate(PERTURBATIONS):
        if name not in perturbations:
            continue
        levels = settings.levels(name)
        t_kind = time.perf_counter()
        for train_seed, params in enumerate(seed_params):
            # the dither control's levels are this seed's measured Gaussian change rates
            values = (_change_rates(results, train_seed, levels) if name == "dither"
                      else levels)
            mats = (flip_matrices(results, train_seed, levels, num_actions)
                    if name == "dither" and by_matrix else [np.eye(num_actions)] * len(levels))
            for start in range(0, len(levels), c):
                chunk = levels[start : start + c]
                t0 = time.perf_counter()
                out = evaluate(params, jnp.int32(kind), levels_array(values[start : start + c]),
                               all_env_keys, all_group_keys,
                               transitions_array(mats[start : start + c]))
                out = jax.tree.map(np.asarray, out)
                for i, level in enumerate(chunk):
                    r = _level_result(out, i, n_seeds, model.name, name, level, seed_index,
                                      train_seed, settings.level_space(name))
                    if name == "dither":
                        r = dataclasses.replace(
                            r, dither_rate=float(values[start + i]),
                            dither_matrix=mats[start + i] if by_matrix else None)
                    results.append(r)
                steps = int(out.length.max()) if out.length.size else 0
                dt = time.perf_counter() - t0
                tell("call", name, dt, f"{model.name} seed {train_seed} {name} {list(chunk)}: "
                     f"{dt:.1f}s (longest scored episode {steps} steps)")
        timing[f"{name}_s"] = time.perf_counter() - t_kind
    return results


def clean_variance_quantile(env: Any, model: Model, seed_params: Sequence[Any], q: float,
                            starts: int = 256) -> float:
    """The q-quantile of the greedy action's probability variance (model.apply's covariance)
    on clean images: the first observation of ``starts`` evaluation starts
    (``make_eval_reset``, one fixed key), pooled over every training seed's parameters. This
    is eval.override_quantile's threshold: the override then fires on about a share 1 - q of
    clean start states, whatever the scale of the moments."""
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(0), EVAL_SALT), starts)
    obs = jax.jit(jax.vmap(make_eval_reset(env)))(keys)[1]

    @jax.jit
    def greedy_var(params):
        pm, pc = model.apply(params, obs)
        return chosen_variance(pc, jnp.argmax(pm, -1))

    var = np.concatenate([np.asarray(greedy_var(p)) for p in seed_params])
    return float(np.quantile(var, q))


def _change_rates(results: Sequence[LevelResult], train_seed: int,
                  sigmas: Sequence[float]) -> list[float]:
    """Per Gaussian sigma: the action-change rate (changed steps / scored steps) that training
    seed ``train_seed`` showed at that level (0 where it was not evaluated)."""
    rates = []
    for sigma in sigmas:
        r = [x for x in results if x.perturbation == "gaussian" and x.level == sigma
             and x.train_seed == train_seed and x.change_count is not None]
        rates.append(float(r[0].change_count.sum() / max(int(r[0].length.sum()), 1))
                     if r else 0.0)
    return rates


def flip_matrices(results: Sequence[LevelResult], train_seed: int, sigmas: Sequence[float],
                  num_actions: int) -> list[np.ndarray]:
    """Per Gaussian sigma: the row-stochastic flip matrix P(noisy greedy = b | clean greedy = a)
    that training seed ``train_seed`` showed at that level, from its scored steps (a row of a
    clean action never seen there is the identity's: no change; identity where the level was
    not evaluated)."""
    mats = []
    for sigma in sigmas:
        r = [x for x in results if x.perturbation == "gaussian" and x.level == sigma
             and x.train_seed == train_seed and x.flip_counts is not None]
        counts = (r[0].flip_counts.sum(0).astype(np.float64) if r
                  else np.zeros((num_actions, num_actions)))
        rows = counts.sum(1, keepdims=True)
        mats.append(np.where(rows > 0, counts / np.maximum(rows, 1.0), np.eye(num_actions)))
    return mats


def _level_result(out: EpisodeStats, i: int, n_seeds: int, model: str, perturbation: str,
                  level: float, seed_index: np.ndarray, train_seed: int,
                  level_space: str) -> LevelResult:
    """The LevelResult of level slot i of one evaluation call's (numpy) output."""
    sl = slice(i * n_seeds, (i + 1) * n_seeds)
    per = {}
    for f in EpisodeStats._fields:
        x = getattr(out, f)
        if f in ("first_frame", "recording") or x is None:
            continue
        x = x[sl]
        per[f] = (x.reshape(-1, *x.shape[-2:]) if f == "flip_counts"
                  else x.reshape(-1, x.shape[-1]) if f.endswith("_steps") or f == "action_counts"
                  else x.reshape(-1))
    frame = out.first_frame[i * n_seeds, 0, :, :, 0]
    rec = None
    if out.recording is not None:  # eval seed 0's first env: group i * n_seeds
        g = i * n_seeds
        n = int(out.length[g, 0])
        rec = {"pose": out.recording.pose[g, :n], "frame": out.recording.frame[g, :n],
               "action": out.recording.action[g, :n], "reward": out.recording.reward[g, :n],
               "walls": out.recording.walls[g]}
    return LevelResult(model, perturbation, level, seed_index, frame=frame,
                       train_seed=train_seed, level_space=level_space, recording=rec, **per)


def evaluate_constant(env: Any, settings: EvalSettings) -> tuple[LevelResult, list[LevelResult]]:
    """The `constant` baseline: each fixed action a in 0..A-1 run on clean observations in the
    same episodes as the agents (same env keys, hence same starts); returns (best, all), best
    being the fixed action of highest mean episode reward (model "constant", gaussian, 0)."""
    clean = dataclasses.replace(settings, gaussian_sigmas=(0.0,), levels_per_batch=1)
    n = int(env.num_actions)
    model = _fixed_action_model(n)
    params = [jnp.int32(a) for a in range(n)]
    runs = evaluate_model(env, model, clean, seed_params=params, perturbations=("gaussian",))
    best = max(runs, key=lambda r: float(np.mean(r.episode_return)))
    return dataclasses.replace(best, train_seed=0), runs


def _fixed_action_model(num_actions: int) -> Model:
    """Model that always takes the action `params` (an int32 scalar, so the fixed actions
    share one compilation): one-hot probabilities of that action, zero covariance, greedy."""

    def apply(params, obs, input_var=None):  # a known input variance changes nothing here
        a = jnp.full(obs.shape[:1], params, jnp.int32)
        return (jax.nn.one_hot(a, num_actions, dtype=jnp.float32),
                jnp.zeros((obs.shape[0], num_actions, num_actions), jnp.float32))

    def select(key, probs_mean, probs_cov):
        return jnp.argmax(probs_mean, -1).astype(jnp.int32), jnp.zeros(probs_mean.shape[:1], bool)

    return Model("constant", apply, jnp.int32(0), select)
