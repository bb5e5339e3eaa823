"""What a new user meets first: bad inputs that must change nothing on disk, corrupt checkpoints,
resuming, extending and stopping runs, the first minute's messages, help and typo suggestions.

Every bad input asserts exit status 2, exactly one stderr line, and an unchanged directory tree
(file names and bytes). The runs here are a random-init checkpoint (no training) or the toy
env of test_train (compiles in seconds), so the module stays fast.
"""

from __future__ import annotations

import hashlib
import io
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _subproc import clean_env
from test_train import CoinEnv, LinearNet

from bac import build, cli, program, runner, stopping
from bac.base import config
from bac.base.errors import UserError
from bac.io import checkpoint, rundir
from bac.io.progress import QUIET_HELP, Progress

REPO = Path(__file__).resolve().parents[1]
TINY_ACTOR = ["agent.actor_channels=[2,2,2,2,2,2,2,2,2,2]", "agent.actor_batch_norm=false",
              "env.name=empty", "env.lidar_beams=8", "env.physics=kinematic"]
TOY = ["agent.kind=det", "train.num_envs=4", "agent.rollout_steps=5",
       "train.checkpoint_every_updates=5", "train.keep_checkpoints=10", "log.every_updates=5",
       "log.segment_updates=10", "log.mcap=false"]


