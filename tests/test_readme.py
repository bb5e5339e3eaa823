"""The docs' Python blocks run as written, wherever they are: README.md's from the repository
root (they load a committed agent), docs/*.md's in a folder with a small run in runs/my-run.
The README's quick start runs as written in a shell whose PATH has no .venv."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import jax
import numpy as np
import pytest
from test_cli_safety import make_run

REPO = Path(__file__).resolve().parents[1]
DOCS = sorted((REPO / "docs").glob("*.md"))


def python_blocks(text: str) -> list[str]:
    """The bodies of the ```python fenced blocks, in order (```py blocks are shown only)."""
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def section_block(text: str, heading: str) -> str:
    """The first fenced block after the markdown heading ``heading``."""
    part = text.split(f"\n{heading}\n", 1)[1]
    return re.search(r"^```[a-z]*\n(.*?)^```", part, flags=re.S | re.M).group(1)


def test_python_blocks_are_found():
    blocks = python_blocks("x\n```python\na = 1\n```\n```\nnot python\n```\n```py\nc\n```\n"
                           "```python\nb\n```\n")
    assert blocks == ["a = 1\n", "b\n"]
    assert section_block("# t\n## Quick start\n\ntext\n```sh\nmake venv\n```\n", "## Quick start") \
        == "make venv\n"


def test_readme_is_short_and_links_every_doc():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    names = {p.name for p in DOCS}
    assert {"usage.md", "evaluation.md", "paper.md", "performance.md", "foxglove.md",
            "architecture.md"} <= names
    for p in DOCS:
        assert f"](docs/{p.name})" in text, p.name
    for other in ("CONTRIBUTING.md", "CHANGELOG.md"):
        assert f"]({other})" in text and (REPO / other).is_file()
    # every relative link of the README and the docs points at a file or folder that exists
    for page in [REPO / "README.md", *DOCS]:
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" not in target:
                assert (page.parent / target).exists(), (page.name, target)


def test_gate_parts_have_one_name_everywhere():
    from bac.report.gate import PARTS

    text = (REPO / "docs" / "evaluation.md").read_text()
    at = [text.index(f"{i}. **{name}**") for i, name in enumerate(PARTS, 1)]
    assert at == sorted(at)
    assert "uses its input" not in text and "uses its input" not in (REPO / "README.md").read_text()


def test_quick_start_runs_as_written_without_venv_on_path():
    """The README's quick start, verbatim, in bash with no .venv on PATH: `make venv` finds the
    environment up to date, `source .venv/bin/activate` puts it first, and `python -m bac` then
    runs (with the system Python alone it would fail to import jax)."""
    block = section_block((REPO / "README.md").read_text(), "## Quick start")
    assert "make venv" in block and "source .venv/bin/activate" in block
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONHOME")}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep)
                                  if p and ".venv" not in p)
    if not (REPO / ".venv" / "bin" / "activate").is_file():
        pytest.skip("no .venv in this checkout (make venv has not run)")
    proc = subprocess.run(["bash", "-e", "-c", block], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "train" in proc.stdout and "eval-noise" in proc.stdout and "render" in proc.stdout


@pytest.mark.slow
def test_readme_python_block_runs_from_the_repository(monkeypatch):
    blocks = python_blocks((REPO / "README.md").read_text())
    assert blocks and any("bac.load" in b for b in blocks)
    monkeypatch.chdir(REPO)  # the block names a committed agent by its repository path
    ns: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), ns)  # noqa: S102 - the README's own code
    assert ns["probs"].shape == (3,) and ns["cov"].shape == (3, 3)
    np.testing.assert_allclose(float(np.sum(ns["probs"])), 1.0, atol=1e-5)


@pytest.mark.slow
def test_docs_python_blocks_run(tmp_path, monkeypatch):
    blocks = [(p.name, b) for p in DOCS for b in python_blocks(p.read_text())]
    assert blocks and any("bac.load" in b for _, b in blocks)
    (tmp_path / "runs").mkdir()
    make_run(tmp_path / "runs", "bayes").rename(tmp_path / "runs" / "my-run")
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    for name, block in blocks:
        exec(compile(block, name, "exec"), ns)  # noqa: S102 - the docs' own code
    env, obs = ns["env"], ns["obs"]
    assert env.observation_space.contains(np.asarray(obs))
    # one observation in, unbatched results out; a batch keeps its batch axis
    assert ns["action"].shape == () and env.action_space.contains(np.asarray(ns["action"]))
    assert ns["probs_mean"].shape == (3,) and ns["probs_cov"].shape == (3, 3)
    np.testing.assert_allclose(float(np.sum(ns["probs_mean"])), 1.0, atol=1e-5)
    assert ns["actions"].shape == (2,)
    assert ns["own_env"].observation_space.shape == env.observation_space.shape
    with pytest.raises(ValueError, match="obs"):
        ns["agent"].act(jax.random.PRNGKey(0), obs[0])
