"""Simulated MIT-mode CAN motors answering on python-can's ``virtual`` interface (in-process)
or, for another process on this machine, its ``udp_multicast`` interface kept to this host.

Each motor behaves like mini-cheetah-style firmware (T-Motor / CubeMars AK, Damiao DM-J):

- special frames to the motor's id: ``FF..FC`` enter MIT mode (enable), ``FD`` exit (disable),
  ``FE`` set the present position as zero, ``FB`` clear a latched error (Damiao); each is
  answered with a state reply;
- an 8-byte command (p16 v12 kp12 kd12 t12, decoded with ``speechact.protocols.mit``, the same
  codec as the host) sets the spring-damper ``t = kp (p_des - p) + kd (v_des - v) + t_ff``,
  clipped to the model's torque range, acting on a link of inertia ``inertia_kg_m2`` with
  viscous damping; every command is answered with position, velocity and torque (AK: 6 bytes on
  reply id 0; Damiao: 8 bytes with the state nibble and temperatures on the master id);
- a motor that hears no command for ``motor_timeout_ms`` disables itself (the motors' CAN
  timeout; Damiao reports state 0xD, communication lost) and needs an enter frame again.

Faults (same spec as the Dynamixel chain, ``sim.faults``): ``silent`` (no replies),
``mute`` (obeys every frame, replies are lost), ``reject`` (hears commands, replies, keeps the
last one it took),
``overheat`` / ``overload`` (Damiao states 0xB / 0xE, the motor disables and latches the error
until a clear frame after the fault ends), ``crc`` (malformed replies: wrong length), ``late``
(replies delayed by ``value`` ms), ``vanish`` (the whole bus goes quiet, as when the adapter or
cable is lost).

Transport over ``udp_multicast`` (``host_local_udp``): python-can binds its UDP port on every
address and sends with hop limit / TTL 1, which is one router hop onto the local network. The
bank's own socket is narrowed after python-can opens it: hop limit / TTL 0 (its replies never
leave this machine, whatever the group), a kernel socket filter that drops every datagram not
addressed to a multicast group (the unicast datagrams the wildcard bind would accept from any
host), and IPV6/IP_MULTICAST_ALL off (only its own group). With an interface-local IPv6 group
(``ff01::/16``, the ``mock-bus`` default) the kernel also keeps the other side's frames on this
machine: it never sends them on a network interface nor accepts them from one.
"""

from __future__ import annotations

import ctypes
import ipaddress
import math
import os
import socket
import struct
import sys
import time
import uuid
from dataclasses import dataclass, field

import can

from speechact.protocols.mit import (
    MIT_CLEAR,
    MIT_ENTER,
    MIT_EXIT,
    MIT_ZERO,
    pack_mit_reply,
    unpack_mit_command,
)
from speechact.retarget_robot.actuators import MIT_MODELS, MitModel
from speechact.sim.base import UNIT_FAULTS, SimBank
from speechact.sim.faults import FaultSchedule

STATE_DISABLED, STATE_ENABLED, STATE_COMM_LOST = 0x0, 0x1, 0xD
FAULT_STATES = {"overheat": 0xB, "overload": 0xE}
MOTOR_FAULTS = UNIT_FAULTS


