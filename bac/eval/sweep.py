"""The pure jitted sweep: one model's episodes under one perturbation kind and level per group.

For each group (one level and evaluation seed) ``episodes / seeds`` envs run as one vmapped
batch; a ``lax.while_loop`` steps all of them for at most ``max_steps`` steps and stops early
once every env has finished. Only each env's FIRST episode counts: an env is masked out after
its first ``done``, so the episodes it auto-resets into are never scored. The perturbation is
applied to the observation the policy sees at every step (never to the env state), with
explicit keys. When the env keeps a map (its step info has explored_fraction / map_accuracy;
decided statically), each first episode's end-of-episode values are recorded too.

Levels are data, not code: the evaluation function takes the perturbation kind (a traced
scalar; one ``lax.switch`` branch runs: Gaussian, the attacks, the dither control, or the
depth-sensor corruptions of ``bac.rl.corrupt``) and per-group levels, so ONE compilation per
model serves every perturbation and level.
The attack branch and the corruption branch are compiled only when the settings give them
levels (the attacks' gradient through the actor is the dearest part of the program); a kind
left out that way is never evaluated, and would see NaN images if it were.

At every step the policy runs on the clean AND the perturbed image of the same state (same
selection key), which gives action_change_rate, prob_shift and the per-step variances behind
noise_detection_auroc. Starts come from an evaluation spawn table drawn with a key family
distinct from the training table's (``eval_spawn_poses``).

Batch norm: the authors' actor normalises with the batch's own statistics, so what forms a batch
matters. With ``batch_stats = "across_envs"`` (default) a batch is one GROUP: the envs of one
(level, seed) pair stepping together (levels are never mixed, and envs that finished their
scored episode keep stepping so the batch keeps its size). White-box gradients are then taken
through the group's statistics too. ``"per_env"`` makes every observation its own batch of one;
for the authors' layout conv10's 1x1 output is then normalised over a single value, i.e.
zeroed, and the actor's output is constant.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from bac.base.errors import UserError
from bac.eval.settings import EVAL_SPAWN_SALT, MAP_COLUMNS, PERTURBATIONS, EvalSettings
from bac.rl import corrupt, perturb, policy
from bac.rl.policy import chosen_variance

if TYPE_CHECKING:  # the annotation only: importing envs starts MuJoCo
    from envs.contract import EnvContract

# Test-time action selection: argmax (the override, when on, picks the least-uncertain action).
EVAL_ACTION_MODE = "greedy"


class Model(NamedTuple):
    """What the evaluator needs from an agent.

    apply(params, obs [B, H, W, C]) -> (probs_mean [B, A], probs_cov [B, A, A]), eval mode;
    with eval.propagate_noise it is also called with ``input_var=[B]`` (the level's known
    pixel variance, normalised units²). probs_cov is what every uncertainty number reads.
    select(key, probs_mean, probs_cov) -> (action [B] int32, overridden [B] bool).
    attack_apply: the same signature, the moments the attacks differentiate (None: apply).
    """

    name: str
    apply: Callable
    params: Any
    select: Callable
    attack_apply: Callable | None = None

    @classmethod
    def from_agent(cls, name: str, agent, override: bool = False,
                   moments: str = "mean_field", mc_samples: int = 32,
                   threshold: float | None = None) -> Model:
        """The Model of a loaded ``bac.agent.Agent``: its actor in eval mode, and the test-time
        action rule (argmax, plus the authors' least-uncertain override when ``override``,
        i.e. eval.uncertainty_override, at the agent's own agent.override_threshold).
        moments / mc_samples: eval.uncertainty_moments / eval.mc_samples, the covariance every
        uncertainty number reads (``bac.eval.moments``); attacks differentiate the actor's own
        moments. threshold: the override's variance threshold (None: the agent's own)."""
        from bac.eval.moments import make_eval_apply

        actor = agent.actor
        if threshold is None:
            threshold = agent.config.agent.override_threshold

        def attack_apply(params, obs):
            return actor.apply(params, obs, train=False)

        def select(key, probs_mean, probs_cov):
            return policy.select_action(key, probs_mean, probs_cov, mode=EVAL_ACTION_MODE,
                                        uncertainty_override=override, threshold=threshold)

        return cls(name, make_eval_apply(actor, moments, mc_samples), agent.actor_params,
                   select, attack_apply=attack_apply)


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
    entropy: jax.Array  # [B] entropy (nats) of the mean action probabilities, perturbed image
    clean_entropy: jax.Array  # [B] the same on the clean image
    clean_margin: jax.Array  # [B] p_max - p_second of the clean mean probabilities
    clean_gap: jax.Array  # [B] log p_max - log p_second (the logit gap of a softmax)
    clean_greedy: jax.Array  # [B] int32 argmax of the clean mean probabilities
    new_choice: jax.Array  # [B] int32 the perturbed greedy action (dither: the dithered one)


def dither(key, action, num_actions: int, rate):
    """action [B] with each entry replaced, with probability ``rate``, by a uniformly drawn
    OTHER action: the random-dither control changes the action at exactly that rate."""
    k_flip, k_other = jax.random.split(key)
    flip = jax.random.uniform(k_flip, action.shape) < rate
    other = (action + jax.random.randint(k_other, action.shape, 1, num_actions)) % num_actions
    return jnp.where(flip, other, action).astype(jnp.int32)


def dither_matrix(key, action, transition):
    """action [B] replaced by a draw from row ``action`` of the row-stochastic ``transition``
    [A, A] (P(new = b | old = a)): the flip-matrix dither, which changes actions as often and
    towards the same actions as a measured flip matrix does."""
    logits = jnp.log(jnp.maximum(transition[action], 0.0))
    return jax.random.categorical(key, logits).astype(jnp.int32)


def greedy_margin(probs):
    """(p_max - p_second, log p_max - log p_second) of each row of probs [B, A]."""
    top2 = jax.lax.top_k(probs, 2)[0]
    tiny = jnp.float32(1e-12)
    gap = jnp.log(jnp.maximum(top2[..., 0], tiny)) - jnp.log(jnp.maximum(top2[..., 1], tiny))
    return top2[..., 0] - top2[..., 1], gap


def make_policy_step(
    model: Model, settings: EvalSettings, max_depth: float | None = None
) -> Callable:
    """policy_step(params, key, obs [B,...], level [B], kind) -> StepOut for one batch.

    kind is an int32 scalar index into PERTURBATIONS. The policy runs on the clean and on the
    perturbed observation of the same states in the same step (same selection key), so the
    greedy actions (argmax of the mean probabilities) and probabilities can be compared.
    For the attacks the target action a* is what the policy selects on the clean observation,
    and the attack maximises `perturb.action_loss(..., a*, settings.attack_loss)` through the
    full actor forward pass. The depth-sensor corruptions (``bac.rl.corrupt``: dropped_pixels,
    range_noise, row_blur, occlusion) share one branch that picks the family from the kind.
    max_depth (m): the env's depth normalisation, needed when settings.noise_space is "metres"
    and for range_noise.
    """
    if settings.noise_space == "metres" and max_depth is None:
        raise UserError("eval.noise_space = 'metres' needs an env with max_depth (metres); "
                          "use eval.noise_space = 'normalised'")
    if settings.range_noise_levels and max_depth is None:
        raise UserError("eval.range_noise_levels needs an env with max_depth (metres)")

    def select(params, key, obs, input_var=None):
        pm, pc = (model.apply(params, obs) if input_var is None
                  else model.apply(params, obs, input_var=input_var))
        action, overridden = model.select(key, pm, pc)
        return action, overridden, pm, pc

    attack_apply = model.attack_apply or model.apply

    def known_var(kind, level):
        """[B] the perturbed image's known pixel variance (normalised units²), or None."""
        if not settings.propagate_noise:
            return None
        sigma = level / max_depth if settings.noise_space == "metres" else level
        return jnp.where(kind == 0, jnp.square(sigma), 0.0).astype(jnp.float32)

    def attack_loss_fn(params, action):
        def loss_fn(x):
            pm, pc = attack_apply(params, x)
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

    def dither_branch(params, kind, noise_key, target, obs, level):
        return obs, jnp.zeros_like(obs)

    first_corruption = PERTURBATIONS.index(corrupt.FAMILIES[0])
    depth_m = 1.0 if max_depth is None else float(max_depth)  # range_noise: checked above
    families = tuple(
        (lambda key, x, lv, f=f: corrupt.apply(f, key, x, lv, depth_m)) for f in corrupt.FAMILIES)

    def corruption_branch(params, kind, noise_key, target, obs, level):
        # every env of a batch has the batch's one level (a group is one level), so the
        # family functions take it as a scalar; the family is picked from the kind (traced)
        family = jnp.clip(kind - first_corruption, 0, len(families) - 1)
        observed = jax.lax.switch(family, families, noise_key, obs, level[0])
        return observed, observed - obs

    def unused_branch(params, kind, noise_key, target, obs, level):
        # a kind with no levels in these settings is never evaluated, so its branch is not
        # compiled (the attack branch, a gradient through the actor, is the dearest one); if
        # it were run anyway, its images are NaN, never silently the clean ones
        nan = jnp.full_like(obs, jnp.nan)
        return nan, nan

    branches = (
        gaussian_branch,
        attack_branch if settings.levels("fgsm") or settings.levels("pgd") else unused_branch,
        dither_branch,
        corruption_branch if any(settings.levels(f) for f in corrupt.FAMILIES)
        else unused_branch,
    )

    is_dither_kind = PERTURBATIONS.index("dither")
    # the branch of each kind: 0 gaussian, 1 fgsm / pgd, 2 dither (clean image), 3 corruptions
    branch_of_kind = jnp.asarray([0, 1, 1, 2] + [3] * len(corrupt.FAMILIES), jnp.int32)
    assert len(branch_of_kind) == len(PERTURBATIONS)

    def policy_step(params, key, obs, level, kind, transition=None):
        """transition: [A, A] row-stochastic flip matrix of the dither (None: the uniform
        dither at rate ``level``)."""
        noise_key, sel_key = jax.random.split(key)
        clean_action, clean_overridden, clean_pm, clean_pc = select(params, sel_key, obs)
        observed, noise = jax.lax.switch(branch_of_kind[kind], branches, params, kind,
                                         noise_key, clean_action, obs, level)
        action, overridden, pm, pc = select(params, sel_key, observed, known_var(kind, level))
        # An unperturbed batch (sigma = 0, eps = 0) is the clean batch: reuse its outputs so
        # the two forward passes' float rounding (fused differently by XLA) cannot differ.
        same = jnp.all(observed == obs)
        action, overridden, pm, pc = jax.tree.map(
            lambda p, c: jnp.where(same, c, p), (action, overridden, pm, pc),
            (clean_action, clean_overridden, clean_pm, clean_pc))
        # the dither control: the clean image's outputs, its action replaced at rate `level`
        dithered = (dither(noise_key, clean_action, pm.shape[-1], level) if transition is None
                    else dither_matrix(noise_key, clean_action, transition))
        is_dither = kind == is_dither_kind
        action = jnp.where(is_dither, dithered, action)
        clean_greedy = jnp.argmax(clean_pm, -1).astype(jnp.int32)
        new_choice = jnp.where(is_dither, action, jnp.argmax(pm, -1)).astype(jnp.int32)
        changed = jnp.where(is_dither, action != clean_action, new_choice != clean_greedy)
        shift = 0.5 * jnp.sum(jnp.abs(pm - clean_pm), -1)
        margin, gap = greedy_margin(clean_pm)
        return StepOut(action.astype(jnp.int32), chosen_variance(pc, action), overridden,
                       observed, noise, chosen_variance(clean_pc, clean_action), changed, shift,
                       _entropy(pm), _entropy(clean_pm), margin, gap, clean_greedy, new_choice)

    return policy_step


