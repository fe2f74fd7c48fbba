"""The robot sink with the SO-101 follower (six STS3215) on the Feetech pty mock: a recording
drives it within limits and it ends at neutral with torque off; with a LeRobot calibration the
servos get its homing offsets and the commands stay inside its ranges; faults are survived."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from speechact.driver.cli import main
from speechact.driver.sinks.robot import make_robot_sink
from speechact.driver.sources import MotionFileSource
from speechact.driver.stream import run_stream
from speechact.retarget_robot.calibration import apply_lerobot_calibration
from speechact.retarget_robot.description import example_robot_path, load_robot
from tests.conftest import TAKE1
from tests.driver.test_robot_sink import (
    HARD_FAULTS,
    Sampler,
    _check_end_state,
    _check_tracking,
    _check_wire,
)

SO101 = example_robot_path("so101_follower")
HOMING = {1: -200, 2: 150, 3: 0, 4: 300, 5: -50, 6: 100}


def _calibration(tmp_path):
    names = [j.name for j in load_robot(SO101).joints]
    cal = {
        n: {
            "id": i + 1,
            "drive_mode": 0,
            "homing_offset": HOMING[i + 1],
            "range_min": 1000,
            "range_max": 3000,
        }
        for i, n in enumerate(names)
    }
    path = tmp_path / "so101.json"
    path.write_text(json.dumps(cal))
    return path


def _stream(duration_s, *, faults=None, initial=None, calibration=None):
    sink, cleanup = make_robot_sink(
        SO101, "mock", faults=faults, initial_rad=initial, calibration=calibration
    )
    sink.open()
    chain = next(iter(sink.mocks.values()))
    chain.goal_log = []
    sampler = Sampler(chain)
    t0 = time.monotonic()
    try:
        stats = run_stream(MotionFileSource(TAKE1.with_suffix(".npz")), [sink], duration_s=duration_s)
    finally:
        sampler.stop()
        cleanup()
    return stats, sink, chain, sampler, t0


def test_so101_recording_drives_the_mock_and_ends_at_neutral_with_torque_off():
    robot = load_robot(SO101)
    initial = {j.name: float(np.clip(j.neutral_rad + 0.3, j.min_rad, j.max_rad)) for j in robot.joints}
    stats, sink, chain, sampler, t0 = _stream(3.5, initial=initial)
    assert stats["close_errors"] == [] and stats["reason"] == "duration reached"
    assert stats["limit_violations"] == 0
    assert not HARD_FAULTS & set(stats["faults"]), stats["faults"]
    assert stats["bus_hz"] == pytest.approx(100, rel=0.05)
    goals = _check_wire(robot, chain, period_s=0.01)
    for j in robot.joints:  # the start-up ramp begins where the servos were
        assert goals[j.name][0] == pytest.approx(initial[j.name], abs=0.01), j.name
    assert all(s.goal_violations == 0 for s in chain.servos.values())
    _check_tracking(robot, sampler, t0 + 2.2, t0 + 3.5, ["shoulder_lift", "elbow_flex"])
    _check_end_state(robot, chain)
    bus_stats = stats["sinks"]["robot"]["buses"]["arm"]
    assert bus_stats["phase"] == "done" and bus_stats["torque_off"] and not bus_stats["shutdown_timed_out"]


def test_so101_with_a_lerobot_calibration(tmp_path):
    cal = _calibration(tmp_path)
    robot = apply_lerobot_calibration(load_robot(SO101), cal)
    stats, sink, chain, sampler, t0 = _stream(2.5, calibration=cal)
    assert stats["close_errors"] == [] and stats["limit_violations"] == 0
    assert {sid: s.get("homing_offset") for sid, s in chain.servos.items()} == HOMING
    _check_wire(robot, chain, period_s=0.01)  # inside the calibrated ranges
    for j in robot.joints:
        assert j.min_rad >= (1000 - 2048) * j.model.rad_per_tick - 1e-9
    _check_end_state(robot, chain)


def test_so101_survives_servo_faults():
    robot = load_robot(SO101)
    stats, sink, chain, sampler, t0 = _stream(3.2, faults="silent:2@1.0-1.4,overload:3@1.2-1.6,crc:5@2.0-2.3")
    f = stats["faults"]
    assert f.get("timeout", 0) >= 1 and f.get("overload") == 1 and f.get("crc", 0) >= 1, f
    assert stats["recoveries"].get("recovered", 0) >= 2, stats["recoveries"]
    assert stats["limit_violations"] == 0 and stats["close_errors"] == []
    _check_wire(robot, chain, period_s=0.01)
    _check_end_state(robot, chain)


def test_stream_cli_takes_calibration_and_feetech_bus_errors(tmp_path, capsys):
    motion = str(TAKE1.with_suffix(".npz"))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"shoulder_pan": {"id": 1}}))
    for argv, word in (
        (["--robot", str(SO101), "--bus", "mock", "--calibration", str(bad)], "bad.json"),
        (["--robot", str(SO101), "--bus", "dynamixel:/dev/x"], "feetech"),
        (["--robot", str(SO101), "--bus", "feetech:/dev/speechact-no-such-port"], "no-such-port"),
    ):
        rc = main(["stream", "--motion", motion, "--duration", "1", "--quiet", *argv])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and word in err, err
