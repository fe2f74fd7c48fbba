"""A simulated chain of Dynamixel X-series servos answering Protocol 2.0 on a pseudo-terminal.

The real ``dynamixel_sdk`` (and so the real ``DynamixelBus``) opens the pty's path like a U2D2
and runs unchanged against it. Packets are framed, byte-stuffed and CRC-checked with
dynamixel-sdk's own routines (``Protocol2PacketHandler.updateCRC``, ``addStuffing``,
``removeStuffing``), not a second implementation.

Served: PING (unicast and broadcast), READ, WRITE, REBOOT, SYNC READ (0x82), SYNC WRITE (0x83),
with Status Return Level, status packets with the hardware-alert bit, and error codes for bad
CRC, unknown instructions, access (EEPROM with torque on, read-only registers) and data range
(goal writes while the Bus Watchdog has tripped) / data limit (goals outside the position limits).

Each servo has the X-series register file (``speechact.protocols.dynamixel``) and simple
dynamics: with torque on, the present position moves toward the goal under Profile Velocity
(0 = the model's no-load speed) and Profile Acceleration (0 = unlimited), inside Min/Max Position
Limit. The Bus Watchdog stops a servo and sets the register to -1 when no instruction packet
arrives for its period.

Faults (``set_fault`` / ``vanish`` / ``restore``, or a ``FaultSchedule``): ``silent`` (stops
answering), ``mute`` (obeys every instruction, sends no status packet), ``overload`` /
``overheat`` (Hardware Error Status bits 5 / 2, torque shut down
until a reboot after the fault clears), ``crc`` (corrupted status CRC), ``late`` (replies
delayed by ``value`` ms), ``reject`` (every Goal Position write refused with the data-limit
error, as if its limit registers disagreed; the servo holds where it is), and the port
vanishing and coming back (the pty closes and a new one appears behind the same path, like a
USB adapter unplugged and replugged).

The pty is reached through a stable symlink (``path``) so that reconnecting works like a udev
``/dev/serial/by-id`` name.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler

from speechact.protocols.dynamixel import (
    BUS_WATCHDOG_UNIT_MS,
    PROFILE_ACCELERATION_UNIT_RPM2,
    PROFILE_VELOCITY_UNIT_RPM,
    REGISTERS,
    STATUS_ALERT,
    TABLE_SIZE,
    Register,
)
from speechact.retarget_robot.actuators import DYNAMIXEL_MODELS, DynamixelModel
from speechact.sim.faults import FaultSchedule
from speechact.sim.pty_chain import PtyChain, chain_for_bus

_PH = Protocol2PacketHandler()  # only its CRC and byte-stuffing routines are used

INST_PING, INST_READ, INST_WRITE, INST_REBOOT = 0x01, 0x02, 0x03, 0x08
INST_SYNC_READ, INST_SYNC_WRITE, INST_STATUS = 0x82, 0x83, 0x55
BROADCAST = 0xFE
ERR_RESULT_FAIL, ERR_INSTRUCTION, ERR_CRC, ERR_RANGE, ERR_LENGTH, ERR_LIMIT, ERR_ACCESS = 1, 2, 3, 4, 5, 6, 7
HW_OVERLOAD, HW_OVERHEAT = 1 << 5, 1 << 2

_BY_ADDRESS: dict[int, Register] = {}
for _r in REGISTERS:
    for _a in range(_r.address, _r.address + _r.size):
        _BY_ADDRESS[_a] = _r
_REG = {r.name: r for r in REGISTERS}
TICKS_PER_RAD = 4096 / (2 * math.pi)


def crc16(data: bytes | bytearray | list[int]) -> int:
    """Dynamixel Protocol 2.0 CRC-16 (polynomial 0x8005), computed by dynamixel-sdk."""
    return _PH.updateCRC(0, list(data), len(data))


def build_packet(
    dxl_id: int, instruction: int, params: bytes | list[int], *, error: int | None = None
) -> bytes:
    """A complete, stuffed, CRC'd Protocol 2.0 packet (status packets pass ``error``)."""
    body = [instruction] + ([error] if error is not None else []) + list(params)
    length = len(body) + 2
    pkt = [0xFF, 0xFF, 0xFD, 0x00, dxl_id, length & 0xFF, length >> 8, *body, 0, 0]
    pkt = _PH.addStuffing(pkt)
    total = (pkt[5] | (pkt[6] << 8)) + 7
    pkt = pkt[:total]
    crc = crc16(pkt[: total - 2])
    pkt[total - 2], pkt[total - 1] = crc & 0xFF, crc >> 8
    return bytes(pkt)


