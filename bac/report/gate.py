"""The competence gate: does a trained policy drive, use its eyes, and beat a fixed action?

A robustness claim about a policy means something only if the policy is competent on clean
images. ``gate_episodes`` plays clean evaluation episodes (the evaluation's spawn table and
keys) under an action rule and measures, per episode and per state:

- ``survived``: the episode reached the step cap without a collision;
- ``forward_clone``: every action of the episode was action 0 (forward). The dynamics are
  deterministic, so such an episode's trajectory *is* the always-forward one from its start;
- action counts (the share of the commonest action flags a collapsed policy);
- a sample of the states it visited, for ``image_swap_change``: the fraction of states whose
  greedy action changes when their image is replaced by another visited state's image.

``gate_row`` condenses one seed's episodes into the gate's columns; ``GATE_DEFAULTS`` are the
thresholds (config keys ``eval.gate_*``). ``PARTS`` names the gate's five parts, the one list
results.md, the log and docs/evaluation.md use; ``gate_checks`` judges parts 2-4 per model
(``bac.report.verdict.sanity_checks`` parts 1 and 5) and ``too_few`` says when the episodes are
too few or too short for the gate to mean anything. Pure JAX inside, numpy out.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bac.eval.sweep import make_eval_reset
from bac.report import stats

RULES = ("greedy", "sample")
# Thresholds of the gate (also eval.gate_* config keys): image_swap_change >= 10%,
# forward_clone_rate <= 20%, a policy giving > 95% of its steps to one action is collapsed.
GATE_DEFAULTS = {"min_swap_change": 0.10, "max_forward_clone": 0.20, "max_action_share": 0.95}
# Key family of the gate's own episodes (apart from training's and the noise sweep's).
GATE_SALT = 0x6A7E_0001 % (2**31)
# The gate's parts, in order: one name each, everywhere (results.md, the log, the docs).
PARTS = ("beats the best fixed action", "uses its eyes", "not a straight-line driver",
         "not collapsed", "reacts to the noise")
# Part 5: the smallest share of steps whose greedy action the largest Gaussian level changes.
MIN_ACTION_CHANGE = 0.01
PART_TITLES = {
    "beats the best fixed action": "clean greedy reward above the best constant action's "
                                   "(one-sided t-test over training seeds; over paired "
                                   "episodes with one seed)",
    "uses its eyes": "the greedy action changes when a state's image is swapped for another "
                     "visited state's (image_swap_change >= eval.gate_min_swap_change)",
    "not a straight-line driver": "few clean episodes take only 'forward' (forward_clone_rate "
                                  "<= eval.gate_max_forward_clone)",
    "not collapsed": "no more than eval.gate_max_action_share of the steps on one action "
                     "(max_action_share)",
    "reacts to the noise": f"the largest Gaussian level changes the greedy action at more than "
                           f"{MIN_ACTION_CHANGE:.0%} of steps (action_change_rate)",
}
# Below these the gate's rates are too coarse to mean anything (one straight episode of 4 is a
# forward-clone rate of 0.25, and a 20-step episode is straight in a corridor anyway):
# eval.episodes (per level and training seed) and eval.max_steps (step calls per episode).
MIN_EPISODES = 20
MIN_STEPS = 100


class Check(NamedTuple):
    """One gate part of one agent (name: one of ``PARTS``)."""

    name: str
    model: str
    passed: bool
    text: str  # the numbers behind it


def too_few(episodes: int, max_steps: int) -> str | None:
    """Why the gate cannot judge ``episodes`` episodes of at most ``max_steps`` steps per
    training seed (None when it can): "too few episodes for the gate (...)"."""
    short = []
    if episodes < MIN_EPISODES:
        short.append(f"eval.episodes = {episodes} < {MIN_EPISODES}")
    if max_steps < MIN_STEPS:
        short.append(f"eval.max_steps = {max_steps} < {MIN_STEPS}")
    return f"too few episodes for the gate ({', '.join(short)})" if short else None


class GateEpisodes(NamedTuple):
    """Per-episode numpy results of ``gate_episodes`` (E episodes, A actions, K snapshots)."""

    episode_return: np.ndarray  # [E] float
    length: np.ndarray  # [E] int
    survived: np.ndarray  # [E] bool: reached max_steps without a collision
    forward_clone: np.ndarray  # [E] bool: only action 0 was taken
    action_counts: np.ndarray  # [E, A] int: steps per action while the episode ran
    snapshots: np.ndarray  # [S, H, W, C]: observations of states the episodes visited


def episode_keys(seed: int, episodes: int) -> jax.Array:
    """E reset keys of the gate's clean episodes for evaluation seed ``seed``."""
    root = jax.random.fold_in(jax.random.PRNGKey(seed), GATE_SALT)
    return jax.vmap(lambda j: jax.random.fold_in(root, j))(jnp.arange(episodes))


