"""`python -m bac eval-noise`: Bayes vs DET under Gaussian and adversarial observation noise.

The authors' noise-robustness protocol. For each model x perturbation x level, `episodes`
episodes are run as one vmapped batch of environments, split evenly over the evaluation `seeds`; a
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
Starts come from an evaluation spawn table drawn with a key family distinct from the training
table's (eval_spawn_poses). At every step the policy runs on the clean AND the perturbed image of
the same state (same selection key), which gives action_change_rate, prob_shift and the per-step
variances behind noise_detection_auroc. Gaussian sigma is in metres on the raw depth by default
(eval.noise_space); attack budgets are normalised. Several training seeds of one model (one
compilation, params swapped) are the statistical unit of summarise / compare_models, and a
`constant` baseline (the best fixed action, same episodes) gates the verdict (sanity_checks).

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

from bac import stats
from bac.config import EvalConfig, check_value
from bac.errors import UserError
from bac.rl import perturb
from bac.rl.policy import chosen_variance

PERTURBATIONS = ("gaussian", "fgsm", "pgd")
MODELS = ("bayes", "det")
BATCH_STATS = ("per_env", "across_envs")
# Mixed into the user's seeds so evaluation streams differ from the training ones.
_EVAL_SALT = 0x5EED_E7A1 % (2**31)
# Key family of the evaluation spawn table (training's table is drawn from jax.random.key(0)
# in envs/env.py `Env._spawn_table`), so evaluation starts are poses training never started at.
_EVAL_SPAWN_SALT = 0x57A2_7E5A % (2**31)
NOISE_SPACES = perturb.NOISE_SPACES
# Statistical tests of the verdict (one-sided / family-wise level).
ALPHA = 0.05
# Check 2: the smallest action-change rate at the largest Gaussian level that counts as
# "the policy uses its input".
MIN_ACTION_CHANGE = 0.01
# Per-call overhead of an evaluation call, in units of one gaussian level's compute.
_CALL_COST = 4.0

CSV_COLUMNS = (
    "model",
    "perturbation",
    "level",
    "level_space",
    "train_seeds",
    "episodes",
    "mean_reward",
    "ci95",
    "ci_method",
    "episode_ci95",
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
    "action_variance_median",
    "action_variance_p90",
    "action_change_rate",
    "prob_shift",
    "noise_detection_auroc",
    "explored_fraction",
    "map_accuracy",
)
# Text columns (the rest are numbers or empty).
TEXT_COLUMNS = ("model", "perturbation", "level_space", "ci_method")
# Columns that exist only when the env keeps a map (info has them); None elsewhere.
MAP_COLUMNS = ("explored_fraction", "map_accuracy")


# --------------------------------------------------------------------------------------------
# Settings


@dataclasses.dataclass(frozen=True)
class EvalSettings(EvalConfig):
    """Static settings of the sweep (Python scalars / tuples only): the ``[eval]`` config
    section's fields, defaults and rules (``bac.config.EvalConfig``), with ``seeds`` resolved
    from a count to the evaluation seeds themselves.

    pgd_step_size is a fraction of epsilon (alpha = pgd_step_size * eps).
    seeds: evaluation seeds; episodes are split evenly over them (episodes = total per level).
    noise_space: "metres": gaussian_sigmas in metres added to the raw depth, then the env's
    own normalisation (depth / max_depth, unclipped; the authors' setting); "normalised": sigma
    on the [0, 1] observation, clipped to [0, 1] when `clip` (clip is used only there).
    FGSM / PGD epsilons are always in normalised units (L-inf on the [0, 1] observation).
    """

    seeds: tuple[int, ...] = tuple(range(EvalConfig.seeds))

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raise a one-line UserError naming the first bad key: each field by its config rule
        (as a config file's value would be), then the rules across fields."""
        for f in dataclasses.fields(EvalConfig):
            if f.name != "seeds":
                object.__setattr__(self, f.name,
                                   check_value("eval", f.name, getattr(self, f.name)))
        if not (self.gaussian_sigmas or self.fgsm_epsilons or self.pgd_epsilons):
            raise UserError("eval: no levels to evaluate (all level lists are empty)")
        if len(self.seeds) < 1:
            raise UserError("eval.seeds must name at least one seed")
        if len(self.seeds) > self.episodes:
            raise UserError(
                f"eval.episodes ({self.episodes}) must be >= the number of seeds "
                f"({len(self.seeds)})"
            )
        if self.episodes % len(self.seeds):
            raise UserError(
                f"eval.episodes ({self.episodes}) must be a multiple of the number of seeds "
                f"({len(self.seeds)})"
            )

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

    def level_space(self, perturbation: str) -> str:
        """Units of a perturbation's levels: "metres" (raw depth) or "normalised" ([0, 1])."""
        return self.noise_space if perturbation == "gaussian" else "normalised"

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
        raise UserError(f"eval.seeds must be an int or a list of ints, got {value!r}")
    if isinstance(value, int):
        if value < 1:
            raise UserError(f"eval.seeds must be >= 1, got {value}")
        return tuple(range(value))
    try:
        return tuple(int(s) for s in value)
    except (TypeError, ValueError):
        raise UserError(f"eval.seeds must be an int or a list of ints, got {value!r}") from None


def settings_from(section: Any) -> EvalSettings:
    """EvalSettings from the ``[eval]`` config section (an ``EvalConfig`` or a mapping of its
    keys); keys a mapping lacks keep the defaults."""
    get = section.get if isinstance(section, dict) else lambda k, d: getattr(section, k, d)
    kwargs = {f.name: get(f.name, None) for f in dataclasses.fields(EvalSettings)}
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    if "seeds" in kwargs:
        kwargs["seeds"] = _as_seeds(kwargs["seeds"])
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
    clean_var: jax.Array  # [B] the same on the clean image (its own chosen action)
    changed: jax.Array  # [B] bool, greedy action on the perturbed image != on the clean one
    prob_shift: jax.Array  # [B] total-variation distance of the two action distributions


def make_policy_step(
    model: Model, settings: EvalSettings, max_depth: float | None = None
) -> Callable:
    """policy_step(params, key, obs [B,...], level [B], kind) -> StepOut for one batch.

    kind is an int32 scalar index into PERTURBATIONS. The policy runs on the clean and on the
    perturbed observation of the same states in the same step (same selection key), so the
    greedy actions (argmax of the mean probabilities) and probabilities can be compared.
    For the attacks the target action a* is what the policy selects on the clean observation,
    and the attack maximises `perturb.action_loss(..., a*, settings.attack_loss)` through the
    full actor forward pass. max_depth (m): the env's depth normalisation, needed when
    settings.noise_space is "metres".
    """
    if settings.noise_space == "metres" and max_depth is None:
        raise UserError("eval.noise_space = 'metres' needs an env with max_depth (metres); "
                          "use eval.noise_space = 'normalised'")

    def select(params, key, obs):
        pm, pc = model.apply(params, obs)
        action, overridden = model.select(key, pm, pc)
        return action, overridden, pm, pc

    def attack_loss_fn(params, action):
        def loss_fn(x):
            pm, pc = model.apply(params, x)
            return perturb.action_loss(pm, pc, action, settings.attack_loss)

        return loss_fn

    def gaussian_branch(params, kind, noise_key, target, obs, level):
        if settings.noise_space == "metres":
            return perturb.gaussian_metres(noise_key, obs, level, max_depth)
        return perturb.gaussian(noise_key, obs, level, settings.clip)

    def attack_branch(params, kind, noise_key, target, obs, level):
        # FGSM and PGD share this branch (and its compilation): FGSM is one full-eps step
        # from the clean image, PGD pgd_steps steps of pgd_step_size * eps keeping the best.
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
        clean_action, clean_overridden, clean_pm, clean_pc = select(params, sel_key, obs)
        branch = jnp.minimum(kind, 1)  # 0: gaussian, 1: fgsm or pgd
        observed, noise = jax.lax.switch(
            branch, (gaussian_branch, attack_branch), params, kind, noise_key, clean_action,
            obs, level
        )
        action, overridden, pm, pc = select(params, sel_key, observed)
        # An unperturbed batch (sigma = 0, eps = 0) is the clean batch: reuse its outputs so
        # the two forward passes' float rounding (fused differently by XLA) cannot differ.
        same = jnp.all(observed == obs)
        action, overridden, pm, pc = jax.tree.map(
            lambda p, c: jnp.where(same, c, p), (action, overridden, pm, pc),
            (clean_action, clean_overridden, clean_pm, clean_pc))
        changed = jnp.argmax(pm, -1) != jnp.argmax(clean_pm, -1)
        shift = 0.5 * jnp.sum(jnp.abs(pm - clean_pm), -1)
        return StepOut(action.astype(jnp.int32), chosen_variance(pc, action), overridden,
                       observed, noise, chosen_variance(clean_pc, clean_action), changed, shift)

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
    truncated: jax.Array  # bool, ended by the env's own max_steps or cut by the evaluator's
    action_var_sum: jax.Array  # sum over its steps of the chosen action's variance
    override_count: jax.Array  # steps at which the uncertainty override fired (int32)
    signal_sq: jax.Array  # sum over its steps of sum(clean obs^2)
    noise_sq: jax.Array  # sum over its steps of sum(noise^2)
    first_frame: jax.Array  # [G, M, H, W, C] the perturbed observation at step 0
    change_count: jax.Array  # steps whose greedy action differs from the clean one (int32)
    prob_shift_sum: jax.Array  # sum over its steps of the clean-vs-perturbed TV distance
    var_steps: jax.Array  # [G, M, max_steps] chosen-action variance per step (NaN: unscored)
    clean_var_steps: jax.Array  # [G, M, max_steps] the same on the clean image
    explored_fraction: jax.Array | None = None
    map_accuracy: jax.Array | None = None
    recording: Any = None  # a Recording of env 0 of each group ([G, ...]), None: no poses


class Recording(NamedTuple):
    """Env 0's first episode of each group, step by step (leading dim G; steps past the
    episode's end, length[:, 0], hold the auto-reset episode and are not replayed).

    pose: [G, T, 3] (x m, y m, yaw rad) before each step; frame: [G, T, H, W] uint8, the
    perturbed observation the policy saw (normalised depth x 255, clipped); action: [G, T];
    reward: [G, T]; walls: [G, K, 5] the episode's walls (0 x 5 for a wall-less env).
    """

    pose: jax.Array
    frame: jax.Array
    action: jax.Array
    reward: jax.Array
    walls: jax.Array


def _recording0(state: Any, obs: jax.Array, t_max: int) -> Recording | None:
    """An empty Recording for env 0 of every group, or None when the env has no pose."""
    qpos = getattr(state, "qpos", None)
    if qpos is None or qpos.shape[-1:] != (3,):
        return None
    g = obs.shape[0]
    walls = getattr(state, "walls", None)
    walls = jnp.zeros((g, 0, 5), jnp.float32) if walls is None else walls[:, 0]
    return Recording(jnp.zeros((g, t_max, 3), jnp.float32),
                     jnp.zeros((g, t_max, *obs.shape[2:4]), jnp.uint8),
                     jnp.zeros((g, t_max), jnp.int32), jnp.zeros((g, t_max), jnp.float32),
                     walls)


def _record_step(rec: Recording, t, state, out, reward) -> Recording:
    """rec with step t of env 0 of each group: pose before the step, observed frame, action."""
    frame = jnp.round(jnp.clip(out.observed[:, 0, ..., 0], 0.0, 1.0) * 255).astype(jnp.uint8)
    return rec._replace(pose=rec.pose.at[:, t].set(state.qpos[:, 0]),
                        frame=rec.frame.at[:, t].set(frame),
                        action=rec.action.at[:, t].set(out.action[:, 0]))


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


def eval_spawn_poses(env: Any) -> jax.Array | None:
    """Start poses [N, 3] of the evaluation spawn table, or None when the env draws no table.

    Fixed worlds with spawn = "random" start training episodes from a table of spawn_table
    poses drawn with jax.random.key(0) (envs/env.py). Evaluation draws its own table of the
    same size from a key of a different family (_EVAL_SPAWN_SALT), so no evaluation episode
    starts where a training episode could have. Other worlds (the maze: walls and spawns from
    the reset key) already differ through the salted evaluation keys.
    """
    n = int(env.spawn_table)
    if n < 1:
        return None
    keys = jax.random.split(jax.random.fold_in(jax.random.key(0), _EVAL_SPAWN_SALT), n)
    return jax.jit(jax.vmap(env.spawn))(keys)


def make_eval_reset(env: Any) -> Callable:
    """reset(key) -> (state, obs) of one env for evaluation: the env's reset, started from a
    pose of eval_spawn_poses(env) (chosen by the key) when the env has such a table."""
    poses = eval_spawn_poses(env)
    if poses is None:
        return env.reset

    def reset(key):
        k_pose, k_env = jax.random.split(key)
        pose = poses[jax.random.randint(k_pose, (), 0, poses.shape[0])]
        return env.reset(k_env, pose=pose)

    return reset


def make_evaluator(env: Any, model: Model, settings: EvalSettings) -> Callable:
    """Jitted evaluate(params, kind, levels [G], env_keys [G, M], group_keys [G]) -> EpisodeStats.

    G groups of M envs; a group is one (level, seed) pair and, with batch_stats "across_envs",
    one batch-norm batch. kind: int32 scalar index into PERTURBATIONS (traced: all kinds share
    one compilation). env_keys drive each env's reset (and, "per_env", its noise); group_keys
    drive the noise / PGD starts / action sampling of a group ("across_envs"). After its first
    episode an env keeps running (auto-reset) so batch-norm batches keep their size, but it is
    no longer scored.
    """
    policy_step = make_policy_step(model, settings, env.max_depth)
    policy = _group_policy(policy_step, settings.batch_stats)
    env_step = _vmap2(env.step)
    env_reset = _vmap2(make_eval_reset(env))
    per_env_keys = settings.batch_stats == "per_env"
    fold = jax.vmap(jax.random.fold_in, in_axes=(0, None))

    def evaluate(params, kind, levels, env_keys, group_keys):
        split = _vmap2(jax.random.split)(env_keys)  # [G, M, 2, key]
        reset_keys, run_keys = split[:, :, 0], split[:, :, 1]
        state, obs = env_reset(reset_keys)
        shape = env_keys.shape[:2]
        zf, zi = jnp.zeros(shape, jnp.float32), jnp.zeros(shape, jnp.int32)
        zb = jnp.zeros(shape, bool)
        zm = zf if _has_map(env_step, state, shape) else None
        trace = jnp.full((*shape, settings.max_steps), jnp.nan, jnp.float32)
        acc0 = EpisodeStats(zf, zi, zb, zb, zf, zi, zf, zf, jnp.zeros_like(obs), zi, zf,
                            trace, trace, zm, zm, _recording0(state, obs, settings.max_steps))
        init = (jnp.int32(0), state, obs, jnp.ones(shape, bool), acc0)

        def cond(carry):
            t, _, _, alive, _ = carry
            return (t < settings.max_steps) & jnp.any(alive)

        def body(carry):
            t, state, obs, alive, acc = carry
            keys = jax.vmap(fold, in_axes=(0, None))(run_keys, t) if per_env_keys else fold(
                group_keys, t)
            out = policy(params, keys, obs, levels, kind)
            recording = acc.recording
            if recording is not None:  # env 0's pose before the step, what it saw and did
                recording = _record_step(recording, t, state, out, None)
            state, next_obs, reward, done, info = env_step(state, out.action)
            if recording is not None:
                recording = recording._replace(
                    reward=recording.reward.at[:, t].set(reward[:, 0].astype(jnp.float32)))
            live = alive.astype(jnp.float32)
            # the env's own truncation (its max_steps), where its info reports it
            env_cut = info["truncated"] if "truncated" in info else jnp.zeros_like(done)
            nan = jnp.float32(jnp.nan)
            acc = EpisodeStats(
                acc.episode_return + live * reward,
                acc.length + alive,
                acc.collided | (alive & done & info["collision"]),
                acc.truncated | (alive & done & env_cut),
                acc.action_var_sum + live * out.action_var,
                acc.override_count + (alive & out.overridden),
                acc.signal_sq + live * _sum_sq(obs),
                acc.noise_sq + live * _sum_sq(out.noise),
                jnp.where(t == 0, out.observed, acc.first_frame),
                acc.change_count + (alive & out.changed),
                acc.prob_shift_sum + live * out.prob_shift,
                acc.var_steps.at[:, :, t].set(jnp.where(alive, out.action_var, nan)),
                acc.clean_var_steps.at[:, :, t].set(jnp.where(alive, out.clean_var, nan)),
                # info at a done step describes the step just ended (before auto-reset)
                _end_value(acc.explored_fraction, info, "explored_fraction", alive),
                _end_value(acc.map_accuracy, info, "map_accuracy", alive),
                recording,
            )
            return t + 1, state, next_obs, alive & ~done, acc

        _, _, _, alive, acc = jax.lax.while_loop(cond, body, init)
        return acc._replace(truncated=acc.truncated | alive)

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
    change_count: np.ndarray | None = None  # [E] steps whose greedy action changed
    prob_shift_sum: np.ndarray | None = None  # [E] summed clean-vs-perturbed TV distance
    var_steps: np.ndarray | None = None  # [E, T] chosen-action variance per step, NaN: unscored
    clean_var_steps: np.ndarray | None = None  # [E, T] the same on the clean images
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
) -> list[LevelResult]:
    """Run every perturbation and level for one model; returns one LevelResult per level.

    seed_params: the actor parameters of each training seed of the model (same architecture;
    default [model.params]); every seed runs the same sweep through the one compilation, and
    its results carry train_seed = its index. perturbations: which of PERTURBATIONS to run.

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
    seed_params = [model.params] if seed_params is None else list(seed_params)
    ref_tree = jax.tree.structure(model.params)
    for i, params in enumerate(seed_params):
        if jax.tree.structure(params) != ref_tree or any(
            a.shape != b.shape for a, b in zip(jax.tree.leaves(params),
                                               jax.tree.leaves(model.params), strict=True)):
            raise UserError(f"{model.name}: training seed {i} has a different architecture "
                              "from the first seed")
    evaluate = make_evaluator(env, model, settings).lower(
        model.params, jnp.int32(0), levels_array(first), all_env_keys, all_group_keys
    ).compile()
    timing["compile_s"] = time.perf_counter() - t0
    if progress:
        progress(f"{model.name}: compiled in {timing['compile_s']:.1f}s "
                 f"({c} levels x {n_seeds} seeds x {m} envs per call)")
    results = []
    for kind, name in enumerate(PERTURBATIONS):
        if name not in perturbations:
            continue
        levels = settings.levels(name)
        t_kind = time.perf_counter()
        for train_seed, params in enumerate(seed_params):
            for start in range(0, len(levels), c):
                chunk = levels[start : start + c]
                t0 = time.perf_counter()
                out = evaluate(
                    params, jnp.int32(kind), levels_array(chunk), all_env_keys, all_group_keys
                )
                out = jax.tree.map(np.asarray, out)
                for i, level in enumerate(chunk):
                    results.append(_level_result(out, i, n_seeds, model.name, name, level,
                                                 seed_index, train_seed,
                                                 settings.level_space(name)))
                if progress:
                    steps = int(out.length.max()) if out.length.size else 0
                    progress(f"{model.name} seed {train_seed} {name} {list(chunk)}: "
                             f"{time.perf_counter() - t0:.1f}s "
                             f"(longest scored episode {steps} steps)")
        timing[f"{name}_s"] = time.perf_counter() - t_kind
    return results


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
        per[f] = x.reshape(-1, x.shape[-1]) if f.endswith("var_steps") else x.reshape(-1)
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

    def apply(params, obs):
        a = jnp.full(obs.shape[:1], params, jnp.int32)
        return (jax.nn.one_hot(a, num_actions, dtype=jnp.float32),
                jnp.zeros((obs.shape[0], num_actions, num_actions), jnp.float32))

    def select(key, probs_mean, probs_cov):
        return jnp.argmax(probs_mean, -1).astype(jnp.int32), jnp.zeros(probs_mean.shape[:1], bool)

    return Model("constant", apply, jnp.int32(0), select)


# --------------------------------------------------------------------------------------------
# Summary table


def _paired_drop(noisy: LevelResult, clean: LevelResult) -> np.ndarray:
    """Per-episode reward drop clean - noisy [E] (episodes are paired by their env key)."""
    return clean.episode_return.astype(np.float64) - noisy.episode_return


def _groups(results: Sequence[LevelResult]) -> dict[tuple, list[LevelResult]]:
    """(model, perturbation, level) -> its LevelResults, one per training seed, in order."""
    out: dict[tuple, list[LevelResult]] = {}
    for r in results:
        out.setdefault((r.model, r.perturbation, r.level), []).append(r)
    return out


def _clean_of(results: Sequence[LevelResult]) -> dict[tuple, LevelResult]:
    """(model, train_seed) -> that run's clean (gaussian, sigma = 0) result."""
    return {(r.model, r.train_seed): r for r in results
            if r.perturbation == "gaussian" and r.level == 0.0}


