"""`python -m bac render RUN --out video.mp4`: one evaluation episode of a trained agent as a video.

The agent of RUN (its latest checkpoint) drives one episode in the env it was trained on, from
an evaluation start (bac.eval.sweep.make_eval_reset, seeded by --seed). ``--action greedy``
(the default) acts as the evaluation does (argmax of the mean probabilities, the paper's rule,
eval.uncertainty_override = false); ``--action sample`` draws from them, as training does.
The command says which rule and which checkpoint it used. Every step is drawn by
MuJoCo's renderer (envs.Env.render: top-down or chase camera, headless through EGL/OSMesa) with
the depth image the policy saw inset in the top-right corner (colour-mapped: violet = 0 m,
yellow = max_depth), and written with imageio's ffmpeg plugin (the optional extra 'render':
imageio, imageio-ffmpeg).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ACTION_RULES = ("greedy", "sample")
RULE_TEXT = {"greedy": "greedy (argmax of the mean probabilities, as eval-noise)",
             "sample": "sample (a draw from the mean probabilities, as in training)"}

EPILOG = """\
examples:
  python -m bac render runs/bayes --out bayes.mp4
  python -m bac render runs/bayes --out chase.mp4 --camera chase --max-steps 300 --seed 3
  python -m bac render runs/bayes --out sampled.mp4 --action sample   # training's rule

--action greedy (default) is the evaluation's rule: the argmax of the mean action
probabilities; --action sample draws from them, as training does.

Needs the 'render' extra (pip install -e '.[render]') and a headless OpenGL library (libEGL, or
libOSMesa with MUJOCO_GL=osmesa).
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `render` on the CLI's subparsers; dispatches to run(args)."""
    p = subparsers.add_parser(
        "render", help="render one evaluation episode of a trained agent to a video",
        description="Run one evaluation episode of the agent in RUN and write it as a video "
                    "(top-down or chase camera, the depth image inset).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", metavar="RUN", help="run directory (with checkpoints/)")
    p.add_argument("--out", metavar="FILE", required=True,
                   help="video file to write (.mp4, .gif, ...); must not exist")
    p.add_argument("--camera", choices=("topdown", "chase"), default="topdown",
                   help="view (default topdown)")
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="stop after N steps (default: the env's max_steps)")
    p.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    p.add_argument("--action", choices=ACTION_RULES, default="greedy",
                   help="how actions are chosen: greedy = argmax of the mean probabilities, as "
                        "eval-noise does (default); sample = a draw from them, as in training")
    p.add_argument("--size", type=int, nargs=2, default=(480, 368), metavar=("W", "H"),
                   help="frame size in pixels (default 480 368; multiples of 16 suit mp4)")
    p.add_argument("--quiet", action="store_true", help="no summary line")
    p.set_defaults(func=run)
    return p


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


def episode_frames(agent, env, camera: str, max_steps: int, seed: int, size,
                   action: str = "greedy"):
    """(frames [T, H, W, 3] uint8, episode return, steps, collided) of one episode, actions
    chosen by ``action``: "greedy" (argmax of the mean probabilities, no uncertainty override:
    the evaluation's default rule) or "sample" (a draw from them)."""
    import jax

    from bac.eval.settings import EVAL_SALT
    from bac.eval.sweep import make_eval_reset

    @jax.jit
    def act(key, obs):
        return agent.act(key, obs[None], mode=action, uncertainty_override=False)[0][0]

    step = jax.jit(env.step)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_SALT)
    k_reset, key = jax.random.split(key)
    state, obs = jax.jit(make_eval_reset(env))(k_reset)
    frames, ret, collided = [], 0.0, False
    width, height = size
    for _ in range(max_steps):
        frames.append(inset_depth(env.render(state, width, height, camera=camera),
                                  np.asarray(obs)))
        key, k_act = jax.random.split(key)
        state, obs, reward, done, info = step(state, act(k_act, obs))
        ret += float(reward)
        if bool(done):
            collided = bool(info["collision"])
            break
    return np.stack(frames), ret, len(frames), collided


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


def run(args) -> int:
    """render entry point; returns the exit status (2 with a one-line error on bad input)."""
    from bac.base.errors import UserError

    try:
        out = Path(args.out)
        if out.exists():
            raise UserError(f"--out {out}: exists (choose a new file; nothing is overwritten)")
        if not out.parent.is_dir():
            raise UserError(f"--out {out}: no such directory {out.parent}")
        if args.max_steps is not None and args.max_steps < 1:
            raise UserError(f"--max-steps must be >= 1, got {args.max_steps}")
        if min(args.size) < 16 or max(args.size) > 4096:
            raise UserError(f"--size must be between 16 and 4096 pixels, got {args.size}")
        try:
            import imageio  # noqa: F401
            import imageio_ffmpeg  # noqa: F401
        except ImportError as e:
            raise UserError(f"render needs the 'render' extra (pip install -e '.[render]'): "
                            f"{e}") from None
        from bac.agent import load

        run_dir = Path(args.run)
        if not run_dir.is_dir():
            raise UserError(f"RUN {run_dir}: no such run directory")
        agent = load(run_dir, quiet=args.quiet)
        env = agent.make_env()
        if not args.quiet:
            print(f"bac render: {run_dir}, checkpoint at update {agent.step}; actions: "
                  f"{RULE_TEXT[args.action]}", file=sys.stderr)
        max_steps = args.max_steps or int(env.config.max_steps)
        try:
            frames, ret, steps, collided = episode_frames(agent, env, args.camera, max_steps,
                                                          args.seed, tuple(args.size),
                                                          args.action)
        except RuntimeError as e:  # the renderer's one-line backend error
            raise UserError(str(e)) from None
    except UserError as e:
        print(f"bac: error: {e}", file=sys.stderr)
        return 2
    tmp = out.with_name(out.stem + ".partial" + out.suffix)
    write_video(tmp, frames, fps=1.0 / float(env.control_dt))
    tmp.replace(out)
    if not args.quiet:
        end = "collision" if collided else "no collision"
        print(f"bac render: wrote {out} ({steps} steps, {len(frames)} frames at "
              f"{1.0 / env.control_dt:g} fps, return {ret:.2f}, {end})", file=sys.stderr)
    return 0
