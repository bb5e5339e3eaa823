"""bac: Bayesian Actor-Critic for robust active SLAM, in pure JAX."""

from bac.base import xla_flags as _xla_flags

_xla_flags.apply()  # before any JAX computation: XLA reads XLA_FLAGS when its backend starts

__version__ = "0.1.0"


def load(run_dir, step=None, *, quiet=False):
    """Load a trained agent from a run directory: ``bac.load(d).act(key, obs)``.

    Returns a ``bac.agent.Agent`` (see there); raises ``bac.base.errors.UserError`` on a bad dir.
    """
    from bac.agent import load as _load

    return _load(run_dir, step, quiet=quiet)


def train(config=None, out_dir=None, *, resume=False, quiet=True, overrides=()):
    """Train from a Config, a TOML path, or None (defaults); returns the run directory.

    ``resume=True`` continues ``out_dir`` (config None: its own config.toml; ``overrides`` may
    then set only train.total_env_steps and log.*). Raises ``bac.stopping.Stopped`` when SIGINT
    or SIGTERM ended the run early (its checkpoint is saved).
    """
    from bac.base import config as _config
    from bac.io.rundir import resume_config
    from bac.runner import train as _train

    if resume and config is None and out_dir is not None:
        from pathlib import Path

        return _train(resume_config(Path(out_dir), list(overrides)), out_dir, resume=True,
                      quiet=quiet)
    if config is None or not isinstance(config, _config.Config):
        config = _config.load(config, list(overrides))
    return _train(config, out_dir, resume=resume, quiet=quiet)
