"""The package's core metadata (what `pip show speechact` and package indexes display)."""

from __future__ import annotations

import email.parser
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

BUILD_METADATA = """
import sys
import setuptools.build_meta as backend
print(backend.prepare_metadata_for_build_wheel(sys.argv[1]))
"""


def test_metadata_names_licence_and_author(tmp_path):
    # The build backend writes the .dist-info (and its egg-info scratch) into tmp_path only.
    p = subprocess.run(
        [sys.executable, "-c", BUILD_METADATA, str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    dist_info = p.stdout.strip().splitlines()[-1]
    meta = email.parser.Parser().parsestr((tmp_path / dist_info / "METADATA").read_text())
    assert meta["Name"] == "speechact"
    # PEP 639: an SPDX expression (pip >= 25.1 shows it as License-Expression) plus the files.
    assert meta["License-Expression"] == "Apache-2.0"
    assert sorted(meta.get_all("License-File")) == ["LICENSE", "NOTICE"]
    assert meta["Author"] == "SpeechAct driver contributors"
