"""One contract for every bus: the real DynamixelBus and FeetechBus on their pty mocks, the real
CanMitBus on the virtual-CAN mock, and (marker ``hardware``, skipped by default) real ports named in
SPEECHACT_DXL_PORT=PORT[@BAUD] (+ SPEECHACT_DXL_ROBOT=robot.yaml), SPEECHACT_FEETECH_PORT=PORT[@BAUD]
(+ SPEECHACT_FEETECH_ROBOT=robot.yaml) or SPEECHACT_CAN=INTERFACE:CHANNEL
(+ SPEECHACT_CAN_ROBOT=robot.yaml). On hardware the tests move each joint by 0.1 rad."""

from __future__ import annotations

import dataclasses
import math
import os
import time

import numpy as np
import pytest

from speechact.driver.bus.base import BusTimeout
from speechact.driver.bus.can_mit import CanMitBus
from speechact.driver.bus.dynamixel import DynamixelBus
from speechact.driver.bus.feetech import FeetechBus
from speechact.driver.sinks.robot import MOCK_REPLY_TIMEOUT_MS
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.sim import feetech_chain
from speechact.sim.dxl_chain import chain_for_robot
from speechact.sim.mit_motors import motors_for_robot

CASES = [
    "dynamixel-pty",
    "can-virtual",
    "feetech-pty",
    pytest.param("dynamixel-hardware", marks=pytest.mark.hardware),
    pytest.param("feetech-hardware", marks=pytest.mark.hardware),
    pytest.param("can-hardware", marks=pytest.mark.hardware),
]


def _start_offsets(robot) -> dict[int, float]:
    """Servos are rarely at zero when a program starts: put them a little off, inside limits."""
    return {
        j.id: float(np.clip(j.neutral_rad + 0.05 * (-1) ** k, j.min_rad, j.max_rad))
        for k, j in enumerate(robot.joints)
    }


def _make(case: str, *, extra_joint: bool = False):
    """(bus, mock or None, robot) for a case; the mock is started, the bus is not opened."""
    if case == "dynamixel-pty":
        robot = load_robot(example_robot_path("dxl_upper_body"))
        mock = chain_for_robot(robot, initial_rad=_start_offsets(robot)).start()
        joints = list(robot.joints)
        if extra_joint:
            joints.append(dataclasses.replace(joints[0], name="ghost", id=99))
        return DynamixelBus(robot.buses[0], joints, port=mock.path, latency_timer_ms=4.0), mock, robot
    if case == "feetech-pty":
        robot = load_robot(example_robot_path("so101_follower"))
        mock = feetech_chain.chain_for_robot(robot, initial_rad=_start_offsets(robot)).start()
        joints = list(robot.joints)
        if extra_joint:
            joints.append(dataclasses.replace(joints[0], name="ghost", id=99))
        return FeetechBus(robot.buses[0], joints, port=mock.path, latency_timer_ms=8.0), mock, robot
    if case == "feetech-hardware":
        spec = os.environ.get("SPEECHACT_FEETECH_PORT")
        if not spec:
            pytest.skip("set SPEECHACT_FEETECH_PORT=PORT[@BAUD] to run against real Feetech servos")
        port, _, baud = spec.partition("@")
        robot = load_robot(os.environ.get("SPEECHACT_FEETECH_ROBOT", example_robot_path("so101_follower")))
        bus = FeetechBus(robot.buses[0], robot.joints, port=port, baud=int(baud) if baud else None)
        return bus, None, robot
    if case == "can-virtual":
        robot = load_robot(example_robot_path("can_mit_arms"))
        mock = motors_for_robot(robot, initial_rad=_start_offsets(robot)).start()
        joints = list(robot.joints)
        if extra_joint:
            joints.append(dataclasses.replace(joints[0], name="ghost", id=99))
        # the in-process mock's replies wait on thread scheduling: the same timeout as `--bus mock`
        opts = {"interface": "virtual", "channel": mock.channel, "reply_timeout_ms": MOCK_REPLY_TIMEOUT_MS}
        bus = CanMitBus(robot.buses[0], joints, **opts)
        return bus, mock, robot
    if case == "dynamixel-hardware":
        spec = os.environ.get("SPEECHACT_DXL_PORT")
        if not spec:
            pytest.skip("set SPEECHACT_DXL_PORT=PORT[@BAUD] to run against real Dynamixels")
        port, _, baud = spec.partition("@")
        robot = load_robot(os.environ.get("SPEECHACT_DXL_ROBOT", example_robot_path("dxl_upper_body")))
        return (
            DynamixelBus(robot.buses[0], robot.joints, port=port, baud=int(baud) if baud else None),
            None,
            robot,
        )
    spec = os.environ.get("SPEECHACT_CAN")
    if not spec:
        pytest.skip("set SPEECHACT_CAN=INTERFACE:CHANNEL to run against real MIT-mode motors")
    interface, _, channel = spec.partition(":")
    robot = load_robot(os.environ.get("SPEECHACT_CAN_ROBOT", example_robot_path("can_mit_arms")))
    return CanMitBus(robot.buses[0], robot.joints, interface=interface, channel=channel), None, robot


