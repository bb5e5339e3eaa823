"""`python -m bac eval-noise`: Bayes vs DET under Gaussian and adversarial observation noise.

Protocol (issue 5, DESIGN 5.2). For each model x perturbation x level, `episodes` episodes are run
as one vmapped batch of environments, split evenly over the evaluation `seeds`; a
`lax.while_loop` steps all of them for at most `max_steps` steps and stops early once every env
has finished. Only each env's FIRST episode counts: an env is masked out after its first `done`,
so the episodes the env auto-resets into are never scored. The perturbation is applied to the
observation the policy sees at every step (never to the env state), with explicit keys.
When the env keeps a map (its step info has explored_fraction / map_accuracy; not with
mapping=False, decided statically), each first episode's end-of-episode values are recorded too.

Levels are data, not code: the evaluation function takes the perturbation kind (a traced scalar;
one `lax.switch` branch runs) and per-group levels, so ONE compilation per model serves every
perturbation and level. Several levels run side by side in one call (`levels_per_batch`).

Keys: episode j of seed s uses the same env key at every level and for both models, so start
states and noise draws are common random numbers and clean-vs-noisy differences are paired.

Batch-norm: the authors' actor normalises with the batch's own statistics, so what forms a batch
matters. With `batch_stats = "across_envs"` (default) a batch is one GROUP: the
episodes/seeds envs of one (level, seed) pair, stepping together (levels are never mixed, and
envs that finished their scored episode keep stepping so the batch keeps its size). White-box
gradients are then taken through the group's statistics too. `"per_env"` makes every
observation its own batch of one; beware that for the authors' layout conv10's 1x1 output is
then normalised over a single value, i.e. zeroed, and the actor's output is constant.
"""

import argparse
import csv
import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bac import perturb, stats

PERTURBATIONS = ("gaussian", "fgsm", "pgd")
MODELS = ("bayes", "det")
BATCH_STATS = ("per_env", "across_envs")
# Mixed into the user's seeds so evaluation streams differ from the training ones.
_EVAL_SALT = 0x5EED_E7A1 % (2**31)
# Per-call overhead of an evaluation call, in units of one gaussian level's compute.
_CALL_COST = 4.0

CSV_COLUMNS = (
    "model",
    "perturbation",
    "level",
    "episodes",
    "mean_reward",
    "ci95",
    "reward_std",
    "seed_std",
    "drop",
    "drop_ci95",
    "collision_rate",
    "collision_ci95",
    "episode_length",
    "truncated_rate",
    "snr_db",
    "action_variance",
    "override_rate",
    "explored_fraction",
    "map_accuracy",
)
# Columns that exist only when the env keeps a map (info has them); None elsewhere.
MAP_COLUMNS = ("explored_fraction", "map_accuracy")


def _user_error(msg: str) -> Exception:
    """bac.errors.UserError when the trainer's module exists, else ValueError (its base class)."""
    try:
        from bac.errors import UserError
    except ImportError:
        return ValueError(msg)
    return UserError(msg)


