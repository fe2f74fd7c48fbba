"""CanMitBus on python-can against simulated MIT motors on the virtual interface: every fault."""

from __future__ import annotations

import time

import pytest

from speechact.driver.bus.base import BusDisconnected, BusError, CorruptReply, ServoError
from speechact.driver.bus.can_mit import CanMitBus
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.sim.mit_motors import motors_for_robot

ROBOT = load_robot(example_robot_path("can_mit_arms"))


@pytest.fixture
def rig():
    bank = motors_for_robot(ROBOT).start()
    bus = CanMitBus(
        ROBOT.buses[0], ROBOT.joints, interface="virtual", channel=bank.channel, reconnect_timeout_s=1.0
    )
    try:
        yield bus, bank
    finally:
        bus.close()
        bank.close()


def _run(bus, seconds, goals=None, until=None):
    goals = goals or {n: 0.1 for n in bus.joint_names}
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        bus.write_positions(goals)
        bus.poll(time.monotonic())
        if until is not None and until():
            return True
        time.sleep(0.005)
    return until() if until else None


def test_commands_drive_the_motors_with_the_joint_gains(rig):
    bus, bank = rig
    bus.open()
    assert not any(bank.torque().values())  # entered with zero gains: nothing moves yet
    bus.set_torque(True)
    _run(bus, 1.0, {n: 0.3 for n in bus.joint_names})
    for j in ROBOT.joints:
        m = bank.motors[j.id]
        assert m.kp == pytest.approx(j.kp, rel=0.01) and m.kd == pytest.approx(j.kd, rel=0.01)
        assert m.p_rad == pytest.approx(0.3, abs=0.02)
    assert bus.read_positions()["l_elbow"] == pytest.approx(0.3, abs=0.02)


def test_motor_timeout_disables_motors_when_the_host_goes_quiet(rig):
    bus, bank = rig
    bus.open()
    bus.set_torque(True)
    _run(bus, 0.2)
    time.sleep(ROBOT.buses[0].motor_timeout_ms / 1000 + 0.1)  # the host "dies"
    assert not any(m.enabled for m in bank.motors.values())
    assert bank.counts.get("motor_timeout") == len(ROBOT.joints)


def test_silent_motor_timeout_then_recovery(rig):
    bus, bank = rig
    bus.open()
    bus.set_torque(True)
    bank.set_fault("silent", 6)
    assert _run(bus, 1.0, until=lambda: bus.health()["r_shoulder_roll"] == "silent")
    assert [e.joint for e in bus.take_events() if e.kind == "timeout"] == ["r_shoulder_roll"]
    _run(bus, 0.5, {n: -0.1 for n in bus.joint_names})
    assert bank.motors[5].p_rad == pytest.approx(-0.1, abs=0.02)  # the others keep moving
    bank.set_fault("silent", 6, False)
    assert _run(bus, 1.5, until=lambda: bus.health()["r_shoulder_roll"] == "ok")
    assert bus.recovery_counts.get("recovered") == 1 and "recovered" not in bus.fault_counts


@pytest.mark.parametrize("fault, name", [("overheat", "mos_overheat"), ("overload", "overload")])
def test_error_state_reported_then_cleared(rig, fault, name):
    bus, bank = rig
    bus.open()
    bus.set_torque(True)
    bank.set_fault(fault, 3)
    assert _run(bus, 1.0, until=lambda: bus.health()["l_shoulder_yaw"] == f"error:{name}")
    errs = [e.error for e in bus.take_events() if isinstance(e.error, ServoError)]
    assert errs[0].joint == "l_shoulder_yaw" and errs[0].names == [name]
    _run(bus, 0.5)
    assert bus.health()["l_shoulder_yaw"].startswith("error")  # latched while the fault lasts
    bank.set_fault(fault, 3, False)
    assert _run(bus, 1.5, until=lambda: bus.health()["l_shoulder_yaw"] == "ok")
    assert bank.motors[3].enabled


def test_malformed_and_late_replies(rig):
    bus, bank = rig
    bus.open()
    bus.set_torque(True)
    bank.set_fault("crc", 2)
    assert _run(bus, 1.0, until=lambda: bus.fault_counts.get("crc", 0) >= 3)
    assert any(isinstance(e.error, CorruptReply) and e.joint == "l_shoulder_roll" for e in bus.take_events())
    bank.set_fault("crc", 2, False)
    assert _run(bus, 1.5, until=lambda: bus.health()["l_shoulder_roll"] == "ok")
    bank.set_fault("late", 4, value=8.0)
    assert _run(bus, 1.0, until=lambda: bus.fault_counts.get("late", 0) > 0)
    bank.set_fault("late", 4, False)
    assert _run(bus, 1.5, until=lambda: set(bus.health().values()) == {"ok"})


def test_bus_going_quiet_reconnects(rig):
    bus, bank = rig
    bus.open()
    bus.set_torque(True)
    bank.vanish()
    assert _run(bus, 2.0, until=lambda: not bus.connected)
    bank.restore()
    assert _run(bus, 2.0, until=lambda: bus.connected and set(bus.health().values()) == {"ok"})
    assert bus.fault_counts.get("disconnect") == 1 and bus.recovery_counts.get("reconnect") == 1
    _run(bus, 0.8, {n: 0.25 for n in bus.joint_names})
    assert bank.motors[1].p_rad == pytest.approx(0.25, abs=0.02)


def test_interface_error_reconnects(rig):
    bus, bank = rig
    bus.open()
    bus.set_torque(True)
    bus.raw_bus().shutdown()  # the interface goes away under the driver
    assert _run(bus, 2.0, until=lambda: bus.recovery_counts.get("reconnect") == 1)
    assert "CanOperationError" in [e for e in bus.take_events() if e.kind == "disconnect"][0].message


def test_bus_gone_for_good_raises(rig):
    bus, bank = rig
    bus.open()
    bank.vanish()
    t0 = time.monotonic()
    with pytest.raises(BusDisconnected, match="giving up"):
        _run(bus, 6.0)
    assert time.monotonic() - t0 < 3.0


def test_set_zero_is_calibration_only(rig):
    bus, bank = rig
    bus.open()
    bank.motors[4].p_rad = 0.7  # the elbow sits away from its encoder zero
    bus.set_torque(True)
    with pytest.raises(BusError, match="torque off"):
        bus.set_zero("l_elbow")
    bus.set_torque(False)
    assert bus.set_zero("l_elbow") == pytest.approx(0.0, abs=0.001)
    assert bank.motors[4].p_rad == pytest.approx(0.0, abs=1e-9)
