"""DynamixelBus on the real dynamixel-sdk against the pty mock: configuration and every fault."""

from __future__ import annotations

import time

import pytest

from speechact.driver.bus.base import BusDisconnected, BusError, CorruptReply, ServoError
from speechact.driver.bus.dynamixel import DynamixelBus, scan
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.sim.dxl_chain import chain_for_robot

ROBOT = load_robot(example_robot_path("dxl_upper_body"))


@pytest.fixture
def rig():
    chain = chain_for_robot(ROBOT).start()
    bus = DynamixelBus(
        ROBOT.buses[0],
        ROBOT.joints,
        port=chain.path,
        latency_timer_ms=4.0,
        late_ms=5.0,
        reconnect_timeout_s=1.0,
    )
    try:
        yield bus, chain
    finally:
        bus.close()
        chain.close()


def _tick_until(bus, pred, timeout_s=3.0, goals=None):
    """Run write/read/poll like the control loop until ``pred()`` or the timeout; returns pred()."""
    t_end = time.monotonic() + timeout_s
    goals = goals or {n: 0.0 for n in bus.joint_names}
    while time.monotonic() < t_end:
        bus.write_positions(goals)
        bus.read_positions()
        bus.poll(time.monotonic())
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_open_configures_the_servos(rig):
    bus, chain = rig
    bus.open()
    j = ROBOT.joint("neck_tilt")
    sid = j.id
    assert chain.register(sid, "return_delay_time") == 0
    assert chain.register(sid, "operating_mode") == 3
    assert chain.register(sid, "bus_watchdog") == ROBOT.buses[0].bus_watchdog_ms // 20
    assert chain.register(sid, "profile_velocity") > 0 and chain.register(sid, "profile_acceleration") > 0
    lo, hi = chain.register(sid, "min_position_limit"), chain.register(sid, "max_position_limit")
    assert j.model.ticks_to_rad(lo) >= j.min_rad - 1e-9 and j.model.ticks_to_rad(hi) <= j.max_rad + 1e-9
    assert hi - lo > 0.9 * (j.max_rad - j.min_rad) / j.model.rad_per_tick
    assert bus.register("neck_tilt", "bus_watchdog") == 5


def test_goals_are_clipped_to_the_servo_limits(rig):
    bus, chain = rig
    bus.open()
    bus.set_torque(True)
    bus.write_positions({"mouth": 5.0})  # far outside 0..0.6: the bus never sends it past the limit
    time.sleep(0.05)
    assert chain.servos[ROBOT.joint("mouth").id].goal_violations == 0
    assert ROBOT.joint("mouth").model.ticks_to_rad(chain.register(4, "goal_position")) <= 0.6 + 1e-9


def test_scan_lists_id_model_position():
    with chain_for_robot(ROBOT, initial_rad={11: 0.4}) as chain:
        found = scan(chain.path, 1_000_000, latency_timer_ms=4.0)
    assert [r.servo_id for r in found] == sorted(j.id for j in ROBOT.joints)
    by_id = {r.servo_id: r for r in found}
    assert by_id[4].model == "XL330-M288" and by_id[1].model == "XM430-W350"
    assert by_id[11].position_rad == pytest.approx(0.4, abs=0.002)


def test_wrong_model_is_refused():
    with chain_for_robot(ROBOT) as chain:
        chain.servos[2].model = chain.servos[4].model  # an XL330 where the YAML says XM430
        chain.servos[2].set("model_number", 1200)
        bus = DynamixelBus(ROBOT.buses[0], ROBOT.joints, port=chain.path, latency_timer_ms=4.0)
        with pytest.raises(BusError, match="neck_tilt.*1200.*XL330-M288"):
            bus.open()
        bus.close()


def test_silent_servo_is_reported_others_keep_moving_then_recovers(rig):
    bus, chain = rig
    bus.open()
    bus.set_torque(True)
    chain.set_fault("silent", 3)
    assert _tick_until(bus, lambda: bus.health()["neck_roll"] == "silent")
    ev = [e for e in bus.take_events() if e.kind == "timeout"]
    assert ev and ev[0].joint == "neck_roll"
    goals = {n: 0.2 for n in bus.joint_names}
    t0 = time.monotonic()
    pos = {}
    while time.monotonic() - t0 < 1.0:
        bus.write_positions(goals)
        pos = bus.read_positions()
        time.sleep(0.01)
    assert "neck_roll" not in pos and pos["neck_pan"] == pytest.approx(0.2, abs=0.02)
    chain.set_fault("silent", 3, False)
    assert _tick_until(bus, lambda: bus.health()["neck_roll"] == "ok", goals=goals)
    assert any(e.kind == "recovered" and e.joint == "neck_roll" for e in bus.take_events())
    assert chain.torque()[3]


