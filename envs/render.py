"""Host-side frames of an env state from MuJoCo's renderer (``Env.render``), outside jit.

Headless: MuJoCo's OpenGL backend comes from MUJOCO_GL (``envs/__init__`` picks "egl" when it
is unset and there is no display).
"""

from __future__ import annotations

import atexit
import os

import mujoco
import numpy as np

RENDER_CAMERAS = ("topdown", "chase", "depth")
_GL_LIBRARIES = {"egl": "libEGL (Debian: apt-get install libegl1 libgl1)",
                 "osmesa": "libOSMesa (Debian: apt-get install libosmesa6)",
                 "glfw": "a display and GLFW"}


def render_backend_error(err: Exception) -> str:
    """One-line message for a renderer that cannot start: the backend and the library needed."""
    backend = os.environ.get("MUJOCO_GL", "glfw").lower()
    need = _GL_LIBRARIES.get(backend, f"the OpenGL backend {backend!r}")
    return (f"env.render(): MuJoCo's {backend!r} renderer failed ({type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else ''}); it needs {need}, or set "
            f"MUJOCO_GL to another backend (egl, osmesa)")


def frame(env, state, width: int = 320, height: int = 240, camera: str = "topdown",
          distance: float | None = None) -> np.ndarray:
    """``Env.render``: RGB frame [height, width, 3] uint8 of one (unbatched) state."""
    if camera not in RENDER_CAMERAS:
        raise ValueError(f"camera must be one of {RENDER_CAMERAS}, got {camera!r}")
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be >= 1, got {width} x {height}")
    d = env.to_mujoco(state)
    renderer = _renderer(env, width, height)
    if camera == "depth":
        renderer.update_scene(d, camera="depth")
    else:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        x, y, yaw = (float(v) for v in d.qpos[:3])
        cam.lookat[:] = (x, y, 0.2)
        if camera == "topdown":
            cam.distance, cam.elevation, cam.azimuth = distance or 12.0, -90.0, 90.0
        else:
            cam.distance, cam.elevation = distance or 3.0, -50.0
            cam.azimuth = float(np.degrees(yaw))
        renderer.update_scene(d, camera=cam)
    return renderer.render().copy()


def _renderer(env, width: int, height: int) -> mujoco.Renderer:
    """A cached mujoco.Renderer of this size (one GL context per size)."""
    cache = env.__dict__.setdefault("_renderers", {})
    if (width, height) not in cache:
        env.mj_model.vis.global_.offwidth = max(env.mj_model.vis.global_.offwidth, width)
        env.mj_model.vis.global_.offheight = max(env.mj_model.vis.global_.offheight, height)
        try:
            cache[(width, height)] = mujoco.Renderer(env.mj_model, height, width)
        except Exception as err:  # noqa: BLE001 - any GL failure: one clear line
            raise RuntimeError(render_backend_error(err)) from None
        atexit.register(cache[(width, height)].close)  # before the GL library unloads
    return cache[(width, height)]
