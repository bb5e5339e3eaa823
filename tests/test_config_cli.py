"""Config loading/validation and the CLI's handling of bad input (one stderr line, exit 2)."""

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from bac import cli
from bac.base import config
from bac.base.errors import UserError

REPO = Path(__file__).resolve().parents[1]


def run_cli(argv, capsys):
    """Run the CLI in-process; returns (exit code, stderr lines)."""
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse usage errors
        code = e.code
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


@pytest.fixture()
def good_toml(tmp_path):
    p = tmp_path / "good.toml"
    p.write_text('[agent]\nkind = "det"\n[train]\nnum_envs = 4\n')
    return p


# ------------------------------------------------------------------------------ config


def test_defaults_and_roundtrip():
    cfg = config.load(None, ["agent.learning_rate=3e-4", "env.name=maze",
                             "eval.gaussian_sigmas=[0.0, 0.3]", "train.seeds=2"])
    assert cfg.agent.learning_rate == 3e-4 and cfg.env.name == "maze"
    assert cfg.eval.gaussian_sigmas == (0.0, 0.3) and cfg.train.seeds == 2
    again = config.from_dict(tomllib.loads(config.to_toml(cfg)))
    assert again == cfg and config.config_hash(again) == config.config_hash(cfg)


def test_eval_section_has_authors_defaults():
    e = config.Config().eval
    assert e.gaussian_sigmas == (1e-4, 1e-3, 0.1, 0.2, 0.3, 0.4, 0.5)
    assert e.fgsm_epsilons == (1e-4, 1e-3, 0.01, 0.05, 0.1, 0.2)
    assert e.episodes == 200 and e.max_steps == 1000 and e.clip is True
    assert e.pgd_steps >= 1 and 0 < e.pgd_step_size <= 1 and e.seeds >= 1


def test_int_accepted_for_float_and_env_overrides_kept():
    cfg = config.load(None, ["agent.learning_rate=1", "env.max_steps=50"])
    assert cfg.agent.learning_rate == 1.0 and isinstance(cfg.agent.learning_rate, float)
    assert config.env_overrides(cfg) == {"max_steps": 50}


def test_shipped_configs_load():
    for name in ("default", "paper_bayes", "paper_det"):
        cfg = config.load(REPO / "experiments" / f"{name}.toml")
        assert cfg.num_updates >= 1
    bayes = config.load(REPO / "experiments" / "paper_bayes.toml")
    det = config.load(REPO / "experiments" / "paper_det.toml")
    assert (bayes.agent.kind, det.agent.kind) == ("bayes", "det")
    assert bayes.env.name == "circuit2" and bayes.train.num_envs >= 1000


@pytest.mark.parametrize("override, fragment", [
    ("agent.kind=foo", "agent.kind"),
    ("train.num_envs=0", "train.num_envs"),
    ("train.num_envs=1.5", "train.num_envs"),
    ("agent.gamma=1.5", "agent.gamma"),
    ("agent.learning_rate=nan", "agent.learning_rate"),
    ("agent.nope=1", "agent.nope"),
    ("nope.key=1", "nope"),
    ("agent.uncertainty_override=1", "agent.uncertainty_override"),
    ("eval.gaussian_sigmas=[0.1, -1]", "eval.gaussian_sigmas"),
    ("agent.actor_channels=[8, 1.5]", "agent.actor_channels"),
])
def test_bad_values_name_the_key(override, fragment):
    with pytest.raises(UserError, match=fragment.replace(".", r"\.")) as e:
        config.load(None, [override])
    assert "\n" not in str(e.value)


# ------------------------------------------------------------------------------ CLI


def _bad_cases(tmp_path, good_toml):
    broken = tmp_path / "broken.toml"
    broken.write_text("[agent\nkind = ")
    badsec = tmp_path / "badsec.toml"
    badsec.write_text("[optimizer]\nlr = 1\n")
    nonempty = tmp_path / "busy"
    nonempty.mkdir()
    (nonempty / "keep.txt").write_text("precious")
    notrun = tmp_path / "notrun"
    notrun.mkdir()
    g = str(good_toml)
    return nonempty, [
        ["train", "--config", str(tmp_path / "missing.toml")],
        ["train", "--config", str(broken)],
        ["train", "--config", str(badsec)],
        ["train", "--config", g, "--set", "agent.kind=foo"],
        ["train", "--config", g, "--set", "train.num_envs=-3"],
        ["train", "--config", g, "--set", "train.num_envs=lots"],
        ["train", "--config", g, "--set", "agent.learning_rate"],
        ["train", "--config", g, "--set", "bogus.key=1"],
        ["train", "--config", g, "--set", "agent.unknown=1"],
        ["train", "--config", g, "--out", str(nonempty)],
        ["train", "--resume", str(tmp_path / "nowhere")],
        ["train", "--resume", str(notrun)],
        ["train"],
        ["train", "--config", g, "--bogus-flag"],
        ["frobnicate"],
        ["train", "--config", g, "--set", "env.not_an_option=1",
         "--out", str(tmp_path / "fresh")],
    ]


def test_cli_bad_inputs_one_line_exit_2(tmp_path, good_toml, capsys):
    nonempty, cases = _bad_cases(tmp_path, good_toml)
    assert len(cases) >= 10
    before = sorted(p.name for p in tmp_path.iterdir())
    for argv in cases:
        code, err = run_cli(argv, capsys)
        assert code == 2, (argv, code, err)
        assert len(err) == 1, (argv, err)
        assert "error" in err[0], (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing created
    assert [p.name for p in nonempty.iterdir()] == ["keep.txt"]
    assert (nonempty / "keep.txt").read_text() == "precious"


@pytest.mark.heavy
def test_cli_subprocess_exit_code_and_help(tmp_path):
    r = subprocess.run([sys.executable, "-m", "bac", "train", "--config",
                        str(tmp_path / "none.toml")], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = subprocess.run([sys.executable, "-m", "bac", "train", "--help"], capture_output=True,
                       text=True, cwd=REPO)
    assert r.returncode == 0
    for word in ("--config", "--out", "--set", "--resume", "--quiet", "agent.learning_rate",
                 "train.num_envs", "examples:"):
        assert word in r.stdout


def test_with_train_checks_the_new_values_like_a_config_file():
    base = config.load(None)
    moved = config.with_train(base, seed=3, num_envs=8)
    assert moved == config.load(None, ["train.seed=3", "train.num_envs=8"])
    assert moved.agent == base.agent and base.train.seed != 3  # the rest as it was, base kept
    with pytest.raises(UserError, match="train.total_env_steps"):
        config.with_train(base, total_env_steps=-5)
    with pytest.raises(UserError, match="did you mean train.seed"):
        config.with_train(base, sede=1)
    with pytest.raises(UserError, match="less than one update"):  # checks across sections too
        config.with_train(base, total_env_steps=1)
    assert config.with_seed(config.load(None, ["train.seeds=4"]), 2) == config.load(
        None, ["train.seed=2"])