def _seed_ci(per_seed: Sequence[float], episodes: np.ndarray) -> tuple[float, float, float]:
    """(mean, ci95, episode_ci95): the mean over training seeds of their means and the t CI
    over seeds when there are several; with one seed the episode CI serves as ci95."""
    ep_mean, ep_ci = stats.mean_ci95(episodes)
    if len(per_seed) >= 2:
        mean, ci = stats.mean_ci95_t(np.asarray(per_seed))
        return mean, ci, ep_ci
    return ep_mean, ep_ci, ep_ci


def _per_step(runs: Sequence[LevelResult], name: str) -> np.ndarray:
    """The scored per-step values [n] of field `name` ([E, T], NaN = unscored) over runs."""
    parts = [getattr(r, name) for r in runs if getattr(r, name) is not None]
    if not parts:
        return np.zeros(0)
    x = np.concatenate([p.reshape(-1) for p in parts]).astype(np.float64)
    return x[~np.isnan(x)]


def _detection_auroc(runs: Sequence[LevelResult]) -> float | None:
    """Mean over training seeds of the AUROC of the chosen action's variance, perturbed
    (positive) vs clean (negative) images of the same states; None for a model without a
    predictive variance (det, constant) or without per-step data."""
    if runs[0].model in ("det", "constant") or runs[0].var_steps is None:
        return None
    vals = [stats.auroc(_per_step([r], "var_steps"), _per_step([r], "clean_var_steps"))
            for r in runs]
    vals = [v for v in vals if not math.isnan(v)]
    return float(np.mean(vals)) if vals else None