def _entropy(probs: jax.Array) -> jax.Array:
    """Entropy (nats) of each row of probs [B, A] (0 log 0 = 0)."""
    p = jnp.clip(probs, 0.0, 1.0)
    return -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0), axis=-1)


def _group_policy(policy_step: Callable, batch_stats: str) -> Callable:
    """policy(params, keys, obs [G, M, ...], levels [G], kind, transitions [G, A, A] | None)
    -> StepOut with dims [G, M].

    "across_envs": the M envs of a group are one batch (one key per group, keys [G]);
    "per_env": every env is its own batch of one (one key per env, keys [G, M]).
    """
    if batch_stats == "across_envs":

        def group(params, key, obs, level, kind, transition):
            return policy_step(params, key, obs, jnp.full(obs.shape[:1], level), kind,
                               transition)

        return jax.vmap(group, in_axes=(None, 0, 0, 0, None, 0))

    def one_env(params, key, obs, level, kind, transition):
        out = policy_step(params, key, obs[None], level[None], kind, transition)
        return jax.tree.map(lambda x: x[0], out)

    per_group = jax.vmap(one_env, in_axes=(None, 0, 0, None, None, None))
    return jax.vmap(per_group, in_axes=(None, 0, 0, 0, None, 0))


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
    action_counts: jax.Array  # [G, M, A] steps of its first episode spent on each action
    var_steps: jax.Array  # [G, M, max_steps] chosen-action variance per step (NaN: unscored)
    clean_var_steps: jax.Array  # [G, M, max_steps] the same on the clean image
    ent_steps: jax.Array  # [G, M, max_steps] entropy of the mean probabilities per step (NaN)
    clean_ent_steps: jax.Array  # [G, M, max_steps] the same on the clean image
    margin_steps: jax.Array  # [G, M, max_steps] clean p_max - p_second per step (NaN: unscored)
    gap_steps: jax.Array  # [G, M, max_steps] clean log p_max - log p_second per step (NaN)
    change_steps: jax.Array  # [G, M, max_steps] 1 where the greedy action changed, 0, NaN
    flip_counts: jax.Array  # [G, M, A, A] scored steps with clean greedy a and new choice b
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
    """fn mapped over the two leading dims [G, M] of every argument, as one vmap over the G*M
    flattened rows: vmap batches fn's jaxpr once instead of twice (for the env step, seconds of
    tracing on a CPU); the reshapes are free and each row is computed as before."""
    def mapped(*args):
        g, m = jax.tree.leaves(args)[0].shape[:2]
        flat = jax.tree.map(lambda x: x.reshape((g * m, *x.shape[2:])), args)
        return jax.tree.map(lambda y: y.reshape((g, m, *y.shape[1:])), jax.vmap(fn)(*flat))

    return mapped


