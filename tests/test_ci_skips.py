"""No silent skips in CI (issue 42): under BAC_CI=1 (set by .ci/run) the suite's conftest turns
a skip into a failure, at collection (a module-level importorskip) as at run time, except the
skips it accepts; without BAC_CI a skip stays a skip. Run on a small suite in a subprocess."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from _subproc import clean_env

HERE = Path(__file__).resolve().parent

RUNTIME = '''
import pytest

def test_needs_an_extra():
    pytest.importorskip("no_such_module_bac_ci", reason="the 'plot' extra is not installed")

def test_no_gl():
    pytest.skip("MUJOCO_GL=egl: no headless OpenGL (libEGL missing)")

def test_no_checker():
    pytest.skip("BAC_FOXGLOVE_CHECK is unset (a Foxglove Studio checker's run.sh)")

def test_passes():
    assert True
'''


def _suite(tmp_path: Path, files: dict[str, str]) -> Path:
    d = tmp_path / "suite" / "tests"
    d.mkdir(parents=True)
    shutil.copy(HERE / "conftest.py", d / "conftest.py")
    for name, text in files.items():
        (d / name).write_text(text)
    return d


def _pytest(folder: Path, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider",
                           str(folder)], cwd=folder, capture_output=True, text=True,
                          timeout=300, env=clean_env(**env))


def test_ci_fails_the_skips_it_does_not_accept(tmp_path):
    d = _suite(tmp_path, {"test_runtime.py": RUNTIME})
    local = _pytest(d)
    assert local.returncode == 0, local.stdout[-2000:]
    assert "1 passed, 3 skipped" in local.stdout
    ci = _pytest(d, BAC_CI="1")
    assert ci.returncode == 1, ci.stdout[-2000:]
    assert "2 failed, 1 passed, 1 skipped" in ci.stdout
    assert "FAILED" in ci.stdout and "test_needs_an_extra" in ci.stdout
    assert "BAC_CI=1: a skip fails in CI (the 'plot' extra is not installed)" in ci.stdout
    # the accepted skip is named at the end, with why
    assert "skips CI accepted" in ci.stdout and "not part of the project" in ci.stdout
    # no headless GL is accepted only where .ci/run said it could not install it
    no_egl = _pytest(d, BAC_CI="1", BAC_CI_NO_EGL="apt-get install libegl1 failed")
    assert "1 failed, 1 passed, 2 skipped" in no_egl.stdout, no_egl.stdout[-2000:]
    assert "could not install it: apt-get install libegl1 failed" in no_egl.stdout


def test_ci_fails_a_module_skipped_at_collection(tmp_path):
    d = _suite(tmp_path, {"test_gym_like.py": 'import pytest\n'
                          'pytest.importorskip("no_such_module_bac_ci")\n'
                          'def test_x():\n    assert True\n'})
    assert "1 skipped" in _pytest(d).stdout
    ci = _pytest(d, BAC_CI="1")
    assert ci.returncode != 0 and "error" in ci.stdout.lower(), ci.stdout[-2000:]
    assert "BAC_CI=1: a skip fails in CI" in ci.stdout
