"""FeetechBus on the real scservo_sdk against the pty mock: configuration, the EEPROM lock, every
fault, SCS byte order, scan, and the sign-magnitude codec."""

from __future__ import annotations

import dataclasses
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from speechact.driver.bus.base import BusDisconnected, BusError, CorruptReply, ServoError
from speechact.driver.bus.feetech import PROFILE_MARGIN, FeetechBus, scan
from speechact.errors import InputError
from speechact.protocols.feetech import (
    decode_sign_magnitude,
    encode_sign_magnitude,
    rad_s2_to_acceleration,
    rad_s_to_goal_speed,
)
from speechact.retarget_robot.actuators import FEETECH_MODELS
from speechact.retarget_robot.description import (
    BusConfig,
    JointConfig,
    Robot,
    example_robot_path,
    load_robot,
)
from speechact.sim.feetech_chain import FeetechChain, chain_for_robot
from tests.driver.test_bus_dynamixel import _tick_until

ROBOT = load_robot(example_robot_path("so101_follower"))
LATENCY_MS = 8.0


def _bus(chain, robot=ROBOT, **kw):
    return FeetechBus(
        robot.buses[0],
        robot.joints,
        port=chain.path,
        latency_timer_ms=LATENCY_MS,
        late_ms=LATENCY_MS + 2.0,
        reconnect_timeout_s=1.0,
        **kw,
    )


@pytest.fixture
def rig():
    chain = chain_for_robot(ROBOT).start()
    bus = _bus(chain)
    try:
        yield bus, chain
    finally:
        bus.close()
        chain.close()


def test_open_configures_limits_behind_the_lock_and_the_backstops(rig):
    bus, chain = rig
    bus.open()
    j = ROBOT.joint("elbow_flex")
    m, sid = j.model, j.id
    lo, hi = chain.register(sid, "min_angle_limit"), chain.register(sid, "max_angle_limit")
    assert m.ticks_to_rad(lo) >= j.min_rad - 1e-9 and m.ticks_to_rad(hi) <= j.max_rad + 1e-9
    assert hi - lo > 0.99 * (j.max_rad - j.min_rad) / m.rad_per_tick
    assert chain.register(sid, "lock") == 1  # the EEPROM is locked again after the writes
    assert chain.register(sid, "return_delay_time") == 0 and chain.register(sid, "operating_mode") == 0
    speed = chain.register(sid, "goal_speed")
    acc = chain.register(sid, "acceleration")
    assert speed == rad_s_to_goal_speed(j.max_velocity_rad_s * PROFILE_MARGIN, m.rad_per_tick)
    assert speed * m.rad_per_tick > j.max_velocity_rad_s  # a backstop above the filter, not below
    assert 0 < acc <= 254 and acc * 100 * m.rad_per_tick > j.max_acceleration_rad_s2
    assert bus.register("elbow_flex", "max_angle_limit") == hi
    writes = bus.stats["eeprom_writes"]
    assert writes >= 2 * len(ROBOT.joints)
    bus.close()
    again = _bus(chain)
    again.open()  # everything already as wanted: no EEPROM write at all
    assert again.stats["eeprom_writes"] == 0
    again.close()


def test_a_servo_whose_lock_cannot_be_opened_fails_open():
    with chain_for_robot(ROBOT) as chain:
        servo = chain.servos[3]
        real_write = servo.write

        def stuck_lock(address, data):  # a servo that never releases its EEPROM lock
            if address == servo._reg["lock"].address:
                return
            real_write(address, data)

        servo.write = stuck_lock
        bus = _bus(chain)
        with pytest.raises(BusError, match="elbow_flex.*EEPROM.*angle_limit"):
            bus.open()
        assert not bus.connected
        bus.close()


def test_goals_are_clipped_to_the_servo_limits(rig):
    bus, chain = rig
    bus.open()
    bus.set_torque(True)
    bus.write_positions({"gripper": 5.0})  # far outside -0.9..0.9: never sent past the limit
    time.sleep(0.05)
    j = ROBOT.joint("gripper")
    assert chain.servos[j.id].goal_violations == 0
    assert j.model.ticks_to_rad(chain.register(j.id, "goal_position")) <= j.max_rad + 1e-9


def test_scan_lists_id_model_position():
    with chain_for_robot(ROBOT, initial_rad={2: -0.4}) as chain:
        found = scan(chain.path, 1_000_000, ids=range(0, 9), latency_timer_ms=LATENCY_MS)
    assert [r.servo_id for r in found] == [1, 2, 3, 4, 5, 6]
    by_id = {r.servo_id: r for r in found}
    assert by_id[2].model == "sts3215" and by_id[2].model_number == 777 and by_id[2].status == []
    assert by_id[2].position_rad == pytest.approx(-0.4, abs=0.002)


