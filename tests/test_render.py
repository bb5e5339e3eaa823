"""env.render (MuJoCo's renderer, headless) and `python -m bac render` on CPU with a short
episode. Skips with the renderer's own one-line reason when no headless GL library works."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from _eval_run import make_run
from _subproc import clean_env

import envs

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env_and_state():
    env = envs.make("empty", lidar_beams=16, mapping=False)
    state, _ = env.reset(jax.random.key(0), pose=np.array([0.5, -0.5, 0.3], np.float32))
    return env, state


def _render(env, state, **kw):
    try:
        return env.render(state, **kw)
    except RuntimeError as e:  # no headless GL here: the one-line reason
        assert len(str(e).splitlines()) == 1 and "MUJOCO_GL" in str(e)
        pytest.skip(str(e))


def test_topdown_frame_shows_the_robot(env_and_state):
    env, state = env_and_state
    img = _render(env, state, width=160, height=120, camera="topdown", distance=3.0)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    # the top-down view is centred on the robot: its dark chassis (rgba 0.15) at the centre,
    # the lighter floor (0.55) near the corners
    centre = img[55:65, 75:85].mean()
    corners = np.mean([img[:10, :10].mean(), img[-10:, -10:].mean()])
    assert centre < 80 < corners, (centre, corners)


def test_chase_and_depth_cameras_and_bad_input(env_and_state):
    env, state = env_and_state
    for cam in ("chase", "depth"):
        img = _render(env, state, width=64, height=48, camera=cam)
        assert img.shape == (48, 64, 3) and len(np.unique(img.reshape(-1, 3), axis=0)) > 1
    with pytest.raises(ValueError, match="camera"):
        env.render(state, camera="side")
    with pytest.raises(ValueError, match="width"):
        env.render(state, width=0)


def test_topdown_frames_the_world_and_draws_the_heading(env_and_state):
    from bac.render import topdown_frame

    env, _ = env_and_state
    centroids = []
    for yaw in (0.0, np.pi / 2):
        state, _ = env.reset(jax.random.key(0), pose=np.array([0.5, -0.5, yaw], np.float32))
        try:
            img = topdown_frame(env, state, 320, 240, reserve_right=80)
        except RuntimeError as e:
            pytest.skip(str(e))
        orange = (img[..., 0] > 180) & (img[..., 1] < 150) & (img[..., 2] < 100)
        assert orange.sum() > 20
        centroids.append(np.argwhere(orange).mean(0))  # (row, col)
        # the walls (dark) frame the world left of the reserved 80 columns: the room spans
        # nearly the full height and the left 240 columns, and nothing dark lies to its right
        dark = np.argwhere(img.mean(-1) < 60)
        assert dark[:, 0].min() < 24 and dark[:, 0].max() > 216
        assert dark[:, 1].min() < 40 and 200 < dark[:, 1].max() < 244
    # yaw 0 points right (+x), yaw 90 degrees points up (+y): the arrow moves with it
    (r0, c0), (r1, c1) = centroids
    assert c0 > c1 and r1 < r0


def test_representative_seed_is_the_median_return():
    from bac.render import representative_seed

    returns = {0: -57.5, 1: 431.7, 2: -30.2, 3: 453.3, 4: 439.8}
    seed, got = representative_seed(lambda s, n: (returns[s], n, False), 10)
    assert seed == 1 and got == returns
    seed, _ = representative_seed(lambda s, n: (float(s), n, False), 10, seeds=(0, 1, 2, 3))
    assert seed == 1  # the lower median of an even count


@pytest.mark.parametrize("out, fragment", [("video.xyz", "cannot write a '.xyz' video"),
                                           ("video", "cannot write a 'suffix-less' video")])
def test_an_unwritable_extension_is_one_line(tmp_path, capsys, out, fragment):
    from bac import cli

    code = cli.main(["render", str(tmp_path), "--out", str(tmp_path / out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and fragment in err[0] and ".mp4" in err[0], err
    assert not (tmp_path / out).exists()


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "bac", "render", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600,
                          env=clean_env())


@pytest.mark.slow
def test_cli_writes_a_video_of_one_episode(tmp_path):
    pytest.importorskip("imageio", reason="the 'render' extra is not installed")
    ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="the 'render' extra is not installed")
    run = make_run(tmp_path / "runs", "bayes")
    out = tmp_path / "episode.mp4"
    proc = _cli(str(run), "--out", str(out), "--max-steps", "6", "--size", "160", "128")
    if proc.returncode == 2 and "MUJOCO_GL" in proc.stderr:
        pytest.skip(proc.stderr.strip())
    assert proc.returncode == 0, proc.stderr[-2000:]
    # it says which rule (the evaluation's greedy one by default) and which checkpoint it used
    assert "actions: greedy" in proc.stderr and "checkpoint at update 0" in proc.stderr
    # without --seed: the median-return start of seeds 0-4, named with its return
    assert "the median return of seeds 0-4" in proc.stderr
    assert re.search(r"wrote .*episode\.mp4: seed [0-4], return -?[0-9.]+, [0-9]+ steps",
                     proc.stderr), proc.stderr
    reader = ffmpeg.read_frames(str(out))  # decoded by ffmpeg itself
    meta = next(reader)
    frames = [np.frombuffer(f, np.uint8).reshape(128, 160, 3) for f in reader]
    assert meta["size"] == (160, 128) and 1 <= len(frames) <= 6
    # the depth inset (top-right, viridis) differs from the scene's greys
    inset = frames[0][2:30, -30:-2].astype(float)
    assert np.ptp(inset[..., 2] - inset[..., 1]) > 20  # coloured, not grey
    # an existing --out is refused, not overwritten
    before = out.read_bytes()
    proc = _cli(str(run), "--out", str(out), "--max-steps", "2")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "exists" in proc.stderr and out.read_bytes() == before