@dataclass
class SimMitMotor:
    """One motor's state and dynamics (output shaft, rad)."""

    motor_id: int
    model: MitModel
    reply_id: int
    p_rad: float = 0.0
    v_rad_s: float = 0.0
    t_nm: float = 0.0
    enabled: bool = False
    state: int = STATE_DISABLED
    p_des: float = 0.0
    v_des: float = 0.0
    kp: float = 0.0
    kd: float = 0.0
    t_ff: float = 0.0
    last_cmd_s: float = 0.0
    inertia_kg_m2: float = 0.004
    damping_nm_s: float = 0.05
    faults: dict[str, float] = field(default_factory=dict)
    commands: int = 0
    goal_log: list[tuple[float, float, float]] | None = None  # (t, p_des, kp) per command

    def step(self, dt: float) -> None:
        """Advance the motor by ``dt`` seconds: the MIT law's torque (clipped to the model's ``t_max_nm``)
        while enabled, none while passive (friction brings it to rest), integrated in sub-steps of at
        most 0.5 ms. A ``dt`` <= 0 does nothing."""
        if dt <= 0:
            return
        if self.enabled:
            t = self.kp * (self.p_des - self.p_rad) + self.kd * (self.v_des - self.v_rad_s) + self.t_ff
            t = min(max(t, -self.model.t_max_nm), self.model.t_max_nm)
        else:
            t = 0.0
        self.t_nm = t
        # semi-implicit Euler in sub-steps short enough for stiff gains
        n = max(1, int(math.ceil(dt / 0.0005)))
        h = dt / n
        for _ in range(n):
            if self.enabled:
                t = self.kp * (self.p_des - self.p_rad) + self.kd * (self.v_des - self.v_rad_s) + self.t_ff
                t = min(max(t, -self.model.t_max_nm), self.model.t_max_nm)
            a = (t - self.damping_nm_s * self.v_rad_s) / self.inertia_kg_m2
            self.v_rad_s += a * h
            if not self.enabled:
                self.v_rad_s *= math.exp(-h / 0.05)  # friction brings a passive joint to rest
            self.p_rad += self.v_rad_s * h

    def reply(self) -> bytes:
        """The motor's feedback frame (position, velocity, torque, state, MOSFET temperature: 90 C while
        ``overheat`` is on, else 35 C), packed for its model."""
        t_mos = 90.0 if "overheat" in self.faults else 35.0
        return pack_mit_reply(
            self.model, self.motor_id, self.p_rad, self.v_rad_s, self.t_nm, state=self.state, t_mos_c=t_mos
        )


# -- keeping python-can's udp_multicast socket to this host (Linux socket options) ----------------

UDP_MULTICAST_PORT = 43113  # python-can's udp_multicast default, which the `stream` side uses
SO_ATTACH_FILTER = 26
IP_MULTICAST_ALL = 49
IPV6_MULTICAST_ALL = 29
_NET = -0x100000  # SKF_NET_OFF: classic BPF loads relative to the IP header
_LDB, _RSH, _AND, _JEQ, _RET = 0x30, 0x74, 0x54, 0x15, 0x06


def _bpf(code: int, jt: int, jf: int, k: int) -> bytes:
    return struct.pack("HBBI", code, jt, jf, k & 0xFFFFFFFF)


# Accept a datagram only when its IP destination is multicast (ff00::/8 or 224.0.0.0/4).
MULTICAST_ONLY_FILTER = b"".join(
    (
        _bpf(_LDB, 0, 0, _NET + 0),  # 0: A = first byte of the IP header
        _bpf(_RSH, 0, 0, 4),  # 1: A = IP version
        _bpf(_JEQ, 0, 2, 6),  # 2: IPv6 ? 3 : 5
        _bpf(_LDB, 0, 0, _NET + 24),  # 3: A = first byte of the IPv6 destination
        _bpf(_JEQ, 4, 5, 0xFF),  # 4: ff00::/8 ? accept : drop
        _bpf(_JEQ, 0, 4, 4),  # 5: IPv4 ? 6 : drop
        _bpf(_LDB, 0, 0, _NET + 16),  # 6: A = first byte of the IPv4 destination
        _bpf(_AND, 0, 0, 0xF0),  # 7
        _bpf(_JEQ, 0, 1, 0xE0),  # 8: 224.0.0.0/4 ? accept : drop
        _bpf(_RET, 0, 0, 0xFFFF),  # 9: accept (up to 64 KiB)
        _bpf(_RET, 0, 0, 0),  # 10: drop
    )
)


def is_interface_local(group: str) -> bool:
    """True for an IPv6 multicast group of interface-local scope (``ff01::/16``, scope 1):
    the kernel never sends it on, nor accepts it from, a network interface."""
    try:
        a = ipaddress.ip_address(group.split("%")[0])
    except ValueError:
        return False
    return a.version == 6 and a.is_multicast and (a.packed[1] & 0x0F) == 1


