"""What the actor sees in training besides the clean image: MC-dropout masks (``agent.dropout``)
and noise augmentation (``agent.train_noise_sigma_max``). Both are off by default, and then
nothing here runs: the rollout and the update are plain A2C's, bit for bit.

MC-dropout (``agent.dropout`` = p > 0, the actor built with rate p at its layout's dropout
positions): inverted dropout (``bac.core.gaussian.dropout``: a unit is kept with probability
1 - p and scaled by 1 / (1 - p), so its mean is unchanged) in the rollout AND in the update.
The convention: each rollout step draws ONE set of masks from its own key (``mask_key`` of the
step's key), the action is drawn from that thinned network's probabilities, and the update
applies the actor to the same step's N observations with the same key, hence the same masks.
The loss therefore scores, and differentiates, exactly the distribution each action was drawn
from (a fresh mask in the update would score another network's probability of the action).
Masks depend only on (key, batch shape), and the update applies the actor per rollout step as
the rollout did (``bac.rl.a2c.actor_moments``). Evaluation applies no masks (the trained
network at its mean), except the benchmark's ``mc-dropout`` method (K fixed masks).

Noise augmentation (``agent.train_noise_sigma_max`` = s > 0 metres): every env's episode gets
its own sigma ~ U[0, s], drawn at init and again at every episode start (the step after a
``done``: the env has auto-reset), carried between updates in ``TrainState.stats["noise_sigma"]``
[N]. At every step the actor sees the clean image with N(0, sigma^2) metres added to the raw
depth, then the env's normalisation depth / max_depth, unclipped (``perturb.gaussian_metres``:
eval's noise_space = "metres"). The critic keeps the clean image (its values and bootstraps are
the true state's); the noisy image is stored (``ActorInput.obs``) and the update scores it.

Keys: every draw here comes from the rollout step's key by ``fold_in`` with a salt of its own
(the step key itself still draws the action), so neither option moves another stream.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from bac.base import draws
from bac.base.errors import UserError
from bac.rl import perturb

DROPOUT_SALT = 0xD0
NOISE_SALT = 0xA1
SIGMA_SALT = 0x51
INIT_SALT = 0x1A


class ActorInput(NamedTuple):
    """What the actor ran on at one rollout step (stacked by the scan to [T, ...])."""

    obs: jax.Array  # [N, H, W, C] the image the actor saw (noisy when augmented)
    key: jax.Array | None  # the step's dropout key (None: no dropout)
    sigma: jax.Array | None  # [N] metres, this step's noise std (None: no augmentation)
    next_sigma: jax.Array | None  # [N] the std after the step (redrawn where an episode ended)


def dropout_on(cfg) -> bool:
    return cfg.agent.dropout > 0


def noise_on(cfg) -> bool:
    return cfg.agent.train_noise_sigma_max > 0


def check(cfg, env) -> None:
    """The options' needs of the env: noise in metres needs its ``max_depth``."""
    if noise_on(cfg) and getattr(env, "max_depth", None) is None:
        raise UserError("agent.train_noise_sigma_max: the env has no max_depth (its images "
                        "are not depth in metres); set it to 0")


def mask_key(step_key):
    """The dropout key of a rollout step (the same in the rollout and in the update)."""
    return jax.random.fold_in(step_key, DROPOUT_SALT)


def draw_sigma(key, n: int, sigma_max: float):
    """[n] noise stds, uniform on [0, sigma_max] metres."""
    return draws.uniform(key, (n,), jnp.float32, 0.0, sigma_max)


def init_stats(cfg, key, stats: dict) -> dict:
    """``stats`` with the first episodes' sigmas (``noise_sigma`` [N]) when augmenting."""
    if not noise_on(cfg):
        return stats
    sigma = draw_sigma(jax.random.fold_in(key, INIT_SALT), cfg.train.num_envs,
                       cfg.agent.train_noise_sigma_max)
    return {**stats, "noise_sigma": sigma}


def carried(traj) -> dict:
    """{"noise_sigma": the sigmas after a rollout [N]} to keep in the stats, or {}."""
    inp = getattr(traj, "actor_in", None)
    if inp is None or inp.next_sigma is None:
        return {}
    return {"noise_sigma": inp.next_sigma[-1]}


def make_step_input(cfg, env):
    """None when both options are off, else ``(before, after)``:

    before(step_key, obs [N, ...], sigma [N] | None) -> ActorInput (next_sigma unset);
    after(step_key, inp, done [N]) -> (inp with next_sigma, sigma for the next step).
    """
    if not (dropout_on(cfg) or noise_on(cfg)):
        return None
    check(cfg, env)
    s_max = cfg.agent.train_noise_sigma_max
    max_depth = float(getattr(env, "max_depth", 0.0) or 0.0)

    def before(step_key, obs, sigma):
        key = mask_key(step_key) if dropout_on(cfg) else None
        if not noise_on(cfg):
            return ActorInput(obs, key, None, None)
        if sigma is None:
            raise ValueError("noise_sigma: the rollout needs the envs' sigmas when augmenting")
        noisy, _ = perturb.gaussian_metres(jax.random.fold_in(step_key, NOISE_SALT), obs,
                                           sigma, max_depth)
        return ActorInput(noisy, key, sigma, None)

    def after(step_key, inp, done):
        if inp.sigma is None:
            return inp, None
        fresh = draw_sigma(jax.random.fold_in(step_key, SIGMA_SALT), done.shape[0], s_max)
        sigma = jnp.where(done, fresh, inp.sigma)
        return inp._replace(next_sigma=sigma), sigma

    return before, after


def apply(actor, params, inp: ActorInput):
    """The actor on one step's ActorInput: masked (train=True) when it carries a key."""
    if inp.key is None:
        return actor.apply(params, inp.obs)
    return actor.apply(params, inp.obs, key=inp.key, train=True)


def moments(actor, params, inp: ActorInput) -> tuple[Any, Any]:
    """The actor per rollout step of a stacked ActorInput [T, ...] (each step's masks)."""
    return jax.vmap(lambda o, k: apply(actor, params, ActorInput(o, k, None, None)))(
        inp.obs, inp.key)
