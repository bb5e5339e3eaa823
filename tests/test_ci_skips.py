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


MODULE = 'import pytest\npytest.importorskip("no_such_module_bac_ci")\n' \
         'def test_x():\n    assert True\n'


def _pytest(folder: Path, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider",
                           "--continue-on-collection-errors", str(folder)], cwd=folder,
                          capture_output=True, text=True, timeout=300, env=clean_env(**env))


def test_ci_fails_the_skips_it_does_not_accept(tmp_path):
    d = _suite(tmp_path, {"test_runtime.py": RUNTIME, "test_module.py": MODULE})
    local = _pytest(d)
    assert local.returncode == 0, local.stdout[-2000:]
    assert "1 passed, 4 skipped" in local.stdout
    ci = _pytest(d, BAC_CI="1")
    assert ci.returncode == 1, ci.stdout[-2000:]
    # the module skipped at collection is an error, the extra skipped at run time a failure
    assert "2 failed, 1 passed, 1 skipped, 1 error" in ci.stdout, ci.stdout[-2000:]
    assert "ERROR" in ci.stdout and "test_module.py" in ci.stdout
    assert "FAILED" in ci.stdout and "test_needs_an_extra" in ci.stdout
    assert "BAC_CI=1: a skip fails in CI (the 'plot' extra is not installed)" in ci.stdout
    # the accepted skip is named at the end, with why
    assert "skips CI accepted" in ci.stdout and "not part of the project" in ci.stdout
    # no headless GL is accepted only where .ci/run said it could not install it
    no_egl = _pytest(d, BAC_CI="1", BAC_CI_NO_EGL="apt-get install libegl1 failed")
    assert "1 failed, 1 passed, 2 skipped, 1 error" in no_egl.stdout, no_egl.stdout[-2000:]
    assert "could not install it: apt-get install libegl1 failed" in no_egl.stdout
