"""The simulated Dynamixel chain speaks Protocol 2.0 to the real dynamixel-sdk over a pty."""

from __future__ import annotations

import time

import pytest
from dynamixel_sdk import COMM_RX_CORRUPT, COMM_RX_TIMEOUT, COMM_SUCCESS, PacketHandler, PortHandler

from speechact.protocols.dynamixel import BY_NAME
from speechact.sim.dxl_chain import DxlChain, build_packet, crc16

A = {n: r.address for n, r in BY_NAME.items()}


@pytest.fixture
def chain():
    with DxlChain({1: "XM430-W350", 2: "XL330-M288", 7: "XL430-W250"}, initial_rad={2: 0.3}) as ch:
        port = PortHandler(ch.path)
        assert port.openPort() and port.setBaudRate(1_000_000)
        try:
            yield ch, port, PacketHandler(2.0)
        finally:
            port.closePort()


def _wait(pred, timeout_s=2.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_packets_use_the_sdk_crc():
    # Ping of id 1, the e-Manual's example packet: FF FF FD 00 01 03 00 01 19 4E
    assert build_packet(1, 0x01, []) == bytes.fromhex("FFFFFD0001030001194E")
    assert crc16(bytes.fromhex("FFFFFD00010300 01".replace(" ", ""))) == 0x4E19


def test_ping_read_and_broadcast_ping(chain):
    ch, port, ph = chain
    assert ph.ping(port, 2) == (1200, COMM_SUCCESS, 0)
    found, result = ph.broadcastPing(port)
    assert result == COMM_SUCCESS
    assert {i: v[0] for i, v in found.items()} == {1: 1020, 2: 1200, 7: 1060}
    ticks, result, _ = ph.read4ByteTxRx(port, 2, A["present_position"])
    assert result == COMM_SUCCESS and ticks == 2048 + round(0.3 * 4096 / 6.283185307179586)
    assert ph.ping(port, 9)[1] == COMM_RX_TIMEOUT


def test_access_rules_and_byte_stuffing(chain):
    ch, port, ph = chain
    assert ph.write1ByteTxRx(port, 1, A["return_delay_time"], 0) == (COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 1, A["torque_enable"], 1) == (COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 1, A["return_delay_time"], 5) == (COMM_SUCCESS, 7)  # EEPROM, torque on
    assert ph.write2ByteTxRx(port, 1, A["present_position"], 5)[1] == 7  # read-only
    # 0x00FDFFFF puts FF FF FD inside the packet: the SDK stuffs it and the chain unstuffs it
    assert ph.write4ByteTxRx(port, 1, A["profile_velocity"], 0x00FDFFFF) == (COMM_SUCCESS, 0)
    assert ph.read4ByteTxRx(port, 1, A["profile_velocity"])[0] == 0x00FDFFFF


def test_sync_write_moves_servos_under_profile_velocity(chain):
    ch, port, ph = chain
    from dynamixel_sdk import GroupSyncRead, GroupSyncWrite

    for i in (1, 2, 7):
        ph.write4ByteTxRx(port, i, A["profile_velocity"], 50)  # 50 * 0.229 rpm = 1.2 rad/s
        ph.write1ByteTxRx(port, i, A["torque_enable"], 1)
    gsw = GroupSyncWrite(port, ph, A["goal_position"], 4)
    for i in (1, 2, 7):
        gsw.addParam(i, list((2048 + 512).to_bytes(4, "little")))
    t0 = time.monotonic()
    assert gsw.txPacket() == COMM_SUCCESS
    time.sleep(0.25)
    gsr = GroupSyncRead(port, ph, A["present_position"], 4)
    for i in (1, 2, 7):
        gsr.addParam(i)
    assert gsr.txRxPacket() == COMM_SUCCESS
    moved = gsr.getData(1, A["present_position"], 4) - 2048
    elapsed = time.monotonic() - t0
    assert 0 < moved < 50 * 0.229 / 60 * 4096 * elapsed + 20  # not faster than the profile allows
    assert _wait(lambda: ch.register(7, "present_position") == 2560, 3.0)


def test_goal_outside_position_limits_is_rejected(chain):
    ch, port, ph = chain
    ph.write4ByteTxRx(port, 1, A["max_position_limit"], 3000)
    assert ph.write4ByteTxRx(port, 1, A["goal_position"], 3500) == (COMM_SUCCESS, 6)  # data limit
    assert ch.servos[1].goal_violations == 1


def test_bus_watchdog_trips_and_must_be_cleared(chain):
    ch, port, ph = chain
    ph.write1ByteTxRx(port, 1, A["torque_enable"], 1)
    ph.write1ByteTxRx(port, 1, A["bus_watchdog"], 2)  # 40 ms
    assert _wait(lambda: ch.register(1, "bus_watchdog") == -1, 1.0)
    assert ph.write4ByteTxRx(port, 1, A["goal_position"], 2100) == (COMM_SUCCESS, 4)  # range error
    assert ph.write1ByteTxRx(port, 1, A["bus_watchdog"], 0) == (COMM_SUCCESS, 0)
    assert ph.write4ByteTxRx(port, 1, A["goal_position"], 2100) == (COMM_SUCCESS, 0)


def test_overload_sets_alert_and_shuts_torque_until_reboot(chain):
    ch, port, ph = chain
    ph.write1ByteTxRx(port, 2, A["torque_enable"], 1)
    ch.set_fault("overload", 2)
    assert _wait(lambda: not ch.torque()[2])
    value, result, error = ph.read1ByteTxRx(port, 2, A["hardware_error_status"])
    assert result == COMM_SUCCESS and value == 0x20 and error & 0x80
    assert ph.write1ByteTxRx(port, 2, A["torque_enable"], 1)[1] & 0x7F == 1  # refused until reboot
    ch.set_fault("overload", 2, False)
    assert ph.reboot(port, 2) == (COMM_SUCCESS, 0x80)
    assert ph.read1ByteTxRx(port, 2, A["hardware_error_status"])[:2] == (0, COMM_SUCCESS)
    assert ph.write1ByteTxRx(port, 2, A["torque_enable"], 1) == (COMM_SUCCESS, 0)


def test_silent_crc_and_late_faults(chain):
    ch, port, ph = chain
    ch.set_fault("silent", 7)
    assert ph.ping(port, 7)[1] == COMM_RX_TIMEOUT
    ch.set_fault("silent", 7, False)
    ch.set_fault("crc", 7)
    assert ph.ping(port, 7)[1] == COMM_RX_CORRUPT
    ch.set_fault("crc", 7, False)
    ch.set_fault("late", 7, value=15.0)
    t0 = time.monotonic()
    assert ph.ping(port, 7)[1] == COMM_SUCCESS  # 15 ms late, inside the SDK's 34 ms timeout
    assert time.monotonic() - t0 >= 0.015


def test_port_vanishes_and_comes_back(chain):
    ch, port, ph = chain
    import termios

    ch.vanish()
    with pytest.raises((OSError, termios.error)):  # what pyserial raises on a hung-up tty
        ph.ping(port, 1)
    ch.restore()
    port2 = PortHandler(ch.path)
    assert port2.openPort()
    try:
        assert ph.ping(port2, 1)[1] == COMM_SUCCESS
    finally:
        port2.closePort()


def test_fault_schedule_applies_on_time():
    from speechact.sim.faults import FaultSchedule

    sched = FaultSchedule.parse("silent:1@0.1-0.3")
    with DxlChain({1: "XM430-W350"}, schedule=sched) as ch:
        assert _wait(lambda: "silent" in ch.servos[1].faults, 1.0)
        assert _wait(lambda: "silent" not in ch.servos[1].faults, 1.0)
        assert ch.elapsed_s() >= 0.3