# --------------------------------------------------------------------------------------------
# Settings


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """Static settings of the sweep (Python scalars / tuples only).

    pgd_step_size is a fraction of epsilon (alpha = pgd_step_size * eps).
    seeds: evaluation seeds; episodes are split evenly over them (episodes = total per level).
    """

    episodes: int = 200
    max_steps: int = 1000
    gaussian_sigmas: tuple[float, ...] = (0.0, 1e-4, 1e-3, 0.1, 0.2, 0.3, 0.4, 0.5)
    fgsm_epsilons: tuple[float, ...] = (1e-4, 1e-3, 0.01, 0.05, 0.1, 0.2)
    pgd_epsilons: tuple[float, ...] = (1e-4, 1e-3, 0.01, 0.05, 0.1, 0.2)
    pgd_steps: int = 10
    pgd_step_size: float = 0.25
    pgd_random_start: bool = True
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    clip: bool = True
    attack_loss: str = "ce"
    batch_stats: str = "across_envs"
    levels_per_batch: int = 0
    ma_window: int = 20
    fig3_sigma: float = 0.5

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raise a one-line UserError naming the first bad key."""
        if self.episodes < 1:
            raise _user_error(f"eval.episodes must be >= 1, got {self.episodes}")
        if self.max_steps < 1:
            raise _user_error(f"eval.max_steps must be >= 1, got {self.max_steps}")
        for name in ("gaussian_sigmas", "fgsm_epsilons", "pgd_epsilons"):
            levels = getattr(self, name)
            bad = [v for v in levels if not (math.isfinite(v) and v >= 0.0)]
            if bad:
                raise _user_error(f"eval.{name} must be finite and >= 0, got {bad[0]}")
        if not (self.gaussian_sigmas or self.fgsm_epsilons or self.pgd_epsilons):
            raise _user_error("eval: no levels to evaluate (all level lists are empty)")
        if self.pgd_steps < 1:
            raise _user_error(f"eval.pgd_steps must be >= 1, got {self.pgd_steps}")
        if not self.pgd_step_size > 0.0:
            raise _user_error(f"eval.pgd_step_size must be > 0, got {self.pgd_step_size}")
        if len(self.seeds) < 1:
            raise _user_error("eval.seeds must name at least one seed")
        if len(self.seeds) > self.episodes:
            raise _user_error(
                f"eval.episodes ({self.episodes}) must be >= the number of seeds "
                f"({len(self.seeds)})"
            )
        if self.episodes % len(self.seeds):
            raise _user_error(
                f"eval.episodes ({self.episodes}) must be a multiple of the number of seeds "
                f"({len(self.seeds)})"
            )
        if self.attack_loss not in perturb.ATTACK_LOSSES:
            raise _user_error(
                f"eval.attack_loss must be one of {perturb.ATTACK_LOSSES}, got {self.attack_loss!r}"
            )
        if self.batch_stats not in BATCH_STATS:
            raise _user_error(
                f"eval.batch_stats must be one of {BATCH_STATS}, got {self.batch_stats!r}"
            )
        if self.levels_per_batch < 0:
            raise _user_error(f"eval.levels_per_batch must be >= 0, got {self.levels_per_batch}")
        if self.ma_window < 1:
            raise _user_error(f"eval.ma_window must be >= 1, got {self.ma_window}")

    @property
    def clean_sigmas(self) -> tuple[float, ...]:
        """Gaussian levels with sigma = 0 prepended when missing (the clean baseline)."""
        sig = tuple(float(s) for s in self.gaussian_sigmas)
        return sig if 0.0 in sig else (0.0, *sig)

    def levels(self, perturbation: str) -> tuple[float, ...]:
        """The levels evaluated for one perturbation (gaussian always includes sigma = 0)."""
        if perturbation == "gaussian":
            return self.clean_sigmas
        return tuple(float(e) for e in getattr(self, f"{perturbation}_epsilons"))

    @property
    def batch_levels(self) -> int:
        """Levels per vmapped call; the same for every perturbation so one compile serves all.

        levels_per_batch if set, else the size minimising a rough cost: padded slots weighted
        by their per-step forward/backward passes (gaussian 1, fgsm 2, pgd steps + 2) plus a
        fixed per-call overhead of _CALL_COST slots (a call is latency-bound on a GPU).
        """
        if self.levels_per_batch:
            return self.levels_per_batch
        weights = {"gaussian": 1.0, "fgsm": 2.0, "pgd": self.pgd_steps + 2.0}
        counts = {p: len(self.levels(p)) for p in PERTURBATIONS}

        def cost(c: int) -> float:
            calls = {p: -(-n // c) for p, n in counts.items()}
            return sum(calls[p] * (_CALL_COST + weights[p] * c) for p in PERTURBATIONS)

        return min(range(max(counts.values()), 0, -1), key=cost)


def _as_seeds(value: Any) -> tuple[int, ...]:
    """eval.seeds as given: an int n (seeds 0..n-1) or a sequence of ints."""
    if isinstance(value, bool):
        raise _user_error(f"eval.seeds must be an int or a list of ints, got {value!r}")
    if isinstance(value, int):
        if value < 1:
            raise _user_error(f"eval.seeds must be >= 1, got {value}")
        return tuple(range(value))
    try:
        return tuple(int(s) for s in value)
    except (TypeError, ValueError):
        raise _user_error(f"eval.seeds must be an int or a list of ints, got {value!r}") from None


def settings_from(section: Any) -> EvalSettings:
    """EvalSettings from the trainer's `eval` config section (a dataclass or a mapping).

    Keys the section lacks keep EvalSettings' defaults.
    """
    get = section.get if isinstance(section, dict) else lambda k, d: getattr(section, k, d)
    kwargs = {}
    for f in dataclasses.fields(EvalSettings):
        value = get(f.name, None)
        if value is None:
            continue
        if f.name == "seeds":
            value = _as_seeds(value)
        elif f.name.endswith(("_sigmas", "_epsilons")):
            value = tuple(float(v) for v in value)
        kwargs[f.name] = value
    return EvalSettings(**kwargs)


# --------------------------------------------------------------------------------------------
# One model's evaluation function (pure, jitted once per model)


class Model(NamedTuple):
    """What the evaluator needs from an agent.

    apply(params, obs [B, H, W, C]) -> (probs_mean [B, A], probs_cov [B, A, A]), eval mode.
    select(key, probs_mean, probs_cov) -> (action [B] int32, overridden [B] bool).
    """

    name: str
    apply: Callable
    params: Any
    select: Callable


class StepOut(NamedTuple):
    """Policy output for a batch of observations (leading dim B)."""

    action: jax.Array  # [B] int32
    action_var: jax.Array  # [B] variance of the chosen action's probability
    overridden: jax.Array  # [B] bool, the uncertainty override fired
    observed: jax.Array  # [B, H, W, C] the perturbed observation the policy saw
    noise: jax.Array  # [B, H, W, C] observed - clean


def make_policy_step(model: Model, settings: EvalSettings) -> Callable:
    """policy_step(params, key, obs [B,...], level [B], kind) -> StepOut for one batch.

    kind is an int32 scalar index into PERTURBATIONS. For the attacks the target action a* is
    what the policy selects on the clean observation (same key), and the attack maximises
    `perturb.action_loss(..., a*, settings.attack_loss)` through the full actor forward pass.
    """

    def select(params, key, obs):
        pm, pc = model.apply(params, obs)
        action, overridden = model.select(key, pm, pc)
        return action, overridden, pm, pc

    def attack_loss_fn(params, action):
        def loss_fn(x):
            pm, pc = model.apply(params, x)
            return perturb.action_loss(pm, pc, action, settings.attack_loss)

        return loss_fn

    def gaussian_branch(params, kind, noise_key, sel_key, obs, level):
        return perturb.gaussian(noise_key, obs, level, settings.clip)

    def attack_branch(params, kind, noise_key, sel_key, obs, level):
        # FGSM and PGD share this branch (and its compilation): FGSM is one full-eps step
        # from the clean image, PGD pgd_steps steps of pgd_step_size * eps keeping the best.
        target = select(params, sel_key, obs)[0]
        is_pgd = kind == PERTURBATIONS.index("pgd")
        return perturb.sign_attack(
            noise_key,
            attack_loss_fn(params, target),
            obs,
            level,
            jnp.where(is_pgd, settings.pgd_steps, 1),
            jnp.where(is_pgd, settings.pgd_step_size, 1.0),
            is_pgd & settings.pgd_random_start,
            is_pgd,
            per_sample=settings.batch_stats == "per_env",  # BN couples a group's samples
        )

    def policy_step(params, key, obs, level, kind):
        noise_key, sel_key = jax.random.split(key)
        branch = jnp.minimum(kind, 1)  # 0: gaussian, 1: fgsm or pgd
        observed, noise = jax.lax.switch(
            branch, (gaussian_branch, attack_branch), params, kind, noise_key, sel_key, obs, level
        )
        action, overridden, _, pc = select(params, sel_key, observed)
        var = jnp.take_along_axis(jnp.diagonal(pc, axis1=-2, axis2=-1), action[:, None], 1)[:, 0]
        return StepOut(action.astype(jnp.int32), var, overridden, observed, noise)

    return policy_step


def _group_policy(policy_step: Callable, batch_stats: str) -> Callable:
    """policy(params, keys, obs [G, M, ...], levels [G], kind) -> StepOut with dims [G, M].

    "across_envs": the M envs of a group are one batch (one key per group, keys [G]);
    "per_env": every env is its own batch of one (one key per env, keys [G, M]).
    """
    if batch_stats == "across_envs":

        def group(params, key, obs, level, kind):
            return policy_step(params, key, obs, jnp.full(obs.shape[:1], level), kind)

        return jax.vmap(group, in_axes=(None, 0, 0, 0, None))

    def one_env(params, key, obs, level, kind):
        out = policy_step(params, key, obs[None], level[None], kind)
        return jax.tree.map(lambda x: x[0], out)

    per_group = jax.vmap(one_env, in_axes=(None, 0, 0, None, None))
    return jax.vmap(per_group, in_axes=(None, 0, 0, 0, None))


class EpisodeStats(NamedTuple):
    """Per-env statistics of the first episode (leading dims [G, M]).

    explored_fraction / map_accuracy: the env's info values at the end of the first episode
    (its done step, else the last step before max_steps), each in [0, 1]; None (an empty
    pytree node) when the env has no map, i.e. its info lacks them.
    """

    episode_return: jax.Array  # sum of rewards of the first episode
    length: jax.Array  # steps of the first episode (int32)
    collided: jax.Array  # bool, the first episode ended in a collision
    truncated: jax.Array  # bool, still running at max_steps (cut by the evaluator)
    action_var_sum: jax.Array  # sum over its steps of the chosen action's variance
    override_count: jax.Array  # steps at which the uncertainty override fired (int32)
    signal_sq: jax.Array  # sum over its steps of sum(clean obs^2)
    noise_sq: jax.Array  # sum over its steps of sum(noise^2)
    first_frame: jax.Array  # [G, M, H, W, C] the perturbed observation at step 0
    explored_fraction: jax.Array | None = None
    map_accuracy: jax.Array | None = None


def _sum_sq(x: jax.Array) -> jax.Array:
    """Sum of squares over the image dims of x [G, M, H, W, C] -> [G, M]."""
    return jnp.sum(jnp.square(x), axis=tuple(range(2, x.ndim)))


def _vmap2(fn: Callable) -> Callable:
    """vmap over the two leading dims [G, M]."""
    return jax.vmap(jax.vmap(fn))


def _has_map(env_step: Callable, state: Any, shape: tuple[int, ...]) -> bool:
    """Whether the env's step info holds the map metrics (static: traced shapes only)."""
    info = jax.eval_shape(env_step, state, jnp.zeros(shape, jnp.int32))[-1]
    return all(c in info for c in MAP_COLUMNS)


