"""``CanMitBus``: MIT-mode CAN actuators (T-Motor / CubeMars AK, Damiao DM-J) on python-can.

Any python-can interface works (``socketcan``, ``slcan``, ``pcan``, ``virtual``...). One
control round = one 8-byte MIT command per motor (``p16 v12 kp12 kd12 t12`` in the model's
ranges, ``speechact.protocols.mit``), then the replies are collected for up to
``reply_timeout_ms``. Commands carry the position target with the joint's ``kp`` / ``kd`` and
zero velocity and feed-forward torque; with torque off the gains are zero (the motor is
passive) or the motor is disabled (``FF..FD``).

- ``open()`` enters MIT mode (``FF..FC``) on every motor and reads its state from the reply,
  then sends a zero-gain command so nothing moves; a motor that does not answer -> ``BusTimeout``.
- A motor that misses ``timeout_ticks`` replies in a row is reported silent (``BusTimeout``) and
  re-entered every ``probe_interval_s`` (the motor's own CAN timeout will have disabled it).
- Damiao replies carry a state nibble: an error state (over-temperature, overload...) is
  reported as ``ServoError`` with its code; recovery sends the clear-error frame (``FF..FB``)
  and enters MIT mode again once the motor reports no error.
- Malformed replies (wrong length, unknown id) are counted as ``crc`` (``CorruptReply``).
- When every motor has been silent for ``vanish_s``, or the interface raises, the bus is
  reported disconnected, shut down, and re-created every ``reconnect_interval_s``; after
  ``reconnect_timeout_s`` without an answer ``poll`` raises ``BusDisconnected``.
- The motors' own CAN timeout (``motor_timeout_ms`` in the description) is configured in the
  motor firmware with the vendor's tool: it is what stops the motors if this process dies.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import can

from speechact.driver.bus.base import (
    BusDisconnected,
    BusError,
    BusTimeout,
    CorruptReply,
    ServoError,
)
from speechact.driver.bus.servo_bus import ServoBus, ServoRecord, ServoState
from speechact.protocols.mit import (
    DAMIAO_STATES,
    MIT_CLEAR,
    MIT_ENTER,
    MIT_EXIT,
    MIT_REPLY_FORMATS,
    MIT_ZERO,
    pack_mit_command,
    unpack_mit_reply,
)
from speechact.retarget_robot.description import BusConfig, JointConfig

TORQUE_OFF_ROUNDS = 3  # exit-MIT-mode rounds at shutdown
IO_ERRORS = (can.CanError, OSError, ValueError)


@dataclass(kw_only=True)
class _Motor(ServoRecord):
    reply_id: int
    key: int  # the id as it appears in the reply's first byte
    misses: int = 0
    p_rad: float | None = None
    v_rad_s: float = 0.0
    t_nm: float = 0.0
    fault_code: int | None = None
    last_reply_s: float = 0.0
    target_rad: float | None = None
    fresh: bool = False


class CanMitBus(ServoBus):
    """The motors of one CAN bus in MIT mode. ``interface``/``channel`` override the description's;
    the lifecycle (open, reconnect, give up, torque off within a time limit, close) is ``ServoBus``'s."""

    kind = "can"
    default_probe_interval_s = 0.3
    link_word = "CAN"
    lost_phrase = "no answer"
    io_lost_word = "interface error"
    io_errors = IO_ERRORS

    def __init__(
        self,
        cfg: BusConfig,
        joints: Sequence[JointConfig],
        *,
        interface: str | None = None,
        channel: str | None = None,
        bitrate: int | None = None,
        reply_timeout_ms: float | None = None,
        retries: int = 3,
        vanish_s: float = 0.5,
        **lifecycle,
    ) -> None:
        super().__init__(cfg, **lifecycle)
        self.interface = interface or cfg.interface
        self.channel = channel or cfg.channel
        self.bitrate = int(bitrate or cfg.bitrate)
        self.reply_timeout_s = (
            reply_timeout_ms if reply_timeout_ms is not None else cfg.reply_timeout_ms
        ) / 1000.0
        self.timeout_ticks = cfg.timeout_ticks
        self.retries = max(1, retries)
        self.vanish_s = vanish_s
        motors = []
        self._by_reply: dict[tuple[int, int], _Motor] = {}
        for j in joints:
            self._check_model(j, "mit")
            key = j.id & (0xF if j.model.reply == "damiao" else 0xFF)
            mot = _Motor(joint=j, model=j.model, reply_id=j.mit_reply_id, key=key)
            motors.append(mot)
            self._by_reply[(mot.reply_id, key)] = mot
        self._add_servos(motors)
        self._motors: dict[str, _Motor] = self._servos
        self._can: can.BusABC | None = None
        self._entered = False
        self.stats = {"rounds": 0, "frames_sent": 0, "replies": 0, "late_or_stray": 0}

    @property
    def link_name(self) -> str:
        """``CAN <interface>:<channel>``, for messages."""
        return f"CAN {self.interface}:{self.channel}"

    # ----------------------------------------------------------------- the link
    def _connect(self) -> None:
        try:
            self._can = can.Bus(interface=self.interface, channel=self.channel, bitrate=self.bitrate)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise BusDisconnected(f"{self.link_name}: cannot open ({e})") from None
        self._connected = True

    def _disconnect(self) -> None:
        bus, self._can = self._can, None
        if bus is not None:
            try:
                bus.shutdown()
            except IO_ERRORS:
                pass

    def _link(self) -> can.BusABC:
        if self._can is None:
            raise BusDisconnected(f"{self.link_name}: not connected")
        return self._can

    def _handshake(self) -> None:
        """Enter MIT mode on every motor (zero gains), read their states; a motor that does not
        answer -> ``BusTimeout``, one that reports an error state -> ``ServoError``."""
        missing = []
        for mot in self._motors.values():
            if not self._enter(mot, self.retries):
                missing.append(f"{mot.name} (id {mot.id})")
        if missing:
            raise BusTimeout(
                f"{self.link_name}: no answer from {', '.join(missing)}; "
                "check power, bitrate, ids and termination"
            )
        bad = [m for m in self._motors.values() if m.fault_code is not None]
        if bad:
            m = bad[0]
            name = DAMIAO_STATES.get(m.fault_code, f"error_{m.fault_code:#x}")
            raise ServoError(
                f"joint {m.name!r} id {m.id}: motor reports {name}",
                bits=m.fault_code,
                names=[name],
                joint=m.name,
                servo_id=m.id,
            )
        self._entered = True
        self._round({n: m.p_rad for n, m in self._motors.items()})

    # ----------------------------------------------------------------- frames
    def _send(self, mot: _Motor, data: bytes) -> None:
        self._link().send(can.Message(arbitration_id=mot.id, data=data, is_extended_id=False), timeout=0.01)
        self.stats["frames_sent"] += 1

    def _collect(self, want: set[str], timeout_s: float) -> set[str]:
        """Read replies until every joint in ``want`` answered or ``timeout_s``; returns who answered."""
        got: set[str] = set()
        deadline = self._clock() + timeout_s
        link = self._link()
        while got != want:
            left = deadline - self._clock()
            if left <= 0:
                break
            msg = link.recv(timeout=left)
            if msg is None:
                break
            mot = self._decode(msg)
            if mot is None:
                continue
            if mot.name in want:
                got.add(mot.name)
            else:
                self.stats["late_or_stray"] += 1
        return got

    def _decode(self, msg: can.Message) -> _Motor | None:
        data = bytes(msg.data)
        if not data:
            return None
        mot = cand = None
        for key_mask in (0xFF, 0x0F):
            c = self._by_reply.get((msg.arbitration_id, data[0] & key_mask))
            if c is not None:
                cand = cand or c
                if len(data) == MIT_REPLY_FORMATS[c.model.reply]:
                    mot = c
                    break
        if mot is None:
            self.log.fault(
                CorruptReply(
                    f"CAN id {msg.arbitration_id:#x}: malformed or unknown reply {data.hex()}",
                    joint=cand.name if cand else None,
                    servo_id=cand.id if cand else None,
                )
            )
            return None
        r = unpack_mit_reply(mot.model, data)
        self.stats["replies"] += 1
        mot.p_rad, mot.v_rad_s, mot.t_nm = r.p_rad, r.v_rad_s, r.t_nm
        mot.last_reply_s = self._clock()
        mot.fresh = True
        mot.misses = 0
        fault = r.fault
        if fault is not None and fault != "comm_lost":
            if mot.fault_code != r.state:
                mot.fault_code = r.state
                if mot.state != ServoState.ERROR:
                    mot.state = ServoState.ERROR
                    mot.next_probe_s = self._clock() + self.probe_interval_s
                    self.log.fault(
                        ServoError(
                            f"joint {mot.name!r} id {mot.id}: motor reports {fault} (state {r.state:#x}, "
                            f"MOSFET {r.t_mos_c} C); it disabled itself",
                            bits=r.state,
                            names=[fault],
                            joint=mot.name,
                            servo_id=mot.id,
                        )
                    )
        elif r.state is not None and r.state < 8:
            mot.fault_code = None
        return mot

    def _enter(self, mot: _Motor, tries: int) -> bool:
        for _ in range(tries):
            if mot.model.reply == "damiao":
                self._send(mot, MIT_CLEAR)
                self._collect({mot.name}, self.reply_timeout_s)
            self._send(mot, MIT_ENTER)
            if self._collect({mot.name}, self.reply_timeout_s * 2):
                return True
        return False

    def _command(self, mot: _Motor, p_rad: float) -> bytes:
        j = mot.joint
        kp, kd = (j.kp or 0.0, j.kd or 0.0) if self._torque_wanted else (0.0, 0.0)
        return pack_mit_command(mot.model, p_rad, 0.0, kp, kd, 0.0)

    def _drain_late(self) -> None:
        """Replies still queued from earlier rounds arrived after their round's timeout."""
        link = self._link()
        while True:
            msg = link.recv(timeout=0.0)
            if msg is None:
                return
            mot = self._decode(msg)
            if mot is not None:
                mot.fresh = False
                self.log.note("late", mot.name, f"joint {mot.name!r} id {mot.id}: reply arrived late")

    def _round(self, positions: dict[str, float | None]) -> set[str]:
        """One command per motor in ``positions`` (silent and faulted ones excluded), then replies."""
        self._drain_late()
        want = set()
        for name, p in positions.items():
            mot = self._motors[name]
            if mot.state != ServoState.OK:
                continue
            if p is None:
                p = mot.p_rad if mot.p_rad is not None else 0.0
            mot.target_rad = p
            mot.fresh = False
            self._send(mot, self._command(mot, p))
            want.add(name)
        self.stats["rounds"] += 1
        got = self._collect(want, self.reply_timeout_s)
        for name in want - got:
            mot = self._motors[name]
            mot.misses += 1
            if mot.misses >= self.timeout_ticks and mot.state == ServoState.OK:
                mot.state = ServoState.SILENT
                mot.next_probe_s = self._clock() + self.probe_interval_s
                self.log.fault(
                    BusTimeout(
                        f"joint {name!r} id {mot.id}: no reply to {mot.misses} commands in a row",
                        joint=name,
                        servo_id=mot.id,
                    )
                )
        return got

    # ----------------------------------------------------------------- contract
    def write_positions(self, positions: dict[str, float]) -> None:
        """One command round: a command to every ``ok`` motor in ``positions`` and their replies (which are
        the next positions read). Nothing is sent while the link is down or before torque was first
        enabled; an I/O error is a lost link (reported, retried in ``poll``), never raised."""
        with self._lock:
            if not self._connected or not self._entered:
                return
            try:
                self._round(dict(positions))
            except IO_ERRORS as e:
                self._io_lost(e)

    def read_positions(self) -> dict[str, float]:
        """The motors' positions from this round's replies (a query round if none is fresh)."""
        with self._lock:
            if not self._connected:
                return {}
            if self._entered and not any(m.fresh for m in self._motors.values()):
                try:
                    self._round({n: m.target_rad for n, m in self._motors.items()})
                except IO_ERRORS as e:
                    self._io_lost(e)
                    return {}
            out = {n: m.p_rad for n, m in self._motors.items() if m.fresh and m.p_rad is not None}
            for m in self._motors.values():
                m.fresh = False
            return out

    def _torque_on(self) -> None:
        """Hold the present positions with the joints' gains (entering MIT mode where needed)."""
        if not self._entered:
            for mot in self._motors.values():
                if mot.state == ServoState.OK:
                    self._enter(mot, self.retries)
            self._entered = True
        self._round({n: m.p_rad for n, m in self._motors.items()})

    def _torque_off_prepare(self) -> None:
        if self._entered:  # zero gains first: passive before disabled
            self._round({n: m.target_rad for n, m in self._motors.items()})

    def _torque_off(self, motors: list[_Motor]) -> list[_Motor]:
        """The exit-MIT-mode frame (``FF..FD``) to every motor, whatever its state, in up to
        ``TORQUE_OFF_ROUNDS`` rounds within the time limit; a motor's reply is its confirmation."""
        self._entered = False
        left = motors
        for _ in range(TORQUE_OFF_ROUNDS):
            for mot in left:
                self._send(mot, MIT_EXIT)
                self.torque_off_sent = True
            wait_s = min(self.reply_timeout_s, max(0.0, self._time_left_s()))
            got = self._collect({m.name for m in left}, wait_s)
            left = [m for m in left if m.name not in got]
            if not left or self._time_left_s() <= 0:
                break
        return left

    def _maintain(self, now_s: float) -> list[str]:
        """A dead bus (every motor silent for ``vanish_s``) is a lost link; else re-enter silent
        motors and clear and re-enter faulted ones whose probe is due."""
        if all(m.state == ServoState.SILENT for m in self._motors.values()):
            newest = max(m.last_reply_s for m in self._motors.values())
            if now_s - newest > self.vanish_s:
                self._lost(f"no motor has answered for {now_s - newest:.2f} s")
                return []
        return super()._maintain(now_s)

    def _probe(self, mot: _Motor, now_s: float) -> bool:
        mot.next_probe_s = now_s + self.probe_interval_s
        was = mot.state
        if not (self._enter(mot, 1) and mot.fault_code is None):
            return False
        mot.state, mot.misses = ServoState.OK, 0
        self.log.recovered("recovered", mot.name, f"joint {mot.name!r} id {mot.id} back (was {was})")
        return True

    def _restore(self, mot: _Motor, now_s: float) -> bool:
        if self._enter(mot, 1) and mot.fault_code is None:
            mot.state, mot.misses = ServoState.OK, 0
            return True
        mot.state = ServoState.SILENT if mot.fault_code is None else ServoState.ERROR
        mot.next_probe_s = now_s + self.probe_interval_s
        return False

    def _after_reconnect(self) -> None:
        self._entered = True

    def _error_text(self, mot: _Motor) -> str:
        if mot.fault_code is None:
            return ""
        return DAMIAO_STATES.get(mot.fault_code, f"{mot.fault_code:#x}")

    def set_zero(self, joint: str) -> float | None:
        """Calibration only: make the motor's present position its zero (``FF..FE``).

        Refused while torque is on (the position target would jump by the old offset).
        Returns the position the motor reports afterwards (about 0), None if it did not answer.
        """
        with self._lock:
            if self._torque_wanted:
                raise BusError(f"joint {joint!r}: set_zero needs torque off")
            if not self._connected:
                raise BusDisconnected(f"{self.link_name}: not connected")
            mot = self._motors[joint]
            self._send(mot, MIT_ZERO)
            if not self._collect({mot.name}, self.reply_timeout_s * 2):
                return None
            return mot.p_rad

    def raw_bus(self) -> can.BusABC | None:
        """The python-can bus in use (diagnostics and tests)."""
        return self._can
