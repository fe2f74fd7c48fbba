"""`speechact bus scan` and `speechact mock-bus` (serving in another process, faults, preview)."""

from __future__ import annotations

import json
import os
import random
import select
import subprocess
import sys
import time

import pytest

from speechact.driver.bus.can_mit import CanMitBus
from speechact.driver.cli import main
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.sim.dxl_chain import chain_for_robot
from tests.conftest import TAKE1

DXL = example_robot_path("dxl_upper_body")
CAN = example_robot_path("can_mit_arms")


def test_bus_scan_lists_every_servo(capsys):
    robot = load_robot(DXL)
    with chain_for_robot(robot, initial_rad={1: -0.5}) as chain:
        rc = main(["bus", "scan", "--bus", f"dynamixel:{chain.path}@1000000", "--latency-ms", "4"])
        out = capsys.readouterr().out
        assert rc == 0
        lines = [ln for ln in out.splitlines() if ln.strip() and ln.split()[0].isdigit()]
        assert [int(ln.split()[0]) for ln in lines] == sorted(j.id for j in robot.joints)
        assert "XL330-M288" in out and "found 14 servo(s)" in out
        rc = main(["bus", "scan", "--bus", f"dynamixel:{chain.path}", "--latency-ms", "4", "--json"])
        rows = json.loads(capsys.readouterr().out)
        assert (
            rc == 0 and rows[0]["servo_id"] == 1 and rows[0]["position_rad"] == pytest.approx(-0.5, abs=0.002)
        )


@pytest.mark.parametrize(
    "argv, word",
    [
        (["bus", "scan", "--bus", "can:speechact-no-such-interface:can0"], "speechact-no-such-interface"),
        (["bus", "scan", "--bus", "rs485:/dev/ttyUSB0"], "known: mock, can, dynamixel, feetech"),
        (["bus", "scan", "--bus", "mock"], "mock-bus"),
        (["bus", "scan", "--bus", "dynamixel:/dev/speechact-missing"], "speechact-missing"),
        (["mock-bus", "--robot", str(DXL), "--faults", "silent:x"], "silent:x"),
        (["mock-bus", "--robot", str(DXL), "--preview", "x.png"], "--motion"),
        (["mock-bus", "--robot", "no-such-robot.yaml"], "no-such-robot.yaml"),
    ],
)
def test_bad_arguments_give_one_line_errors(argv, word, capsys):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and word in err, err


def test_bus_without_an_action_prints_help(capsys):
    assert main(["bus"]) == 2
    assert "scan" in capsys.readouterr().out


def _serve(robot_path, *extra):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "speechact.driver.cli",
            "mock-bus",
            "--robot",
            str(robot_path),
            "--quiet",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    deadline = time.monotonic() + 20
    lines = []
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.5)
        if ready:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if " on " in line:  # the first line names the address; the rest may sit in the buffer
                return proc, lines
    proc.kill()
    proc.communicate(timeout=10)
    raise AssertionError(f"mock-bus printed no address: {lines}")


def test_mock_bus_serves_a_chain_that_another_process_can_scan(capsys):
    proc, lines = _serve(DXL, "--duration", "30")
    try:
        path = lines[0].split(" on ")[1].strip()
        assert main(["bus", "scan", "--bus", f"dynamixel:{path}", "--latency-ms", "4"]) == 0
        assert "found 14 servo(s)" in capsys.readouterr().out
    finally:
        proc.terminate()  # SIGTERM: the mock stops cleanly, and says it was a signal (128 + 15)
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 143, err
    assert not os.path.exists(path)  # the pty link is gone once the mock stops


def test_mock_bus_serves_mit_motors_over_udp_multicast():
    group = f"ff01::5350:{random.randint(1, 0xFFFF):x}"  # interface-local: the test stays on this machine
    robot = load_robot(CAN)
    proc, _ = _serve(CAN, "--duration", "30", "--can-channel", group)
    bus = CanMitBus(
        robot.buses[0], robot.joints, interface="udp_multicast", channel=group, reply_timeout_ms=50
    )
    try:
        bus.open()
        assert set(bus.read_positions()) == set(robot.joint_names)
        bus.set_torque(False)
    finally:
        bus.close()
        proc.terminate()
        proc.communicate(timeout=15)
    assert proc.returncode == 143


def test_mock_bus_preview_writes_a_png(tmp_path, capsys):
    out = tmp_path / "p.png"
    rc = main(
        ["mock-bus", "--robot", str(DXL), "--motion", str(TAKE1.with_suffix(".npz")), "--preview", str(out)]
    )
    assert rc == 0 and out.read_bytes()[:4] == b"\x89PNG"
    assert "all within limits: True" in capsys.readouterr().out
