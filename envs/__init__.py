"""envs: MJX differential-drive robot environments with depth vision (knows nothing of bac).

``envs.make(name, **overrides)`` builds "circuit2", "empty" or "maze"; see ``envs.env``.
"""

import os as _os
import sys as _sys

# Env.render() draws headless: MuJoCo picks its OpenGL backend from MUJOCO_GL when it is first
# imported, so choose EGL here (before envs.env imports mujoco) unless the user chose one or a
# display exists.
if _sys.platform.startswith("linux") and not _os.environ.get("DISPLAY") \
        and "mujoco" not in _sys.modules:
    _os.environ.setdefault("MUJOCO_GL", "egl")

# Must run before any module imports mujoco.mjx (it prints notices on first import).
import envs._quiet_mjx  # noqa: F401, I001
from envs.config import ACTION_PRESETS, EnvConfig, resolve_config
from envs.contract import EnvContract, SensorGeometry, StepInfo, check
from envs.env import ACTION_NAMES, Box, Discrete, Env, EnvState, make

__all__ = ["ACTION_NAMES", "ACTION_PRESETS", "Box", "Discrete", "Env", "EnvConfig", "EnvContract",
           "EnvState", "SensorGeometry", "StepInfo", "check", "make", "resolve_config"]
