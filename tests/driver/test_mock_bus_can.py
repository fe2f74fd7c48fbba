"""`speechact mock-bus` for CAN: the simulated motors' udp_multicast socket is kept to this host
(hop limit 0, multicast datagrams only, its own group only) and the default group is
interface-local. Only loopback and interface-local (ff01::/16) addresses are used here."""

from __future__ import annotations

import os
import random
import socket
import time

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from speechact.driver.commands.mock_bus import DEFAULT_CAN_GROUP, check_can_group
from speechact.errors import InputError
from speechact.protocols.mit import MIT_ENTER
from speechact.sim.mit_motors import IPV6_MULTICAST_ALL, MitMotorBank, is_interface_local

MOTOR = 0x55


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return s.getsockname()[1]


def _enabled(bank: MitMotorBank) -> bool:
    with bank._lock:
        return bank.motors[MOTOR].enabled


def test_the_default_group_is_interface_local_and_other_groups_are_warned_about():
    assert is_interface_local(DEFAULT_CAN_GROUP) and check_can_group(DEFAULT_CAN_GROUP) is None
    assert not is_interface_local("ff02::1") and not is_interface_local("239.74.163.2")
    for group in ("239.74.163.2", "ff05::1234"):
        note = check_can_group(group)
        assert (
            note.startswith(f"warning: --can-channel {group} is not an interface-local") and "leave" in note
        )
    for bad in ("can0", "10.0.0.1", "::1"):
        with pytest.raises(InputError, match=f"--can-channel '?{bad}'?: "):
            check_can_group(bad)


@pytest.mark.skipif(not socket.has_ipv6, reason="needs IPv6")
def test_the_mock_motors_socket_stays_on_this_host():
    group = f"ff01::5350:{random.randint(1, 0xFFFF):x}"
    port = _free_udp_port()
    bank = MitMotorBank(
        [(MOTOR, "AK80-6", 0)], interface="udp_multicast", channel=group, port=port, motor_timeout_ms=60_000
    ).start()
    try:
        with socket.socket(fileno=os.dup(bank._bus.fileno())) as s:
            assert s.family == socket.AF_INET6
            assert s.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS) == 0
            assert s.getsockopt(socket.IPPROTO_IPV6, IPV6_MULTICAST_ALL) == 0
        # python-can binds the port on every address; an enter frame sent by unicast (here from
        # loopback, as it could be from any host) must not reach the motors.
        enter = pack_message(can.Message(arbitration_id=MOTOR, data=MIT_ENTER, is_extended_id=False))
        for family, addr in ((socket.AF_INET6, "::1"), (socket.AF_INET, "127.0.0.1")):
            with socket.socket(family, socket.SOCK_DGRAM) as u:
                u.sendto(enter, (addr, port))
        time.sleep(0.3)
        assert not _enabled(bank)
        # The same frame to the group, from python-can's own bus as `stream` opens it, does.
        with can.Bus(interface="udp_multicast", channel=group, port=port) as host:
            host.send(can.Message(arbitration_id=MOTOR, data=MIT_ENTER, is_extended_id=False))
            deadline = time.monotonic() + 5.0
            reply = None
            while time.monotonic() < deadline and reply is None:
                msg = host.recv(0.1)
                if msg is not None and bytes(msg.data) != MIT_ENTER:
                    reply = msg  # the motor's state reply (hop limit 0 still reaches this host)
        assert _enabled(bank) and reply is not None and reply.data[0] == MOTOR
    finally:
        bank.close()