def _rate(runs: Sequence[LevelResult], name: str) -> float | None:
    """Per-step rate of a per-episode count/sum field, pooled within a seed, mean over seeds."""
    if getattr(runs[0], name) is None:
        return None
    return float(np.mean([getattr(r, name).sum() / max(int(r.length.sum()), 1) for r in runs]))


def summarise(results: Sequence[LevelResult]) -> list[dict]:
    """One row per model x perturbation x level with the CSV_COLUMNS.

    The training seed is the unit: with several training seeds (LevelResult.train_seed) the
    per-seed mean is one data point and ci95 / drop_ci95 are t intervals over seeds
    (ci_method "t over training seeds"); with one seed they are over episodes (normal approx.,
    ci_method "normal over episodes"). episode_ci95: the CI over all pooled episodes.
    seed_std: std over the evaluation seeds of their mean reward (mean over training seeds).
    drop: clean (gaussian sigma = 0) mean reward minus this level's, paired per run.
    snr_db from the summed squares of the clean observations and of the applied perturbation
    over all scored steps (normalised units). action_variance, override_rate,
    action_change_rate and prob_shift are per-step means; action_variance_median / _p90 the
    quantiles of the chosen action's per-step variance; noise_detection_auroc see
    _detection_auroc. explored_fraction / map_accuracy: means over episodes; None without a map.
    """
    clean = _clean_of(results)
    rows = []
    for (model, pert, level), runs in _groups(results).items():
        returns = np.concatenate([r.episode_return for r in runs]).astype(np.float64)
        seed_means = [float(np.mean(r.episode_return)) for r in runs]
        mean, ci, ep_ci = _seed_ci(seed_means, returns)
        drops = [_paired_drop(r, clean[(model, r.train_seed)]) for r in runs]
        drop, drop_ci, _ = _seed_ci([float(d.mean()) for d in drops], np.concatenate(drops))
        collided = np.concatenate([r.collided for r in runs]).astype(np.float64)
        coll, coll_ci, _ = _seed_ci([float(r.collided.mean()) for r in runs], collided)
        lengths = np.concatenate([r.length for r in runs])
        eval_seed_std = []
        for r in runs:
            means = [r.episode_return[r.seed_index == s].mean() for s in np.unique(r.seed_index)]
            eval_seed_std.append(float(np.std(means, ddof=1)) if len(means) > 1 else 0.0)
        var = _per_step(runs, "var_steps")
        rows.append(
            {
                "model": model,
                "perturbation": pert,
                "level": level,
                "level_space": runs[0].level_space,
                "train_seeds": len(runs),
                "episodes": int(runs[0].episode_return.size),
                "mean_reward": mean,
                "ci95": ci,
                "ci_method": "t over training seeds" if len(runs) > 1
                else "normal over episodes",
                "episode_ci95": ep_ci,
                "reward_std": float(np.std(returns, ddof=1)) if returns.size > 1 else 0.0,
                "seed_std": float(np.mean(eval_seed_std)),
                "drop": drop,
                "drop_ci95": drop_ci,
                "collision_rate": coll,
                "collision_ci95": coll_ci,
                "episode_length": float(lengths.mean()),
                "truncated_rate": float(np.mean([r.truncated.mean() for r in runs])),
                "snr_db": stats.snr_db(float(sum(r.signal_sq.sum() for r in runs)),
                                       float(sum(r.noise_sq.sum() for r in runs))),
                "action_variance": _rate(runs, "action_var_sum"),
                "override_rate": _rate(runs, "override_count"),
                "action_variance_median": float(np.median(var)) if var.size else None,
                "action_variance_p90": float(np.quantile(var, 0.9)) if var.size else None,
                "action_change_rate": _rate(runs, "change_count"),
                "prob_shift": _rate(runs, "prob_shift_sum"),
                "noise_detection_auroc": _detection_auroc(runs),
                **{c: _mean_or_none(_cat(runs, c)) for c in MAP_COLUMNS},
            }
        )
    return rows


