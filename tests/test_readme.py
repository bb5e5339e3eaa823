"""The README's Python blocks run as written (against a small run directory in runs/my-run)."""

from __future__ import annotations

import re
from pathlib import Path

import jax
import numpy as np
import pytest
from test_cli_safety import make_run

REPO = Path(__file__).resolve().parents[1]


def python_blocks(text: str) -> list[str]:
    """The bodies of the ```python fenced blocks, in order."""
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_python_blocks_are_found():
    blocks = python_blocks("x\n```python\na = 1\n```\n```\nnot python\n```\n```python\nb\n```\n")
    assert blocks == ["a = 1\n", "b\n"]


@pytest.mark.slow
def test_readme_python_blocks_run(tmp_path, monkeypatch):
    blocks = python_blocks((REPO / "README.md").read_text())
    assert blocks and any("bac.load" in b for b in blocks)
    (tmp_path / "runs").mkdir()
    make_run(tmp_path / "runs", "bayes").rename(tmp_path / "runs" / "my-run")
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), ns)  # noqa: S102 - the README's own code
    env, obs = ns["env"], ns["obs"]
    assert env.observation_space.contains(np.asarray(obs))
    # one observation in, unbatched results out; a batch keeps its batch axis
    assert ns["action"].shape == () and env.action_space.contains(np.asarray(ns["action"]))
    assert ns["probs_mean"].shape == (3,) and ns["probs_cov"].shape == (3, 3)
    np.testing.assert_allclose(float(np.sum(ns["probs_mean"])), 1.0, atol=1e-5)
    assert ns["actions"].shape == (2,)
    with pytest.raises(ValueError, match="obs"):
        ns["agent"].act(jax.random.PRNGKey(0), obs[0])
