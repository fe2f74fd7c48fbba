"""``SerialServoBus``: the lifecycle that the serial servo buses (Dynamixel, Feetech) share.

A chain of position servos behind one serial port, driven through an SDK in the ROBOTIS mould
(dynamixel-sdk, or Feetech's scservo_sdk fork of it: same ``PortHandler`` / ``PacketHandler``
calls and result codes). The base owns what does not depend on the protocol:

- the joints -> servo records (``SerialServo``: state ``ok`` / ``silent`` / ``error``, tick
  limits from the joint limits, hardware bits, next probe), one lock around the port;
- connect / lose / reconnect (``ReconnectTimer``) / give up, ``link_state``, ``close``;
- ``read_positions`` (an I/O error is a lost port, never an exception), ``set_torque`` (on:
  each healthy servo holds its present position; off: broadcast + per id, repeated, returning
  who never confirmed), ``poll`` (reconnect, or probe at most one silent or faulted servo per
  ``PROBE_SPACING_S``).

A driver implements the protocol hooks: ``open``, ``write_positions``, ``health``,
``_configure(servo, eeprom=)``, ``_enable(servo)``, ``_probe(servo, now_s)``,
``_torque_off_broadcast()`` / ``_torque_off_confirm(servo)``, ``_decode_present`` /
``_read_present`` / ``_reply_error`` (for the shared sync read), and sets ``kind``, ``port_cls``,
``sync_read_cls``, ``comm_rx_corrupt`` (the SDK's), ``present_addr`` / ``present_size`` and
``self._ph`` (the SDK packet handler).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

from speechact.driver.bus.base import (
    Bus,
    BusDisconnected,
    BusError,
    BusTimeout,
    CorruptReply,
    ReconnectTimer,
)
from speechact.driver.bus.serial_port import (
    IO_ERRORS,
    PROBE_SPACING_S,
    close_port,
    open_port,
    torque_off_rounds,
)
from speechact.retarget_robot.description import BusConfig, JointConfig

COMM_SUCCESS = 0  # the same in dynamixel-sdk and scservo_sdk (their COMM_RX_CORRUPT differ)


@dataclass
class SerialServo:
    """One servo of a serial chain: its joint, model, tick limits and health."""

    joint: JointConfig
    model: object
    min_tick: int
    max_tick: int
    state: str = "ok"  # ok | silent | error (a driver may add its own, e.g. rebooting)
    hw_bits: int = 0
    next_probe_s: float = 0.0
    last_goal_ticks: int | None = None

    @property
    def id(self) -> int:
        return self.joint.id

    @property
    def name(self) -> str:
        return self.joint.name


class SerialServoBus(Bus):
    """The shared lifecycle of a serial servo chain (see the module docstring)."""

    kind = "serial"
    servo_cls = SerialServo
    port_cls: type = type(None)
    comm_rx_corrupt = -1  # the SDK's COMM_RX_CORRUPT
    sync_read_cls: type = type(None)  # the SDK's GroupSyncRead
    present_addr = 0  # Present Position: address and size in bytes
    present_size = 2

    def __init__(
        self,
        cfg: BusConfig,
        joints: Sequence[JointConfig],
        *,
        port: str | None = None,
        baud: int | None = None,
        latency_timer_ms: float | None = None,
        retries: int = 2,
        setup_latency_timer_ms: float | None = None,
        late_ms: float | None = None,
        probe_interval_s: float = 0.5,
        reconnect_interval_s: float = 0.25,
        reconnect_timeout_s: float = 5.0,
        clock=time.monotonic,
    ) -> None:
        super().__init__()
        if cfg.kind != self.kind:
            raise ValueError(f"bus {cfg.name!r} is {cfg.kind}, not {self.kind}")
        self.cfg = cfg
        self.port_name = port or cfg.port
        if not self.port_name:
            raise ValueError(f"bus {cfg.name!r}: no port (set 'port' in the YAML or --bus {self.kind}:PORT)")
        self.baud = int(baud or cfg.baud)
        self.latency_timer_ms = float(
            latency_timer_ms if latency_timer_ms is not None else cfg.latency_timer_ms
        )
        self.retries = max(1, int(retries))
        # The status timeout outside the control loop's run: from ``open()`` until the first
        # ``poll`` (configuration, first read, torque on) and for the last torque-off's last round
        # (``torque_off_rounds``); None = the
        # run's. For the in-process mock, whose thread waits for the interpreter lock behind busy
        # threads; a real bus keeps its timeouts.
        self.setup_latency_timer_ms = setup_latency_timer_ms and float(setup_latency_timer_ms)
        self._starting = False
        # A status arriving this long after the previous one counts as late (it still counts).
        self.late_s = (late_ms if late_ms is not None else self.latency_timer_ms + 5.0) / 1000.0
        self.probe_interval_s = probe_interval_s
        self._clock = clock
        self._reconnect = ReconnectTimer(reconnect_interval_s, reconnect_timeout_s, clock)
        self._servos: dict[str, SerialServo] = {}
        for j in joints:
            m = j.model
            if getattr(m, "kind", None) != self.kind:
                raise ValueError(f"joint {j.name!r}: {m.name} is not a {self.kind} model")
            lo = max(m.min_tick, math.ceil(m.centre_tick + j.min_rad / m.rad_per_tick - 1e-9))
            hi = min(m.max_tick, math.floor(m.centre_tick + j.max_rad / m.rad_per_tick + 1e-9))
            self._servos[j.name] = self.servo_cls(j, m, lo, hi)
        self.joint_names = tuple(self._servos)
        self.servo_ids = tuple(s.id for s in self._servos.values())
        self._lock = threading.RLock()
        self._ph = None
        self._port = None
        self._connected = False
        self._torque_wanted = False
        self._closed = False
        self._sync_ids: tuple[int, ...] = ()
        self._gsr = None
        self._next_probe_any_s = 0.0
        self._last_tx_s: float | None = None  # the last instruction packet sent (``_note_tx``)
        self._tx_gap_s = 0.0  # the longest quiet stretch on the wire since it was last looked at
        self.stats = {"sync_writes": 0, "sync_reads": 0, "fallback_reads": 0, "retries": 0}

    # ----------------------------------------------------------------- protocol hooks
    def _configure(self, s: SerialServo, *, eeprom: bool) -> None:
        raise NotImplementedError

    def _enable(self, s: SerialServo) -> float:
        raise NotImplementedError

    def _probe(self, s: SerialServo, now_s: float) -> bool:
        raise NotImplementedError

    def _decode_present(self, s: SerialServo, data: list[int]) -> float:
        """Present Position bytes of a sync-read reply -> rad."""
        raise NotImplementedError

    def _read_present(self, s: SerialServo) -> float:
        """Present Position of one servo, read on its own (rad); typed errors on failure."""
        raise NotImplementedError

    def _reply_error(self, s: SerialServo, error: int) -> None:
        """The error byte of a status packet that carried data: report what it flags."""
        raise NotImplementedError

    def _torque_off_broadcast(self) -> None:
        raise NotImplementedError

    def _torque_off_confirm(self, s: SerialServo) -> bool:
        raise NotImplementedError

    def _start_timeouts(self) -> None:
        """From ``open()`` (after ``_connect``): the start-up status timeout until the first poll."""
        self._starting = True
        self._setup_timeouts()

    def _setup_timeouts(self) -> None:
        if self.setup_latency_timer_ms is not None and self._port is not None:
            self._port.latency_timer_ms = self.setup_latency_timer_ms

    def _run_timeouts(self) -> None:
        self._starting = False
        if self._port is not None:
            self._port.latency_timer_ms = self.latency_timer_ms

    def _note_tx(self) -> None:
        """An instruction packet went out: every servo on the chain heard it (watchdog timers)."""
        now = self._clock()
        if self._last_tx_s is not None:
            self._tx_gap_s = max(self._tx_gap_s, now - self._last_tx_s)
        self._last_tx_s = now

    def _quiet_s(self) -> float:
        """The longest the wire was quiet since the last call (the current silence included)."""
        gap = self._tx_gap_s
        if self._last_tx_s is not None:
            gap = max(gap, self._clock() - self._last_tx_s)
        self._tx_gap_s = 0.0
        return gap

    # ----------------------------------------------------------------- connection
    def _connect(self) -> None:
        self._port = open_port(self.port_cls(self.port_name, self.latency_timer_ms), self.baud)
        self._connected = True
        self._sync_ids = ()
        self._gsr = None

    def _drop_port(self) -> None:
        port, self._port = self._port, None
        self._connected = False
        close_port(port)

    def _lost(self, e: BaseException) -> None:
        """The port failed mid-transaction: report once, close it, retry in ``poll``."""
        if self._connected:
            self.log.fault(BusDisconnected(f"{self.port_name}: port lost ({type(e).__name__}: {e})"))
            self._reconnect.lost()
        self._drop_port()

    @property
    def connected(self) -> bool:
        return self._connected

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._drop_port()

    def _ping(self, s: SerialServo, tries: int) -> int | None:
        """The servo's model number, or None when it does not answer in ``tries`` pings."""
        for _ in range(tries):
            try:
                number, result, _err = self._ph.ping(self._port, s.id)
            except IndexError:  # scservo_sdk: a model-number reply shorter than two bytes
                number, result = 0, self.comm_rx_corrupt
            self._note_tx()
            if result == COMM_SUCCESS:
                return int(number)
            if result == self.comm_rx_corrupt:
                self.log.fault(
                    CorruptReply(
                        f"joint {s.name!r} id {s.id}: corrupt ping reply", joint=s.name, servo_id=s.id
                    )
                )
        return None

    # ----------------------------------------------------------------- contract
    def read_positions(self) -> dict[str, float]:
        with self._lock:
            if not self._connected:
                return {}
            try:
                return self._read_positions()
            except IO_ERRORS as e:
                self._lost(e)
                return {}

    def _read_positions(self) -> dict[str, float]:
        """One sync read of Present Position (``present_addr``, ``present_size``); servos whose
        reply did not come (and every later one: their replies may have been consumed while
        waiting) are read one by one, and a servo that fails that too is marked silent."""
        usable = [s for s in self._servos.values() if s.state in ("ok", "error")]
        if not usable:
            return {}
        ids = tuple(s.id for s in usable)
        if ids != self._sync_ids or self._gsr is None:
            self._gsr = self.sync_read_cls(self._port, self._ph, self.present_addr, self.present_size)
            for i in ids:
                self._gsr.addParam(i)
            self._sync_ids = ids
        out: dict[str, float] = {}
        self.stats["sync_reads"] += 1
        rest: list[SerialServo] = usable
        sent = self._gsr.txPacket()
        self._note_tx()
        if sent == COMM_SUCCESS:
            rest = []
            t_prev = self._clock()
            for k, s in enumerate(usable):
                data, result, error = self._ph.readRx(self._port, s.id, self.present_size)
                t_now = self._clock()
                if result == COMM_SUCCESS and t_now - t_prev > self.late_s:
                    self.log.note(
                        "late",
                        s.name,
                        f"joint {s.name!r} id {s.id}: status {1e3 * (t_now - t_prev):.0f} ms late",
                    )
                t_prev = t_now
                if result != COMM_SUCCESS or len(data) < self.present_size:
                    if result == self.comm_rx_corrupt:
                        self.log.fault(
                            CorruptReply(
                                f"joint {s.name!r} id {s.id}: corrupt status in sync read",
                                joint=s.name,
                                servo_id=s.id,
                            )
                        )
                    rest = usable[k:]
                    break
                out[s.name] = self._decode_present(s, data)
                if error:
                    self._reply_error(s, error)
        for s in rest:
            self.stats["fallback_reads"] += 1
            try:
                out[s.name] = self._read_present(s)
            except (BusTimeout, CorruptReply) as e:
                s.state = "silent"
                s.next_probe_s = self._clock() + self.probe_interval_s
                self.log.fault(e)
            except BusError as e:
                self.log.fault(e)
        return out

    def set_torque(self, enabled: bool) -> None:
        with self._lock:
            self._torque_wanted = bool(enabled)
            if not enabled:
                self.torque_off_unconfirmed = self._torque_off_everywhere()
                return
            if not self._connected:
                return
            for s in self._servos.values():
                if s.state != "ok":
                    continue
                try:
                    self._enable(s)
                except IO_ERRORS as e:
                    self._lost(e)
                    return
                except BusError as e:
                    self.log.fault(e)

    def _torque_off_everywhere(self) -> tuple[str, ...]:
        """Torque off to every servo, whatever state it is in; returns who never confirmed.

        Each round is a broadcast write (no status packet: it reaches every servo that still
        listens, even one whose replies are lost) and then a write to each unconfirmed servo by
        id, whose status packet is the confirmation (``serial_port.torque_off_rounds``). If the
        port fails midway, every servo counts as unconfirmed.
        """
        servos = list(self._servos.values())
        if not self._reopen_for_torque_off():
            return tuple(s.name for s in servos)

        def broadcast() -> None:
            self._torque_off_broadcast()
            self.torque_off_sent = True

        left = servos
        try:
            # the last round with the setup timeout: a mute chain costs it once per servo
            left = torque_off_rounds(
                servos, broadcast, self._torque_off_confirm, before_last=self._setup_timeouts
            )
        except IO_ERRORS as e:
            self._lost(e)
        return tuple(s.name for s in left)

    def poll(self, now_s: float) -> list[str]:
        """Reconnect a lost port, or probe the longest-waiting servo that is not ``ok``
        (never blocks long). Returns the joints that came back, for the controller to restart
        from their present positions (see each driver's ``_probe``)."""
        with self._lock:
            if self._starting:
                self._run_timeouts()  # the control loop runs: the run's timeouts from now on
            if not self._connected:
                return self._try_reconnect(now_s)
            if now_s < self._next_probe_any_s:
                return []
            due = [s for s in self._servos.values() if s.state != "ok" and now_s >= s.next_probe_s]
            if not due:
                return []
            s = min(due, key=lambda s: s.next_probe_s)  # the longest waiting; the others later
            self._next_probe_any_s = now_s + PROBE_SPACING_S
            try:
                return [s.name] if self._probe(s, now_s) else []
            except IO_ERRORS as e:
                self._lost(e)
                return []

    def _try_reconnect(self, now_s: float) -> list[str]:
        if not self._reconnect.due(now_s, f"{self.port_name}: port gone"):
            return []
        self.log.info(
            "reconnect_attempt",
            None,
            f"{self.port_name}: reconnecting (attempt {self._reconnect.attempts}, port gone "
            f"{self._reconnect.gone_s(now_s):.1f} s of {self._reconnect.timeout_s:.1f} s allowed)",
        )
        try:
            self._connect()
        except BusDisconnected:
            return []
        back = []
        try:
            for s in self._servos.values():
                if self._ping(s, 1) is None:
                    s.state = "silent"
                    s.next_probe_s = now_s + self.probe_interval_s
                    continue
                try:
                    self._configure(s, eeprom=False)
                    if s.hw_bits:
                        s.state = "error"
                        continue
                    s.state = "ok"
                    if self._torque_wanted:
                        self._enable(s)
                    back.append(s.name)
                except BusError as e:
                    self.log.fault(e)
        except IO_ERRORS as e:
            self._lost(e)
            return []
        if not back:
            self._drop_port()
            return []
        self._reconnect.back()
        self.log.recovered("reconnect", None, f"{self.port_name}: reconnected; {len(back)} servos back")
        return back

    def link_state(self, now_s: float) -> str | None:
        if self._connected or self._closed:
            return None
        r = self._reconnect
        return f"port lost {r.gone_s(now_s):.1f}s, reconnecting (try {r.attempts})"
