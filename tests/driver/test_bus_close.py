"""``close()`` turns torque off on every bus kind, within ``torque_off_timeout_s``: with healthy
servos, with servos that stopped answering (they are reported, the others go limp) and with a
port that vanished (close returns at once and reports every joint)."""

from __future__ import annotations

import dataclasses
import time

import pytest

from speechact.driver.bus.base import BusTimeout
from speechact.driver.bus.can_mit import CanMitBus
from speechact.driver.bus.dynamixel import DynamixelBus
from speechact.driver.bus.feetech import FeetechBus
from speechact.driver.bus.servo_bus import ServoState
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.sim import dxl_chain, feetech_chain, mit_motors

KINDS = ["dynamixel", "feetech", "can"]
SERIAL = {
    "dynamixel": ("dxl_upper_body", dxl_chain, DynamixelBus),
    "feetech": ("so101_follower", feetech_chain, FeetechBus),
}
# Scheduling slack on a loaded 2-core host, on top of the bound the bus promises (its time
# limit plus one reply timeout).
SLACK_S = 0.5


def _rig(kind: str, *, torque_off_timeout_s: float = 2.0, reply_ms: float = 20.0, ghost: bool = False):
    """(bus, mock, robot, one reply timeout in s): a started mock and a bus on it, not opened.
    ``reply_ms`` sets the status / reply timeout, long enough that a chain that stopped
    answering would overrun the time limit without it. ``ghost``: one more joint, on an id
    nobody answers."""
    if kind in SERIAL:
        example, chains, driver = SERIAL[kind]
        robot = load_robot(example_robot_path(example))
        mock = chains.chain_for_robot(robot).start()
        bus = driver(
            robot.buses[0],
            _joints(robot, ghost),
            port=mock.path,
            latency_timer_ms=reply_ms / 2,
            torque_off_timeout_s=torque_off_timeout_s,
        )
        return bus, mock, robot, (reply_ms + 2.0) / 1000.0
    robot = load_robot(example_robot_path("can_mit_arms"))
    mock = mit_motors.motors_for_robot(robot).start()
    bus = CanMitBus(
        robot.buses[0],
        _joints(robot, ghost),
        interface="virtual",
        channel=mock.channel,
        reply_timeout_ms=max(reply_ms, 15.0),
        torque_off_timeout_s=torque_off_timeout_s,
    )
    return bus, mock, robot, max(reply_ms, 15.0) / 1000.0


def _joints(robot, ghost: bool) -> list:
    joints = list(robot.joints)
    if ghost:
        joints.append(dataclasses.replace(joints[0], name="ghost", id=99))
    return joints


def _hold(bus, seconds: float) -> None:
    goals = {n: p for n, p in bus.read_positions().items()}
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        bus.write_positions(goals)
        bus.poll(time.monotonic())
        time.sleep(0.01)


def _ids(robot, names) -> set[int]:
    return {j.id for j in robot.joints if j.name in names}


@pytest.mark.parametrize("kind", KINDS)
def test_close_turns_torque_off_without_set_torque(kind):
    bus, mock, robot, _ = _rig(kind)
    try:
        bus.open()
        bus.set_torque(True)
        _hold(bus, 0.15)
        assert all(mock.torque().values())
        bus.close()  # no set_torque(False) first: close() itself is the last word
        assert not any(mock.torque().values())
        assert bus.torque_off_unconfirmed == () and bus.torque_off_sent
        assert not bus.connected and bus.health() == {n: "closed" for n in robot.joint_names}
        bus.close()  # idempotent
    finally:
        bus.close()
        mock.close()