def _end_value(acc: jax.Array | None, info: dict, name: str, alive: jax.Array):
    """info[name] where the first episode is still running (so its last value sticks)."""
    return None if acc is None else jnp.where(alive, info[name], acc)


def make_evaluator(env: Any, model: Model, settings: EvalSettings) -> Callable:
    """Jitted evaluate(params, kind, levels [G], env_keys [G, M], group_keys [G]) -> EpisodeStats.

    G groups of M envs; a group is one (level, seed) pair and, with batch_stats "across_envs",
    one batch-norm batch. kind: int32 scalar index into PERTURBATIONS (traced: all kinds share
    one compilation). env_keys drive each env's reset (and, "per_env", its noise); group_keys
    drive the noise / PGD starts / action sampling of a group ("across_envs"). After its first
    episode an env keeps running (auto-reset) so batch-norm batches keep their size, but it is
    no longer scored.
    """
    policy = _group_policy(make_policy_step(model, settings), settings.batch_stats)
    env_step = _vmap2(env.step)
    per_env_keys = settings.batch_stats == "per_env"
    fold = jax.vmap(jax.random.fold_in, in_axes=(0, None))

    def evaluate(params, kind, levels, env_keys, group_keys):
        split = _vmap2(jax.random.split)(env_keys)  # [G, M, 2, key]
        reset_keys, run_keys = split[:, :, 0], split[:, :, 1]
        state, obs = _vmap2(env.reset)(reset_keys)
        shape = env_keys.shape[:2]
        zf, zi = jnp.zeros(shape, jnp.float32), jnp.zeros(shape, jnp.int32)
        zb = jnp.zeros(shape, bool)
        zm = zf if _has_map(env_step, state, shape) else None
        acc0 = EpisodeStats(zf, zi, zb, zb, zf, zi, zf, zf, jnp.zeros_like(obs), zm, zm)
        init = (jnp.int32(0), state, obs, jnp.ones(shape, bool), acc0)

        def cond(carry):
            t, _, _, alive, _ = carry
            return (t < settings.max_steps) & jnp.any(alive)

        def body(carry):
            t, state, obs, alive, acc = carry
            keys = jax.vmap(fold, in_axes=(0, None))(run_keys, t) if per_env_keys else fold(
                group_keys, t)
            out = policy(params, keys, obs, levels, kind)
            state, next_obs, reward, done, info = env_step(state, out.action)
            live = alive.astype(jnp.float32)
            acc = EpisodeStats(
                acc.episode_return + live * reward,
                acc.length + alive,
                acc.collided | (alive & done & info["collision"]),
                acc.truncated,
                acc.action_var_sum + live * out.action_var,
                acc.override_count + (alive & out.overridden),
                acc.signal_sq + live * _sum_sq(obs),
                acc.noise_sq + live * _sum_sq(out.noise),
                jnp.where(t == 0, out.observed, acc.first_frame),
                # info at a done step describes the step just ended (before auto-reset)
                _end_value(acc.explored_fraction, info, "explored_fraction", alive),
                _end_value(acc.map_accuracy, info, "map_accuracy", alive),
            )
            return t + 1, state, next_obs, alive & ~done, acc

        _, _, _, alive, acc = jax.lax.while_loop(cond, body, init)
        return acc._replace(truncated=alive)

    return jax.jit(evaluate)


