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
depth-sensor corruptions of ``bac.eval.corrupt``) and per-group levels, so ONE compilation per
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
from bac.eval import corrupt, episode
from bac.eval.episode import EpisodeStats, eval_spawn_poses, level_keys, make_eval_reset  # noqa: F401
from bac.eval.settings import PERTURBATIONS, EvalSettings
from bac.rl import perturb, policy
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
    full actor forward pass. The depth-sensor corruptions (``bac.eval.corrupt``: dropped_pixels,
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
    env_step = episode.vmap2(env.step)
    env_reset = episode.vmap2(make_eval_reset(env))
    per_env_keys = settings.batch_stats == "per_env"
    fold = jax.vmap(jax.random.fold_in, in_axes=(0, None))
    num_actions = int(env.num_actions)

    def evaluate(params, kind, levels, env_keys, group_keys, transitions=None):
        split = episode.vmap2(jax.random.split)(env_keys)  # [G, M, 2, key]
        reset_keys, run_keys = split[:, :, 0], split[:, :, 1]
        # the same episodes (reset keys) at every level, but each level's own noise draws
        group_keys, run_keys = level_keys(group_keys, run_keys, kind, levels)
        state, obs = env_reset(reset_keys)
        shape = env_keys.shape[:2]
        zf, zi = jnp.zeros(shape, jnp.float32), jnp.zeros(shape, jnp.int32)
        zb = jnp.zeros(shape, bool)
        zm = zf if episode.has_map(env_step, state, shape) else None
        trace = jnp.full((*shape, settings.max_steps), jnp.nan, jnp.float32)
        za = jnp.zeros((*shape, num_actions), jnp.int32)
        zflip = jnp.zeros((*shape, num_actions, num_actions), jnp.int32)
        acc0 = EpisodeStats(zf, zi, zb, zb, zf, zi, zf, zf, jnp.zeros_like(obs), zi, zf, za,
                            trace, trace, trace, trace, trace, trace, trace, zflip, zm, zm,
                            episode.recording0(state, obs, settings.max_steps))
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
                recording = episode.record_step(recording, t, state, out, None)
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
                acc.signal_sq + live * episode.sum_sq(obs),
                acc.noise_sq + live * episode.sum_sq(out.noise),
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
                episode.end_value(acc.explored_fraction, info, "explored_fraction", alive),
                episode.end_value(acc.map_accuracy, info, "map_accuracy", alive),
                recording,
            )
            return t + 1, state, next_obs, alive & ~done, acc

        _, _, _, alive, acc = jax.lax.while_loop(cond, body, init)
        return acc._replace(truncated=acc.truncated | alive)

    return jax.jit(evaluate)
