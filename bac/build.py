"""Build what a config names: the env (``envs.make``) and the actor and critic networks.

The one place a ``Config`` becomes objects; the trainer (``bac.runner``), the evaluator and
``bac.load`` all build through here, so the same config always gives the same parts. Config
errors surface as one-line ``UserError``s naming the section.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

from bac.base import config as config_mod
from bac.base.config import Config
from bac.base.errors import UserError
from bac.rl import networks
from bac.rl.critic import make_critic

if TYPE_CHECKING:  # the annotation only: importing envs starts MuJoCo
    from envs.contract import EnvContract


class Components(NamedTuple):
    """The parts of a run: env (``envs.contract.EnvContract``), actor and critic networks."""

    env: EnvContract
    actor: Any
    critic: Any


def _env_error(e: Exception) -> UserError:
    msg = str(e).splitlines()[0] if str(e) else type(e).__name__
    return UserError(msg if msg.startswith("env") else f"env: {msg}")


def check_env(cfg: Config) -> None:
    """Validate the ``[env]`` section without building the env (cheap; UserError if bad)."""
    import envs

    try:
        envs.resolve_config(cfg.env.name, **config_mod.env_overrides(cfg))
    except (TypeError, ValueError) as e:
        raise _env_error(e) from None


def build_env(cfg: Config) -> EnvContract:
    """The environment a config names (``envs.make(name, **overrides)``)."""
    import envs

    try:
        return envs.make(cfg.env.name, **config_mod.env_overrides(cfg))
    except (TypeError, ValueError) as e:
        raise _env_error(e) from None


def build_networks(cfg: Config):
    """(actor, critic) networks for ``cfg.agent``."""
    a = cfg.agent
    speed = {"compute_dtype": a.compute_dtype, "fuse": a.conv_fusion,  # bound here, once
             "conv_impl": a.conv_impl}
    opts = {"batch_norm": a.actor_batch_norm, "mean_std": a.actor_init_std,
            "rho_init": a.actor_rho_init, "softmax": a.softmax_moments,
            "input_noise_var": a.input_noise_var, **speed}
    if a.actor_channels:
        opts["channels"] = a.actor_channels
    if a.dropout > 0:  # MC-dropout training (bac.rl.augment); off: the layout as it is
        opts["dropout"] = a.dropout
    try:
        actor = networks.make_actor(kind=a.kind, layout=a.actor_layout, **opts)
        critic_opts = {"channels": a.critic_channels or None, **speed}
        if a.critic_hidden:
            critic_opts["hidden"] = tuple(a.critic_hidden)
        critic = make_critic(kind=a.critic_kind, **critic_opts)
    except (TypeError, ValueError) as e:
        raise UserError(f"agent: {str(e).splitlines()[0]}") from None
    return actor, critic


def build(cfg: Config) -> Components:
    """env, actor and critic of ``cfg`` (an env the training options cannot use: UserError)."""
    from bac.rl import augment

    env = build_env(cfg)
    augment.check(cfg, env)
    return Components(env, *build_networks(cfg))