def snapshot(root: Path) -> dict:
    """{relative path: sha256} of every file under root (and the directories, as None)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
    return out


def run_cli(argv, capsys):
    """(exit status, stderr lines) of the CLI run in-process."""
    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code
    captured = capsys.readouterr()
    return code, captured.err.strip().splitlines()


def assert_bad_input(argv, capsys, root: Path, *needles):
    before = snapshot(root)
    code, err = run_cli(argv, capsys)
    assert code == 2, (argv, code, err)
    assert len(err) == 1, (argv, err)
    for n in needles:
        assert n in err[0], (n, err[0])
    assert snapshot(root) == before, argv
    return err[0]


def make_run(root: Path, kind: str, step: int = 0, sets=()) -> Path:
    """A run directory: config.toml + a random-init actor checkpoint at ``step``."""
    cfg = config.load(None, [f"agent.kind={kind}", *TINY_ACTOR, *sets])
    d = root / kind
    d.mkdir(parents=True)
    (d / "config.toml").write_text(config.to_toml(cfg))
    actor, _ = build.build_networks(cfg)
    checkpoint.save(d / "checkpoints", step, {"actor_params": actor.init(jax.random.PRNGKey(0))},
                    {"kind": kind, "config_hash": config.config_hash(cfg)})
    return d


def truncate(path: Path, keep: int = 40) -> None:
    path.write_bytes(path.read_bytes()[:keep])


# ------------------------------------------------------------------------- corrupt checkpoints


@pytest.mark.parametrize("ext", [".npz", ".json"])
def test_corrupt_checkpoint_is_one_line(tmp_path, ext):
    tree = {"w": jnp.arange(3.0)}
    checkpoint.save(tmp_path, 1, tree, {})
    truncate(tmp_path / f"ckpt-00000001{ext}")
    with pytest.raises(checkpoint.CorruptCheckpoint, match="corrupt or truncated") as e:
        checkpoint.load(tmp_path, tree)
    assert "\n" not in str(e.value) and f"ckpt-00000001{ext}" in str(e.value)


def test_newest_intact_skips_corrupt_checkpoints(tmp_path):
    cfg = config.load(None, ["train.num_envs=2"])
    for step in (3, 6, 9):
        checkpoint.save(tmp_path / "checkpoints", step, {"w": jnp.full(2, float(step))},
                        {"step_note": step})
    truncate(tmp_path / "checkpoints" / "ckpt-00000009.npz")
    (tmp_path / "checkpoints" / "ckpt-00000006.json").write_text("{not json")
    step, arrays, metas, skipped = rundir.newest_intact(cfg, [tmp_path])
    assert step == 3 and metas[0]["step_note"] == 3
    np.testing.assert_array_equal(arrays[0]["['w']"], [3.0, 3.0])
    assert len(skipped) == 2 and "ckpt-00000009.npz" in skipped[0]
    assert "ckpt-00000006.json" in skipped[1]


def test_train_resume_with_only_corrupt_checkpoints(tmp_path, capsys):
    run = make_run(tmp_path, "det")
    truncate(run / "checkpoints" / "ckpt-00000000.npz")
    assert_bad_input(["train", "--resume", str(run)], capsys, tmp_path, "no intact checkpoint")


@pytest.mark.parametrize("ext", [".npz", ".json"])
def test_eval_noise_corrupt_checkpoint(tmp_path, capsys, ext):
    runs = tmp_path / "runs"
    bayes, det = make_run(runs, "bayes"), make_run(runs, "det")
    truncate(bayes / "checkpoints" / f"ckpt-00000000{ext}")
    assert_bad_input(["eval-noise", "--bayes", str(bayes), "--det", str(det), "--out",
                      str(tmp_path / "eval")], capsys, tmp_path, "--bayes", "corrupt")


# ------------------------------------------------------------------------- eval-noise --out


def test_eval_noise_refuses_a_non_empty_out(tmp_path, capsys):
    runs = tmp_path / "runs"
    bayes, det = make_run(runs, "bayes"), make_run(runs, "det")
    out = tmp_path / "eval"
    out.mkdir()
    (out / "results.csv").write_text("an earlier evaluation\n")
    assert_bad_input(["eval-noise", "--bayes", str(bayes), "--det", str(det), "--out", str(out)],
                     capsys, tmp_path, "--out", "not empty")


def test_eval_noise_error_leaves_no_empty_out(tmp_path, capsys):
    # No run directories: eval-noise creates --out and trains there, and the env rejects size.
    out = tmp_path / "new" / "eval"
    assert_bad_input(["eval-noise", "--out", str(out), "--set", "env.size=-1"], capsys,
                     tmp_path, "size")
    assert not (tmp_path / "new").exists()


def test_eval_record_holds_each_runs_own_config(tmp_path):
    cfg = config.load(None, ["eval.episodes=7"])
    own = {k: config.load(None, [f"agent.kind={k}", "agent.learning_rate=0.02",
                                 "train.num_envs=3"]) for k in ("bayes", "det")}
    agents = {k: SimpleNamespace(config=c, run_dir=tmp_path / k, step=40)
              for k, c in own.items()}
    seed1 = config.with_seed(own["det"], 1)
    agents["det"] = [agents["det"], SimpleNamespace(config=seed1, run_dir=tmp_path / "d1",
                                                    step=40)]
    from bac.eval.record import write_eval_record

    write_eval_record(tmp_path, cfg, agents)
    sweep = tomllib.loads((tmp_path / "config.toml").read_text())
    assert set(sweep) == {"eval"} and sweep["eval"]["episodes"] == 7
    for stem, c, d in (("run-bayes", own["bayes"], "bayes"), ("run-det-0", own["det"], "det"),
                       ("run-det-1", seed1, "d1")):
        text = (tmp_path / f"{stem}.toml").read_text()
        assert config.from_dict(tomllib.loads(text)) == c
        assert str((tmp_path / d).resolve()) in text.splitlines()[0]
        assert config.config_hash(c) in text.splitlines()[0] and "step 40" in text


def test_eval_default_config_is_found_from_any_folder(tmp_path, monkeypatch):
    from bac.commands import eval_noise as evaluate

    monkeypatch.chdir(tmp_path)
    args = SimpleNamespace(config=None, overrides=[])
    assert evaluate._load_config(args) == config.load(REPO / "experiments" / "eval_noise.toml")
    for name in ("eval_noise.toml", "default.toml"):
        assert rundir.packaged_config(name).read_bytes() == \
            (REPO / "experiments" / name).read_bytes()


# ------------------------------------------------------------------------- resume / extend


def test_resume_keys_and_length_checks(tmp_path, capsys):
    run = make_run(tmp_path, "det", step=12, sets=["train.num_envs=2", "agent.rollout_steps=4"])
    cases = [
        (["--set", "agent.learning_rate=0.1"], "not allowed with --resume"),
        (["--set", "train.num_envs=4"], "train.num_envs"),
        (["--set", "train.total_env_steps=40"], "less than the 96 env steps"),
        (["--set", "log.every_updates=0"], "log.every_updates"),
        (["--set", "train.total_env_steps=9999", "--config", str(run / "missing.toml")],
         "missing.toml"),
    ]
    for extra, needle in cases:
        assert_bad_input(["train", "--resume", str(run), *extra], capsys, tmp_path, needle)
    cfg = rundir.resume_config(run, ["train.total_env_steps=400", "log.every_updates=2"])
    assert cfg.train.total_env_steps == 400 and cfg.log.every_updates == 2
    assert rundir.resume_hash(cfg) == rundir.resume_hash(config.load(run / "config.toml"))
    sched = make_run(tmp_path / "s", "det", step=1, sets=["agent.lr_schedule=linear"])
    assert_bad_input(["train", "--resume", str(sched), "--set", "train.total_env_steps=999999"],
                     capsys, tmp_path, "lr_schedule")


@pytest.fixture(scope="module")
def toy_long(tmp_path_factory):
    """The toy config trained for 30 updates (finished): the reference of the tests below."""
    root = tmp_path_factory.mktemp("toy")
    comp = build.Components(CoinEnv(), LinearNet(3), LinearNet(1))
    long = config.load(None, [*TOY, "train.total_env_steps=600"])  # 30 updates of 4 x 5
    runner.train(long, root / "long", components=comp, quiet=True)
    return root / "long", comp, long


def test_resume_of_a_finished_run_says_so(toy_long, capsys):
    run = toy_long[0]
    before = snapshot(run)
    code, err = run_cli(["train", "--resume", str(run)], capsys)
    assert code == 0 and len(err) == 1 and "finished" in err[0], err
    assert "30 of 30 updates" in err[0] and "train.total_env_steps" in err[0]
    assert snapshot(run) == before


def _csv_without_rate(path: Path) -> list[list[str]]:
    import csv

    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    col = rows[0].index("steps_per_second")
    return [r[:col] + r[col + 1:] for r in rows]


def test_sigterm_then_extend_past_a_corrupt_checkpoint(toy_long, tmp_path, monkeypatch, capsys):
    """A 20-update run stopped by SIGTERM at update 10, its newest checkpoint then truncated,
    resumed and extended to 30 updates: equal to the uninterrupted 30-update run."""
    reference, comp, long = toy_long
    short = config.load(None, [*TOY, "train.total_env_steps=400"])  # 20 updates
    real = Progress.advance

    def advance_then_signal(self, *a, **kw):
        real(self, *a, **kw)
        if self.done == 10:
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(Progress, "advance", advance_then_signal)
    handler = signal.getsignal(signal.SIGTERM)
    run = tmp_path / "run"
    with pytest.raises(stopping.Stopped) as e:
        runner.train(short, run, components=comp, quiet=True)
    assert e.value.signum == signal.SIGTERM and e.value.update == 10
    assert checkpoint.list_steps(run / "checkpoints") == [5, 10]
    assert signal.getsignal(signal.SIGTERM) is handler  # the caller's handler is back
    monkeypatch.setattr(Progress, "advance", real)
    # the run says where it writes before it starts
    assert f"bac: training 20 updates; run directory {run}" in capsys.readouterr().err

    truncate(run / "checkpoints" / "ckpt-00000010.npz")  # the newest is corrupt: use update 5
    extended = rundir.resume_config(run, ["train.total_env_steps=600"])
    runner.train(extended, run, resume=True, components=comp, quiet=True)
    err = capsys.readouterr().err
    assert "skipping unreadable checkpoint" in err and "ckpt-00000010.npz" in err
    assert f"resuming {run} from the newest intact checkpoint, update 5 of 30" in err
    assert "done: 30 updates, 600 env-steps" in err.strip().splitlines()[-1]
    assert config.load(run / "config.toml") == long
    a = dict(np.load(run / "checkpoints" / "ckpt-00000030.npz"))
    b = dict(np.load(reference / "checkpoints" / "ckpt-00000030.npz"))
    assert set(a) == set(b) and any("actor_params" in k for k in a)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    ours, ref = (_csv_without_rate(d / "metrics.csv") for d in (run, reference))
    assert len(ours) == 31 and ours == ref  # rows after update 5 redone, none twice


@pytest.mark.parametrize("signum, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_cli_exit_status_of_a_stopped_run(tmp_path, capsys, monkeypatch, signum, status):
    def stopped(cfg, out, **kw):
        raise stopping.Stopped(signum, Path(out), 7)

    monkeypatch.setattr(runner, "train", stopped)
    code, err = run_cli(["train", "--config", str(REPO / "experiments" / "default.toml"),
                         "--out", str(tmp_path / "r")], capsys)
    assert code == status and len(err) == 1 and "--resume" in err[0], err


# ------------------------------------------------------------------------- the first minute


@pytest.mark.parametrize("remaining, every", [(r, e) for r in range(1, 40) for e in (1, 3, 10)])
def test_chunk_length_divides_the_run(remaining, every):
    n = program.chunk_updates(remaining, every)
    best = max(d for d in range(1, min(every, remaining) + 1) if remaining % d == 0)
    assert n == best


def test_progress_compiling_then_eta_after_the_first_chunk():
    out = io.StringIO()
    p = Progress(total=6, initial=0, steps_per_update=8, quiet=True, stream=out, every_s=0.0)
    with p.compiling(2, tick_s=0.01):
        time.sleep(0.3)
    p.advance(2, 100.0, 1.0)
    p.advance(2, 100.0, 1.0)
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("compiling") and lines[0].endswith("…")
    assert any(ln.startswith("compiling") and ln.endswith("s)") for ln in lines[1:-3])
    assert lines[-3].startswith("compiled in ") and lines[-3].endswith("s")
    assert lines[-2].endswith("eta …")  # nothing to extrapolate from yet
    assert lines[-1].startswith("update 4/6") and lines[-1].split("eta ")[1].endswith("s")
    p.advance(2, 100.0, 1.0)  # the last line estimates nothing
    last = out.getvalue().splitlines()[-1]
    assert last.startswith("update 6/6") and "eta" not in last and last.endswith("1.000")
    one = io.StringIO()  # a run of one chunk: its only line has no "eta …" either
    Progress(total=2, initial=0, steps_per_update=8, quiet=True, stream=one).advance(2, 9.0, 0.5)
    assert one.getvalue().splitlines() == [
        "update 2/2  env_steps 16  env-steps/s 9  reward 0.500"]


def test_missing_warp_notices_are_dropped_and_nothing_else():
    from envs import _quiet_mjx

    sink = io.StringIO()
    f = _quiet_mjx._LineFilter(sink)
    f.write("Failed to import warp: No module named 'warp'\nkeep me\n")
    f.write("Failed to import mujoco_warp: No module named 'warp'\n")
    f.write("Failed to import warp: CUDA driver too old\npartial")
    f.flush()
    assert sink.getvalue() == "keep me\nFailed to import warp: CUDA driver too old\npartial"
    proc = subprocess.run([sys.executable, "-c", "import envs, bac.runner"], cwd=REPO,
                          capture_output=True, text=True, env=clean_env())
    assert proc.returncode == 0, proc.stderr
    assert "Failed to import" not in proc.stdout + proc.stderr


# ------------------------------------------------------------------------- help and typos


@pytest.mark.parametrize("override, suggestion", [
    ("agent.learnig_rate=1e-3", "did you mean agent.learning_rate?"),
    ("env.sise=3.0", "did you mean env.size?"),
    ("agnt.kind=det", "did you mean agent?"),
    ("train.num_env=4", "did you mean train.num_envs?"),
])
def test_typos_get_the_nearest_key(override, suggestion):
    with pytest.raises(UserError) as e:
        config.load(None, [override])
    assert suggestion in str(e.value) and "\n" not in str(e.value)


def test_no_suggestion_when_nothing_is_close():
    with pytest.raises(UserError) as e:
        config.load(None, ["agent.zzzzzz=1"])
    assert "did you mean" not in str(e.value)


def _help(argv, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 0
    return capsys.readouterr().out


def test_train_help_lists_allowed_values_and_env_keys(capsys):
    import envs

    text = _help(["train", "--help"], capsys)
    for line in ('agent.kind = "bayes"  [{bayes|det}]',
                 "agent.gamma = 0.99  [number in [0.0, 1.0]]",
                 "train.num_envs = 16  [int in [1, 1048576]]", "[true|false]"):
        assert line in text, line
    for f in envs.EnvConfig.__dataclass_fields__:
        if f != "world":
            assert f"env.{f} = " in text, f
    assert "env.rewards" in text and "explore" in text and "130" in text


def test_eval_help_lists_eval_keys_and_quiet_means_the_same(capsys):
    text = _help(["eval-noise", "--help"], capsys)
    for f in config.EvalConfig.__dataclass_fields__:
        assert f"eval.{f} = " in text, f
    shipped = config.load(REPO / "experiments" / "eval_noise.toml").eval
    assert shipped.gaussian_sigmas[0] == 0.0 != config.EvalConfig().gaussian_sigmas[0]
    assert "eval.gaussian_sigmas = [0.0, " in text  # the values the command uses
    train_text = _help(["train", "--help"], capsys)
    assert QUIET_HELP.split(" (")[0] in " ".join(text.split())
    assert QUIET_HELP.split(" (")[0] in " ".join(train_text.split())


# ------------------------------------------------------------------------- env API


def test_env_spaces_and_eager_action_check():
    import envs
    from envs.env import check_action

    space = envs.Env.action_space
    assert space.n == 3 and space.names == ("forward", "left", "right")
    obs_space = envs.Env.observation_space
    assert obs_space.shape == (32, 32, 1) and (obs_space.low, obs_space.high) == (0.0, 1.0)
    assert np.dtype(obs_space.dtype) == np.float32
    assert space.contains(2) and not space.contains(3) and not space.contains(1.0)
    assert obs_space.contains(np.zeros((32, 32, 1), np.float32))
    assert not obs_space.contains(np.full((32, 32, 1), 1.5, np.float32))
    a = space.sample(jax.random.PRNGKey(0))
    assert space.contains(a)
    for good in (0, 2, np.int32(1), jnp.int32(2)):
        check_action(good, 3)
    for bad, needle in ((7, "got 7"), (-1, "got -1"), (1.0, "integer"), (True, "integer"),
                        (np.array([0, 1]), "scalar")):
        with pytest.raises(ValueError, match=needle):
            check_action(bad, 3)
    assert int(jax.jit(lambda x: (check_action(x, 3), x)[1])(7)) == 7  # traced: not checked


def test_env_step_rejects_a_bad_action_before_stepping():
    import envs

    env = envs.make("empty", spawn_table=0, mapping=False, lidar_beams=8)
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))[0]  # never used: rejected first
    with pytest.raises(ValueError, match=r"action must be in \{0, \.\.\., 2\}"):
        env.step(state, 7)
