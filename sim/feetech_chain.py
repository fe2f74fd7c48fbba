"""A simulated chain of Feetech serial-bus servos (STS/SMS or SCS) answering on a pseudo-terminal.

The real ``scservo_sdk`` (and so the real ``FeetechBus``) opens the pty's path like a USB
adapter and runs unchanged against it. Packets are the SCS/STS format::

    0xFF 0xFF ID LEN INSTRUCTION PARAM... CHECKSUM      (status: ERROR in place of INSTRUCTION)

with LEN = number of parameters + 2 and CHECKSUM = ~(ID + LEN + INSTRUCTION + PARAM...) & 0xFF.
scservo_sdk computes that sum inline in ``txPacket`` / ``rxPacket`` and exposes no routine for
it, so ``checksum`` here is the mock's own; ``tests/sim/test_feetech_chain.py`` checks it
against the bytes the SDK itself sends.

Served: PING, READ, WRITE, SYNC READ (0x82), SYNC WRITE (0x83), broadcast writes, Response
Status Level (0 = replies to PING and READ only). Each servo has the register file of its series
(``speechact.protocols.feetech``, 16-bit values in that series' byte order, sign-magnitude
where the table says so) and simple dynamics: with torque on, the present position moves toward
the goal under Goal Speed (steps/s, 0 = the model's no-load speed) and Acceleration (100
steps/s^2, 0 = unlimited), inside Min/Max Angle Limit; a goal past the limits is clamped to them
(and counted in ``goal_violations``). Present Position = encoder - Homing Offset. EEPROM writes
(addresses below Torque Enable) are kept only while Lock is 0, like the firmware's lock; writes
to read-only registers are ignored. The Status register holds the protection bits while their
cause lasts; a bit that is also in Unloading Condition cuts the torque, and torque cannot be
enabled while it is set. Every status packet's error byte is the Status register.

Faults, as in ``sim.dxl_chain`` (``set_fault`` / ``vanish`` / ``restore``, or a
``FaultSchedule``): ``silent``, ``mute`` (obeys, never replies), ``overload`` (status bit 5),
``overheat`` (bit 2), ``crc`` (corrupted reply checksums), ``late`` (replies ``value`` ms late),
``reject`` (Goal Position writes are not taken, counted in ``goals_refused``: the servo holds
where it is), the port vanishing and coming back.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from speechact.protocols.feetech import (
    ACCELERATION_UNIT_STEPS_S2,
    SERIES,
    Series,
    decode_sign_magnitude,
    encode_sign_magnitude,
)
from speechact.retarget_robot.actuators import FEETECH_MODELS, FeetechModel
from speechact.sim.faults import FaultSchedule
from speechact.sim.pty_chain import PtyChain, chain_for_bus

INST_PING, INST_READ, INST_WRITE, INST_SYNC_READ, INST_SYNC_WRITE = 0x01, 0x02, 0x03, 0x82, 0x83
BROADCAST = 0xFE
ST_OVERLOAD, ST_OVERHEAT = 1 << 5, 1 << 2


def checksum(body: bytes | bytearray | list[int]) -> int:
    """SCS/STS checksum of ID, LEN, INSTRUCTION/ERROR and the parameters: the inverted byte sum."""
    return ~sum(body) & 0xFF


def build_packet(servo_id: int, inst_or_error: int, params: bytes | list[int] = b"") -> bytes:
    """A complete instruction or status packet."""
    body = [servo_id, len(params) + 2, inst_or_error, *params]
    return bytes([0xFF, 0xFF, *body, checksum(body)])


@dataclass
class SimFeetechServo:
    """One simulated servo: register file, dynamics, injected faults."""

    servo_id: int
    model: FeetechModel
    raw_ticks: float = 2048.0  # the encoder, before the homing offset
    velocity_ticks_s: float = 0.0
    last_packet_s: float = 0.0
    faults: dict[str, float] = field(default_factory=dict)
    goal_violations: int = 0
    goals_refused: int = 0  # goal writes not taken (``reject``)

    def __post_init__(self) -> None:
        self.series: Series = SERIES[self.model.series]
        self._reg = self.series.by_name
        self._order = "little" if self.series.protocol_end == 0 else "big"
        self.regs = bytearray(self.series.table_size)
        for r in self.series.registers:
            self.set(r.name, r.default)
        self.set("model_number", self.model.model_number)
        self.set("id", self.servo_id)
        self.set("max_angle_limit", self.model.max_tick)
        self.set("present_position", int(round(self.raw_ticks)))
        self.set("goal_position", int(round(self.raw_ticks)))

    def get(self, name: str) -> int:
        """Register ``name``'s value, decoded with the series' byte order and sign bit; ``KeyError`` for a
        register the series does not have."""
        r = self._reg[name]
        raw = int.from_bytes(self.regs[r.address : r.address + r.size], self._order)
        return decode_sign_magnitude(raw, self.series.sign_bits.get(name))

    def set(self, name: str, value: int) -> None:
        """Write ``value`` to register ``name``, encoded with the series' sign bit and byte order and
        wrapped to its size; ``KeyError`` for a register the series does not have."""
        r = self._reg[name]
        raw = encode_sign_magnitude(int(value), self.series.sign_bits.get(name)) & ((1 << (8 * r.size)) - 1)
        self.regs[r.address : r.address + r.size] = raw.to_bytes(r.size, self._order)

    def has(self, name: str) -> bool:
        """True when the series has register ``name``."""
        return name in self._reg

    @property
    def offset_ticks(self) -> int:
        """The Homing Offset register in ticks (0 for a series without one)."""
        return self.get("homing_offset") if self.has("homing_offset") else 0

    @property
    def position_ticks(self) -> float:
        """Position in the register frame (encoder - homing offset)."""
        return self.raw_ticks - self.offset_ticks

    @property
    def torque_on(self) -> bool:
        """True while Torque Enable is 1."""
        return self.get("torque_enable") == 1

    @property
    def status(self) -> int:
        """The status register (hardware error bits; 0: no error)."""
        return self.get("status")

    def read(self, address: int, length: int) -> bytes | None:
        """``length`` bytes of the control table from ``address``, or None when the range falls outside it."""
        if length <= 0 or address < 0 or address + length > len(self.regs):
            return None
        return bytes(self.regs[address : address + length])

    def write(self, address: int, data: bytes) -> None:
        """Apply a write like the firmware: locked EEPROM and read-only bytes are not kept."""
        touched = []
        for k, byte in enumerate(data):
            a = address + k
            r = next((r for r in self.series.registers if r.address <= a < r.address + r.size), None)
            if r is None or r.access != "RW":
                continue
            if r.name == "goal_position" and "reject" in self.faults:
                if a == r.address:
                    self.goals_refused += 1
                continue
            if a < self.series.eeprom_end and self.get("lock") != 0:
                continue
            self.regs[a] = byte
            if r not in touched:
                touched.append(r)
        for r in touched:
            if r.name == "goal_position":
                g = self.get("goal_position")
                lo, hi = self.get("min_angle_limit"), self.get("max_angle_limit")
                if not lo <= g <= hi:
                    self.goal_violations += 1
                    self.set("goal_position", min(max(g, lo), hi))
            elif r.name == "torque_enable":
                v = self.get("torque_enable")
                if v not in (0, 1) or (v == 1 and self.status & self.get("unloading_condition")):
                    self.set("torque_enable", 0)
                elif v == 1:
                    self.set("goal_position", min(max(self.get("goal_position"), 0), self.model.max_tick))

    def update(self, now_s: float, dt_s: float) -> None:
        """Advance the dynamics by ``dt_s`` and apply the protections."""
        status = 0
        if "overload" in self.faults:
            status |= ST_OVERLOAD
        if "overheat" in self.faults:
            status |= ST_OVERHEAT
        self.set("status", status)  # the bits last as long as their cause
        self.set("present_temperature", 75 if "overheat" in self.faults else 30)
        if status & self.get("unloading_condition"):
            self.set("torque_enable", 0)
        if self.torque_on and dt_s > 0:
            self._move(dt_s)
        else:
            self.velocity_ticks_s = 0.0
        self.set("present_position", int(round(self.position_ticks)))
        speed = int(round(self.velocity_ticks_s))  # SCS: magnitude only (no sign bit in the table)
        self.set("present_speed", speed if "present_speed" in self.series.sign_bits else abs(speed))
        self.set("moving", 1 if abs(self.velocity_ticks_s) > 1.0 else 0)

    def _move(self, dt: float) -> None:
        pos = self.position_ticks
        goal = float(self.get("goal_position"))
        speed = self.get("goal_speed") if self.has("acceleration") else 0
        v_max = speed if speed > 0 else self.model.no_load_speed_rad_s / self.model.rad_per_tick
        acc = self.get("acceleration") if self.has("acceleration") else 0
        a_max = acc * ACCELERATION_UNIT_STEPS_S2 if acc else math.inf
        d = goal - pos
        stop = math.sqrt(2.0 * a_max * abs(d)) if math.isfinite(a_max) else math.inf
        want = math.copysign(min(abs(d) / dt, v_max, stop), d)
        if math.isfinite(a_max):
            want = min(max(want, self.velocity_ticks_s - a_max * dt), self.velocity_ticks_s + a_max * dt)
        lo, hi = self.get("min_angle_limit"), self.get("max_angle_limit")
        self.raw_ticks = min(max(pos + want * dt, lo), hi) + self.offset_ticks
        self.velocity_ticks_s = want


class FeetechChain(PtyChain):
    """Feetech servos behind one pseudo-terminal (``sim.pty_chain``).

    servos: {id: model name, e.g. "sts3215"}. initial_rad: optional {id: starting angle}.
    ``path`` is the device path to open (a symlink to the current pty).
    """

    link_prefix = "speechact-feetech-"
    link_name = "ttyFT0"
    thread_name = "sim-feetech-chain"

    def __init__(
        self,
        servos: dict[int, str],
        *,
        initial_rad: dict[int, float] | None = None,
        schedule: FaultSchedule | None = None,
        link_dir: str | Path | None = None,
        clock=time.monotonic,
    ) -> None:
        self.servos: dict[int, SimFeetechServo] = {}
        for sid, name in servos.items():
            if name not in FEETECH_MODELS:
                raise ValueError(f"servo {sid}: unknown Feetech model {name!r}")
            m = FEETECH_MODELS[name]
            start = m.rad_to_ticks(initial_rad[sid]) if initial_rad and sid in initial_rad else m.centre_tick
            self.servos[sid] = SimFeetechServo(sid, m, raw_ticks=float(start))
        if len({s.series.protocol_end for s in self.servos.values()}) > 1:
            raise ValueError("one chain cannot mix SCS (big-endian) and STS/SMS (little-endian) servos")
        super().__init__(schedule=schedule, link_dir=link_dir, clock=clock)

    @staticmethod
    def _take_packet(buf: bytearray) -> bytes | None:
        while True:
            start = buf.find(b"\xff\xff")
            if start < 0:
                del buf[: max(0, len(buf) - 1)]
                return None
            del buf[:start]
            if len(buf) >= 3 and buf[2] == 0xFF:
                del buf[:1]  # 0xFF 0xFF 0xFF: the header is the last two
                continue
            break
        if len(buf) < 4:
            return None
        total = 4 + buf[3]
        if buf[3] < 2:
            del buf[:2]  # impossible length: skip this header
            return None
        if len(buf) < total:
            return None
        pkt = bytes(buf[:total])
        del buf[:total]
        return pkt

    def _status(self, s: SimFeetechServo, params: bytes | list[int] = b"") -> tuple[float, bytes]:
        if "mute" in s.faults:
            self._count("muted_replies")
            return 0.0, b""
        pkt = bytearray(build_packet(s.servo_id, s.status & 0x7F, params))
        if "crc" in s.faults:
            pkt[-1] ^= 0x5A
            self._count("crc_corrupted")
        return s.faults.get("late", 0.0) / 1000.0, bytes(pkt)

    def _handle(self, pkt: bytes, now: float) -> list[tuple[float, bytes]]:
        """One instruction packet -> the status packets to send (with their delays)."""
        if checksum(pkt[2:-1]) != pkt[-1]:
            self._count("bad_checksum_in")
            return []  # the firmware drops a damaged packet without a word
        sid, inst, params = pkt[2], pkt[4], pkt[5:-1]
        for s in self.servos.values():
            s.last_packet_s = now
        self._count(f"inst_{inst:#04x}")
        if inst == INST_SYNC_WRITE:
            self._sync_write(params, now)
            return []
        if inst == INST_SYNC_READ:
            return self._sync_read(params)
        if sid == BROADCAST:
            if inst == INST_WRITE and params:
                for s in self.servos.values():
                    if self._answering(s.servo_id):
                        s.write(params[0], params[1:])
            return []
        s = self._answering(sid)
        if s is None:
            return []
        replies_all = s.get("response_status_level") >= 1
        if inst == INST_PING:
            return [self._status(s)]
        if inst == INST_READ:
            data = s.read(params[0], params[1]) if len(params) == 2 else None
            return [self._status(s, data)] if data is not None else []
        if inst == INST_WRITE and params:
            s.write(params[0], params[1:])
            self._log_goal(now, s, params[0])
            if params[0] == s._reg["id"].address and s.get("id") != s.servo_id:
                self._renumber(s)
            return [self._status(s)] if replies_all else []
        return []

    def _log_goal(self, now: float, s: SimFeetechServo, address: int) -> None:
        if self.goal_log is not None and address == s._reg["goal_position"].address:
            self.goal_log.append((now, s.servo_id, s.get("goal_position")))

    def _sync_write(self, params: bytes, now: float) -> None:
        if len(params) < 2:
            return
        addr, n = params[0], params[1]
        i = 2
        while i + 1 + n <= len(params):
            s = self._answering(params[i])
            if s is not None:
                s.write(addr, params[i + 1 : i + 1 + n])
                self._log_goal(now, s, addr)
            i += 1 + n

    def _sync_read(self, params: bytes) -> list[tuple[float, bytes]]:
        if len(params) < 3:
            return []
        addr, n = params[0], params[1]
        out = []
        for sid in params[2:]:
            s = self._answering(sid)
            if s is None:
                continue  # a servo that does not answer leaves a gap; the next ones still answer
            data = s.read(addr, n)
            if data is not None:
                out.append(self._status(s, data))
        return out


def chain_for_robot(robot, bus_name: str | None = None, **kw) -> FeetechChain:
    """A ``FeetechChain`` with the servos (ids, models) of a robot description's Feetech bus."""
    return chain_for_bus(FeetechChain, "feetech", robot, bus_name, **kw)