def _cat(runs: Sequence[LevelResult], name: str) -> np.ndarray | None:
    parts = [getattr(r, name) for r in runs]
    return None if any(p is None for p in parts) else np.concatenate(parts)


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
        w.writerow(["model", "perturbation", "level", "level_space", "train_seed", "seed_index",
                    "episode", "episode_return", "length", "collided", "truncated",
                    *MAP_COLUMNS])
        for r in results:
            maps = [getattr(r, c) for c in MAP_COLUMNS]
            for j in range(r.episode_return.size):
                w.writerow([r.model, r.perturbation, r.level, r.level_space, r.train_seed,
                            int(r.seed_index[j]), j,
                            float(r.episode_return[j]), int(r.length[j]), int(r.collided[j]),
                            int(r.truncated[j]), *("" if m is None else float(m[j]) for m in maps)])


def compare_models(results: Sequence[LevelResult], alpha: float = ALPHA) -> list[dict]:
    """Per perturbed level: Bayes drop minus DET drop with its 95% CI and two-sided p-value.

    With >= 2 training seeds per model: Welch's t-test over seeds on the per-seed drops
    (test "Welch t over training seeds"); otherwise the episodes' drop differences, paired by
    env key (test "paired normal over episodes"; both runs see the same episodes).
    Negative diff = Bayes lost less reward than DET. significant: rejected by Holm's step-down
    correction at family-wise level alpha across all the compared levels.
    """
    groups = _groups(results)
    clean = _clean_of(results)
    out = []
    for (model, pert, level), bayes in groups.items():
        det = groups.get(("det", pert, level))
        if model != "bayes" or det is None or (pert == "gaussian" and level == 0.0):
            continue
        b_drops = [_paired_drop(r, clean[("bayes", r.train_seed)]) for r in bayes]
        d_drops = [_paired_drop(r, clean[("det", r.train_seed)]) for r in det]
        if len(bayes) >= 2 and len(det) >= 2:
            diff, ci, p = stats.welch([x.mean() for x in b_drops], [x.mean() for x in d_drops])
            test = "Welch t over training seeds"
        else:
            diff, ci, p = stats.paired_normal(np.mean(b_drops, 0) - np.mean(d_drops, 0))
            test = "paired normal over episodes"
        out.append({"perturbation": pert, "level": level, "diff": diff, "ci95": ci,
                    "p_value": p, "test": test})
    for c, rejected in zip(out, stats.holm([c["p_value"] for c in out], alpha), strict=True):
        c["significant"] = rejected
    return out


