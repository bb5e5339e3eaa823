"""What a new user tripped over (issue 25): bac.load's fallback past an unreadable checkpoint,
agent.act's input checks and its greedy mode, and render's action rule."""

import jax
import numpy as np
import pytest
from _eval_run import make_run

import bac
from bac import cli
from bac.io import checkpoint


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("user") / "runs", "bayes")


def test_load_falls_back_to_the_newest_intact_checkpoint(tmp_path, capsys):
    run = make_run(tmp_path, "det")
    first = bac.load(run).actor_params
    later = jax.tree.map(lambda a: a + 1.0, first)
    checkpoint.save(run / "checkpoints", 7, {"actor_params": later}, {"kind": "det"})
    assert bac.load(run).step == 7  # intact: the newest is used
    npz = run / "checkpoints" / "ckpt-00000007.npz"
    npz.write_bytes(npz.read_bytes()[:100])  # truncated, as by a kill mid-copy
    capsys.readouterr()
    agent = bac.load(run)
    err = capsys.readouterr().err
    assert agent.step == 0 and len(agent.skipped) == 1 and "ckpt-00000007.npz" in agent.skipped[0]
    for a, b in zip(jax.tree.leaves(agent.actor_params), jax.tree.leaves(first), strict=True):
        np.testing.assert_array_equal(a, b)
    assert "skipping unreadable checkpoint" in err and "update 0" in err
    with pytest.raises(checkpoint.CorruptCheckpoint):  # an explicit step is not replaced
        bac.load(run, step=7)


def test_act_refuses_nan_and_integer_observations_and_reports_the_given_shape(run_dir):
    agent = bac.load(run_dir)
    key = jax.random.PRNGKey(0)
    obs = np.full((32, 32, 1), 0.5, np.float32)
    obs[3, 4, 0] = np.nan
    with pytest.raises(ValueError, match="1 non-finite"):
        agent.act(key, obs)
    with pytest.raises(ValueError, match="dtype uint8"):
        agent.act(key, np.zeros((32, 32, 1), np.uint8))
    with pytest.raises(ValueError, match=r"got shape \(64, 64, 1\)"):
        agent.act(key, np.zeros((64, 64, 1), np.float32))
    with pytest.raises(ValueError, match=r"got shape \(2, 32, 32\)"):
        agent.act(key, np.zeros((2, 32, 32), np.float32))


def test_act_greedy_is_the_argmax_and_sample_is_the_default(run_dir):
    agent = bac.load(run_dir)
    batch = jax.random.uniform(jax.random.PRNGKey(1), (64, 32, 32, 1))
    probs, _ = agent.moments(batch)
    greedy, _, _ = agent.act(jax.random.PRNGKey(2), batch, mode="greedy")
    np.testing.assert_array_equal(greedy, np.argmax(np.asarray(probs), axis=-1))
    assert agent.config.agent.action_mode == "sample"
    # the default draws: over 64 keys on one image, an action that is not the argmax appears
    one = batch[0]
    draws = {int(agent.act(jax.random.PRNGKey(k), one)[0]) for k in range(64)}
    assert len(draws) > 1 and min(np.asarray(probs[0])) > 0.05


def test_render_defaults_to_the_evaluations_greedy_rule():
    args = cli.make_parser().parse_args(["render", "RUN", "--out", "x.mp4"])
    assert args.action == "greedy"
    args = cli.make_parser().parse_args(["render", "RUN", "--out", "x.mp4", "--action", "sample"])
    assert args.action == "sample"
    with pytest.raises(SystemExit):
        cli.make_parser().parse_args(["render", "RUN", "--out", "x.mp4", "--action", "argmax"])