# --------------------------------------------------------------------------------------------
# Host loop over perturbations and levels


def episode_keys(settings: EvalSettings) -> tuple[jax.Array, jax.Array]:
    """Env keys [S, M] (M = episodes / seeds) and group keys [S], one row per seed.

    Episode j of seed s: fold_in(root_s, j) with root_s = fold_in(PRNGKey(seed_s), salt); the
    group key of seed s is fold_in(root_s, 2^31 - 1). The same keys serve every level.
    """
    m = settings.episodes // len(settings.seeds)
    roots = jnp.stack(
        [jax.random.fold_in(jax.random.PRNGKey(s), _EVAL_SALT) for s in settings.seeds]
    )
    env_keys = jax.vmap(lambda r: jax.vmap(lambda j: jax.random.fold_in(r, j))(jnp.arange(m)))(
        roots
    )
    group_keys = jax.vmap(lambda r: jax.random.fold_in(r, 2**31 - 1))(roots)
    return env_keys, group_keys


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


def evaluate_model(
    env: Any,
    model: Model,
    settings: EvalSettings,
    progress: Callable[[str], None] | None = None,
    timing: dict | None = None,
) -> list[LevelResult]:
    """Run every perturbation and level for one model; returns one LevelResult per level.

    Each call evaluates `batch_levels` levels x seeds groups of episodes/seeds envs; the last
    chunk of a perturbation is padded with copies of its last level (results dropped) so that
    every call has the same shapes and reuses the one compilation (compiled ahead of time; its
    seconds go to timing["compile_s"], each perturbation's run seconds to timing[name + "_s"]).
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

    t0 = time.perf_counter()
    first = settings.levels("gaussian")[:c] or (0.0,)
    evaluate = make_evaluator(env, model, settings).lower(
        model.params, jnp.int32(0), levels_array(first), all_env_keys, all_group_keys
    ).compile()
    timing["compile_s"] = time.perf_counter() - t0
    if progress:
        progress(f"{model.name}: compiled in {timing['compile_s']:.1f}s "
                 f"({c} levels x {n_seeds} seeds x {m} envs per call)")
    results = []
    for kind, name in enumerate(PERTURBATIONS):
        levels = settings.levels(name)
        t_kind = time.perf_counter()
        for start in range(0, len(levels), c):
            chunk = levels[start : start + c]
            t0 = time.perf_counter()
            out = evaluate(
                model.params, jnp.int32(kind), levels_array(chunk), all_env_keys, all_group_keys
            )
            out = jax.tree.map(np.asarray, out)
            for i, level in enumerate(chunk):
                sl = slice(i * n_seeds, (i + 1) * n_seeds)
                per = {
                    f: getattr(out, f)[sl].reshape(-1)
                    for f in EpisodeStats._fields
                    if f != "first_frame" and getattr(out, f) is not None
                }
                frame = out.first_frame[i * n_seeds, 0, :, :, 0]
                results.append(LevelResult(model.name, name, level, seed_index, frame=frame, **per))
            if progress:
                steps = int(out.length.max()) if out.length.size else 0
                progress(f"{model.name} {name} {list(chunk)}: {time.perf_counter() - t0:.1f}s "
                         f"(longest scored episode {steps} steps)")
        timing[f"{name}_s"] = time.perf_counter() - t_kind
    return results


# --------------------------------------------------------------------------------------------
# Summary table


def _paired_drop(noisy: LevelResult, clean: LevelResult) -> np.ndarray:
    """Per-episode reward drop clean - noisy [E] (episodes are paired by their env key)."""
    return clean.episode_return.astype(np.float64) - noisy.episode_return


def summarise(results: Sequence[LevelResult]) -> list[dict]:
    """One row per model x perturbation x level with the CSV_COLUMNS.

    ci95: half-width of the 95% CI of the mean episode reward, over episodes (normal approx.).
    seed_std: std over seeds of the per-seed mean reward. drop: clean (gaussian sigma = 0) mean
    reward minus this level's, drop_ci95 its paired CI over episodes. snr_db from the summed
    squares of the clean observations and of the applied perturbation over all scored steps.
    action_variance and override_rate are means over all scored steps. explored_fraction and
    map_accuracy are means over episodes of their end-of-episode values; None without a map.
    """
    clean = {r.model: r for r in results if r.perturbation == "gaussian" and r.level == 0.0}
    rows = []
    for r in results:
        mean, ci = stats.mean_ci95(r.episode_return)
        drop, drop_ci = stats.mean_ci95(_paired_drop(r, clean[r.model]))
        coll, coll_ci = stats.mean_ci95(r.collided.astype(np.float64))
        seed_means = [r.episode_return[r.seed_index == s].mean() for s in np.unique(r.seed_index)]
        steps = max(int(r.length.sum()), 1)
        rows.append(
            {
                "model": r.model,
                "perturbation": r.perturbation,
                "level": r.level,
                "episodes": int(r.episode_return.size),
                "mean_reward": mean,
                "ci95": ci,
                "reward_std": float(np.std(r.episode_return, ddof=1)) if r.length.size > 1 else 0.0,
                "seed_std": float(np.std(seed_means, ddof=1)) if len(seed_means) > 1 else 0.0,
                "drop": drop,
                "drop_ci95": drop_ci,
                "collision_rate": coll,
                "collision_ci95": coll_ci,
                "episode_length": float(r.length.mean()),
                "truncated_rate": float(r.truncated.mean()),
                "snr_db": stats.snr_db(float(r.signal_sq.sum()), float(r.noise_sq.sum())),
                "action_variance": float(r.action_var_sum.sum() / steps),
                "override_rate": float(r.override_count.sum() / steps),
                **{c: _mean_or_none(getattr(r, c)) for c in MAP_COLUMNS},
            }
        )
    return rows


def _mean_or_none(x: np.ndarray | None) -> float | None:
    return None if x is None else float(np.mean(x))


def _cell(x: float | None) -> float | str:
    """A CSV cell: the number, or empty where the metric does not exist (no map)."""
    return "" if x is None else x


def write_csv(rows: Sequence[dict], path: Path) -> None:
    """results.csv with CSV_COLUMNS (floats in repr precision; inf SNR written as 'inf'; the
    map columns empty when the env has no map)."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        w.writeheader()
        for row in rows:
            w.writerow({k: _cell(row[k]) for k in CSV_COLUMNS})