@dataclass
class SimServo:
    """One simulated servo: register file, dynamics, injected faults."""

    servo_id: int
    model: DynamixelModel
    regs: bytearray = field(default_factory=lambda: bytearray(TABLE_SIZE))
    position_ticks: float = 2048.0
    velocity_ticks_s: float = 0.0
    last_packet_s: float = 0.0
    faults: dict[str, float] = field(default_factory=dict)  # kind -> value (late: ms)
    goal_violations: int = 0  # goals outside the position limits that were rejected
    goals_refused: int = 0  # goals not taken for any reason (limits, tripped watchdog, ``reject``)
    rebooted: int = 0

    def __post_init__(self) -> None:
        self.factory_reset(keep_position=False)

    def factory_reset(self, *, keep_position: bool = True) -> None:
        """Every register back to its default, with this servo's model number, id and baud rate index 3;
        present and goal position set to where the servo is. ``keep_position`` (a reboot) keeps the
        EEPROM area (addresses 0-63) as it was."""
        eeprom = bytes(self.regs[:64]) if keep_position else None
        for r in REGISTERS:
            self._set(r, r.default)
        self._set(_REG["model_number"], self.model.model_number)
        self._set(_REG["id"], self.servo_id)
        self._set(_REG["baud_rate"], 3)
        if eeprom is not None:
            self.regs[:64] = eeprom  # a reboot keeps the EEPROM area
        self._set(_REG["present_position"], int(round(self.position_ticks)))
        self._set(_REG["goal_position"], int(round(self.position_ticks)))

    def get(self, name: str) -> int:
        """Register ``name``'s value, decoded with its size and sign; ``KeyError`` for an unknown name."""
        r = _REG[name]
        return int.from_bytes(self.regs[r.address : r.address + r.size], "little", signed=r.signed)

    def _set(self, r: Register, value: int) -> None:
        v = int(value)
        if r.signed and v < 0:
            v += 1 << (8 * r.size)
        self.regs[r.address : r.address + r.size] = (v & ((1 << (8 * r.size)) - 1)).to_bytes(r.size, "little")

    def set(self, name: str, value: int) -> None:
        """Write ``value`` to register ``name``, wrapped to its size (the host's write checks do not
        apply); ``KeyError`` for an unknown name."""
        self._set(_REG[name], value)

    @property
    def torque_on(self) -> bool:
        """True while Torque Enable is 1."""
        return self.get("torque_enable") == 1

    @property
    def hardware_error(self) -> int:
        """The Hardware Error Status register (0: no error)."""
        return self.get("hardware_error_status")

    def status_error(self, code: int = 0) -> int:
        """A status packet's error byte: ``code`` with the Alert bit set while a hardware error is latched."""
        return code | (STATUS_ALERT if self.hardware_error else 0)

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        """(error code, bytes) of ``length`` bytes from ``address``: ``ERR_ACCESS`` and no data when the
        range falls outside the control table."""
        if length <= 0 or address < 0 or address + length > TABLE_SIZE:
            return ERR_ACCESS, b""
        return 0, bytes(self.regs[address : address + length])

    def write(self, address: int, data: bytes) -> int:
        """Apply a write like the firmware: returns the status error number (0 = ok)."""
        if not data or address + len(data) > TABLE_SIZE:
            return ERR_ACCESS
        touched: list[Register] = []
        for a in range(address, address + len(data)):
            r = _BY_ADDRESS.get(a)
            if r is None or r.access != "RW":
                return ERR_ACCESS
            if r.eeprom and self.torque_on:
                return ERR_ACCESS
            if r not in touched:
                touched.append(r)
        new = bytearray(self.regs)
        new[address : address + len(data)] = data

        def value(r: Register) -> int:
            return int.from_bytes(new[r.address : r.address + r.size], "little", signed=r.signed)

        for r in touched:
            if r.name == "goal_position":
                if self.get("bus_watchdog") == -1:
                    self.goals_refused += 1
                    return ERR_RANGE
                g = value(r)
                if not self.get("min_position_limit") <= g <= self.get("max_position_limit"):
                    self.goal_violations += 1
                    self.goals_refused += 1
                    return ERR_LIMIT
                if "reject" in self.faults:
                    self.goals_refused += 1
                    return ERR_LIMIT
            if r.name == "bus_watchdog":
                v = value(r)
                if self.get("bus_watchdog") == -1 and v != 0:
                    return ERR_RANGE
                if not 0 <= v <= 127:
                    return ERR_RANGE
            if r.name == "torque_enable":
                v = value(r)
                if v not in (0, 1):
                    return ERR_RANGE
                if v == 1 and self.hardware_error:
                    return ERR_RESULT_FAIL  # after a shutdown only a reboot re-enables torque
            if r.name == "id" and not 0 <= value(r) <= 252:
                return ERR_RANGE
        self.regs[:] = new
        return 0

    def reboot(self) -> None:
        """What a Reboot instruction does: counted in ``rebooted``, registers reset (EEPROM kept, torque
        off, hardware error cleared), the servo at rest where it is."""
        self.rebooted += 1
        self.factory_reset(keep_position=True)
        self.velocity_ticks_s = 0.0

    def update(self, now_s: float, dt_s: float) -> None:
        """Advance the dynamics by ``dt_s`` and apply faults and the Bus Watchdog."""
        hw = 0
        if "overload" in self.faults:
            hw |= HW_OVERLOAD
        if "overheat" in self.faults:
            hw |= HW_OVERHEAT
            self.set("present_temperature", 82)
        if hw:
            self.set("hardware_error_status", self.hardware_error | hw)
        if self.hardware_error & self.get("shutdown"):
            self.set("torque_enable", 0)
        wd = self.get("bus_watchdog")
        if wd > 0 and self.torque_on and now_s - self.last_packet_s > wd * BUS_WATCHDOG_UNIT_MS / 1000.0:
            self.set("bus_watchdog", -1)
            self.set("goal_position", int(round(self.position_ticks)))
            self.velocity_ticks_s = 0.0
        if self.torque_on and dt_s > 0:
            self._move(dt_s)
        else:
            self.velocity_ticks_s = 0.0
        self.set("present_position", int(round(self.position_ticks)))
        rpm = self.velocity_ticks_s / 4096 * 60.0
        self.set("present_velocity", int(round(rpm / PROFILE_VELOCITY_UNIT_RPM)))
        self.set("moving", 1 if abs(self.velocity_ticks_s) > 1.0 else 0)
        self.set("realtime_tick", int(now_s * 1000) % 32768)

    def _move(self, dt: float) -> None:
        goal = float(self.get("goal_position"))
        pv = self.get("profile_velocity")
        v_max = (
            pv * PROFILE_VELOCITY_UNIT_RPM / 60.0 * 4096
            if pv
            else self.model.no_load_speed_rad_s * TICKS_PER_RAD
        )
        if self.get("bus_watchdog") == -1:
            v_max = 0.0
        pa = self.get("profile_acceleration")
        a_max = pa * PROFILE_ACCELERATION_UNIT_RPM2 / 3600.0 * 4096 if pa else math.inf
        d = goal - self.position_ticks
        stop = math.sqrt(2.0 * a_max * abs(d)) if math.isfinite(a_max) else math.inf
        want = math.copysign(min(abs(d) / dt, v_max, stop), d)
        if math.isfinite(a_max):
            want = min(max(want, self.velocity_ticks_s - a_max * dt), self.velocity_ticks_s + a_max * dt)
        lo, hi = self.get("min_position_limit"), self.get("max_position_limit")
        self.position_ticks = min(max(self.position_ticks + want * dt, lo), hi)
        self.velocity_ticks_s = want