def test_wrong_model_is_refused():
    with chain_for_robot(ROBOT) as chain:
        chain.servos[2].set("model_number", 1284)
        bus = _bus(chain)
        with pytest.raises(BusError, match="shoulder_lift.*1284.*scs0009"):
            bus.open()
        bus.close()


def test_silent_servo_is_reported_others_keep_moving_then_recovers(rig):
    bus, chain = rig
    bus.open()
    bus.set_torque(True)
    chain.set_fault("silent", 3)
    assert _tick_until(bus, lambda: bus.health()["elbow_flex"] == "silent")
    ev = [e for e in bus.take_events() if e.kind == "timeout"]
    assert ev and ev[0].joint == "elbow_flex"
    goals = {n: 0.2 for n in bus.joint_names}
    t0 = time.monotonic()
    pos = {}
    while time.monotonic() - t0 < 1.0:
        bus.write_positions(goals)
        pos = bus.read_positions()
        time.sleep(0.01)
    assert "elbow_flex" not in pos and pos["shoulder_pan"] == pytest.approx(0.2, abs=0.02)
    chain.set_fault("silent", 3, False)
    assert _tick_until(bus, lambda: bus.health()["elbow_flex"] == "ok", goals=goals)
    assert any(e.kind == "recovered" and e.joint == "elbow_flex" for e in bus.take_events())
    assert chain.torque()[3]


@pytest.mark.parametrize("fault, name, bit", [("overload", "overload", 0x20), ("overheat", "overheat", 0x04)])
def test_status_bits_are_reported_then_the_servo_is_re_enabled(rig, fault, name, bit):
    bus, chain = rig
    bus.open()
    bus.set_torque(True)
    chain.set_fault(fault, 4)
    assert _tick_until(bus, lambda: bus.health()["wrist_flex"].startswith("error"))
    errs = [e.error for e in bus.take_events() if isinstance(e.error, ServoError)]
    assert errs and errs[0].joint == "wrist_flex" and errs[0].bits == bit and name in errs[0].names
    assert bus.health()["wrist_flex"] == f"error:{name}"
    assert not chain.torque()[4]  # the servo unloaded itself
    _tick_until(bus, lambda: False, timeout_s=0.8)  # still faulted: it stays out
    assert bus.health()["wrist_flex"] != "ok" and not chain.torque()[4]
    chain.set_fault(fault, 4, False)
    assert _tick_until(bus, lambda: bus.health()["wrist_flex"] == "ok")
    assert chain.torque()[4]


def test_corrupt_checksum_is_counted_and_survived(rig):
    bus, chain = rig
    bus.open()
    chain.set_fault("crc", 5)
    _tick_until(bus, lambda: bus.fault_counts.get("crc", 0) > 0, timeout_s=2.0)
    assert bus.fault_counts.get("crc", 0) > 0
    assert any(isinstance(e.error, CorruptReply) for e in bus.take_events())
    pos = bus.read_positions()
    assert "shoulder_pan" in pos and "gripper" in pos  # servos after it in the chain still read
    chain.set_fault("crc", 5, False)
    assert _tick_until(bus, lambda: bus.health()["wrist_roll"] == "ok")


def test_late_replies_are_reported(rig):
    bus, chain = rig
    bus.open()
    chain.set_fault("late", 2, value=LATENCY_MS + 4.0)  # later than usual, inside the status timeout
    assert _tick_until(bus, lambda: bus.fault_counts.get("late", 0) > 0, timeout_s=2.0)
    chain.set_fault("late", 2, value=80.0)  # past the timeout: the servo looks silent, then returns
    assert _tick_until(bus, lambda: bus.health()["shoulder_lift"] == "silent")
    chain.set_fault("late", 2, False)
    assert _tick_until(bus, lambda: bus.health()["shoulder_lift"] == "ok")


def test_torque_off_reaches_a_mute_servo_and_names_it_unconfirmed(rig):
    bus, chain = rig
    bus.open()
    bus.set_torque(True)
    _tick_until(bus, lambda: False, timeout_s=0.1)
    chain.set_fault("mute", 6)  # hears everything, answers nothing
    bus.set_torque(False)
    assert bus.torque_off_unconfirmed == ("gripper",) and bus.torque_off_sent
    assert not any(chain.torque().values())  # the broadcast reached it all the same