class Check(NamedTuple):
    """One verdict check of one agent."""

    name: str  # "beats constant" / "uses its input"
    model: str
    passed: bool
    text: str  # the numbers behind it


def sanity_checks(rows: Sequence[dict], results: Sequence[LevelResult],
                  alpha: float = ALPHA) -> list[Check]:
    """The two checks made before any robustness statement, in order, per agent:

    1. beats constant: the agent's clean mean reward exceeds the constant baseline's (the best
       fixed action, same episodes). With >= 2 training seeds: one-sided one-sample t-test on
       the per-seed differences (seed mean - constant mean; the constant's episodes are the
       same for every seed); with one seed: one-sided t-test on the per-episode differences,
       paired by env key. Passes when p < alpha. (Every agent must pass, an intersection-union
       test, so no multiplicity correction is needed.)
    2. uses its input: action_change_rate at the largest Gaussian level > MIN_ACTION_CHANGE.

    Without a constant row, check 1 fails ("no constant baseline evaluated").
    """
    groups = _groups(results)
    constant = groups.get(("constant", "gaussian", 0.0))
    row = {(r["model"], r["perturbation"], r["level"]): r for r in rows}
    agents = [m for m in MODELS if (m, "gaussian", 0.0) in groups]
    sigmas = sorted({r["level"] for r in rows if r["perturbation"] == "gaussian"})
    checks = []
    for m in agents:
        runs = groups[(m, "gaussian", 0.0)]
        if constant is None:
            checks.append(Check("beats constant", m, False, "no constant baseline evaluated"))
        else:
            c_ret = constant[0].episode_return.astype(np.float64)
            if len(runs) >= 2:
                d = np.array([r.episode_return.mean() - c_ret.mean() for r in runs])
                how = f"one-sided t-test over {len(runs)} training seeds"
            else:
                d = runs[0].episode_return.astype(np.float64) - c_ret
                how = f"one-sided paired t-test over {d.size} episodes, one training seed"
            p = stats.one_sided_p(d)
            ok = bool(p < alpha)
            checks.append(Check("beats constant", m, ok,
                                f"{_fmt2(float(np.mean([r.episode_return.mean() for r in runs])))}"
                                f" vs {_fmt2(float(c_ret.mean()))}, p = {_fmt_p(p)}, {how}"))
        top = sigmas[-1] if sigmas else None
        rate = row.get((m, "gaussian", top), {}).get("action_change_rate") if top else None
        if top is None or top == 0.0 or rate is None:
            checks.append(Check("uses its input", m, False, "no perturbed Gaussian level"))
        else:
            checks.append(Check("uses its input", m, rate > MIN_ACTION_CHANGE,
                                f"action_change_rate {rate:.2%} at σ = {_fmt_level(top)}"))
    return checks


def _fmt_p(p: float) -> str:
    return "nan" if math.isnan(p) else f"{p:.2g}" if p >= 1e-4 else "< 1e-4"


def checks_text(checks: Sequence[Check]) -> tuple[bool, str]:
    """(all passed, the two check sentences in order)."""
    parts = []
    for i, (name, title) in enumerate(
            (("beats constant", "beats the best constant action"),
             ("uses its input", f"changes its greedy action at the largest Gaussian level at "
                                f"more than {MIN_ACTION_CHANGE:.0%} of steps")), 1):
        mine = [c for c in checks if c.name == name]
        verdicts = "; ".join(f"{c.model} {'passes' if c.passed else 'FAILS'} ({c.text})"
                             for c in mine) or "no agent evaluated"
        parts.append(f"Check {i}, each agent {title}: {verdicts}.")
    ok = bool(checks) and all(c.passed for c in checks)
    return ok, " ".join(parts)


def verdict(rows: Sequence[dict], comparisons: Sequence[dict],
            checks: Sequence[Check] | None = None) -> str:
    """The verdict, computed from the numbers: the two sanity checks first (when given), then,
    only if both pass, whether Bayes degrades less than DET (Holm-corrected across levels).
    checks=None: the robustness sentence alone."""
    prefix = ""
    if checks is not None:
        ok, text = checks_text(checks)
        if not ok:
            return (f"{text} A check failed, so these results make no claim about robustness "
                    f"either way: an agent that does not beat a fixed action, or does not react "
                    f"to its input, shows no drop under noise whatever its design.")
        prefix = text + " "
    return prefix + _robustness(rows, comparisons)


