"""``python -m bac render RUN --out video.mp4``: one evaluation episode of a trained agent as a
video (the drawing is ``bac.render``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bac import render
from bac.commands import flags

EPILOG = """\
examples:
  python -m bac render runs/bayes --out bayes.mp4   # the median-return start of seeds 0-4
  python -m bac render runs/bayes --out chase.mp4 --camera chase --max-steps 300 --seed 3
  python -m bac render runs/bayes --out sampled.mp4 --action sample   # training's rule

Without --seed the episode is representative: of the starts of seeds 0-4, the one whose return
is the median. --action greedy (default) is the evaluation's rule: the argmax of the mean action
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
    flags.add_out(p, metavar="FILE", required=True,
                  help=f"video file to write ({', '.join(render.FORMATS)}); must not exist")
    p.add_argument("--camera", choices=("topdown", "chase"), default="topdown",
                   help="view: topdown frames the whole world, an arrow on the robot for its "
                        "heading; chase follows the robot (default topdown)")
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="stop after N steps (default: the env's max_steps)")
    p.add_argument("--seed", type=int, default=None,
                   help="episode seed (default: of seeds 0-4, the one whose return is the "
                        "median)")
    p.add_argument("--action", choices=render.ACTION_RULES, default="greedy",
                   help="how actions are chosen: greedy = argmax of the mean probabilities, as "
                        "eval-noise does (default); sample = a draw from them, as in training")
    p.add_argument("--size", type=int, nargs=2, default=(480, 368), metavar=("W", "H"),
                   help="frame size in pixels (default 480 368; multiples of 16 suit mp4)")
    flags.add_quiet(p, "no summary line")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """render entry point; returns the exit status (2 with a one-line error on bad input)."""
    from bac.base.errors import UserError

    try:
        out = Path(args.out)
        if out.exists():
            raise UserError(f"--out {out}: exists (choose a new file; nothing is overwritten)")
        if not out.parent.is_dir():
            raise UserError(f"--out {out}: no such directory {out.parent}")
        if out.suffix.lower() not in render.FORMATS:
            raise UserError(f"--out {out}: cannot write a {out.suffix or 'suffix-less'!r} "
                            f"video; name a file ending in one of {', '.join(render.FORMATS)}")
        if args.seed is not None and args.seed < 0:
            raise UserError(f"--seed must be >= 0, got {args.seed}")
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
                  f"{render.RULE_TEXT[args.action]}", file=sys.stderr)
        max_steps = args.max_steps or int(getattr(env, "max_steps", env.config.max_steps))
        try:
            play = render.make_player(agent, env, args.action)
            seed = args.seed
            if seed is None:
                seed, returns = render.representative_seed(play, max_steps)
                if not args.quiet:
                    print(f"bac render: seed {seed}, the median return of seeds "
                          f"{render.CANDIDATE_SEEDS[0]}-{render.CANDIDATE_SEEDS[-1]} ("
                          + ", ".join(f"{s}: {r:.1f}" for s, r in returns.items())
                          + "; --seed S picks another)", file=sys.stderr)
            frames, ret, steps, collided = render.episode_frames(play, env, args.camera, max_steps,
                                                          seed, tuple(args.size))
        except RuntimeError as e:  # the renderer's one-line backend error
            raise UserError(str(e).splitlines()[0] if str(e) else repr(e)) from None
        tmp = out.with_name(out.stem + ".partial" + out.suffix)
        try:
            render.write_video(tmp, frames, fps=1.0 / float(env.control_dt))
        except (OSError, ValueError, RuntimeError) as e:
            tmp.unlink(missing_ok=True)
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise UserError(f"--out {out}: could not write the video ({first})") from None
        tmp.replace(out)
    except UserError as e:
        print(f"bac: error: {e}", file=sys.stderr)
        return 2
    if not args.quiet:
        end = "collision" if collided else "no collision"
        print(f"bac render: wrote {out}: seed {seed}, return {ret:.2f}, {steps} steps, {end} "
              f"({len(frames)} frames at {1.0 / env.control_dt:g} fps)", file=sys.stderr)
    return 0