def _has_map(env_step: Callable, state: Any, shape: tuple[int, ...]) -> bool:
    """Whether the env's step info holds the map metrics (static: traced shapes only)."""
    info = jax.eval_shape(env_step, state, jnp.zeros(shape, jnp.int32))[-1]
    return all(c in info for c in MAP_COLUMNS)


def _end_value(acc: jax.Array | None, info: dict, name: str, alive: jax.Array):
    """info[name] where the first episode is still running (so its last value sticks)."""
    return None if acc is None else jnp.where(alive, info[name], acc)


def eval_spawn_poses(env: EnvContract) -> jax.Array | None:
    """Start poses [N, 3] of the evaluation spawn table, or None when the env draws no table.

    Fixed worlds with spawn = "random" start training episodes from a table of spawn_table
    poses drawn with jax.random.key(0) (envs/env.py). Evaluation draws its own table of the
    same size from a key of a different family (EVAL_SPAWN_SALT), so no evaluation episode
    starts where a training episode could have. Other worlds (the maze: walls and spawns from
    the reset key) already differ through the salted evaluation keys.
    """
    n = int(env.spawn_table)
    if n < 1:
        return None
    keys = jax.random.split(jax.random.fold_in(jax.random.key(0), EVAL_SPAWN_SALT), n)
    return jax.jit(jax.vmap(env.spawn))(keys)