class DxlChain(PtyChain):
    """Servos behind one pseudo-terminal, served by a background thread (``sim.pty_chain``).

    servos: {id: model name}. initial_rad: optional {id: starting angle} (servos are not
    usually at their centre when a program starts). Use as a context manager, or ``start()``
    and ``close()``. ``path`` is the device path to open (a symlink to the current pty).
    """

    link_prefix = "speechact-dxl-"
    link_name = "ttyDXL0"
    thread_name = "sim-dxl-chain"

    def __init__(
        self,
        servos: dict[int, str],
        *,
        initial_rad: dict[int, float] | None = None,
        schedule: FaultSchedule | None = None,
        link_dir: str | Path | None = None,
        clock=time.monotonic,
    ) -> None:
        self.servos: dict[int, SimServo] = {}
        for sid, model in servos.items():
            if model not in DYNAMIXEL_MODELS:
                raise ValueError(f"servo {sid}: unknown Dynamixel model {model!r}")
            m = DYNAMIXEL_MODELS[model]
            s = SimServo(sid, m)
            if initial_rad and sid in initial_rad:
                s.position_ticks = float(m.rad_to_ticks(initial_rad[sid]))
                s.factory_reset(keep_position=True)
            self.servos[sid] = s
        super().__init__(schedule=schedule, link_dir=link_dir, clock=clock)

    @staticmethod
    def _take_packet(buf: bytearray) -> bytes | None:
        start = buf.find(b"\xff\xff\xfd\x00")
        if start < 0:
            del buf[: max(0, len(buf) - 3)]
            return None
        if start:
            del buf[:start]
        if len(buf) < 7:
            return None
        total = 7 + (buf[5] | (buf[6] << 8))
        if total > 1024:
            del buf[:4]  # impossible length: skip this header
            return None
        if len(buf) < total:
            return None
        pkt = bytes(buf[:total])
        del buf[:total]
        return pkt

    def _status(self, s: SimServo, params: bytes | list[int] = b"", code: int = 0) -> tuple[float, bytes]:
        if "mute" in s.faults:
            self._count("muted_replies")
            return 0.0, b""  # it did what it was told; its reply never reaches the host
        pkt = bytearray(build_packet(s.servo_id, INST_STATUS, params, error=s.status_error(code)))
        if "crc" in s.faults:
            pkt[-1] ^= 0x5A
            self._count("crc_corrupted")
        delay = s.faults.get("late", 0.0) / 1000.0 if "late" in s.faults else 0.0
        return delay, bytes(pkt)

    def _handle(self, pkt: bytes, now: float) -> list[tuple[float, bytes]]:
        """One instruction packet -> the status packets to send (with their delays)."""
        crc_ok = crc16(pkt[:-2]) == (pkt[-2] | (pkt[-1] << 8))
        dxl_id = pkt[4]
        if not crc_ok:
            self._count("bad_crc_in")
            s = self._answering(dxl_id)
            return [self._status(s, code=ERR_CRC)] if s and dxl_id != BROADCAST else []
        body = _PH.removeStuffing(list(pkt))
        length = body[5] | (body[6] << 8)
        inst = body[7]
        params = bytes(body[8 : 8 + length - 3])
        for s in self.servos.values():
            s.last_packet_s = now  # every servo hears every instruction packet
        self._count(f"inst_{inst:#04x}")
        if inst == INST_PING:
            if dxl_id == BROADCAST:
                return [self._ping_reply(s) for sid, s in sorted(self.servos.items()) if self._answering(sid)]
            s = self._answering(dxl_id)
            return [self._ping_reply(s)] if s else []
        if inst == INST_SYNC_WRITE:
            self._sync_write(params, now)
            return []
        if inst == INST_SYNC_READ:
            return self._sync_read(params)
        if dxl_id == BROADCAST:
            if inst == INST_WRITE and len(params) >= 2:
                for s in self.servos.values():
                    if self._answering(s.servo_id):
                        s.write(params[0] | (params[1] << 8), params[2:])
            return []
        s = self._answering(dxl_id)
        if s is None:
            return []
        level = s.get("status_return_level")
        if inst == INST_READ:
            if len(params) != 4:
                return [self._status(s, code=ERR_LENGTH)] if level >= 1 else []
            addr, n = params[0] | (params[1] << 8), params[2] | (params[3] << 8)
            err, data = s.read(addr, n)
            return [self._status(s, data, err)] if level >= 1 else []
        if inst == INST_WRITE:
            if len(params) < 3:
                return [self._status(s, code=ERR_LENGTH)] if level >= 2 else []
            addr = params[0] | (params[1] << 8)
            err = s.write(addr, params[2:])
            if not err and self.goal_log is not None and addr == _REG["goal_position"].address:
                self.goal_log.append((now, s.servo_id, s.get("goal_position")))
            if not err and addr == _REG["id"].address and s.get("id") != s.servo_id:
                self._renumber(s)
            return [self._status(s, code=err)] if level >= 2 else []
        if inst == INST_REBOOT:
            reply = [self._status(s)] if level >= 2 else []
            s.reboot()
            return reply
        return [self._status(s, code=ERR_INSTRUCTION)] if level >= 2 else []

    def _ping_reply(self, s: SimServo) -> tuple[float, bytes]:
        m = s.model.model_number
        return self._status(s, [m & 0xFF, m >> 8, s.get("firmware_version")])

    def _sync_write(self, params: bytes, now: float) -> None:
        if len(params) < 4:
            return
        addr, n = params[0] | (params[1] << 8), params[2] | (params[3] << 8)
        i = 4
        while i + 1 + n <= len(params):
            sid, data = params[i], params[i + 1 : i + 1 + n]
            s = self._answering(sid)
            if s is not None:
                err = s.write(addr, data)
                if not err and self.goal_log is not None and addr == _REG["goal_position"].address:
                    self.goal_log.append((now, sid, s.get("goal_position")))
            i += 1 + n

    def _sync_read(self, params: bytes) -> list[tuple[float, bytes]]:
        if len(params) < 5:
            return []
        addr, n = params[0] | (params[1] << 8), params[2] | (params[3] << 8)
        out = []
        for sid in params[4:]:
            s = self._answering(sid)
            if s is None:
                continue  # a servo that does not answer leaves a gap; the next ones still answer
            err, data = s.read(addr, n)
            out.append(self._status(s, data, err))
        return out


def chain_for_robot(robot, bus_name: str | None = None, **kw) -> DxlChain:
    """A ``DxlChain`` with the servos (ids, models) of a robot description's Dynamixel bus."""
    return chain_for_bus(DxlChain, "dynamixel", robot, bus_name, **kw)
