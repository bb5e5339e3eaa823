"""Training's answers to a new user (issue 25): a too-small run refused, rounded values recorded
in config.toml, Ctrl-C while compiling honoured at once, a signal in the last chunk reported."""

from __future__ import annotations

import os
import signal
import threading
import time
import tomllib
from pathlib import Path

import pytest
from test_train import CoinEnv, LinearNet

from bac import build, cli, runner, stopping
from bac.base import config
from bac.base.errors import UserError
from bac.program import Chunks

REPO = Path(__file__).resolve().parents[1]
TOY = ["agent.kind=det", "train.num_envs=4", "agent.rollout_steps=5",  # 20 env steps / update
       "train.checkpoint_every_updates=5", "log.every_updates=5", "log.segment_updates=10",
       "log.mcap=false"]


def _comp():
    return build.Components(CoinEnv(), LinearNet(3), LinearNet(1))


def test_too_small_total_env_steps_is_refused_naming_the_minimum(tmp_path, capsys):
    with pytest.raises(UserError, match="the minimum is 20 ") as e:
        config.load(None, [*TOY, "train.total_env_steps=5"])
    assert "\n" not in str(e.value)
    config.load(None, [*TOY, "train.total_env_steps=20"])  # one update is allowed
    out = tmp_path / "r"
    code = cli.main(["train", "--config", str(REPO / "experiments" / "default.toml"), "--out",
                     str(out), "--set", "train.total_env_steps=5"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "minimum is 128" in err[0], err  # 8 envs x 16 steps
    assert not out.exists()


def test_rounded_values_are_what_config_toml_records(tmp_path, capsys):
    cfg = config.load(None, [*TOY, "train.total_env_steps=50"])  # 2.5 updates: 3 run
    run = runner.train(cfg, tmp_path / "r", components=_comp(), quiet=True)
    err = capsys.readouterr().err
    rec = tomllib.loads((run / "config.toml").read_text())
    assert rec["train"]["total_env_steps"] == 60 and "runs as 60" in err
    # 5 updates per chunk do not divide 3 updates: chunks of 3 ran, and that is recorded
    assert rec["log"]["every_updates"] == 3 and "runs as 3" in err
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3  # header + one row per update: 3 updates ran, as recorded
    # resuming with the same --config is not refused: it is compared as it would run
    capsys.readouterr()
    toml = tmp_path / "given.toml"
    toml.write_text(config.to_toml(cfg))
    assert cli.main(["train", "--resume", str(run), "--config", str(toml)]) == 0
    assert "finished" in capsys.readouterr().err


def _slow_compile(monkeypatch, seconds=60.0):
    """The compile takes ``seconds``, and Ctrl-C arrives once it has started."""
    def compile_(self, n, ts):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(seconds)

    monkeypatch.setattr(Chunks, "compile", compile_)


def test_sigint_while_compiling_stops_at_once_and_removes_a_fresh_run(tmp_path, monkeypatch,
                                                                       capsys):
    cfg = config.load(None, [*TOY, "train.total_env_steps=100"])
    out = tmp_path / "new" / "run"
    _slow_compile(monkeypatch)
    t = time.monotonic()
    with pytest.raises(stopping.StoppedCompiling) as e:
        runner.train(cfg, out, components=_comp(), quiet=True)
    assert time.monotonic() - t < 20  # not the 60 s the "compile" takes
    assert e.value.signum == signal.SIGINT and not e.value.resume
    assert not (tmp_path / "new").exists()  # nothing left: not the run, not its parent
    err = capsys.readouterr().err
    assert "compile stopped after" in err and "compiled in" not in err


def test_sigint_while_compiling_a_resume_keeps_the_run(tmp_path, monkeypatch):
    cfg = config.load(None, [*TOY, "train.total_env_steps=200"])  # 10 updates
    out = runner.train(cfg, tmp_path / "run", components=_comp(), quiet=True,
                       stop_after_updates=5)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    _slow_compile(monkeypatch)
    with pytest.raises(stopping.StoppedCompiling) as e:
        runner.train(None, out, resume=True, components=_comp(), quiet=True)
    assert e.value.resume and sorted(p.relative_to(out) for p in out.rglob("*")) == before


def test_cli_exits_130_at_once_when_stopped_while_compiling(tmp_path, capsys, monkeypatch):
    def stopped(cfg, out, **kw):
        raise stopping.StoppedCompiling(signal.SIGINT, Path(out), 0, resume=False)

    def exit_now(code):  # os._exit would end pytest too
        raise SystemExit(code)

    monkeypatch.setattr(runner, "train", stopped)
    monkeypatch.setattr(cli.os, "_exit", exit_now)
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--config", str(REPO / "experiments" / "default.toml"),
                  "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 130 and len(err) == 1 and "while compiling" in err[0], err
    assert "nothing to resume" in err[0]


def test_signal_during_the_last_chunk_says_the_run_finished(tmp_path, monkeypatch, capsys):
    cfg = config.load(None, [*TOY, "train.total_env_steps=100"])  # 5 updates: one chunk
    real = Chunks.__call__

    def signalled(self, n):
        program = real(self, n)

        def run(ts):
            os.kill(os.getpid(), signal.SIGINT)  # arrives while the chunk runs
            return program(ts)

        return run

    monkeypatch.setattr(Chunks, "__call__", signalled)
    out = runner.train(cfg, tmp_path / "run", components=_comp(), quiet=True)
    err = capsys.readouterr().err
    assert "during the last chunk; the run finished anyway" in err
    assert "done: 5 updates" in err and (out / "checkpoints" / "ckpt-00000005.json").is_file()


def test_config_default_names_the_packaged_default_and_help_says_so(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # outside the repository: no experiments/ here
    from bac.commands import train as train_cmd
    from bac.io.rundir import packaged_config

    assert train_cmd.config_path("default") == packaged_config("default.toml")
    assert train_cmd.config_path("x.toml") == Path("x.toml")
    on_disk = tomllib.loads((REPO / "experiments" / "default.toml").read_text())
    assert config.load(train_cmd.config_path("default")).env.name == on_disk["env"]["name"]
    help_text = cli.make_parser()._subparsers._group_actions[0].choices["train"].format_help()
    help_text = " ".join(help_text.split())  # the epilog's line breaks fall anywhere
    assert "built-in default listed below (bac/base/config.py)" in help_text
    assert f'env.name = "{on_disk["env"]["name"]}"' in help_text  # the packaged file's value
    assert 'env.name = "empty"' in help_text  # and the built-in one, in the key list


def test_make_train_passes_set(tmp_path):
    import subprocess

    proc = subprocess.run(["make", "-n", "-o", ".venv/.installed", "train",
                           "SET=train.num_envs=4 agent.kind=det"], cwd=REPO,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "--set train.num_envs=4 --set agent.kind=det" in proc.stdout


def test_xla_log_lines_are_hidden_unless_verbose(monkeypatch):
    monkeypatch.delenv("TF_CPP_MIN_LOG_LEVEL", raising=False)
    cli.quiet_xla(["train", "--verbose"])
    assert "TF_CPP_MIN_LOG_LEVEL" not in os.environ
    cli.quiet_xla(["train", "--config", "default"])
    assert os.environ["TF_CPP_MIN_LOG_LEVEL"] == "3"
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "1")  # the user's own choice is kept
    cli.quiet_xla(["train"])
    assert os.environ["TF_CPP_MIN_LOG_LEVEL"] == "1"
    args = cli.make_parser().parse_args(["eval-noise", "--verbose"])
    assert args.verbose


def test_ticker_prints_the_elapsed_time_until_stopped():
    import io

    from bac.io.progress import start_ticker

    out, stop = io.StringIO(), threading.Event()
    start_ticker("compiling…", stop, every_s=0.05, stream=out, first_s=0.05)
    deadline = time.monotonic() + 30  # a loaded machine may delay the ticker's thread
    while len(out.getvalue().splitlines()) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    stop.set()
    time.sleep(0.2)
    lines = out.getvalue().splitlines()
    n = len(lines)
    time.sleep(0.2)
    assert lines[0] == "compiling…" and n >= 3 and lines[1].startswith("compiling… (")
    assert len(out.getvalue().splitlines()) == n  # nothing after stop
    quick, stop = io.StringIO(), threading.Event()
    start_ticker("compiling…", stop, stream=quick, first_s=0.3)
    stop.set()  # e.g. a bad input found at once: its error stays the only line
    time.sleep(0.5)
    assert quick.getvalue() == ""