@pytest.fixture(params=CASES)
def case(request):
    bus, mock, robot = _make(request.param)
    try:
        yield bus, mock, robot
    finally:
        try:
            bus.set_torque(False)
        finally:
            bus.close()
            if mock is not None:
                mock.close()


def _hold(bus, positions: dict[str, float], seconds: float, hz: float = 100.0) -> None:
    """Write the same goals at a control rate (MIT motors disable themselves without commands)."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        bus.write_positions(positions)
        bus.poll(time.monotonic())
        time.sleep(1.0 / hz)


def _read_all(bus, names, tries: int = 3) -> dict[str, float]:
    """Present positions of every joint: a reply that misses its round on a loaded host (it is
    counted as late) is picked up by the next read."""
    got: dict[str, float] = {}
    for _ in range(tries):
        got.update(bus.read_positions())
        if set(names) <= set(got):
            break
    return got


def test_open_reads_every_joint(case):
    bus, _, robot = case
    bus.open()
    pos = _read_all(bus, robot.joint_names)
    assert set(pos) == set(robot.joint_names)
    for j in robot.joints:
        lo, hi = j.reachable_rad
        assert math.isfinite(pos[j.name]) and lo - 1e-6 <= pos[j.name] <= hi + 1e-6
    assert set(bus.health().values()) == {"ok"}


def test_torque_on_holds_the_present_position(case):
    bus, _, robot = case
    bus.open()
    before = _read_all(bus, robot.joint_names)
    bus.set_torque(True)
    _hold(bus, before, 0.4)
    after = _read_all(bus, robot.joint_names)
    for n in robot.joint_names:
        assert after[n] == pytest.approx(before[n], abs=0.03), n


def test_written_goals_are_reached(case):
    bus, _, robot = case
    bus.open()
    start = _read_all(bus, robot.joint_names)
    bus.set_torque(True)
    goal = {}
    for j in robot.joints:
        step = 0.1 if start[j.name] + 0.1 <= j.max_rad else -0.1
        goal[j.name] = start[j.name] + step
    _hold(bus, goal, 1.2)
    got = _read_all(bus, robot.joint_names)
    for n in robot.joint_names:
        assert got[n] == pytest.approx(goal[n], abs=0.03), n
    assert not {k: v for k, v in bus.fault_counts.items() if k != "late"}


def test_torque_off_and_close_are_safe_to_repeat(case):
    bus, _, robot = case
    bus.open()
    bus.set_torque(True)
    _hold(bus, bus.read_positions(), 0.1)
    bus.set_torque(False)
    bus.set_torque(False)
    bus.close()
    bus.close()
    assert bus.read_positions() == {}
    assert not bus.connected


def test_torque_really_goes_off(case):
    bus, mock, robot = case
    if mock is None:
        pytest.skip("needs the mock to look inside the servos")
    bus.open()
    bus.set_torque(True)
    _hold(bus, bus.read_positions(), 0.1)
    assert all(mock.torque().values())
    bus.set_torque(False)
    assert not any(mock.torque().values())


@pytest.mark.parametrize("which", ["dynamixel-pty", "can-virtual", "feetech-pty"])
def test_a_missing_servo_fails_open_with_a_timeout(which):
    bus, mock, _ = _make(which, extra_joint=True)
    try:
        with pytest.raises(BusTimeout, match="ghost"):
            bus.open()
        assert not bus.connected
    finally:
        bus.close()
        mock.close()