def _robustness(rows: Sequence[dict], comparisons: Sequence[dict]) -> str:
    """One sentence on whether Bayes degrades less than DET."""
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
    unit = "m" if b.get("level_space") == "metres" else "(normalised)"
    return (
        f"{head}: its reward drop from clean is significantly smaller at {len(less)} of {n} "
        f"perturbed levels, significantly larger at {len(more)}, and not distinguishable at "
        f"{n - len(less) - len(more)} ({worst['test']}, Holm-corrected across levels at "
        f"{ALPHA}); at {worst['perturbation']} "
        f"{_fmt_level(worst['level'])} {unit} Bayes dropped by {f2(b['drop'])} ± "
        f"{f2(b['drop_ci95'])} and DET by {f2(d['drop'])} ± {f2(d['drop_ci95'])} "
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


MD_COLUMNS = ("model", "perturbation", "level", "level_space", "mean_reward", "ci95",
              "episode_ci95", "drop", "drop_ci95", "collision_rate", "episode_length",
              "truncated_rate", "snr_db", "action_variance", "action_variance_median",
              "action_variance_p90", "override_rate", "action_change_rate", "prob_shift",
              "noise_detection_auroc", *MAP_COLUMNS)


def _md_cell(x: Any) -> str:
    return x if isinstance(x, str) else "—" if x is None else _fmt(x)


def write_markdown(
    rows: Sequence[dict], comparisons: Sequence[dict], settings: EvalSettings, path: Path,
    checks: Sequence[Check] | None = None, notes: Sequence[str] = (),
) -> str:
    """results.md: the verdict (checks first, see sanity_checks / verdict), the table, the
    model comparison and how the numbers were made; returns the verdict."""
    sentence = verdict(rows, comparisons, checks)
    cols = MD_COLUMNS
    lines = ["# Bayes vs DET under observation noise", "", sentence, "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_md_cell(r[c]) for c in cols) + " |" for r in rows]
    if comparisons:
        lines += ["", "Bayes drop minus DET drop (negative: Bayes lost less); significant = "
                  f"rejected by Holm's correction across all {len(comparisons)} levels at "
                  f"family-wise {ALPHA}:", "",
                  "| perturbation | level | level_space | diff | ci95 | p_value | test | "
                  "significant |", "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {c['perturbation']} | {_fmt_level(c['level'])} | "
                  f"{settings.level_space(c['perturbation'])} | {_fmt(c['diff'])} | "
                  f"{_fmt(c['ci95'])} | {_fmt_p(c['p_value'])} | {c['test']} | "
                  f"{'yes' if c['significant'] else 'no'} |" for c in comparisons]
    seeds = ", ".join(str(s) for s in settings.seeds)
    n_train = max((r["train_seeds"] for r in rows if r["model"] in MODELS), default=1)
    if n_train > 1:
        unit = (f"The training seed is the unit: each model's {n_train} training seeds give one "
                "data point each (its mean over the episodes); ci95 and drop_ci95 are 95% "
                "t-distribution intervals over training seeds (t quantile computed "
                "numerically from the regularised incomplete beta); episode_ci95 is the "
                "secondary CI over all pooled episodes (normal approximation).")
    else:
        unit = ("Only one training seed per model: training variance is NOT covered; ci95 "
                "and drop_ci95 are over episodes (1.96·std/√n, normal approximation) and "
                "say nothing about how another training run would do.")
    if settings.noise_space == "metres":
        noise = ("Gaussian σ is in metres (level_space = metres): N(0, σ²) added to the raw "
                 "depth image, which then goes through the env's own normalisation "
                 "(depth / 8 m) with no clipping, as the authors did")
    else:
        noise = ("Gaussian σ is in normalised units (level_space = normalised): N(0, σ²) "
                 "added to depth / 8 m, " + ("then clipped to [0, 1]" if settings.clip
                                              else "unclipped"))
    lines += [
        "",
        unit,
        "",
        f"{settings.episodes} episodes per level and training seed over evaluation seeds "
        f"{seeds} (first episode of each env only, at most {settings.max_steps} steps; starts "
        f"drawn from an evaluation spawn table whose key differs from training's). {noise}. "
        f"FGSM / PGD ε are in normalised units (L-inf on the [0, 1] observation, projected to "
        f"[0, 1]; ε = 0.1 is 0.8 m of depth). SNR (dB) uses the applied perturbation, in "
        f"normalised units. Attacks maximise the actor's loss `{settings.attack_loss}` for "
        f"the action it selects on the clean image (white-box, through the full forward "
        f"pass); PGD: {settings.pgd_steps} steps of {settings.pgd_step_size}·ε"
        f"{', random start' if settings.pgd_random_start else ''}. Batch-norm statistics: "
        f"{settings.batch_stats}.",
        "",
        "action_change_rate: fraction of scored steps whose greedy action (argmax of the mean "
        "probabilities) on the perturbed image differs from that on the clean image of the "
        "same state, both computed in the same step. prob_shift: mean total-variation distance "
        "between the clean and perturbed action probabilities. noise_detection_auroc: AUROC "
        "(ties count 1/2) of the chosen action's predicted variance separating perturbed from "
        "clean images of the same states, over all scored steps of a level (mean over "
        "training seeds; — for DET and constant, which predict no variance). "
        "action_variance_median / _p90: quantiles of the chosen action's per-step variance. "
        "constant: the best single fixed action on clean images in the same episodes. "
        "truncated_rate counts the env's own max_steps truncations and the evaluator's cap. "
        "explored_fraction and map_accuracy: the env map's values at the end of each "
        "episode, mean over episodes (— when the env keeps no map).",
        *[ln for n in notes for ln in ("", n)],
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
        **{c: {"type": "string"} for c in TEXT_COLUMNS},
        **{c: {"type": "number"} for c in CSV_COLUMNS if c not in TEXT_COLUMNS},
    },
}


_EVAL_LABEL_SCHEMA = {
    "title": "bac.EvalLabel", "type": "object",
    "properties": {"model": {"type": "string"}, "perturbation": {"type": "string"},
                   "level": {"type": "number"}, "level_space": {"type": "string"},
                   "train_seed": {"type": "integer"}, "episode_return": {"type": "number"},
                   "length": {"type": "integer"}, "text": {"type": "string"}},
}
_EVAL_STEP_SCHEMA = {
    "title": "bac.EvalStep", "type": "object",
    "properties": {"step": {"type": "integer"}, "reward": {"type": "number"},
                   "episode_return": {"type": "number"}, "action": {"type": "integer"},
                   "level": {"type": "number"}},
}
EVAL_TOPICS = {
    "/eval/label": "bac.EvalLabel",  # at each episode's start: which model/perturbation/level
    "/eval/metrics": "bac.EvalMetrics",  # the results.csv row of that episode's level
    "/eval/step": "bac.EvalStep",  # every step: reward, return so far, action
    "/eval/depth": "foxglove.RawImage",  # every step: the perturbed depth the policy saw
    "/tf": "foxglove.FrameTransform",  # every step: world -> base_link
    "/world/walls": "foxglove.SceneUpdate",  # at each episode's start: walls and robot
    "/eval/trajectory": "foxglove.SceneUpdate",  # the episode's path so far
    "/log": "foxglove.Log",  # the labels as log lines, and the verdict at the end
}
_EPISODE_GAP_S = 1.0  # pause between replayed episodes


def _unit(level_space: str) -> str:
    return "m" if level_space == "metres" else "normalised"


_MODEL_NAMES = {"bayes": "Bayes", "det": "DET"}


def _label(r: LevelResult) -> dict:
    """The /eval/label message of r's recorded episode (its text names everything in it)."""
    rewards = np.zeros(0) if r.recording is None else np.asarray(r.recording["reward"])
    ret = float(np.sum(rewards, dtype=np.float64))
    sym = "σ" if r.perturbation == "gaussian" else "ε"
    text = (f"{_MODEL_NAMES.get(r.model, r.model)} · {r.perturbation} {sym} = "
            f"{_fmt_level(r.level)} {_unit(r.level_space)} · training seed {r.train_seed}, "
            f"eval seed 0, episode 0: {rewards.size} steps, return {ret:.2f}")
    from bac.mcap_log import finite

    return {"model": r.model, "perturbation": r.perturbation, "level": finite(r.level),
            "level_space": r.level_space, "train_seed": int(r.train_seed),
            "episode_return": finite(ret), "length": int(rewards.size), "text": text}


def write_mcap(
    rows: Sequence[dict], results: Sequence[LevelResult], sentence: str, out_dir: Path,
    dt_s: float = 0.1, start_ns: int | None = None, trajectory_every: int = 5,
) -> Path:
    """eval-000.mcap: a real-time replay of one episode per (model, perturbation, level).

    The episodes (env 0 of eval seed 0, first training seed; LevelResult.recording) follow one
    another, each taking its length x dt_s seconds of log time from start_ns (default: now),
    with a _EPISODE_GAP_S pause between them. At each episode's start: /eval/label (and the
    same text on /log), its level's /eval/metrics row and the walls with the robot; every step:
    /tf, /eval/depth (the perturbed image, colour-mapped with the fixed range 0 .. max_depth),
    /eval/step (reward, episode return so far, action); every trajectory_every steps the path.
    A level without a recording (env without poses) gets its label, metrics and first frame.
    Rows of models without episodes here (the constant baseline) and the verdict (/log) close
    the file.
    """
    from bac import mcap_log

    schemas = {**mcap_log.SCHEMAS, "bac.EvalMetrics": _EVAL_METRICS_SCHEMA,
               "bac.EvalLabel": _EVAL_LABEL_SCHEMA, "bac.EvalStep": _EVAL_STEP_SCHEMA}
    writer = mcap_log.SegmentedMcapWriter(out_dir, "eval", schemas, EVAL_TOPICS)
    order = {p: i for i, p in enumerate(PERTURBATIONS)}
    episodes = sorted((r for r in results if r.train_seed == 0),
                      key=lambda r: (r.model, order.get(r.perturbation, 99), r.level))
    row_of = {(r["model"], r["perturbation"], r["level"]): r for r in rows}
    dt_ns = int(round(dt_s * 1e9))
    t = int(time.time_ns() if start_ns is None else start_ns)

    def metrics_msg(row):  # metrics the env lacks (no map) are left out: no null type
        return {k: (v if isinstance(v, str) else mcap_log.finite(v))
                for k, v in row.items() if v is not None}

    written = set()
    try:
        for r in episodes:
            key = (r.model, r.perturbation, r.level)
            rec = r.recording
            label = _label(r)
            writer.write("/eval/label", label, t)
            writer.write("/log", mcap_log.log_msg(t, label["text"], name="bac.evaluate"), t)
            if key in row_of:
                writer.write("/eval/metrics", metrics_msg(row_of[key]), t)
                written.add(key)
            if rec is None or len(rec["reward"]) == 0:
                writer.write("/eval/depth", mcap_log.depth_image_msg(t, r.frame, color=True), t)
                t += dt_ns + int(_EPISODE_GAP_S * 1e9)
                continue
            writer.write("/world/walls", mcap_log.walls_msg(t, rec["walls"]), t)
            ret = 0.0
            for k in range(len(rec["reward"])):
                writer.write("/tf", mcap_log.frame_transform_msg(t, rec["pose"][k]), t)
                writer.write("/eval/depth", mcap_log.depth_image_msg(
                    t, rec["frame"][k].astype(np.float32) / 255.0, color=True), t)
                ret += float(rec["reward"][k])
                writer.write("/eval/step", {
                    "step": k, "reward": mcap_log.finite(rec["reward"][k]),
                    "episode_return": mcap_log.finite(ret), "action": int(rec["action"][k]),
                    "level": mcap_log.finite(r.level)}, t)
                if k % trajectory_every == 0 or k == len(rec["reward"]) - 1:
                    writer.write("/eval/trajectory",
                                 mcap_log.trajectory_msg(t, rec["pose"][: k + 1, :2]), t)
                t += dt_ns
            t += int(_EPISODE_GAP_S * 1e9)
        for row in rows:
            key = (row["model"], row["perturbation"], row["level"])
            if key not in written:
                writer.write("/eval/metrics", metrics_msg(row), t)
        writer.write("/log", mcap_log.log_msg(t, sentence, name="bac.evaluate"), t)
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

    Fig. 3's noisy curves use the Gaussian level nearest eval.fig3_sigma; each (training seed,
    evaluation seed) pair is its own run of episodes (never chained). With several training
    seeds the level figures draw each seed's summary thinly. Returns the paths written (none
    when matplotlib, the 'plot' extra, is missing; a level figure without data is skipped).
    """
    from bac import figures

    if not figures.available():
        return []
    gauss = [r for r in results if r.perturbation == "gaussian"]
    sigma = _nearest(sorted({r.level for r in gauss if r.level > 0} or {0.0}), settings.fig3_sigma)
    curves: dict[tuple[str, str], list[np.ndarray]] = {}
    for r in gauss:
        cond = "clean" if r.level == 0.0 else "noisy" if r.level == sigma else None
        if cond is None:
            continue
        for s in np.unique(r.seed_index):
            curves.setdefault((r.model, cond), []).append(r.episode_return[r.seed_index == s])
    seeds = sorted({r.train_seed for r in results})
    seed_rows = None
    if len(seeds) > 1:
        seed_rows = [{**row, "train_seed": s} for s in seeds
                     for row in summarise([r for r in results if r.train_seed == s])]
    space = gauss[0].level_space if gauss else "normalised"
    unit = " m" if space == "metres" else " (normalised)"
    paths = [out_dir / n for n in ("fig3_moving_average.png", "fig3_cumulative.png")]
    figures.fig3(curves, f"σ = {sigma:g}{unit}", paths[0], paths[1], settings.ma_window)
    for name, draw in (("robustness_vs_level.png", figures.robustness_vs_level),
                       ("uncertainty_vs_level.png", figures.uncertainty_vs_level)):
        if draw(rows, out_dir / name, seed_rows):
            paths.append(out_dir / name)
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
  python -m bac eval-noise --bayes runs/b1 runs/b2 --det runs/det-3seeds   # seeds as the unit
  python -m bac eval-noise --bayes runs/bayes --det runs/det \\
      --set eval.episodes=50 --set eval.pgd_epsilons=[0.01,0.1]

--set keys of the [eval] section steer the sweep; with no run directories the other sections
(and --train-config) configure the two training runs (see `python -m bac train --help`).
--out must be new or empty (nothing is overwritten); outputs there: results.csv,
episodes.csv, results.md, fig3_moving_average.png, fig3_cumulative.png,
robustness_vs_level.png, uncertainty_vs_level.png, eval-000.mcap, timing.json, config.toml
(the [eval] settings) and run-bayes.toml / run-det.toml (each evaluated run's own resolved
config, with its directory, checkpoint step and config hash; run-bayes-<i>.toml, i = 0, 1,
..., when several training seeds are evaluated).

eval-000.mcap replays one recorded episode per model x perturbation x level in real time; open
it in Foxglove with experiments/foxglove_eval_layout.json.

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
    p.add_argument("--bayes", metavar="RUN_DIR", nargs="+",
                   help="run directory of the Bayesian agent: one run, a run with "
                   "train.seeds > 1 (its seed-<s>/ directories), or several runs")
    p.add_argument("--det", metavar="RUN_DIR", nargs="+",
                   help="run directory of the deterministic agent (same forms as --bayes)")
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
    """Train bayes and det with the default training config (train.seeds seeds each, as
    configured); returns their run dirs (the parent of the seed-<s>/ dirs when seeds > 1)."""
    import bac
    from bac import build
    from bac import config as config_mod

    path = DEFAULT_TRAIN_CONFIG if args.train_config is None else args.train_config
    sets = [s for s in args.overrides if not s.strip().startswith("eval.")]
    # train.seeds from the config / --set: every seed directory is then evaluated
    cfgs = {kind: config_mod.load(path, [*sets, f"agent.kind={kind}"]) for kind in MODELS}
    for cfg in cfgs.values():
        build.check_env(cfg)  # a bad [env] is one line before anything is trained
    runs = {}
    for kind, cfg in cfgs.items():
        say(f"no run directories given: training {kind} ({cfg.train.total_env_steps} env steps)")
        runs[kind] = Path(bac.train(cfg, out / f"train-{kind}", quiet=args.quiet))
    return runs


def _check_run_dir(flag: str, path: str) -> Path:
    d = Path(path)
    if not d.exists():
        raise UserError(f"--{flag} {path}: no such run directory")
    if not d.is_dir():
        raise UserError(f"--{flag} {path}: not a directory")
    if not any(d.iterdir()):
        raise UserError(f"--{flag} {path}: run directory is empty")
    return d


def _seed_number(d: Path) -> int:
    try:
        return int(d.name.removeprefix("seed-"))
    except ValueError:
        return 1 << 30


def expand_run_dirs(flag: str, paths: Sequence[str] | str) -> list[Path]:
    """The training-seed run directories behind --bayes / --det: each path is a run (it has
    checkpoints/) or a train.seeds > 1 run (its seed-<s>/ directories, in seed order; see
    bac.io.rundir.seed_dirs). Every path is checked; duplicates are an error."""
    paths = [paths] if isinstance(paths, str | Path) else list(paths)
    out: list[Path] = []
    for path in paths:
        d = _check_run_dir(flag, str(path))
        seeds = sorted((c for c in d.glob("seed-*") if c.is_dir()), key=_seed_number)
        out += seeds if seeds and not (d / "checkpoints").is_dir() else [d]
    resolved = [p.resolve() for p in out]
    if len(set(resolved)) != len(resolved):
        raise UserError(f"--{flag}: the same run directory is given twice")
    return out


def load_model(flag: str, run_dir: Path) -> tuple[Model, Any]:
    """(Model, agent) from a run directory; the actor must be of kind `flag` (bayes / det)."""
    import bac

    try:
        agent = bac.load(run_dir)
    except UserError as e:
        raise UserError(f"--{flag} {run_dir}: {e}") from None
    kind = agent.config.agent.kind
    if kind != flag:
        raise UserError(f"--{flag} {run_dir}: holds a {kind!r} actor, expected {flag!r}")
    select = _eval_select(agent)
    return Model(flag, _eval_apply(agent.actor), agent.actor_params, select), agent


def _eval_apply(actor) -> Callable:
    def apply(params, obs):
        return actor.apply(params, obs, train=False)

    return apply


# Test-time action selection: the authors' rule, argmax + least-uncertain override (the
# threshold is each agent's own agent.override_threshold).
EVAL_ACTION_MODE = "greedy"
EVAL_UNCERTAINTY_OVERRIDE = True


def _eval_select(agent) -> Callable:
    """select(key, probs_mean, probs_cov) -> (action, overridden) by the evaluation rule."""
    from bac.rl import policy

    threshold = agent.config.agent.override_threshold

    def select(key, probs_mean, probs_cov):
        return policy.select_action(key, probs_mean, probs_cov, mode=EVAL_ACTION_MODE,
                                    uncertainty_override=EVAL_UNCERTAINTY_OVERRIDE,
                                    threshold=threshold)

    return select


def _same_env(cfgs) -> bool:
    return len({(c.env.name, c.env.overrides) for c in cfgs}) == 1


def run(args) -> int:
    """eval-noise entry point; returns the exit status (2 with a one-line error on bad input)."""
    import json
    import sys

    from bac.io import rundir

    say = _log()
    try:
        cfg = _load_config(args)
        settings = settings_from(cfg.eval)
        given = {k: getattr(args, k) for k in MODELS if getattr(args, k) is not None}
        dirs = {k: expand_run_dirs(k, v) for k, v in given.items()}
        stamp = time.strftime("eval-noise-%Y%m%d-%H%M%S")
        out = Path(args.out) if args.out else Path("runs") / stamp
        rundir.check_fresh_out(out, "pick another --out; nothing is overwritten")
        with removed_if_left_empty(out):
            if not dirs:
                out.mkdir(parents=True, exist_ok=True)
                dirs = {k: expand_run_dirs(k, [str(d)])
                        for k, d in _train_both(args, out, say).items()}
            loaded = {k: [load_model(k, d) for d in ds] for k, ds in dirs.items()}
    except UserError as e:
        print(f"bac: error: {e}", file=sys.stderr)
        return 2
    agents = [agent for runs in loaded.values() for _, agent in runs]
    if not _same_env([a.config for a in agents]):
        say("warning: the runs were trained in different envs; evaluating in the first one's")
    env = agents[0].make_env()
    out.mkdir(parents=True, exist_ok=True)  # only now: a failed input check leaves no folder
    write_eval_record(out, cfg, {name: [agent for _, agent in runs]
                                 for name, runs in loaded.items()})

    results, timing = [], {"backend": jax.default_backend(), "device": str(jax.devices()[0])}
    t_all = time.perf_counter()
    try:
        for name, runs in loaded.items():
            t0 = time.perf_counter()
            timing[name] = {}
            model = runs[0][0]
            results += evaluate_model(env, model, settings, progress=say, timing=timing[name],
                                      seed_params=[m.params for m, _ in runs])
            timing[name]["total_s"] = time.perf_counter() - t0
            say(f"{name}: {timing[name]['total_s']:.1f}s ({len(runs)} training seed(s))")
        t0 = time.perf_counter()
        constant, fixed = evaluate_constant(env, settings)
    except UserError as e:
        print(f"bac: error: {e}", file=sys.stderr)
        return 2
    timing["constant_s"] = time.perf_counter() - t0
    best_action = int(np.argmax([np.mean(r.episode_return) for r in fixed]))
    timing["total_s"] = time.perf_counter() - t_all
    rows = summarise([*results, constant])
    comparisons = compare_models(results)
    checks = sanity_checks(rows, [*results, constant])
    write_csv(rows, out / "results.csv")
    write_episodes_csv([*results, constant], out / "episodes.csv")
    fixed_means = ", ".join(f"action {i}: {_fmt2(float(np.mean(r.episode_return)))}"
                            for i, r in enumerate(fixed))
    notes = [f"constant = fixed action {best_action} (mean reward of each fixed action: "
             f"{fixed_means}).",
             "Runs: " + "; ".join(f"{k} = " + ", ".join(str(d) for d in ds)
                                  for k, ds in dirs.items())
             + f". Sweep time {timing['total_s']:.1f}s on {timing['device']}."]
    sentence = write_markdown(rows, comparisons, settings, out / "results.md", checks, notes)
    figs = write_figures(rows, results, settings, out)
    if not figs:
        say("matplotlib missing (install the 'plot' extra): figures skipped")
    write_mcap(rows, results, sentence, out, dt_s=float(getattr(env, "control_dt", 0.1)))
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    say(sentence)
    say(f"wrote {out}")
    return 0
