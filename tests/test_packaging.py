"""Packaging: every package folder is installed, and the live path never imports torch."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _wheel_names(tmp_path) -> tuple[set[str], str]:
    """Build the wheel of the checkout into tmp_path: (its file names, the build's output)."""
    p = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "--no-build-isolation", "-w", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    (wheel,) = tmp_path.glob("speechact-*.whl")
    with zipfile.ZipFile(wheel) as z:
        return set(z.namelist()), p.stdout + p.stderr


def test_wheel_holds_every_tracked_file_of_the_package_folders(tmp_path):
    # setup.py finds the packages and their folders; pyproject's package-data globs name the data.
    sys.path.insert(0, str(ROOT))
    try:
        import setup as layout  # noqa: PLC0415 - the checkout's setup.py, read for its table
    finally:
        sys.path.remove(str(ROOT))
    folders = layout.FOLDERS
    tracked = subprocess.run(
        ["git", "ls-files", *folders.values()], cwd=ROOT, capture_output=True, text=True, timeout=60
    ).stdout.split()
    if not tracked:
        pytest.skip("not a git checkout")
    by_folder = {folder: name for name, folder in folders.items()}
    expected = set()
    for path in tracked:
        top, rest = path.split("/", 1)
        expected.add(by_folder[top].replace(".", "/") + "/" + rest)
    names, log = _wheel_names(tmp_path)
    assert expected - names == set(), "files of the package folders missing from the wheel"
    assert not any("__pycache__" in n for n in names)
    # No packaging warnings: no data folder mistaken for a package that is absent from the list.
    assert "absent from the `packages` configuration" not in log


def test_checkout_does_not_shadow_the_installed_package():
    # A folder named speechact/ at the root would hide the installed package for `python -m`
    # and for pytest run from the checkout (issue #15).
    assert not (ROOT / "speechact").exists()
    out = subprocess.run(
        [sys.executable, "-m", "speechact.driver.cli", "--version"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("speechact ")


def test_live_path_imports_no_torch():
    code = (
        "import sys; import speechact.driver, speechact.retarget_robot, speechact.sim, "
        "speechact.driver.cli, speechact.driver.stream, speechact.model.body.points, "
        "speechact.model.data.beat2; "
        "import importlib.util as u\n"
        "for m in ('speechact.model.runtime', 'speechact.model.features', 'speechact.driver.audio'):\n"
        "    if u.find_spec(m): __import__(m)\n"
        "bad = [m for m in sys.modules if m == 'torch' or m.startswith('torch.')]\n"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_cli_lists_every_subcommand():
    out = subprocess.run(
        [sys.executable, "-m", "speechact.driver.cli", "--help"], capture_output=True, text=True, timeout=60
    ).stdout
    for cmd in (
        "demo",
        "generate",
        "stream",
        "say",
        "devices",
        "robot",
        "train",
        "export",
        "eval",
        "mock-bus",
        "bus",
    ):
        assert cmd in out
