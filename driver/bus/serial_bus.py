"""``SerialServoBus``: what the serial servo buses (Dynamixel, Feetech) share on top of ``ServoBus``.

A chain of position servos behind one serial port, driven through an SDK in the ROBOTIS mould
(dynamixel-sdk, or Feetech's scservo_sdk fork of it: same ``PortHandler`` / ``PacketHandler``
calls and result codes). ``ServoBus`` owns the lifecycle (open, lose / reconnect / give up,
poll, health, torque off within a time limit, close); this layer adds the serial port and what
the two SDKs have in common:

- the servo records (``SerialServo``: tick limits from the joint limits, hardware bits);
- the port (``_connect`` / ``_disconnect``), the handshake (ping every servo, check its model
  number, configure it), one SDK transaction with bounded retries whose results are decoded by
  name (``SdkResult``), the start-up status timeout;
- ``read_positions`` (one sync read; an I/O error is a lost port, never an exception), torque on
  (each healthy servo holds its present position), torque off (broadcast + per id, repeated,
  within the time limit), and bringing servos back after a reconnect.

A driver implements the protocol hooks: ``write_positions``, ``_configure(servo, eeprom=)``,
``_enable(servo)``, ``_probe(servo, now_s)``, ``_status_error(servo, error, what)``,
``_startup_fault(servo)``, ``_torque_off_broadcast()`` / ``_torque_off_confirm(servo)``,
``_decode_present`` / ``_read_present`` / ``_reply_error`` (for the shared sync read),
``_error_text``, and sets ``kind``, ``models`` (its model table), ``port_cls``,
``sync_read_cls``, ``comm_rx_corrupt`` (the SDK's), ``present_addr`` / ``present_size`` and
``self._ph`` (the SDK packet handler).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from speechact.driver.bus.base import (
    BusError,
    BusTimeout,
    CorruptReply,
    ServoError,
)
from speechact.driver.bus.serial_port import (
    IO_ERRORS,
    PROBE_SPACING_S,
    close_port,
    open_port,
    torque_off_rounds,
)
from speechact.driver.bus.servo_bus import (
    ServoBus,
    ServoRecord,
    ServoState,
)
from speechact.retarget_robot.description import BusConfig, JointConfig

COMM_SUCCESS = 0  # the same in dynamixel-sdk and scservo_sdk (their COMM_RX_CORRUPT differ)


class SdkResult(NamedTuple):
    """One SDK transaction's outcome by name: ``value`` (reads and pings; None for writes), the
    SDK's ``comm`` result code and the status packet's ``error`` byte."""

    value: int | None
    comm: int
    error: int

    @classmethod
    def of_read(cls, out) -> SdkResult:
        """``read*ByteTxRx`` / ``ping``: (value, comm result, error)."""
        value, comm, error = out
        return cls(value, comm, error)

    @classmethod
    def of_write(cls, out) -> SdkResult:
        """``write*ByteTxRx`` / ``reboot``: (comm result, error)."""
        comm, error = out
        return cls(None, comm, error)


@dataclass(kw_only=True)
class SerialServo(ServoRecord):
    """One servo of a serial chain: its tick limits (from the joint limits) and hardware bits."""

    min_tick: int
    max_tick: int
    hw_bits: int = 0
    last_goal_ticks: int | None = None


class SerialServoBus(ServoBus):
    """The serial-port layer of the Dynamixel and Feetech buses (see the module docstring)."""

    kind = "serial"
    link_word = "port"
    lost_phrase = "port gone"
    io_lost_word = "port lost"
    io_errors = IO_ERRORS
    probe_spacing_s = PROBE_SPACING_S
    default_probe_interval_s = 0.5
    servo_cls = SerialServo
    models: dict = {}  # the family's model table (model number -> name in the mismatch message)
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
        **lifecycle,
    ) -> None:
        super().__init__(cfg, **lifecycle)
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
        # (``torque_off_rounds``); None = the run's. For the in-process mock, whose thread waits for
        # the interpreter lock behind busy threads; a real bus keeps its timeouts.
        self.setup_latency_timer_ms = setup_latency_timer_ms and float(setup_latency_timer_ms)
        self._starting = False
        # A status arriving this long after the previous one counts as late (it still counts).
        self.late_s = (late_ms if late_ms is not None else self.latency_timer_ms + 5.0) / 1000.0
        records = []
        for j in joints:
            self._check_model(j, self.kind)
            m = j.model
            lo = max(m.min_tick, math.ceil(m.centre_tick + j.min_rad / m.rad_per_tick - 1e-9))
            hi = min(m.max_tick, math.floor(m.centre_tick + j.max_rad / m.rad_per_tick + 1e-9))
            records.append(self.servo_cls(joint=j, model=m, min_tick=lo, max_tick=hi))
        self._add_servos(records)
        self._ph = None
        self._port = None
        self._sync_ids: tuple[int, ...] = ()
        self._gsr = None
        self._last_tx_s: float | None = None  # the last instruction packet sent (``_note_tx``)
        self._tx_gap_s = 0.0  # the longest quiet stretch on the wire since it was last looked at
        self.stats = {"sync_writes": 0, "sync_reads": 0, "fallback_reads": 0, "retries": 0}

    @property
    def link_name(self) -> str:
        """The serial port's name, for messages."""
        return self.port_name

    # ----------------------------------------------------------------- protocol hooks
    def _configure(self, s: SerialServo, *, eeprom: bool) -> None:
        raise NotImplementedError

    def _enable(self, s: SerialServo) -> float:
        raise NotImplementedError

    def _status_error(self, s: SerialServo, error: int, what: str) -> None:
        """The error byte of a status packet that answered ``what``: report it (or raise)."""
        raise NotImplementedError

    def _startup_fault(self, s: SerialServo) -> ServoError:
        """The error ``open()`` raises for a servo whose hardware bits are set after configuring."""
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

    # ----------------------------------------------------------------- timeouts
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

    # ----------------------------------------------------------------- the port
    def _connect(self) -> None:
        self._port = open_port(self.port_cls(self.port_name, self.latency_timer_ms), self.baud)
        self._connected = True
        self._sync_ids = ()
        self._gsr = None

    def _disconnect(self) -> None:
        port, self._port = self._port, None
        close_port(port)

    def _handshake(self) -> None:
        """Ping every servo, check its model number, configure it (EEPROM where it differs)."""
        self._starting = True  # the start-up status timeout until the first poll
        self._setup_timeouts()
        self._check_models()
        for s in self._servos.values():
            self._configure(s, eeprom=True)
            if s.hw_bits:
                s.state = ServoState.ERROR
                raise self._startup_fault(s)
            s.state = ServoState.OK

    def _check_models(self) -> None:
        missing = []
        for s in self._servos.values():
            number = self._ping(s, self.retries)
            if number is None:
                missing.append(f"{s.name} (id {s.id})")
            elif number != s.model.model_number:
                found = next((m.name for m in self.models.values() if m.model_number == number), "unknown")
                raise BusError(
                    f"{self.port_name}: joint {s.name!r} id {s.id} is model number {number} ({found}), "
                    f"the description says {s.model.name} ({s.model.model_number})",
                    joint=s.name,
                    servo_id=s.id,
                )
        if missing:
            raise BusTimeout(
                f"{self.port_name} @ {self.baud}: no answer from {', '.join(missing)}; check power, wiring, "
                f"ids and baud (try `speechact bus scan --bus {self.kind}:{self.port_name}@{self.baud}`)"
            )

    def _ping(self, s: SerialServo, tries: int) -> int | None:
        """The servo's model number, or None when it does not answer in ``tries`` pings."""
        for _ in range(tries):
            try:
                r = SdkResult.of_read(self._ph.ping(self._port, s.id))
            except IndexError:  # scservo_sdk: a model-number reply shorter than two bytes
                r = SdkResult(0, self.comm_rx_corrupt, 0)
            self._note_tx()
            if r.comm == COMM_SUCCESS:
                return int(r.value)
            if r.comm == self.comm_rx_corrupt:
                self.log.fault(
                    CorruptReply(
                        f"joint {s.name!r} id {s.id}: corrupt ping reply", joint=s.name, servo_id=s.id
                    )
                )
        return None

    def _txrx(self, s: SerialServo, what: str, fn, *args, reads: bool, tries: int | None = None):
        """One SDK transaction with bounded retries; typed errors on failure. ``reads``: ``fn``
        returns (value, comm, error) and the value is returned; else (comm, error). The error
        byte of a status packet goes to ``_status_error``."""
        decode = SdkResult.of_read if reads else SdkResult.of_write
        last = None
        for attempt in range(tries or self.retries):
            if attempt:
                self.stats["retries"] += 1
            try:
                r = decode(fn(self._port, s.id, *args))
            except IndexError:  # scservo_sdk indexes a status packet shorter than asked for
                last = self.comm_rx_corrupt
                continue
            finally:
                self._note_tx()
            if r.comm == COMM_SUCCESS:
                if r.error:
                    self._status_error(s, r.error, what)
                return r.value
            last = r.comm
        if last == self.comm_rx_corrupt:
            raise CorruptReply(
                f"joint {s.name!r} id {s.id}: {what}: corrupt reply", joint=s.name, servo_id=s.id
            )
        raise BusTimeout(f"joint {s.name!r} id {s.id}: {what}: no reply", joint=s.name, servo_id=s.id)

    # ----------------------------------------------------------------- contract
    def read_positions(self) -> dict[str, float]:
        """{joint: rad} of the servos that answered this read (empty while the port is down); an I/O error
        is a lost link (reported, retried in ``poll``), never raised."""
        with self._lock:
            if not self._connected:
                return {}
            try:
                return self._read_positions()
            except IO_ERRORS as e:
                self._io_lost(e)
                return {}

    def _read_positions(self) -> dict[str, float]:
        """One sync read of Present Position (``present_addr``, ``present_size``); servos whose
        reply did not come (and every later one: their replies may have been consumed while
        waiting) are read one by one, and a servo that fails that too is marked silent."""
        usable = [s for s in self._servos.values() if s.state in (ServoState.OK, ServoState.ERROR)]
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
                s.state = ServoState.SILENT
                s.next_probe_s = self._clock() + self.probe_interval_s
                self.log.fault(e)
            except BusError as e:
                self.log.fault(e)
        return out

    def _torque_on(self) -> None:
        for s in self._servos.values():
            if s.state != ServoState.OK:
                continue
            try:
                self._enable(s)
            except BusError as e:
                self.log.fault(e)

    def _torque_off(self, servos: list[SerialServo]) -> list[SerialServo]:
        """Each round is a broadcast write (no status packet: it reaches every servo that still
        listens, even one whose replies are lost) and then a write to each unconfirmed servo by
        id, whose status packet is the confirmation (``serial_port.torque_off_rounds``); the
        last round with the setup timeout (a mute chain costs it once per servo), all of it
        within the time limit."""

        def broadcast() -> None:
            self._torque_off_broadcast()
            self.torque_off_sent = True

        return torque_off_rounds(
            servos,
            broadcast,
            self._torque_off_confirm,
            before_last=self._setup_timeouts,
            time_left_s=self._time_left_s,
        )

    def poll(self, now_s: float) -> list[str]:
        """``ServoBus.poll``; the first one ends the start-up status timeout."""
        with self._lock:
            if self._starting:
                self._run_timeouts()  # the control loop runs: the run's timeouts from now on
            return super().poll(now_s)

    def _restore(self, s: SerialServo, now_s: float) -> bool:
        """After a reconnect: ping, reconfigure (a tripped watchdog is cleared), torque on again."""
        if self._ping(s, 1) is None:
            s.state = ServoState.SILENT
            s.next_probe_s = now_s + self.probe_interval_s
            return False
        self._configure(s, eeprom=False)
        if s.hw_bits:
            s.state = ServoState.ERROR
            return False
        s.state = ServoState.OK
        if self._torque_wanted:
            self._enable(s)
        return True