def write_episodes_csv(results: Sequence[LevelResult], path: Path) -> None:
    """episodes.csv: one row per scored episode (for re-analysis); map columns empty without
    a map."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "perturbation", "level", "seed_index", "episode", "episode_return",
                    "length", "collided", "truncated", *MAP_COLUMNS])
        for r in results:
            maps = [getattr(r, c) for c in MAP_COLUMNS]
            for j in range(r.episode_return.size):
                w.writerow([r.model, r.perturbation, r.level, int(r.seed_index[j]), j,
                            float(r.episode_return[j]), int(r.length[j]), int(r.collided[j]),
                            int(r.truncated[j]), *("" if m is None else float(m[j]) for m in maps)])


def compare_models(results: Sequence[LevelResult]) -> list[dict]:
    """Per perturbed level: Bayes drop minus DET drop, paired over episodes, with its 95% CI.

    Negative diff = Bayes lost less reward than DET. significant = the CI excludes 0.
    """
    by_key = {(r.model, r.perturbation, r.level): r for r in results}
    clean = {m: by_key.get((m, "gaussian", 0.0)) for m in MODELS}
    out = []
    for (model, pert, level), bayes in by_key.items():
        det = by_key.get(("det", pert, level))
        if model != "bayes" or det is None or (pert == "gaussian" and level == 0.0):
            continue
        diff = _paired_drop(bayes, clean["bayes"]) - _paired_drop(det, clean["det"])
        mean, ci = stats.mean_ci95(diff)
        out.append(
            {"perturbation": pert, "level": level, "diff": mean, "ci95": ci,
             "significant": abs(mean) > ci}
        )
    return out


def verdict(rows: Sequence[dict], comparisons: Sequence[dict]) -> str:
    """One sentence, computed from the numbers, on whether Bayes degrades less than DET."""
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
    f2 = _fmt2
    return (
        f"{head}: its reward drop from clean is significantly smaller at {len(less)} of {n} "
        f"perturbed levels, significantly larger at {len(more)}, and not distinguishable at "
        f"{n - len(less) - len(more)} (paired 95% CIs over episodes); at {worst['perturbation']} "
        f"{_fmt_level(worst['level'])} Bayes dropped by {f2(b['drop'])} ± {f2(b['drop_ci95'])} "
        f"and DET by {f2(d['drop'])} ± {f2(d['drop_ci95'])} "
        f"(mean reward {f2(b['mean_reward'])} ± {f2(b['ci95'])} vs "
        f"{f2(d['mean_reward'])} ± {f2(d['ci95'])})."
    )


def _fmt2(x: float) -> str:
    text = f"{x:.2f}"
    return "0.00" if text == "-0.00" else text


def _fmt_level(level: float) -> str:
    return f"{level:g}"


def _fmt(x: float) -> str:
    return "inf" if x == math.inf else f"{x:.3g}" if abs(x) < 1e4 else f"{x:.4g}"


def write_markdown(
    rows: Sequence[dict], comparisons: Sequence[dict], settings: EvalSettings, path: Path
) -> str:
    """results.md: verdict sentence, table and how the numbers were made; returns the verdict."""
    sentence = verdict(rows, comparisons)
    cols = ("model", "perturbation", "level", "mean_reward", "ci95", "drop", "drop_ci95",
            "collision_rate", "episode_length", "snr_db", "action_variance", "override_rate",
            *MAP_COLUMNS)
    lines = ["# Bayes vs DET under observation noise", "", sentence, "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = [r[c] if isinstance(r[c], str) else "—" if r[c] is None else _fmt(r[c])
                 for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    if comparisons:
        lines += ["", "Bayes drop minus DET drop (negative: Bayes lost less), paired by episode:",
                  "", "| perturbation | level | diff | ci95 |", "|---|---|---|---|"]
        lines += [f"| {c['perturbation']} | {_fmt_level(c['level'])} | {_fmt(c['diff'])} | "
                  f"{_fmt(c['ci95'])} |" for c in comparisons]
    seeds = ", ".join(str(s) for s in settings.seeds)
    lines += [
        "",
        f"{settings.episodes} episodes per level over seeds {seeds} (first episode of each env "
        f"only, at most {settings.max_steps} steps). ci95 = 1.96·std/√n over episodes. "
        f"Attacks maximise the actor's loss `{settings.attack_loss}` for the action it selects "
        f"on the clean image (white-box, through the full forward pass); PGD: "
        f"{settings.pgd_steps} steps of {settings.pgd_step_size}·ε"
        f"{', random start' if settings.pgd_random_start else ''}. Gaussian noise "
        f"{'clipped to [0, 1]' if settings.clip else 'unclipped'}; SNR uses the applied "
        f"perturbation. Batch-norm statistics: {settings.batch_stats}. explored_fraction and "
        f"map_accuracy: the env map's values at the end of each episode, mean over episodes "
        f"(— when the env keeps no map).",
        "",
    ]
    path.write_text("\n".join(lines))
    return sentence


# --------------------------------------------------------------------------------------------
# MCAP log of the evaluation

_EVAL_METRICS_SCHEMA = {
    "title": "bac.EvalMetrics",
    "type": "object",
    "properties": {
        "model": {"type": "string"},
        "perturbation": {"type": "string"},
        **{c: {"type": "number"} for c in CSV_COLUMNS if c not in ("model", "perturbation")},
    },
}


def _frame_topic(model: str, perturbation: str) -> str:
    return f"/eval/frames/{model}/{perturbation}"


def write_mcap(
    rows: Sequence[dict], results: Sequence[LevelResult], sentence: str, out_dir: Path
) -> Path:
    """eval-000.mcap: /eval/metrics (one message per row), one noisy frame per level as
    foxglove.RawImage on /eval/frames/<model>/<perturbation>, and the verdict on /log.

    Log time of a level = (perturbation index * 100 + level index) s, so each perturbation's
    sweep is its own stretch of the timeline and both models share time stamps.
    """
    from bac import mcap_log

    topics = {"/eval/metrics": "bac.EvalMetrics", "/log": "foxglove.Log"}
    for r in results:
        topics[_frame_topic(r.model, r.perturbation)] = "foxglove.RawImage"
    schemas = {**mcap_log.SCHEMAS, "bac.EvalMetrics": _EVAL_METRICS_SCHEMA}
    writer = mcap_log.SegmentedMcapWriter(out_dir, "eval", schemas, topics)
    level_index = {}
    for p in PERTURBATIONS:
        levels = sorted({r.level for r in results if r.perturbation == p})
        level_index.update({(p, lv): i for i, lv in enumerate(levels)})

    def ns(perturbation: str, level: float) -> int:
        i = PERTURBATIONS.index(perturbation) * 100 + level_index[(perturbation, level)]
        return i * 1_000_000_000

    try:
        for row in rows:
            # metrics the env lacks (no map) are left out: the schema has no null type
            msg = {k: (v if isinstance(v, str) else mcap_log.finite(v))
                   for k, v in row.items() if v is not None}
            writer.write("/eval/metrics", msg, ns(row["perturbation"], row["level"]))
        for r in results:
            t = ns(r.perturbation, r.level)
            img = mcap_log.depth_image_msg(t, r.frame, frame_id=f"{r.perturbation}_{r.level:g}")
            writer.write(_frame_topic(r.model, r.perturbation), img, t)
        end = (len(PERTURBATIONS) * 100) * 1_000_000_000
        writer.write("/log", mcap_log.log_msg(end, sentence, name="bac.evaluate"), end)
    finally:
        writer.close()
    return writer.paths[0]


# --------------------------------------------------------------------------------------------
# Figures


def _nearest(levels: Sequence[float], want: float) -> float:
    return min(levels, key=lambda lv: abs(lv - want))


def write_figures(
    rows: Sequence[dict], results: Sequence[LevelResult], settings: EvalSettings, out_dir: Path
) -> list[Path]:
    """Fig. 3 (moving average, cumulative), robustness_vs_level, uncertainty_vs_level PNGs.

    Fig. 3's noisy curves use the Gaussian level nearest eval.fig3_sigma. Returns the paths
    written (none when matplotlib, the 'plot' extra, is missing).
    """
    from bac import figures

    if not figures.available():
        return []
    gauss = [r for r in results if r.perturbation == "gaussian"]
    sigma = _nearest(sorted({r.level for r in gauss if r.level > 0} or {0.0}), settings.fig3_sigma)
    curves = {}
    for r in gauss:
        if r.level == 0.0:
            curves[(r.model, "clean")] = r.episode_return
        if r.level == sigma:
            curves[(r.model, "noisy")] = r.episode_return
    paths = [out_dir / n for n in ("fig3_moving_average.png", "fig3_cumulative.png",
                                   "robustness_vs_level.png", "uncertainty_vs_level.png")]
    figures.fig3(curves, f"σ = {sigma:g}", paths[0], paths[1], settings.ma_window)
    figures.robustness_vs_level(rows, paths[2])
    figures.uncertainty_vs_level(rows, paths[3])
    return paths


# --------------------------------------------------------------------------------------------
# Command line

from bac.cli import (  # noqa: E402 - the CLI layer's helpers
    QUIET_HELP,
    packaged_config,
    removed_if_left_empty,
    write_eval_record,
)
from bac.config import describe_fields  # noqa: E402
from bac.config import load as config_load  # noqa: E402

# Shipped in the package (bac/configs/, the same files as experiments/): found from any folder.
DEFAULT_CONFIG = packaged_config("eval_noise.toml")
DEFAULT_TRAIN_CONFIG = packaged_config("default.toml")

EPILOG = """\
examples:
  python -m bac eval-noise                                   # trains bayes + det first
  python -m bac eval-noise --bayes runs/bayes --det runs/det --out runs/eval
  python -m bac eval-noise --bayes runs/bayes --det runs/det \\
      --set eval.episodes=50 --set eval.pgd_epsilons=[0.01,0.1]