@pytest.mark.parametrize("kind", KINDS)
def test_close_is_bounded_with_servos_that_stopped_answering(kind):
    """Every servo but one goes silent: each costs a reply timeout per round, more than the limit
    in all; close() returns within the limit (+ one reply timeout) and reports the silent ones."""
    limit_s = 0.15
    bus, mock, robot, reply_s = _rig(kind, torque_off_timeout_s=limit_s, reply_ms=80.0)
    try:
        bus.open()
        bus.set_torque(True)
        _hold(bus, 0.1)
        keep = robot.joints[0]
        silent = [j for j in robot.joints if j is not keep]
        for j in silent:
            mock.set_fault("silent", j.id)
        t0 = time.monotonic()
        bus.close()
        took = time.monotonic() - t0
        assert took < limit_s + 2 * reply_s + SLACK_S, took
        assert keep.name not in bus.torque_off_unconfirmed
        assert set(bus.torque_off_unconfirmed) <= {j.name for j in silent}
        assert bus.torque_off_unconfirmed  # at least the first silent ones were asked and missed
        assert not mock.torque()[keep.id]
    finally:
        bus.close()
        mock.close()


@pytest.mark.parametrize("kind", ["dynamixel", "feetech"])
def test_close_with_a_vanished_port_returns_at_once_and_reports_every_joint(kind):
    bus, mock, robot, reply_s = _rig(kind, torque_off_timeout_s=0.3)
    try:
        bus.open()
        bus.set_torque(True)
        _hold(bus, 0.1)
        mock.vanish()
        _hold(bus, 0.05)  # the bus notices: the port is lost
        t0 = time.monotonic()
        bus.close()
        took = time.monotonic() - t0
        assert took < 0.3 + reply_s + SLACK_S, took
        assert set(bus.torque_off_unconfirmed) == set(robot.joint_names)
        assert not bus.torque_off_sent
    finally:
        bus.close()
        mock.close()


def test_can_close_with_a_quiet_bus_reports_every_motor():
    """A CAN bus that went quiet (adapter or cable lost) still carries frames: close sends the
    exit frames, bounded by the limit, and reports every motor unconfirmed."""
    bus, mock, robot, reply_s = _rig("can", torque_off_timeout_s=0.2)
    try:
        bus.open()
        bus.set_torque(True)
        _hold(bus, 0.1)
        mock.vanish()
        t0 = time.monotonic()
        bus.close()
        took = time.monotonic() - t0
        assert took < 0.2 + 2 * reply_s + SLACK_S, took
        assert set(bus.torque_off_unconfirmed) == set(robot.joint_names)
    finally:
        bus.close()
        mock.close()


def test_states_are_an_enum_reported_by_value():
    bus, mock, robot, _ = _rig("can")
    try:
        bus.open()
        rec = bus._servos[robot.joints[0].name]
        assert rec.state is ServoState.OK and bus.health()[rec.name] == "ok"
        assert type(bus.health()[rec.name]) is str
    finally:
        bus.close()
        mock.close()


def test_a_bad_time_limit_and_a_wrong_model_are_errors():
    robot = load_robot(example_robot_path("can_mit_arms"))
    with pytest.raises(ValueError, match="torque_off_timeout_s"):
        CanMitBus(robot.buses[0], robot.joints, interface="virtual", channel="x", torque_off_timeout_s=0)
    dxl = load_robot(example_robot_path("dxl_upper_body"))
    with pytest.raises(ValueError, match="is not a mit model"):
        CanMitBus(robot.buses[0], dxl.joints[:1], interface="virtual", channel="x")


def _enabled(mock) -> dict[int, bool]:
    """Which simulated units have their drive on (servo torque enable; MIT motor enabled)."""
    if hasattr(mock, "motors"):
        return {i: m.enabled for i, m in mock.motors.items()}
    return mock.torque()


@pytest.mark.parametrize("kind", KINDS)
def test_a_failed_open_leaves_no_servo_enabled(kind):
    """A missing servo fails open() after the others were reached (CAN: they entered MIT mode,
    enabled): they get their torque-off before the link is closed."""
    bus, mock, robot, _ = _rig(kind, torque_off_timeout_s=0.5, ghost=True)
    try:
        with pytest.raises(BusTimeout, match="ghost"):
            bus.open()
        assert not bus.connected
        assert not any(_enabled(mock).values())
        assert "ghost" in bus.torque_off_unconfirmed
    finally:
        bus.close()
        mock.close()