@pytest.mark.parametrize("fault, bit_name", [("overload", "overload"), ("overheat", "overheating")])
def test_hardware_error_reported_with_bits_then_reboot_recovers(rig, fault, bit_name):
    bus, chain = rig
    bus.open()
    bus.set_torque(True)
    chain.set_fault(fault, 12)
    assert _tick_until(bus, lambda: bus.health()["l_shoulder_roll"].startswith("error"))
    errs = [e.error for e in bus.take_events() if isinstance(e.error, ServoError)]
    assert errs and errs[0].joint == "l_shoulder_roll" and bit_name in errs[0].names
    assert errs[0].bits == (0x20 if fault == "overload" else 0x04)
    assert bus.health()["l_shoulder_roll"] == f"error:{bit_name}"
    time.sleep(0.6)  # still faulted: reboots do not bring it back while the fault lasts
    _tick_until(bus, lambda: False, timeout_s=0.5)
    assert bus.health()["l_shoulder_roll"] != "ok"
    chain.set_fault(fault, 12, False)
    assert _tick_until(bus, lambda: bus.health()["l_shoulder_roll"] == "ok")
    assert chain.servos[12].rebooted >= 1 and chain.torque()[12]


def test_corrupt_crc_is_counted_and_survived(rig):
    bus, chain = rig
    bus.open()
    chain.set_fault("crc", 14)
    _tick_until(bus, lambda: bus.fault_counts.get("crc", 0) > 0, timeout_s=2.0)
    assert bus.fault_counts.get("crc", 0) > 0
    assert any(isinstance(e.error, CorruptReply) for e in bus.take_events())
    pos = bus.read_positions()
    assert "neck_pan" in pos and "r_wrist" in pos  # servos after it in the chain still read
    chain.set_fault("crc", 14, False)
    assert _tick_until(bus, lambda: bus.health()["l_elbow"] == "ok")


def test_late_replies_are_reported(rig):
    bus, chain = rig
    bus.open()
    chain.set_fault("late", 13, value=7.0)  # later than usual, inside the status timeout
    assert _tick_until(bus, lambda: bus.fault_counts.get("late", 0) > 0, timeout_s=2.0)
    assert "l_shoulder_yaw" in bus.read_positions()
    chain.set_fault("late", 13, value=40.0)  # past the timeout: the servo looks silent, then returns
    assert _tick_until(bus, lambda: bus.health()["l_shoulder_yaw"] == "silent")
    chain.set_fault("late", 13, False)
    assert _tick_until(bus, lambda: bus.health()["l_shoulder_yaw"] == "ok")


def test_port_vanishing_reconnects_and_clears_the_tripped_watchdog(rig):
    bus, chain = rig
    bus.open()
    bus.set_torque(True)
    chain.vanish()
    assert _tick_until(bus, lambda: not bus.connected, timeout_s=1.0)
    time.sleep(0.3)  # longer than the 100 ms Bus Watchdog: the servos stop by themselves
    assert chain.register(1, "bus_watchdog") == -1
    chain.restore()
    assert _tick_until(bus, lambda: bus.connected and set(bus.health().values()) == {"ok"})
    counts = bus.fault_counts
    assert counts.get("disconnect") == 1 and bus.recovery_counts.get("reconnect") == 1
    assert "reconnect" not in counts  # a recovery is not a fault
    assert chain.register(1, "bus_watchdog") == 5 and all(chain.torque().values())
    assert _tick_until(
        bus, lambda: abs(chain.positions_rad()[1] - 0.1) < 0.01, goals={n: 0.1 for n in bus.joint_names}
    )


def test_port_gone_for_good_raises_disconnected(rig):
    bus, chain = rig
    bus.open()
    chain.vanish()
    t0 = time.monotonic()
    with pytest.raises(BusDisconnected, match="giving up"):
        while time.monotonic() - t0 < 5.0:
            bus.write_positions({n: 0.0 for n in bus.joint_names})
            bus.read_positions()
            bus.poll(time.monotonic())
            time.sleep(0.02)
    assert 0.9 < time.monotonic() - t0 < 2.5
