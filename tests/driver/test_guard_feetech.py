"""The bus guard reaches Feetech servos: a stream on an SO-101 that is killed outright still gets
torque-off on every servo (Feetech servos have no bus watchdog of their own)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

from speechact.driver.bus.guard import GuardTarget, _feetech_torque_off
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.sim.feetech_chain import chain_for_robot
from tests.conftest import TAKE1

SO101 = example_robot_path("so101_follower")
REC = str(TAKE1.with_suffix(".npz"))


def test_a_killed_feetech_stream_gets_torque_off_from_the_guard():
    robot = load_robot(SO101)
    with chain_for_robot(robot) as chain:
        p = subprocess.Popen(
            [sys.executable, "-m", "speechact.driver.cli", "stream", "--motion", REC,
             "--robot", str(SO101), "--bus", f"feetech:{chain.path}", "--quiet"],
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
            err = p.stderr.read()
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
            p.stderr.close()
    assert "speechact guard: the stream process died" in err and "(6 confirmed)" in err


def test_guard_feetech_torque_off_counts_a_mute_servo_as_unconfirmed():
    robot = load_robot(SO101)
    with chain_for_robot(robot) as chain:
        for s in chain.servos.values():
            s.set("torque_enable", 1)
        chain.set_fault("mute", 4)
        target = GuardTarget("feetech", tuple(range(1, 7)), port=chain.path, baud=1_000_000, series="sts")
        sent, confirmed = _feetech_torque_off(vars(target))
        assert sent == 3 and confirmed == [1, 2, 3, 5, 6]
        assert not any(chain.torque().values())  # the broadcast reached the mute one too