def make_eval_reset(env: EnvContract) -> Callable:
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


def level_keys(group_keys: jax.Array, run_keys: jax.Array, kind: jax.Array,
               levels: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Noise keys of each group made distinct per (perturbation kind, level): group_keys [G],
    run_keys [G, M], levels [G] float32. Without this every level would scale ONE standard
    normal draw, so the levels of a sweep would be one random event, not several."""
    tag = jax.lax.bitcast_convert_type(levels.astype(jnp.float32), jnp.uint32)
    tag = tag ^ (kind.astype(jnp.uint32) * jnp.uint32(0x9E3779B1))

    def fold(key, t):
        return jax.random.fold_in(key, t)

    groups = jax.vmap(fold)(group_keys, tag)
    runs = jax.vmap(lambda keys, t: jax.vmap(fold, in_axes=(0, None))(keys, t))(run_keys, tag)
    return groups, runs


def make_evaluator(env: EnvContract, model: Model, settings: EvalSettings) -> Callable:
    """Jitted evaluate(params, kind, levels [G], env_keys [G, M], group_keys [G],
    transitions [G, A, A] | None) -> EpisodeStats.

    transitions: each group's row-stochastic flip matrix for the dither kind (eval.dither_rule
    "flip_matrix"); None: the uniform dither at rate ``levels`` (a separate compilation).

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
    num_actions = int(env.num_actions)

    def evaluate(params, kind, levels, env_keys, group_keys, transitions=None):
        split = _vmap2(jax.random.split)(env_keys)  # [G, M, 2, key]
        reset_keys, run_keys = split[:, :, 0], split[:, :, 1]
        # the same episodes (reset keys) at every level, but each level's own noise draws
        group_keys, run_keys = level_keys(group_keys, run_keys, kind, levels)
        state, obs = env_reset(reset_keys)
        shape = env_keys.shape[:2]
        zf, zi = jnp.zeros(shape, jnp.float32), jnp.zeros(shape, jnp.int32)
        zb = jnp.zeros(shape, bool)
        zm = zf if _has_map(env_step, state, shape) else None
        trace = jnp.full((*shape, settings.max_steps), jnp.nan, jnp.float32)
        za = jnp.zeros((*shape, num_actions), jnp.int32)
        zflip = jnp.zeros((*shape, num_actions, num_actions), jnp.int32)
        acc0 = EpisodeStats(zf, zi, zb, zb, zf, zi, zf, zf, jnp.zeros_like(obs), zi, zf, za,
                            trace, trace, trace, trace, trace, trace, trace, zflip, zm, zm,
                            _recording0(state, obs, settings.max_steps))
        init = (jnp.int32(0), state, obs, jnp.ones(shape, bool), acc0)

        def cond(carry):
            t, _, _, alive, _ = carry
            return (t < settings.max_steps) & jnp.any(alive)

        def body(carry):
            t, state, obs, alive, acc = carry
            keys = jax.vmap(fold, in_axes=(0, None))(run_keys, t) if per_env_keys else fold(
                group_keys, t)
            out = policy(params, keys, obs, levels, kind, transitions)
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
                acc.action_counts + alive[..., None] * jax.nn.one_hot(
                    out.action, num_actions, dtype=jnp.int32),
                acc.var_steps.at[:, :, t].set(jnp.where(alive, out.action_var, nan)),
                acc.clean_var_steps.at[:, :, t].set(jnp.where(alive, out.clean_var, nan)),
                acc.ent_steps.at[:, :, t].set(jnp.where(alive, out.entropy, nan)),
                acc.clean_ent_steps.at[:, :, t].set(jnp.where(alive, out.clean_entropy, nan)),
                acc.margin_steps.at[:, :, t].set(jnp.where(alive, out.clean_margin, nan)),
                acc.gap_steps.at[:, :, t].set(jnp.where(alive, out.clean_gap, nan)),
                acc.change_steps.at[:, :, t].set(
                    jnp.where(alive, out.changed.astype(jnp.float32), nan)),
                acc.flip_counts + alive[..., None, None] * (
                    jax.nn.one_hot(out.clean_greedy, num_actions, dtype=jnp.int32)[..., :, None]
                    * jax.nn.one_hot(out.new_choice, num_actions, dtype=jnp.int32)[..., None, :]),
                # info at a done step describes the step just ended (before auto-reset)
                _end_value(acc.explored_fraction, info, "explored_fraction", alive),
                _end_value(acc.map_accuracy, info, "map_accuracy", alive),
                recording,
            )
            return t + 1, state, next_obs, alive & ~done, acc

        _, _, _, alive, acc = jax.lax.while_loop(cond, body, init)
        return acc._replace(truncated=acc.truncated | alive)

    return jax.jit(evaluate)
