"""envs: MJX differential-drive robot environments with depth vision (knows nothing of bac).

``envs.make(name, **overrides)`` builds "circuit2", "empty" or "maze"; see ``envs.env``.
"""

from envs.env import ACTION_PRESETS, Env, EnvConfig, EnvState, make, resolve_config

__all__ = ["ACTION_PRESETS", "Env", "EnvConfig", "EnvState", "make", "resolve_config"]