def test_port_vanishing_reconnects(rig):
    bus, chain = rig
    bus.open()
    bus.set_torque(True)
    chain.vanish()
    assert _tick_until(bus, lambda: not bus.connected, timeout_s=1.0)
    assert bus.link_state(time.monotonic()).startswith("port lost")
    chain.restore()
    assert _tick_until(bus, lambda: bus.connected and set(bus.health().values()) == {"ok"})
    assert bus.fault_counts.get("disconnect") == 1 and bus.recovery_counts.get("reconnect") == 1
    assert all(chain.torque().values())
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
    bus.set_torque(False)
    assert set(bus.torque_off_unconfirmed) == set(ROBOT.joint_names) and not bus.torque_off_sent


def test_homing_offset_is_written_and_moves_the_frame():
    j = ROBOT.joint("shoulder_pan")
    robot = dataclasses.replace(ROBOT, joints=(dataclasses.replace(j, homing_offset_ticks=-300),))
    with FeetechChain({1: "sts3215"}) as chain:
        bus = _bus(chain, robot)
        bus.open()
        assert chain.register(1, "homing_offset") == -300 and chain.register(1, "lock") == 1
        # the encoder sat at the centre tick: with the offset subtracted it reads 300 ticks higher
        assert bus.read_positions()["shoulder_pan"] == pytest.approx(300 * j.model.rad_per_tick, abs=1e-9)
        bus.close()


def test_scs_servos_speak_big_endian():
    model = FEETECH_MODELS["scs0009"]
    bus_cfg = BusConfig("head", "feetech", port="/dev/null")
    joints = tuple(JointConfig(f"j{i}", "head", i, model, None, -1.0, 1.0, 3.0, 30.0) for i in (1, 2))
    robot = Robot("scs_head", (bus_cfg,), joints)
    with FeetechChain({1: "scs0009", 2: "scs0009"}, initial_rad={2: 0.5}) as chain:
        bus = _bus(chain, robot)
        try:
            bus.open()
            pos = bus.read_positions()
            assert pos["j1"] == pytest.approx(0.0, abs=1e-9)
            assert pos["j2"] == pytest.approx(0.5, abs=model.rad_per_tick)
            bus.set_torque(True)
            assert _tick_until(
                bus, lambda: abs(chain.positions_rad()[1] + 0.3) < 0.01, goals={"j1": -0.3, "j2": 0.5}
            )
            assert chain.register(1, "max_angle_limit") == int(model.centre_tick + 1.0 / model.rad_per_tick)
        finally:
            bus.set_torque(False)
            bus.close()
        assert not any(chain.torque().values())


def test_a_description_mixing_sts_and_scs_is_refused():
    raw_bus = BusConfig("arm", "feetech", port="/dev/null")
    sts, scs = FEETECH_MODELS["sts3215"], FEETECH_MODELS["scs0009"]
    joints = (
        JointConfig("a", "arm", 1, sts, None, -1.0, 1.0, 3.0, 30.0),
        JointConfig("b", "arm", 2, scs, None, -1.0, 1.0, 3.0, 30.0),
    )
    with pytest.raises(InputError, match="joint 'b'.*scs0009.*SCS.*one byte order") as e:
        Robot("mixed", (raw_bus,), joints)
    assert len(str(e.value).splitlines()) == 1


@given(st.integers(-32767, 32767))
def test_sign_magnitude_round_trip(v):
    assert decode_sign_magnitude(encode_sign_magnitude(v, 15), 15) == v


def test_sign_magnitude_known_values():
    assert encode_sign_magnitude(-5, 15) == 0x8005 and decode_sign_magnitude(0x8005, 15) == -5
    assert encode_sign_magnitude(-300, 11) == 0x800 | 300
    with pytest.raises(ValueError):
        encode_sign_magnitude(4096, 11)


def test_acceleration_above_the_register_leaves_the_ramp_off():
    rpt = FEETECH_MODELS["sts3215"].rad_per_tick
    assert rad_s2_to_acceleration(1000.0, rpt) == 0  # 0 = no ramp: never slower than the filter
    assert rad_s2_to_acceleration(10.0, rpt) * 100 * rpt >= 10.0


def test_a_reply_that_came_after_its_timeout_never_answers_the_next_request(rig):
    bus, chain = rig
    bus.open()
    chain.set_fault("late", 2, value=60.0)  # past the ~20 ms status timeout
    with pytest.raises(BusError):
        bus.register("shoulder_lift", "min_angle_limit")
    chain.set_fault("late", 2, False)
    time.sleep(0.2)  # the late replies (min_angle_limit) are waiting in the input buffer now
    assert bus.register("shoulder_lift", "max_angle_limit") == chain.register(2, "max_angle_limit")
