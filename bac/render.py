"""One evaluation episode of a trained agent as a video (the drawing behind
`python -m bac render RUN --out video.mp4`, ``bac.commands.render``).

The agent of RUN (its latest checkpoint) drives one episode in the env it was trained on, from
an evaluation start (bac.eval.sweep.make_eval_reset, seeded by --seed). Without --seed the
episode is a representative one: of the starts of seeds 0..4 (``CANDIDATE_SEEDS``), the one
whose return is the median (a single start is often an 11-step crash or a best case). The
command names the seed, the rule and the checkpoint it used, and the episode's return.
``--action greedy`` (the default) acts as the evaluation does (argmax of the mean
probabilities, the paper's rule, eval.uncertainty_override = false); ``--action sample`` draws
from them, as training does. Every step is drawn by MuJoCo's renderer (headless through
EGL/OSMesa): ``--camera topdown`` frames the whole world from above, with an arrow on the robot
for its heading; ``chase`` follows it (envs.Env.render). The depth image the policy saw is
inset in the top-right corner (colour-mapped: violet = 0 m, yellow = max_depth). Written with
imageio (the optional extra 'render': imageio, imageio-ffmpeg) in one of ``FORMATS``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ACTION_RULES = ("greedy", "sample")
# --seed omitted: the start of these seeds whose return is the median
CANDIDATE_SEEDS = tuple(range(5))
# what imageio writes here: ffmpeg for the videos, pillow for .gif
VIDEO_FORMATS = (".mp4", ".mkv", ".avi", ".mov", ".webm")
FORMATS = (*VIDEO_FORMATS, ".gif")
RULE_TEXT = {"greedy": "greedy (argmax of the mean probabilities, as eval-noise)",
             "sample": "sample (a draw from the mean probabilities, as in training)"}

def inset_depth(frame: np.ndarray, obs: np.ndarray, scale: int | None = None,
                border: int = 2) -> np.ndarray:
    """frame [H, W, 3] uint8 with the depth observation obs [h, w(, 1)] in [0, 1] pasted in
    the top-right corner, colour-mapped (bac.io.mcap_log.colormap), upscaled by an integer factor
    (default: to about a third of the frame's height), inside a white border."""
    from bac.io.mcap_log import colormap

    depth = np.asarray(obs, np.float32).reshape(np.shape(obs)[:2])
    h, w = depth.shape
    scale = scale or max(1, frame.shape[0] // (3 * h))
    img = np.repeat(np.repeat(colormap(depth), scale, 0), scale, 1)
    out = frame.copy()
    ih, iw = img.shape[:2]
    if ih + 2 * border > out.shape[0] or iw + 2 * border > out.shape[1]:
        return out
    x0 = out.shape[1] - iw - border
    out[0:ih + 2 * border, x0 - border:out.shape[1]] = 255
    out[border:border + ih, x0:x0 + iw] = img
    return out


def make_player(agent, env, action: str = "greedy"):
    """play(seed, max_steps, on_step=None) -> (episode return, steps, collided): one episode
    from the evaluation start of ``seed``, actions chosen by ``action``: "greedy" (argmax of
    the mean probabilities, no uncertainty override: the evaluation's default rule) or
    "sample" (a draw from them). ``on_step(state, obs)`` sees every state before its action.
    The jitted functions are made once, so every episode reuses their compiles, and an episode
    played twice is the same episode."""
    import jax

    from bac.eval.settings import EVAL_SALT
    from bac.eval.sweep import make_eval_reset

    @jax.jit
    def act(key, obs):
        return agent.act(key, obs[None], mode=action, uncertainty_override=False)[0][0]

    step, reset = jax.jit(env.step), jax.jit(make_eval_reset(env))

    def play(seed: int, max_steps: int, on_step=None):
        key = jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_SALT)
        k_reset, key = jax.random.split(key)
        state, obs = reset(k_reset)
        ret, steps, collided = 0.0, 0, False
        for steps in range(1, max_steps + 1):  # noqa: B007 - steps is the episode's length
            if on_step is not None:
                on_step(state, obs)
            key, k_act = jax.random.split(key)
            state, obs, reward, done, info = step(state, act(k_act, obs))
            ret += float(reward)
            if bool(done):
                collided = bool(info["collision"])
                break
        return ret, steps, collided

    return play


def representative_seed(play, max_steps: int, seeds=CANDIDATE_SEEDS) -> tuple[int, dict]:
    """(the seed whose episode return is the median of ``seeds``' (the lower median for an
    even count), {seed: return})."""
    returns = {s: play(s, max_steps)[0] for s in seeds}
    order = sorted(returns, key=lambda s: (returns[s], s))
    return order[(len(order) - 1) // 2], returns


def world_view(env) -> dict:
    """The top-down camera's frame of the whole world: its centre and extent in metres."""
    x0, x1, y0, y1 = (float(v) for v in env.world_extent)
    return {"centre": ((x0 + x1) / 2, (y0 + y1) / 2), "extent": (x1 - x0, y1 - y0)}


def topdown_frame(env, state, width: int, height: int, reserve_right: int = 0,
                  margin: float = 0.3) -> np.ndarray:
    """RGB frame [height, width, 3] uint8 of ``state`` seen from straight above, framed so the
    world (env.world_extent plus ``margin`` m, at the walls' 1 m height) fills the frame left of
    ``reserve_right`` pixels (kept for the depth inset), with an arrow from the robot along its
    heading. +x is to the right, +y up."""
    import mujoco

    from envs.render import _renderer

    d = env.to_mujoco(state)
    renderer = _renderer(env, width, height)
    view = world_view(env)
    usable = max(16, width - reserve_right)
    f = (height / 2) / np.tan(np.radians(float(env.mj_model.vis.global_.fovy)) / 2)
    ex, ey = (e + 2 * margin for e in view["extent"])
    wall_h = 1.0
    dist = f * max(ex / usable, ey / height) + wall_h
    ppm = f / dist  # pixels per metre on the floor
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cx, cy = view["centre"]
    cam.lookat[:] = (cx + (width - usable) / 2 / ppm, cy, 0.0)
    cam.distance, cam.elevation, cam.azimuth = dist, -90.0, 90.0
    renderer.update_scene(d, camera=cam)
    x, y, yaw = (float(v) for v in d.qpos[:3])
    scene = renderer.scene
    if scene.ngeom < scene.maxgeom:  # the heading: an arrow from the robot's centre
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3),
                            np.eye(3).ravel(), np.array([1.0, 0.35, 0.1, 1.0], np.float32))
        z = 0.45  # above the chassis
        length = max(0.6, 0.08 * max(view["extent"]))  # about 1/12 of the frame
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_ARROW, 0.15 * length,
                             np.array([x, y, z]),
                             np.array([x + length * np.cos(yaw), y + length * np.sin(yaw), z]))
        scene.ngeom += 1
    return renderer.render().copy()


