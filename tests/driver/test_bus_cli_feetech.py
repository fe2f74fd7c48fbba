"""`speechact bus scan --bus feetech:...` and `speechact mock-bus` with a Feetech robot."""

from __future__ import annotations

import json
import os

import pytest

from speechact.driver.cli import main
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.sim.feetech_chain import chain_for_robot
from tests.driver.test_bus_cli import _serve

SO101 = example_robot_path("so101_follower")


def test_feetech_scan_lists_every_servo(capsys):
    robot = load_robot(SO101)
    with chain_for_robot(robot, initial_rad={3: 0.7}) as chain:
        rc = main(
            ["bus", "scan", "--bus", f"feetech:{chain.path}@1000000", "--latency-ms", "8", "--ids", "0-9"]
        )
        out = capsys.readouterr().out
        assert rc == 0, out
        lines = [ln for ln in out.splitlines() if ln.strip() and ln.split()[0].isdigit()]
        assert [int(ln.split()[0]) for ln in lines] == [1, 2, 3, 4, 5, 6]
        assert "sts3215" in out and "777" in out and "found 6 servo(s)" in out
        rc = main(
            ["bus", "scan", "--bus", f"feetech:{chain.path}", "--latency-ms", "8", "--ids", "3", "--json"]
        )
        rows = json.loads(capsys.readouterr().out)
    assert rc == 0 and [r["servo_id"] for r in rows] == [3]
    assert rows[0]["position_rad"] == pytest.approx(0.7, abs=0.002) and rows[0]["status"] == []


@pytest.mark.parametrize(
    "argv, word",
    [
        (["bus", "scan", "--bus", "feetech:/dev/speechact-missing"], "speechact-missing"),
        (["bus", "scan", "--bus", "feetech:/dev/x", "--ids", "9-3"], "--ids"),
        (["bus", "scan", "--bus", "feetech:/dev/x@76800"], "76800"),
        (["bus", "scan", "--bus", "dynamixel:/dev/x", "--ids", "1-3"], "feetech"),
        (["bus", "scan", "--bus", "feetech:/dev/x", "--model", "AK80-6"], "--model applies to can"),
    ],
)
def test_bad_scan_arguments_give_one_line_errors(argv, word, capsys):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and word in err, err


def test_scan_help_says_how_can_is_scanned(capsys):
    with pytest.raises(SystemExit):
        main(["bus", "scan", "--help"])
    out = capsys.readouterr().out
    assert "feetech:PORT" in out and "can:INTERFACE:CHANNEL" in out and "goes limp" in out


def test_mock_bus_serves_a_feetech_chain_that_another_process_can_scan(capsys):
    proc, lines = _serve(SO101, "--duration", "30")
    try:
        path = lines[0].split(" on ")[1].strip()
        assert lines[0].startswith("feetech bus 'arm': 6 servos")
        assert main(["bus", "scan", "--bus", f"feetech:{path}", "--latency-ms", "8", "--ids", "1-6"]) == 0
        assert "found 6 servo(s)" in capsys.readouterr().out
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 143, err
    assert not os.path.exists(path)