def gate_steps(env: Any, max_steps: int) -> int:
    """The step calls a gate episode lasts at most: ``max_steps``, or the env's own episode
    limit where that is shorter (an env with an action repeat ends sooner in step calls), so
    that an episode that reaches it has survived."""
    limit = getattr(env, "max_steps", None)
    return min(max_steps, int(limit)) if isinstance(limit, int | np.integer) else max_steps


def make_gate_rollout(env: Any, apply: Callable, max_steps: int,
                      snapshot_every: int = 25) -> Callable:
    """Jitted rollout(params, keys [E], sample: bool) -> dict of per-episode arrays and
    snapshots; one compilation serves both rules (``sample`` is traced).

    apply(params, obs [E, ...]) -> (probs_mean [E, A], probs_cov [E, A, A]) (batch-norm batch:
    the E envs). sample False: greedy (argmax of the mean); True: a categorical draw from it.
    Every ``snapshot_every`` steps each live env's observation is kept for the swap test.
    """
    from bac.rl import policy

    reset = jax.vmap(make_eval_reset(env))
    step = jax.vmap(env.step)
    max_steps = gate_steps(env, max_steps)
    n_snap = max(1, -(-max_steps // snapshot_every))
    num_actions = int(env.num_actions)

    def rollout(params, keys, sample):
        split = jax.vmap(jax.random.split)(keys)
        state, obs = reset(split[:, 0])
        run_key = split[0, 1]
        e = keys.shape[0]
        snaps = jnp.zeros((n_snap, *obs.shape), obs.dtype)
        snap_ok = jnp.zeros((n_snap, e), bool)

        def body(carry, t):
            state, obs, alive, ret, length, collided, counts, snaps, snap_ok = carry
            probs, cov = apply(params, obs)
            drawn, _ = policy.select_action(jax.random.fold_in(run_key, t), probs, cov,
                                            mode="sample")
            action = jnp.where(sample, drawn, jnp.argmax(probs, -1).astype(jnp.int32))
            is_snap = (t % snapshot_every) == 0
            slot = t // snapshot_every
            snaps = jnp.where(is_snap, snaps.at[slot].set(obs), snaps)
            snap_ok = jnp.where(is_snap, snap_ok.at[slot].set(alive), snap_ok)
            state, obs, reward, done, info = step(state, action)
            live = alive.astype(jnp.float32)
            ret = ret + live * reward
            length = length + alive
            collided = collided | (alive & done & info["collision"])
            counts = counts + alive[:, None] * jax.nn.one_hot(action, num_actions,
                                                              dtype=jnp.int32)
            return (state, obs, alive & ~done, ret, length, collided, counts, snaps,
                    snap_ok), None

        zf, zi = jnp.zeros((e,), jnp.float32), jnp.zeros((e,), jnp.int32)
        init = (state, obs, jnp.ones((e,), bool), zf, zi, jnp.zeros((e,), bool),
                jnp.zeros((e, num_actions), jnp.int32), snaps, snap_ok)
        (_, _, _, ret, length, collided, counts, snaps, snap_ok), _ = jax.lax.scan(
            body, init, jnp.arange(max_steps))
        return {"episode_return": ret, "length": length, "collided": collided,
                "action_counts": counts, "snapshots": snaps, "snapshot_ok": snap_ok}

    return jax.jit(rollout)


def gate_episodes(env: Any, apply: Callable, params: Any, *, episodes: int, max_steps: int,
                  rule: str = "greedy", seed: int = 0,
                  rollout: Callable | None = None) -> GateEpisodes:
    """Play ``episodes`` clean episodes (first episode of each env) under ``rule``.
    rollout: a ``make_gate_rollout`` of the same env/apply/max_steps to reuse its compile."""
    if rule not in RULES:
        raise ValueError(f"rule: must be one of {RULES}, got {rule!r}")
    rollout = rollout or make_gate_rollout(env, apply, max_steps)
    out = jax.device_get(rollout(params, episode_keys(seed, episodes),
                                 jnp.bool_(rule == "sample")))
    counts = np.asarray(out["action_counts"])
    length = np.asarray(out["length"])
    snaps = np.asarray(out["snapshots"])[np.asarray(out["snapshot_ok"])]
    return GateEpisodes(
        episode_return=np.asarray(out["episode_return"], np.float64), length=length,
        survived=(~np.asarray(out["collided"])) & (length >= gate_steps(env, max_steps)),
        forward_clone=counts[:, 0] == length, action_counts=counts, snapshots=snaps)


def swap_permutation(n: int, seed: int = 0) -> np.ndarray:
    """A permutation of range(n) with no fixed point (n >= 2): a shuffled cycle, so every state
    gets another state's image."""
    order = np.random.default_rng(seed).permutation(n)
    perm = np.empty(n, np.int64)
    perm[order] = np.roll(order, 1)
    return perm


def image_swap_change(greedy: Callable, params: Any, snapshots: np.ndarray,
                      seed: int = 0) -> float:
    """Fraction of states whose greedy action changes when their image is swapped for
    another state's (``swap_permutation``). greedy(params, obs [S, ...]) -> actions [S].
    NaN with fewer than 2 states."""
    n = len(snapshots)
    if n < 2:
        return float("nan")
    obs = jnp.asarray(snapshots)
    own = np.asarray(greedy(params, obs))
    swapped = np.asarray(greedy(params, obs[swap_permutation(n, seed)]))
    return float(np.mean(own != swapped))


def gate_row(eps: GateEpisodes, swap_change: float) -> dict:
    """One seed's gate columns from its clean episodes."""
    share = eps.action_counts.sum(0) / max(1, int(eps.action_counts.sum()))
    return {"reward": float(np.mean(eps.episode_return)),
            "survival": float(np.mean(eps.survived)),
            "forward_clone_rate": float(np.mean(eps.forward_clone)),
            "image_swap_change": swap_change,
            "max_action_share": float(np.max(share)),
            **{f"action_share_{i}": float(s) for i, s in enumerate(share)}}


def passes(row: dict, thresholds: dict | None = None) -> dict:
    """The per-seed gate parts (2-4) as booleans, and the threshold values used."""
    th = {**GATE_DEFAULTS, **(thresholds or {})}
    return {"uses_eyes": row["image_swap_change"] >= th["min_swap_change"],
            "not_forward_clone": row["forward_clone_rate"] <= th["max_forward_clone"],
            "not_collapsed": row["max_action_share"] <= th["max_action_share"]}


def beats_fixed(rewards: np.ndarray, best_fixed: float, alpha: float = 0.05) -> dict:
    """Gate part 1 over training seeds: one-sided one-sample t-test of the seeds' clean
    rewards against the best fixed action's (a number, the same spawns for every seed)."""
    r = np.asarray(rewards, np.float64) - best_fixed
    p = stats.one_sided_p(r)
    return {"mean_minus_fixed": float(np.mean(r)), "p": p, "beats": bool(p < alpha)}


def seed_rows(env: Any, model: Any, seed_params: list, clean: list, *, episodes: int,
              max_steps: int) -> list[dict]:
    """The gate's per-training-seed rows of one evaluated model.

    clean: that model's clean sweep results (``LevelResult``, gaussian σ = 0), one per training
    seed in order: reward, survival, forward_clone_rate and action shares come from them (the
    same episodes as every other number of the sweep). The gate's own clean episodes give
    image_swap_change (greedy, states visited every 25 steps) and the sampled rule's reward and
    survival, so both action rules are reported side by side.
    """
    rollout = make_gate_rollout(env, model.apply, max_steps)

    def greedy_fn(params, obs):
        return jnp.argmax(model.apply(params, obs)[0], axis=-1)

    greedy = jax.jit(greedy_fn)
    rows = []
    for i, (params, res) in enumerate(zip(seed_params, clean, strict=True)):
        counts = res.action_counts
        share = counts.sum(0) / max(1, int(counts.sum()))
        greedy_eps = gate_episodes(env, model.apply, params, episodes=episodes,
                                   max_steps=max_steps, rule="greedy", rollout=rollout)
        sampled = gate_episodes(env, model.apply, params, episodes=episodes,
                                max_steps=max_steps, rule="sample", rollout=rollout)
        rows.append({
            "model": model.name, "train_seed": i,
            "reward": float(np.mean(res.episode_return)),
            "survival": float(np.mean(~res.collided)),
            "forward_clone_rate": float(np.mean(counts[:, 0] == res.length)),
            "image_swap_change": image_swap_change(greedy, params, greedy_eps.snapshots, seed=i),
            "max_action_share": float(np.max(share)),
            **{f"action_share_{a}": float(x) for a, x in enumerate(share)},
            "sampled_reward": float(np.mean(sampled.episode_return)),
            "sampled_survival": float(np.mean(sampled.survived)),
            "swap_states": int(len(greedy_eps.snapshots)),
        })
    return rows


def gate_thresholds(settings) -> dict:
    """The gate's thresholds from the eval settings (eval.gate_* keys)."""
    return {"min_swap_change": settings.gate_min_swap_change,
            "max_forward_clone": settings.gate_max_forward_clone,
            "max_action_share": settings.gate_max_action_share,
            "min_seed_share": settings.gate_min_seed_share}


def gate_checks(gate_rows: Sequence[dict], thresholds: dict,
                models: Sequence[str] = ("bayes", "det")) -> list[Check]:
    """Gate parts 2-4 per model, from its per-seed rows (``seed_rows``): a part passes when at
    least ``min_seed_share`` of the training seeds meet it; the text gives every seed's value
    and names the seeds that fail. thresholds: min_swap_change, max_forward_clone,
    max_action_share, min_seed_share."""
    tests = ((PARTS[1], "image_swap_change",
              lambda v: v >= thresholds["min_swap_change"], "≥", "min_swap_change"),
             (PARTS[2], "forward_clone_rate",
              lambda v: v <= thresholds["max_forward_clone"], "≤", "max_forward_clone"),
             (PARTS[3], "max_action_share",
              lambda v: v <= thresholds["max_action_share"], "≤", "max_action_share"))
    checks = []
    for m in models:
        rows = [r for r in gate_rows if r["model"] == m]
        if not rows:
            continue
        for name, col, ok, sym, key in tests:
            good = [bool(ok(r[col])) for r in rows]
            need = math.ceil(thresholds["min_seed_share"] * len(rows) - 1e-9)
            failing = [f"seed {r['train_seed']}" for r, g in zip(rows, good, strict=True)
                       if not g]
            values = ", ".join(f"{r[col]:.2f}" for r in rows)
            text = (f"{col} per seed {values} (need {sym} {thresholds[key]:g} on {need} of "
                    f"{len(rows)} seeds)" + (f"; failing: {', '.join(failing)}"
                                             if failing else ""))
            checks.append(Check(name, m, sum(good) >= need, text))
    return checks


def part_lines(checks: Sequence[Check]) -> list[str]:
    """One markdown line per gate part, in ``PARTS`` order: its number, name, what it tests and
    each agent's outcome with the numbers behind it (parts no check covers are left out)."""
    lines = []
    for i, name in enumerate(PARTS, 1):
        mine = [c for c in checks if c.name == name]
        if mine:
            lines.append(f"{i}. **{name}**: {PART_TITLES[name]}. " + "; ".join(
                f"{c.model} {'passes' if c.passed else 'FAILS'} ({c.text})" for c in mine) + ".")
    return lines


def failing(checks: Sequence[Check]) -> list[str]:
    """"model: part" of every failed check, in ``PARTS`` order."""
    order = {n: i for i, n in enumerate(PARTS)}
    return [f"{c.model}: {c.name}" for c in sorted(checks, key=lambda c: order.get(c.name, 99))
            if not c.passed]