def episode_frames(play, env, camera: str, max_steps: int, seed: int, size):
    """(frames [T, H, W, 3] uint8, episode return, steps, collided) of ``play``'s episode of
    ``seed`` (``make_player``), each step drawn by ``camera`` with the depth inset."""
    width, height = size
    inset_w = 32 * max(1, height // (3 * 32)) + 8
    frames = []

    def draw(state, obs):
        if camera == "topdown":
            img = topdown_frame(env, state, width, height, reserve_right=inset_w)
        else:
            img = env.render(state, width, height, camera=camera)
        frames.append(inset_depth(img, np.asarray(obs)))

    ret, steps, collided = play(seed, max_steps, draw)
    return np.stack(frames), ret, steps, collided


def write_video(path: Path, frames: np.ndarray, fps: float) -> None:
    """frames [T, H, W, 3] uint8 to path with imageio (ffmpeg for video formats)."""
    import warnings

    import imageio.v2 as imageio

    # ffmpeg runs as a subprocess; JAX's fork warning is about forked Python, not exec'd ffmpeg
    warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
    with imageio.get_writer(path, fps=fps, macro_block_size=1) if path.suffix in (
            ".mp4", ".mkv", ".avi", ".mov", ".webm") else imageio.get_writer(
            path, duration=1.0 / fps) as w:
        for f in frames:
            w.append_data(f)