--set keys of the [eval] section steer the sweep; with no run directories the other sections
(and --train-config) configure the two training runs (see `python -m bac train --help`).
--out must be new or empty (nothing is overwritten); outputs there: results.csv,
episodes.csv, results.md, fig3_moving_average.png, fig3_cumulative.png,
robustness_vs_level.png, uncertainty_vs_level.png, eval-000.mcap, timing.json, config.toml
(the [eval] settings) and run-bayes.toml / run-det.toml (each evaluated run's own resolved
config, with its directory, checkpoint step and config hash).

eval keys (eval.key = value in the packaged eval_noise.toml  [allowed values]  meaning):
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `eval-noise` on the CLI's subparsers; dispatches to run(args)."""
    p = subparsers.add_parser(
        "eval-noise",
        help="Bayes vs DET under Gaussian and adversarial observation noise",
        description="Evaluate a Bayesian and a deterministic agent under test-time Gaussian "
        "noise, FGSM and PGD on the depth image; writes a table, figures and an MCAP.",
        epilog=EPILOG + describe_fields(("eval",), config_load(DEFAULT_CONFIG)),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML config with an [eval] section (default: the packaged "
                   "eval_noise.toml, i.e. experiments/eval_noise.toml)")
    p.add_argument("--bayes", metavar="RUN_DIR", help="run directory of the Bayesian agent")
    p.add_argument("--det", metavar="RUN_DIR", help="run directory of the deterministic agent")
    p.add_argument("--out", metavar="DIR",
                   help="output directory, new or empty (default "
                   "runs/eval-noise-<timestamp>)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a config key, VALUE parsed as TOML (repeatable)")
    p.add_argument("--train-config", metavar="FILE", default=None,
                   help="config used to train both agents when no run directory is given "
                   "(default: the packaged default.toml, i.e. experiments/default.toml, with "
                   "the non-eval --set keys)")
    p.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    p.set_defaults(func=run)
    return p


def _log() -> Callable[[str], None]:
    """Progress lines on stderr (always plain lines; --quiet only drops training's bar)."""
    import sys

    def say(msg: str) -> None:
        print(f"eval-noise: {msg}", file=sys.stderr, flush=True)

    return say


def _load_config(args):
    from bac import config as config_mod

    path = DEFAULT_CONFIG if args.config is None else args.config
    return config_mod.load(path, list(args.overrides))


def _train_both(args, out: Path, say) -> dict[str, Path]:
    """Train bayes and det with the default training config; returns their run dirs."""
    import bac
    from bac import config as config_mod
    from bac import runner

    path = DEFAULT_TRAIN_CONFIG if args.train_config is None else args.train_config
    sets = [s for s in args.overrides if not s.strip().startswith("eval.")]
    cfgs = {kind: config_mod.load(path, [*sets, f"agent.kind={kind}", "train.seeds=1"])
            for kind in MODELS}
    for cfg in cfgs.values():
        runner.check_env(cfg)  # a bad [env] is one line before anything is trained
    runs = {}
    for kind, cfg in cfgs.items():
        say(f"no run directories given: training {kind} ({cfg.train.total_env_steps} env steps)")
        runs[kind] = Path(bac.train(cfg, out / f"train-{kind}", quiet=args.quiet))
    return runs


def _check_run_dir(flag: str, path: str) -> Path:
    d = Path(path)
    if not d.exists():
        raise _user_error(f"--{flag} {path}: no such run directory")
    if not d.is_dir():
        raise _user_error(f"--{flag} {path}: not a directory")
    if not any(d.iterdir()):
        raise _user_error(f"--{flag} {path}: run directory is empty")
    return d


def load_model(flag: str, run_dir: Path, eval_section: Any = None) -> tuple[Model, Any]:
    """(Model, agent) from a run directory; the actor must be of kind `flag` (bayes / det).

    eval_section: the sweep's [eval] config (test-time action selection); default the run's.
    """
    import bac
    from bac.errors import UserError

    try:
        agent = bac.load(run_dir)
    except UserError as e:
        raise _user_error(f"--{flag} {run_dir}: {e}") from None
    kind = agent.config.agent.kind
    if kind != flag:
        raise _user_error(f"--{flag} {run_dir}: holds a {kind!r} actor, expected {flag!r}")
    select = _eval_select(agent, agent.config.eval if eval_section is None else eval_section)
    return Model(flag, _eval_apply(agent.actor), agent.actor_params, select), agent


def _eval_apply(actor) -> Callable:
    def apply(params, obs):
        return actor.apply(params, obs, train=False)

    return apply


def _eval_select(agent, ev) -> Callable:
    """Test-time action selection: eval.action_mode / eval.uncertainty_override when the
    config has them, else the authors' rule (argmax + least-uncertain override); the threshold
    is the agent's agent.override_threshold."""
    from bac import policy

    a = agent.config.agent
    mode = getattr(ev, "action_mode", "greedy")
    override = getattr(ev, "uncertainty_override", True)

    def select(key, probs_mean, probs_cov):
        return policy.select_action(key, probs_mean, probs_cov, mode=mode,
                                    uncertainty_override=override,
                                    threshold=a.override_threshold)

    return select


def _same_env(cfgs) -> bool:
    return len({(c.env.name, c.env.overrides) for c in cfgs}) == 1


def run(args) -> int:
    """eval-noise entry point; returns the exit status (2 with a one-line error on bad input)."""
    import json
    import sys

    from bac import runner
    from bac.errors import UserError

    say = _log()
    try:
        cfg = _load_config(args)
        settings = settings_from(cfg.eval)
        given = {k: getattr(args, k) for k in MODELS if getattr(args, k) is not None}
        dirs = {k: _check_run_dir(k, v) for k, v in given.items()}
        stamp = time.strftime("eval-noise-%Y%m%d-%H%M%S")
        out = Path(args.out) if args.out else Path("runs") / stamp
        runner.check_fresh_out(out, "pick another --out; nothing is overwritten")
        with removed_if_left_empty(out):
            if not dirs:
                out.mkdir(parents=True, exist_ok=True)
                dirs = _train_both(args, out, say)
            loaded = {k: load_model(k, d, cfg.eval) for k, d in dirs.items()}
    except UserError as e:
        print(f"bac: error: {e}", file=sys.stderr)
        return 2
    agents = [agent for _, agent in loaded.values()]
    if not _same_env([a.config for a in agents]):
        say("warning: the runs were trained in different envs; evaluating in the first one's")
    env = agents[0].make_env()
    out.mkdir(parents=True, exist_ok=True)  # only now: a failed input check leaves no folder
    write_eval_record(out, cfg, {name: agent for name, (_, agent) in loaded.items()})

    results, timing = [], {"backend": jax.default_backend(), "device": str(jax.devices()[0])}
    t_all = time.perf_counter()
    for name, (model, _) in loaded.items():
        t0 = time.perf_counter()
        timing[name] = {}
        results += evaluate_model(env, model, settings, progress=say, timing=timing[name])
        timing[name]["total_s"] = time.perf_counter() - t0
        say(f"{name}: {timing[name]['total_s']:.1f}s")
    timing["total_s"] = time.perf_counter() - t_all
    rows = summarise(results)
    comparisons = compare_models(results)
    write_csv(rows, out / "results.csv")
    write_episodes_csv(results, out / "episodes.csv")
    sentence = write_markdown(rows, comparisons, settings, out / "results.md")
    with open(out / "results.md", "a") as f:
        f.write("Runs: " + ", ".join(f"{k} = {d}" for k, d in dirs.items())
                + f". Sweep time {timing['total_s']:.1f}s on {timing['device']}.\n")
    figs = write_figures(rows, results, settings, out)
    if not figs:
        say("matplotlib missing (install the 'plot' extra): figures skipped")
    write_mcap(rows, results, sentence, out)
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    say(sentence)
    say(f"wrote {out}")
    return 0
