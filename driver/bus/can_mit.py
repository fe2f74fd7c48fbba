"""``CanMitBus``: MIT-mode CAN actuators (T-Motor / CubeMars AK, Damiao DM-J) on python-can.

Any python-can interface works (``socketcan``, ``slcan``, ``pcan``, ``virtual``...). One
control round = one 8-byte MIT command per motor (``p16 v12 kp12 kd12 t12`` in the model's
ranges, ``retarget_robot.actuators``), then the replies are collected for up to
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

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import can

from speechact.driver.bus.base import (
    Bus,
    BusDisconnected,
    BusError,
    BusTimeout,
    CorruptReply,
    ReconnectTimer,
    ServoError,
)
from speechact.retarget_robot.actuators import (
    DAMIAO_STATES,
    MIT_ENTER,
    MIT_EXIT,
    MIT_REPLY_FORMATS,
    MIT_ZERO,
    MitModel,
    pack_mit_command,
    unpack_mit_reply,
)
from speechact.retarget_robot.description import BusConfig, JointConfig

MIT_CLEAR = bytes([0xFF] * 7 + [0xFB])
TORQUE_OFF_ROUNDS = 3  # exit-MIT-mode rounds at shutdown
IO_ERRORS = (can.CanError, OSError, ValueError)


@dataclass
class _Motor:
    joint: JointConfig
    model: MitModel
    reply_id: int
    key: int  # the id as it appears in the reply's first byte
    state: str = "ok"  # ok | silent | error
    misses: int = 0
    p_rad: float | None = None
    v_rad_s: float = 0.0
    t_nm: float = 0.0
    fault_code: int | None = None
    last_reply_s: float = 0.0
    next_probe_s: float = 0.0
    target_rad: float | None = None
    fresh: bool = False

    @property
    def name(self) -> str:
        return self.joint.name

    @property
    def id(self) -> int:
        return self.joint.id


class CanMitBus(Bus):
    """The motors of one CAN bus in MIT mode. ``interface``/``channel`` override the description's."""

    kind = "can"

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
        probe_interval_s: float = 0.3,
        vanish_s: float = 0.5,
        reconnect_interval_s: float = 0.25,
        reconnect_timeout_s: float = 5.0,
        clock=time.monotonic,
    ) -> None:
        super().__init__()
        if cfg.kind != "can":
            raise ValueError(f"bus {cfg.name!r} is {cfg.kind}, not can")
        self.cfg = cfg
        self.interface = interface or cfg.interface
        self.channel = channel or cfg.channel
        self.bitrate = int(bitrate or cfg.bitrate)
        self.reply_timeout_s = (
            reply_timeout_ms if reply_timeout_ms is not None else cfg.reply_timeout_ms
        ) / 1000.0
        self.timeout_ticks = cfg.timeout_ticks
        self.retries = max(1, retries)
        self.probe_interval_s = probe_interval_s
        self.vanish_s = vanish_s
        self._clock = clock
        self._reconnect = ReconnectTimer(reconnect_interval_s, reconnect_timeout_s, clock)
        self._motors: dict[str, _Motor] = {}
        self._by_reply: dict[tuple[int, int], _Motor] = {}
        for j in joints:
            m = j.model
            assert isinstance(m, MitModel)
            key = j.id & (0xF if m.reply == "damiao" else 0xFF)
            mot = _Motor(j, m, j.mit_reply_id, key)
            self._motors[j.name] = mot
            self._by_reply[(mot.reply_id, key)] = mot
        self.joint_names = tuple(self._motors)
        self.servo_ids = tuple(x.id for x in self._motors.values())
        self._lock = threading.RLock()
        self._can: can.BusABC | None = None
        self._connected = False
        self._torque = False
        self._entered = False
        self._closed = False
        self.stats = {"rounds": 0, "frames_sent": 0, "replies": 0, "late_or_stray": 0}

    # ----------------------------------------------------------------- connection
    def _connect(self) -> None:
        try:
            self._can = can.Bus(interface=self.interface, channel=self.channel, bitrate=self.bitrate)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise BusDisconnected(f"CAN {self.interface}:{self.channel}: cannot open ({e})") from None
        self._connected = True

    def _drop(self) -> None:
        bus, self._can = self._can, None
        self._connected = False
        if bus is not None:
            try:
                bus.shutdown()
            except IO_ERRORS:
                pass

    def _lost(self, why: str) -> None:
        if self._connected:
            self.log.fault(BusDisconnected(f"CAN {self.interface}:{self.channel}: {why}"))
            self._reconnect.lost()
        self._drop()

    @property
    def connected(self) -> bool:
        return self._connected

    def open(self) -> None:
        """Open the interface, enter MIT mode on every motor (zero gains), read their states."""
        with self._lock:
            self._closed = False
            self._connect()
            try:
                missing = []
                for mot in self._motors.values():
                    if not self._enter(mot, self.retries):
                        missing.append(f"{mot.name} (id {mot.id})")
                if missing:
                    raise BusTimeout(
                        f"CAN {self.interface}:{self.channel}: no answer from {', '.join(missing)}; "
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
                self._torque = False
                self._round({n: m.p_rad for n, m in self._motors.items()})
            except BaseException:
                self._drop()
                raise

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._drop()

    # ----------------------------------------------------------------- frames
    def _send(self, mot: _Motor, data: bytes) -> None:
        assert self._can is not None
        self._can.send(can.Message(arbitration_id=mot.id, data=data, is_extended_id=False), timeout=0.01)
        self.stats["frames_sent"] += 1

    def _collect(self, want: set[str], timeout_s: float) -> set[str]:
        """Read replies until every joint in ``want`` answered or ``timeout_s``; returns who answered."""
        got: set[str] = set()
        deadline = self._clock() + timeout_s
        assert self._can is not None
        while got != want:
            left = deadline - self._clock()
            if left <= 0:
                break
            msg = self._can.recv(timeout=left)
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
                if mot.state != "error":
                    mot.state = "error"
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
        kp, kd = (j.kp or 0.0, j.kd or 0.0) if self._torque else (0.0, 0.0)
        return pack_mit_command(mot.model, p_rad, 0.0, kp, kd, 0.0)

    def _drain_late(self) -> None:
        """Replies still queued from earlier rounds arrived after their round's timeout."""
        assert self._can is not None
        while True:
            msg = self._can.recv(timeout=0.0)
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
            if mot.state != "ok":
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
            if mot.misses >= self.timeout_ticks and mot.state == "ok":
                mot.state = "silent"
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
        with self._lock:
            if not self._connected or not self._entered:
                return
            try:
                self._round(dict(positions))
            except IO_ERRORS as e:
                self._lost(f"interface error ({type(e).__name__}: {e})")

    def read_positions(self) -> dict[str, float]:
        """The motors' positions from this round's replies (a query round if none is fresh)."""
        with self._lock:
            if not self._connected:
                return {}
            if self._entered and not any(m.fresh for m in self._motors.values()):
                try:
                    self._round({n: m.target_rad for n, m in self._motors.items()})
                except IO_ERRORS as e:
                    self._lost(f"interface error ({type(e).__name__}: {e})")
                    return {}
            out = {n: m.p_rad for n, m in self._motors.items() if m.fresh and m.p_rad is not None}
            for m in self._motors.values():
                m.fresh = False
            return out

    def set_torque(self, enabled: bool) -> None:
        """On: hold the present positions with the joints' gains. Off: zero gains, then disable."""
        with self._lock:
            if not self._connected and enabled:
                self._torque = True
                return
            try:
                if not self._connected:
                    self._torque = False
                elif enabled:
                    if not self._entered:
                        for mot in self._motors.values():
                            if mot.state == "ok":
                                self._enter(mot, self.retries)
                        self._entered = True
                    self._torque = True
                    self._round({n: m.p_rad for n, m in self._motors.items()})
                else:
                    self._torque = False
                    if self._entered:  # zero gains first: passive before disabled
                        self._round({n: m.target_rad for n, m in self._motors.items()})
            except IO_ERRORS as e:
                self._lost(f"interface error ({type(e).__name__}: {e})")
            if not enabled:
                self.torque_off_unconfirmed = self._exit_everywhere()
                self._entered = False

    def _exit_everywhere(self) -> tuple[str, ...]:
        """The exit-MIT-mode frame (``FF..FD``) to every motor, whatever its state, in up to
        ``TORQUE_OFF_ROUNDS`` rounds; a motor's reply is its confirmation. Returns who never
        confirmed (every motor when the interface is gone)."""
        left = list(self._motors.values())
        if not self._reopen_for_torque_off():
            return tuple(m.name for m in left)
        try:
            for _ in range(TORQUE_OFF_ROUNDS):
                for mot in left:
                    self._send(mot, MIT_EXIT)
                    self.torque_off_sent = True
                got = self._collect({m.name for m in left}, self.reply_timeout_s)
                left = [m for m in left if m.name not in got]
                if not left:
                    break
        except IO_ERRORS as e:
            self._lost(f"interface error ({type(e).__name__}: {e})")
        return tuple(m.name for m in left)

    def poll(self, now_s: float) -> list[str]:
        """Re-enter silent motors, clear and re-enter faulted ones, detect a dead bus, reconnect."""
        with self._lock:
            if not self._connected:
                return self._try_reconnect(now_s)
            back = []
            try:
                if all(m.state == "silent" for m in self._motors.values()):
                    newest = max(m.last_reply_s for m in self._motors.values())
                    if now_s - newest > self.vanish_s:
                        self._lost(f"no motor has answered for {now_s - newest:.2f} s")
                        return []
                for mot in self._motors.values():
                    if mot.state == "ok" or now_s < mot.next_probe_s:
                        continue
                    mot.next_probe_s = now_s + self.probe_interval_s
                    was = mot.state
                    if self._enter(mot, 1) and mot.fault_code is None:
                        mot.state, mot.misses = "ok", 0
                        back.append(mot.name)
                        self.log.recovered(
                            "recovered", mot.name, f"joint {mot.name!r} id {mot.id} back (was {was})"
                        )
            except IO_ERRORS as e:
                self._lost(f"interface error ({type(e).__name__}: {e})")
                return []
            return back

    def _try_reconnect(self, now_s: float) -> list[str]:
        if not self._reconnect.due(now_s, f"CAN {self.interface}:{self.channel}: no answer"):
            return []
        self.log.info(
            "reconnect_attempt",
            None,
            f"CAN {self.interface}:{self.channel}: reconnecting (attempt {self._reconnect.attempts}, "
            f"gone {self._reconnect.gone_s(now_s):.1f} s of {self._reconnect.timeout_s:.1f} s allowed)",
        )
        try:
            self._connect()
        except BusDisconnected:
            return []
        back = []
        try:
            for mot in self._motors.values():
                if self._enter(mot, 1) and mot.fault_code is None:
                    mot.state, mot.misses = "ok", 0
                    back.append(mot.name)
                else:
                    mot.state = "silent" if mot.fault_code is None else "error"
                    mot.next_probe_s = now_s + self.probe_interval_s
        except IO_ERRORS:
            back = []
        if not back:
            self._drop()
            return []
        self._entered = True
        self._reconnect.back()
        self.log.recovered("reconnect", None, f"CAN {self.interface}:{self.channel}: {len(back)} motors back")
        return back

    def link_state(self, now_s: float) -> str | None:
        if self._connected or self._closed:
            return None
        r = self._reconnect
        return f"CAN lost {r.gone_s(now_s):.1f}s, reconnecting (try {r.attempts})"

    def health(self) -> dict[str, str]:
        with self._lock:
            if not self._connected:
                return {n: "closed" if self._closed else "disconnected" for n in self._motors}
            out = {}
            for n, m in self._motors.items():
                if m.state == "error" and m.fault_code is not None:
                    out[n] = "error:" + DAMIAO_STATES.get(m.fault_code, f"{m.fault_code:#x}")
                else:
                    out[n] = m.state
            return out

    def set_zero(self, joint: str) -> float | None:
        """Calibration only: make the motor's present position its zero (``FF..FE``).

        Refused while torque is on (the position target would jump by the old offset).
        Returns the position the motor reports afterwards (about 0), None if it did not answer.
        """
        with self._lock:
            if self._torque:
                raise BusError(f"joint {joint!r}: set_zero needs torque off")
            if not self._connected:
                raise BusDisconnected(f"CAN {self.interface}:{self.channel}: not connected")
            mot = self._motors[joint]
            self._send(mot, MIT_ZERO)
            if not self._collect({mot.name}, self.reply_timeout_s * 2):
                return None
            return mot.p_rad

    def raw_bus(self) -> can.BusABC | None:
        """The python-can bus in use (diagnostics and tests)."""
        return self._can
