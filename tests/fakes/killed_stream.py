"""Kill a real `speechact stream` outright and watch a mock chain for the bus guard's torque-off."""

from __future__ import annotations

import os
import subprocess
import sys
import time


def kill_stream_and_wait_for_torque_off(chain, robot_yaml: str, bus_spec: str, recording: str) -> str:
    """Start a stream on ``bus_spec`` (a mock ``chain`` behind it), wait until torque is on, SIGKILL
    it, wait up to 5 s for every servo of ``chain`` to be limp; return the stream's stderr
    (which the guard shares). Asserts along the way."""
    p = subprocess.Popen(
        [sys.executable, "-m", "speechact.driver.cli", "stream", "--motion", recording, "--robot",
         str(robot_yaml), "--bus", bus_spec, "--quiet"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while not all(chain.torque().values()) and time.monotonic() < deadline:
            time.sleep(0.05)  # torque goes on once the stream has opened the bus
        assert all(chain.torque().values()) and p.poll() is None
        time.sleep(0.3)
        p.kill()
        p.wait(timeout=10)
        deadline = time.monotonic() + 5
        while any(chain.torque().values()) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not any(chain.torque().values()), chain.torque()
        return p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stderr.close()
