"""`speechact bus scan --bus can:INTERFACE:CHANNEL` on the simulated MIT motors (virtual CAN):
the motors that answer are listed, nothing moves, a faulted motor shows its state."""

from __future__ import annotations

import json

import pytest

from speechact.driver.bus.can_scan import scan
from speechact.driver.cli import main
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.sim.mit_motors import motors_for_robot

ROBOT = load_robot(example_robot_path("can_mit_arms"))


@pytest.fixture
def bank():
    with motors_for_robot(ROBOT, initial_rad={3: 0.4}) as b:
        yield b


def test_scan_lists_every_motor_and_moves_none(bank):
    before = bank.positions_rad()
    found = scan("virtual", bank.channel, ids=range(1, 12), model=ROBOT.joints[0].model.name)
    assert [r.servo_id for r in found] == sorted(j.id for j in ROBOT.joints)
    by_id = {r.servo_id: r for r in found}
    assert by_id[3].position_rad == pytest.approx(0.4, abs=1e-3)
    assert all(r.reply == ROBOT.joints[0].model.reply for r in found)
    assert {r.reply_id for r in found} == {j.mit_reply_id for j in ROBOT.joints}
    assert not any(bank.torque().values())  # nobody was enabled
    after = bank.positions_rad()
    assert all(after[i] == pytest.approx(before[i], abs=1e-3) for i in before)


def test_scan_shows_a_faulted_motor_and_skips_a_silent_one(bank):
    bank.set_fault("overload", 2)
    bank.set_fault("silent", 4)
    found = {r.servo_id: r for r in scan("virtual", bank.channel, ids=range(1, 9))}
    assert 4 not in found and set(found) == {1, 2, 3, 5, 6, 7, 8}
    if ROBOT.joints[0].model.reply == "damiao":
        assert found[2].state == "overload" and found[1].state == "disabled"
    assert found[1].position_rad is None  # no --model: positions are not guessed


def test_scan_cli_table_and_json(bank, capsys):
    rc = main(["bus", "scan", "--bus", f"can:virtual:{bank.channel}", "--ids", "1-10"])
    out = capsys.readouterr().out
    assert rc == 0, out
    lines = [ln for ln in out.splitlines() if ln.strip() and ln.split()[0].isdigit()]
    assert [int(ln.split()[0]) for ln in lines] == list(range(1, 9))
    assert f"found 8 servo(s) on can:virtual:{bank.channel}" in out
    model = ROBOT.joints[0].model.name
    rc = main(
        ["bus", "scan", "--bus", f"can:virtual:{bank.channel}", "--ids", "3", "--model", model, "--json"]
    )
    rows = json.loads(capsys.readouterr().out)
    assert rc == 0 and [r["servo_id"] for r in rows] == [3]
    assert rows[0]["position_rad"] == pytest.approx(0.4, abs=1e-3)


def test_scan_cli_nothing_found_and_bad_model(bank, capsys):
    assert main(["bus", "scan", "--bus", f"can:virtual:{bank.channel}", "--ids", "20-22"]) == 1
    assert "found 0 servo(s)" in capsys.readouterr().out
    rc = main(["bus", "scan", "--bus", f"can:virtual:{bank.channel}", "--model", "AK99"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "AK99" in err and "AK80-6" in err
