"""scripts/python_env.sh: which interpreters pip may install into (PEP 668), as test.sh decides.

Checked on real interpreters: this machine's Debian /usr/bin/python3 (externally managed), a
virtual environment made from it (not: the marker does not apply in a venv), and the Python
running the tests.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DEBIAN_PYTHON = Path("/usr/bin/python3")


def _marker(python: str) -> bool:
    code = "import os, sysconfig; print(os.path.join(sysconfig.get_path('stdlib'), 'EXTERNALLY-MANAGED'))"
    path = subprocess.run([python, "-c", code], capture_output=True, text=True, check=True, timeout=30).stdout
    return Path(path.strip()).is_file()


def externally_managed(python: str | Path) -> bool:
    """What scripts/python_env.sh's is_externally_managed says about ``python``."""
    p = subprocess.run(
        ["bash", "-c", '. scripts/python_env.sh && is_externally_managed "$1"', "_", str(python)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert p.returncode in (0, 1), p.stderr
    return p.returncode == 0


def test_the_python_running_the_tests_is_not_externally_managed():
    # pip installed the test extras into it (or it is a venv), so pip may install here
    marker = Path(sysconfig.get_path("stdlib")) / "EXTERNALLY-MANAGED"
    assert not marker.is_file() or sys.prefix != sys.base_prefix
    assert externally_managed(sys.executable) is False


@pytest.mark.skipif(
    not DEBIAN_PYTHON.exists() or not _marker(str(DEBIAN_PYTHON)),
    reason="needs a Debian/Ubuntu /usr/bin/python3 with its EXTERNALLY-MANAGED marker",
)
def test_debian_python_is_externally_managed_and_a_venv_from_it_is_not(tmp_path):
    assert externally_managed(DEBIAN_PYTHON) is True
    venv = tmp_path / "venv"
    # --without-pip: a venv in a fraction of a second, and without Debian's python3-venv
    subprocess.run([str(DEBIAN_PYTHON), "-m", "venv", "--without-pip", str(venv)], check=True, timeout=60)
    assert externally_managed(venv / "bin" / "python") is False
    assert _marker(str(venv / "bin" / "python")), "the marker is still there; the venv is what matters"


def test_test_script_refuses_a_missing_interpreter_in_one_line(tmp_path):
    missing = tmp_path / "python9"
    p = subprocess.run(
        ["bash", "scripts/test.sh"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
        env={**os.environ, "PYTHON": str(missing)},
    )
    assert p.returncode == 2 and p.stderr.strip() == f"scripts/test.sh: PYTHON={missing}: no such interpreter"
