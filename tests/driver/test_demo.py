"""`speechact demo` end to end, as a newcomer runs it (viewer off so the test needs no port)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import numpy as np

from tests.fakes.no_torch import CLI_WITHOUT_TORCH


def test_demo_runs_to_completion_with_a_recording_and_no_limit_violations(tmp_path):
    rec, stats = tmp_path / "demo.npz", tmp_path / "stats.json"
    # torch is made unimportable: the demo is the live path
    cmd = [sys.executable, "-c", CLI_WITHOUT_TORCH, "demo", "--seconds", "5", "--no-viewer"]
    cmd += ["--record", str(rec), "--stats-json", str(stats)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "recording" in p.stdout and str(rec) in p.stdout
    assert "0 limit violations" in p.stdout
    with np.load(rec) as z:
        assert z["poses"].shape[0] >= 140 and z["poses"].shape[1] == 165
        assert int(z["mocap_frame_rate"]) == 30
        assert z["poses"].std(axis=0).max() > 0.01, "the recording moves"
    s = json.loads(stats.read_text())
    assert s["limit_violations"] == 0
    assert s["bus_writes"] > 100 and s["frames"] >= 140
    assert s["reason"] == "duration reached"


def test_demo_without_a_bundled_model_or_with_a_bad_one_says_so(tmp_path):
    bad = tmp_path / "model"
    bad.mkdir()
    p = subprocess.run(
        [sys.executable, "-m", "speechact.driver.cli", "demo", "--model", str(bad), "--no-viewer"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert p.returncode == 2
    assert "model.json" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_demo_port_in_use_names_the_port_option(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cmd = [sys.executable, "-m", "speechact.driver.cli", "demo", "--port", str(port), "--seconds", "1"]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert p.returncode == 2, p.stderr[-2000:]
    err = [ln for ln in p.stderr.splitlines() if "error" in ln]
    assert len(err) == 1 and f"--port 127.0.0.1:{port}: cannot listen" in err[0], p.stderr
    assert "--viewer" not in p.stderr and "Traceback" not in p.stderr