def host_local_udp(bus: can.BusABC) -> None:
    """Narrow a python-can ``udp_multicast`` bus's socket to this host (module docstring):
    hop limit 0, multicast datagrams only, its own group only. Linux; elsewhere only the hop
    limit is set (python-can's own argument)."""
    sock = socket.socket(fileno=os.dup(bus.fileno()))
    try:
        v6 = sock.family == socket.AF_INET6
        if sys.platform.startswith("linux"):
            program = ctypes.create_string_buffer(MULTICAST_ONLY_FILTER)
            fprog = struct.pack("@HP", len(MULTICAST_ONLY_FILTER) // 8, ctypes.addressof(program))
            sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
            if v6:
                sock.setsockopt(socket.IPPROTO_IPV6, IPV6_MULTICAST_ALL, 0)
            else:
                sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
        if v6:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 0)
        else:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    finally:
        sock.close()  # the duplicate descriptor; python-can's own stays open


class MitMotorBank(SimBank):
    """MIT motors on one virtual CAN channel, served by a background thread.

    motors: [(id, model name, reply id)]. ``interface``/``channel``: the python-can bus to serve
    on: ``virtual`` (in-process; a unique channel name is made when not given) or, to reach
    another process on this machine, ``udp_multicast`` with a multicast group as the channel
    (on ``port``), its socket kept to this host by ``host_local_udp``.
    """

    thread_name = "sim-mit-motors"

    def __init__(
        self,
        motors: list[tuple[int, str, int]],
        *,
        channel: str | None = None,
        interface: str = "virtual",
        motor_timeout_ms: float = 200.0,
        initial_rad: dict[int, float] | None = None,
        schedule: FaultSchedule | None = None,
        clock=time.monotonic,
        port: int = UDP_MULTICAST_PORT,
    ) -> None:
        super().__init__(schedule=schedule, clock=clock)
        self.interface = interface
        self.port = port
        self.channel = channel or f"speechact-mock-{uuid.uuid4().hex[:8]}"
        self.motors: dict[int, SimMitMotor] = {}
        for mid, model, reply_id in motors:
            if model not in MIT_MODELS:
                raise ValueError(f"motor {mid}: unknown MIT model {model!r}")
            m = SimMitMotor(mid, MIT_MODELS[model], reply_id)
            if initial_rad and mid in initial_rad:
                m.p_rad = float(initial_rad[mid])
            self.motors[mid] = m
        self.motor_timeout_s = motor_timeout_ms / 1000.0
        self._bus: can.BusABC | None = None
        self.vanished = False

    def units(self) -> dict:
        """{motor id: SimMitMotor}."""
        return self.motors

    def _open_link(self) -> None:
        if self.interface == "udp_multicast":
            # hop_limit=0 is python-can's own argument; host_local_udp narrows the rest.
            self._bus = can.Bus(interface=self.interface, channel=self.channel, port=self.port, hop_limit=0)
            try:
                host_local_udp(self._bus)
            except BaseException:
                self._bus.shutdown()
                raise
        else:
            self._bus = can.Bus(interface=self.interface, channel=self.channel, receive_own_messages=False)

    def _close_link(self) -> None:
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def _schedule_vanish(self, active: bool) -> None:
        self.vanished = active

    def vanish(self) -> None:
        """The bus goes silent: no motor answers until ``restore``. Any thread."""
        with self._lock:
            self.vanished = True

    def restore(self) -> None:
        """The motors answer again after ``vanish``. Any thread."""
        with self._lock:
            self.vanished = False

    def packets_heard(self) -> int:
        """Commands the motors have taken (for ``mock-bus``'s status line)."""
        return sum(m.commands for m in self.motors.values())

    def _run(self) -> None:
        last = self._clock()
        bus = self._bus
        assert bus is not None
        while not self._stop.is_set():
            try:
                msg = bus.recv(timeout=0.001)
            except can.CanError:
                msg = None
            now = self._clock()
            replies = []
            with self._lock:
                self._apply_schedule(now - self._t0)
                for m in self.motors.values():
                    self._faults_and_timeout(m, now)
                    m.step(now - last)
                last = now
                if msg is not None and not msg.is_extended_id:
                    replies = self._handle(msg, now)
            for delay_s, out in replies:
                if out is None:
                    continue
                if delay_s > 0:
                    time.sleep(delay_s)
                try:
                    bus.send(out)
                except can.CanError:
                    pass

    def _faults_and_timeout(self, m: SimMitMotor, now: float) -> None:
        for kind, code in FAULT_STATES.items():
            if kind in m.faults and m.model.reply == "damiao" and m.state != code:
                m.state, m.enabled = code, False
        if m.enabled and now - m.last_cmd_s > self.motor_timeout_s:
            m.enabled = False
            m.state = STATE_COMM_LOST if m.model.reply == "damiao" else STATE_DISABLED
            self._count("motor_timeout")

    def _handle(self, msg: can.Message, now: float) -> list[tuple[float, can.Message]]:
        m = self.motors.get(msg.arbitration_id)
        if m is None or self.vanished or "silent" in m.faults:
            return []
        data = bytes(msg.data)
        errored = m.state >= 8 and m.state != STATE_COMM_LOST
        if data == MIT_ENTER:
            if not errored:
                m.enabled, m.state = True, STATE_ENABLED
                m.p_des, m.v_des, m.kp, m.kd, m.t_ff = m.p_rad, 0.0, 0.0, 0.0, 0.0
                m.last_cmd_s = now
            return [self._reply(m)]
        if data == MIT_EXIT:
            m.enabled = False
            if not errored:
                m.state = STATE_DISABLED
            return [self._reply(m)]
        if data == MIT_ZERO:
            m.p_rad = 0.0
            return [self._reply(m)]
        if data == MIT_CLEAR:
            if not any(k in m.faults for k in FAULT_STATES):
                m.state = STATE_DISABLED if not m.enabled else STATE_ENABLED
            return [self._reply(m)]
        if len(data) != 8:
            return []
        if errored:
            return [self._reply(m)]  # a faulted motor ignores commands but reports its state
        if not m.enabled:
            return []
        if "reject" in m.faults:
            m.last_cmd_s = now  # it heard the command (no timeout) but does not take it
            return [self._reply(m)]
        m.p_des, m.v_des, m.kp, m.kd, m.t_ff = unpack_mit_command(m.model, data)
        m.last_cmd_s = now
        m.commands += 1
        if m.goal_log is not None:
            m.goal_log.append((now, m.p_des, m.kp))
        return [self._reply(m)]

    def _reply(self, m: SimMitMotor) -> tuple[float, can.Message | None]:
        if "mute" in m.faults:
            self._count("muted_replies")
            return 0.0, None  # it obeyed; its reply never reaches the host
        data = m.reply()
        if "crc" in m.faults:
            data = data[:-1]  # a damaged frame: wrong length
            self._count("corrupted")
        delay = m.faults.get("late", 0.0) / 1000.0 if "late" in m.faults else 0.0
        return delay, can.Message(arbitration_id=m.reply_id, data=data, is_extended_id=False)

    def positions_rad(self) -> dict[int, float]:
        """{motor id: position rad}. Any thread."""
        with self._lock:
            return {mid: m.p_rad for mid, m in self.motors.items()}

    def goals_rad(self) -> dict[int, float]:
        """{motor id: the last commanded position rad}. Any thread."""
        with self._lock:
            return {mid: m.p_des for mid, m in self.motors.items()}

    def torque(self) -> dict[int, bool]:
        """Whether each motor is enabled with a nonzero position gain (actively holding)."""
        with self._lock:
            return {mid: m.enabled and m.kp > 0 for mid, m in self.motors.items()}


def motors_for_robot(robot, bus_name: str | None = None, **kw) -> MitMotorBank:
    """A ``MitMotorBank`` with the motors (ids, models, reply ids) of a robot's CAN bus."""
    buses = [b for b in robot.buses if b.kind == "can" and (bus_name is None or b.name == bus_name)]
    if not buses:
        raise ValueError(f"robot {robot.name!r} has no CAN bus{f' {bus_name!r}' if bus_name else ''}")
    joints = robot.joints_on(buses[0].name)
    kw.setdefault("motor_timeout_ms", buses[0].motor_timeout_ms)
    return MitMotorBank([(j.id, j.model.name, j.mit_reply_id) for j in joints], **kw)
