"""``FeetechBus``: Feetech STS/SMS (and SCS) serial-bus servos on the vendor's ``scservo_sdk``.

- Goal positions go out as one GroupSyncWrite of Goal Position (42); present positions come back
  from one Sync Read of Present Position (56): ``GroupSyncRead.txPacket`` and then ``readRx``
  per servo, so that the error byte of every status packet is seen. A non-zero error byte (the
  servo's status bits: voltage, angle, overheat, over-current, overload) triggers a read of the
  Status register (65) and a ``ServoError`` with its bits.
- ``open()`` pings every servo (bounded retries), checks its model number, turns torque off and
  configures it: Return Delay Time (7) = 0, position servo mode, Min/Max Angle Limit from the
  joint limits (a hardware backstop) and the Homing Offset from a calibration, all EEPROM and
  written only when different, with the Lock register (55; SCS: 48) opened around the writes and
  closed after them, then read back; Acceleration (41) and Goal Speed (46) from the joint's
  limits times ``PROFILE_MARGIN`` (another backstop above the safety filter).
- The byte order lives in a module global of scservo_sdk (``PacketHandler(protocol_end)``: 0 for
  STS/SMS, 1 for SCS), so a bus serves one family and a description may not mix them.
- Feetech servos have no reboot instruction and no bus watchdog: a servo that tripped a
  protection (its torque is unloaded) is re-enabled once its Status reads clear; a process that
  dies leaves the servos at their last goal with torque on, which the bus guard covers.
- A servo that stops answering is reported (``BusTimeout``), dropped from the sync read and the
  sync write (with no watchdog, a servo that heard goals we could not see it take would jump to
  the newest when it is back), probed at most one per ``PROBE_SPACING_S`` and restarted from
  its own position when it answers again; the port vanishing is retried every
  ``reconnect_interval_s`` and given up after ``reconnect_timeout_s`` (``BusDisconnected``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from scservo_sdk import (
    BROADCAST_ID,
    COMM_RX_CORRUPT,
    COMM_SUCCESS,
    SCS_HIBYTE,
    SCS_LOBYTE,
    SCS_MAKEWORD,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from speechact.driver.bus.base import (
    BusError,
    ServoError,
)
from speechact.driver.bus.serial_bus import SdkResult, SerialServo, SerialServoBus
from speechact.driver.bus.serial_port import IO_ERRORS, LatencyTimer, close_port, open_port
from speechact.driver.bus.servo_bus import ServoState
from speechact.protocols.feetech import (
    SERIES,
    decode_sign_magnitude,
    encode_sign_magnitude,
    rad_s2_to_acceleration,
    rad_s_to_goal_speed,
    status_names,
)
from speechact.retarget_robot.actuators import FEETECH_MODELS, FeetechModel
from speechact.retarget_robot.description import BusConfig, JointConfig

PROFILE_MARGIN = 1.25  # the servo's own speed / acceleration limits sit above the filter's
POSITION_MODE = 0


class FeetechPort(LatencyTimer, PortHandler):
    """scservo_sdk's ``PortHandler`` with the adapter's latency timer as a parameter, and stale
    input dropped before each instruction packet.

    The SDK matches a status packet to its request by id only: a reply that came after its
    timeout would be taken as the answer to the next request to that servo (and a shorter one
    makes the SDK index past its data). On a half-duplex bus nothing that arrived before a new
    instruction can answer it, so ``clearPort`` (which the SDK calls before every send) empties
    the input buffer as well as flushing the output.
    """

    def clearPort(self):  # noqa: N802 - SDK method name
        """Drop stale input and flush the output (the SDK calls this before every send)."""
        self.ser.reset_input_buffer()
        self.ser.flush()


@dataclass(frozen=True)
class ScanResult:
    """One servo found by ``scan``."""

    servo_id: int
    model_number: int
    model: str | None
    firmware: str
    position_rad: float | None
    status: list[str]


def _series_of(joints: Sequence[JointConfig]):
    names = {j.model.series for j in joints}
    ends = {SERIES[n].protocol_end for n in names}
    if len(ends) != 1:
        raise BusError("one Feetech bus cannot mix SCS (big-endian) and STS/SMS (little-endian) servos")
    return SERIES["scs" if "scs" in names else "sts"]


class FeetechBus(SerialServoBus):
    """The joints of one Feetech bus. ``port``/``baud`` override the description's; the other
    options are ``SerialServoBus``'s (latency timer, retries, probe and reconnect timing)."""

    kind = "feetech"
    models = FEETECH_MODELS
    port_cls = FeetechPort
    comm_rx_corrupt = COMM_RX_CORRUPT
    sync_read_cls = GroupSyncRead
    present_size = 2

    def __init__(self, cfg: BusConfig, joints: Sequence[JointConfig], **options) -> None:
        self.series = _series_of(joints)
        self.present_addr = self.series.by_name["present_position"].address
        super().__init__(cfg, joints, **options)
        self._addr = {n: r.address for n, r in self.series.by_name.items()}
        self._sign = self.series.sign_bits
        self._ph = PacketHandler(self.series.protocol_end)
        self.stats["eeprom_writes"] = 0

    def _connect(self) -> None:
        PacketHandler(self.series.protocol_end)  # the SDK's byte order is process-wide
        super()._connect()

    def _startup_fault(self, s: SerialServo) -> ServoError:
        names = status_names(s.hw_bits)
        return ServoError(
            f"joint {s.name!r} id {s.id}: status {names} ({s.hw_bits:#04x}) at start; "
            "clear the cause (power supply, load, temperature) and start again",
            bits=s.hw_bits,
            names=names,
            joint=s.name,
            servo_id=s.id,
        )

    # ----------------------------------------------------------------- low level
    def _status_error(self, s: SerialServo, error: int, what: str) -> None:
        """A status packet with error bits still carries the answer: the bits are reported."""
        self._note_error(s, error)

    def _read(self, s: SerialServo, name: str, *, tries: int | None = None) -> int:
        size = self.series.by_name[name].size
        fn = self._ph.read1ByteTxRx if size == 1 else self._ph.read2ByteTxRx
        raw = self._txrx(s, f"read {name}", fn, self._addr[name], reads=True, tries=tries)
        return decode_sign_magnitude(raw, self._sign.get(name))

    def _write(self, s: SerialServo, name: str, value: int) -> None:
        size = self.series.by_name[name].size
        raw = encode_sign_magnitude(value, self._sign.get(name))
        fn = self._ph.write1ByteTxRx if size == 1 else self._ph.write2ByteTxRx
        self._txrx(
            s, f"write {name}", fn, self._addr[name], raw & (0xFF if size == 1 else 0xFFFF), reads=False
        )

    def _note_error(self, s: SerialServo, error: int) -> None:
        """A status packet carried error bits: read the Status register and report it once."""
        if s.state == ServoState.ERROR:
            return
        s.state = ServoState.ERROR  # first: the read below carries the same bits
        s.next_probe_s = self._clock() + self.probe_interval_s
        try:
            bits = self._read(s, "status", tries=1)
        except BusError:
            bits = 0
        s.hw_bits = bits or error
        names = status_names(s.hw_bits)
        self.log.fault(
            ServoError(
                f"joint {s.name!r} id {s.id}: status {names} ({s.hw_bits:#04x}); torque may be unloaded",
                bits=s.hw_bits,
                names=names,
                joint=s.name,
                servo_id=s.id,
            )
        )

    def _configure(self, s: SerialServo, *, eeprom: bool) -> None:
        """Torque off, then the registers this driver relies on (EEPROM only when different)."""
        self._write(s, "torque_enable", 0)
        s.hw_bits = self._read(s, "status")
        if eeprom:
            self._configure_eeprom(s)
        if self.series.has_acceleration:
            j = s.joint
            rpt = s.model.rad_per_tick
            self._write(
                s, "acceleration", rad_s2_to_acceleration(j.max_acceleration_rad_s2 * PROFILE_MARGIN, rpt)
            )
            self._write(s, "goal_speed", rad_s_to_goal_speed(j.max_velocity_rad_s * PROFILE_MARGIN, rpt))
            self._write(s, "goal_time", 0)

    def _eeprom_wanted(self, s: SerialServo) -> dict[str, int]:
        want = {"return_delay_time": 0, "min_angle_limit": s.min_tick, "max_angle_limit": s.max_tick}
        if "operating_mode" in self._addr:
            want["operating_mode"] = POSITION_MODE
        if s.joint.homing_offset_ticks is not None:
            want["homing_offset"] = s.joint.homing_offset_ticks
        return want

    def _configure_eeprom(self, s: SerialServo) -> None:
        """Write the EEPROM values that differ, with the Lock register opened around them, and
        check them by reading back (a servo that kept its lock would silently keep the old ones)."""
        want = self._eeprom_wanted(s)
        diff = {n: v for n, v in want.items() if self._read(s, n) != v}
        if not diff:
            return
        self._write(s, "lock", 0)
        try:
            for name, value in diff.items():
                self._write(s, name, value)
                self.stats["eeprom_writes"] += 1
        finally:
            self._write(s, "lock", 1)
        # read twice before calling it refused: a late reply to an earlier read can stand in once
        bad = {n: v for n, v in diff.items() if self._read(s, n) != v}
        bad = {n: (got, v) for n, v in bad.items() if (got := self._read(s, n)) != v}
        if bad:
            name, (got, value) = next(iter(bad.items()))
            raise BusError(
                f"joint {s.name!r} id {s.id}: EEPROM {name} reads {got} after writing {value} "
                "(the lock was not released?)",
                joint=s.name,
                servo_id=s.id,
            )

    def _enable(self, s: SerialServo) -> float:
        """Goal = present position, then torque on; returns the present position (rad)."""
        ticks = self._read(s, "present_position")
        goal = min(max(ticks, s.min_tick), s.max_tick)
        self._write(s, "goal_position", goal)
        s.last_goal_ticks = goal
        self._write(s, "torque_enable", 1)
        return s.model.ticks_to_rad(ticks)

    # ----------------------------------------------------------------- contract
    def _decode_present(self, s: SerialServo, data: list[int]) -> float:
        raw = SCS_MAKEWORD(data[0], data[1])  # in the SDK's current byte order
        return s.model.ticks_to_rad(decode_sign_magnitude(raw, self._sign.get("present_position")))

    def _read_present(self, s: SerialServo) -> float:
        return s.model.ticks_to_rad(self._read(s, "present_position"))

    def _reply_error(self, s: SerialServo, error: int) -> None:
        self._note_error(s, error)

    def write_positions(self, positions: dict[str, float]) -> None:
        """One sync write of goal positions, each clipped to the servo's tick range and encoded with the
        model's sign bit; only ``ok`` servos are written (a silent or faulted one restarts from its own
        position once it is back, in ``poll``). Nothing is sent while the port is down; an I/O error is a
        lost link (reported, retried in ``poll``), never raised."""
        with self._lock:
            if not self._connected:
                return
            gsw = GroupSyncWrite(self._port, self._ph, self._addr["goal_position"], 2)
            sign = self._sign.get("goal_position")
            for name, rad in positions.items():
                s = self._servos[name]
                if s.state != ServoState.OK:
                    # error: torque is unloaded there. silent: with no watchdog to stop it, a servo
                    # that hears goals we cannot see it take would jump to the current one the
                    # moment it is back. Either way it restarts from its own position (``poll``).
                    continue
                ticks = min(max(s.model.rad_to_ticks(rad), s.min_tick), s.max_tick)
                s.last_goal_ticks = ticks
                raw = encode_sign_magnitude(ticks, sign)
                gsw.addParam(s.id, [SCS_LOBYTE(raw), SCS_HIBYTE(raw)])
            try:
                gsw.txPacket()
                self.stats["sync_writes"] += 1
            except IO_ERRORS as e:
                self._io_lost(e)

    def _torque_off_broadcast(self) -> None:
        self._ph.write1ByteTxOnly(self._port, BROADCAST_ID, self._addr["torque_enable"], 0)

    def _torque_off_confirm(self, s: SerialServo) -> bool:
        r = SdkResult.of_write(self._ph.write1ByteTxRx(self._port, s.id, self._addr["torque_enable"], 0))
        return r.comm == COMM_SUCCESS  # its error bits do not matter here: torque is off

    def _probe(self, s: SerialServo, now_s: float) -> bool:
        s.next_probe_s = now_s + self.probe_interval_s
        was = s.state
        if was == ServoState.SILENT and self._ping(s, 1) is None:
            return False
        try:
            bits = self._read(s, "status", tries=1)
            if bits:
                s.hw_bits = bits
                if was != ServoState.ERROR:
                    self._note_error(s, bits)
                return False
            s.state = ServoState.OK  # before the writes below: their replies must not re-flag it
            self._configure(s, eeprom=False)
            if self._torque_wanted:
                self._enable(s)
        except BusError:
            s.state = was
            return False
        s.hw_bits = 0
        self.log.recovered("recovered", s.name, f"joint {s.name!r} id {s.id} answers again (was {was})")
        return True

    def _error_text(self, s: SerialServo) -> str:
        return ",".join(status_names(s.hw_bits) or ["status"])

    def register(self, joint: str, name: str) -> int:
        """Read one control-table register of one joint's servo (diagnostics, tests)."""
        with self._lock:
            return self._read(self._servos[joint], name)


def scan(
    port: str,
    baud: int = 1_000_000,
    *,
    ids: Sequence[int] = range(0, 253),
    series: str = "sts",
    latency_timer_ms: float = 16.0,
) -> list[ScanResult]:
    """Ping each id on a Feetech port; return each servo's id, model, firmware, position and status.

    scservo_sdk has no broadcast ping, so every id costs one status timeout when nothing answers
    (~35 ms with the FTDI default latency timer, ~4 ms at 1 ms): narrow ``ids`` to scan faster.
    Nothing moves: torque is not touched.
    """
    table = SERIES[series]
    ph = PacketHandler(table.protocol_end)
    p = open_port(FeetechPort(port, latency_timer_ms), baud)
    regs = table.by_name
    out = []
    try:
        for sid in ids:
            number, result, _ = ph.ping(p, sid)
            if result != COMM_SUCCESS:
                continue
            model = next((m for m in FEETECH_MODELS.values() if m.model_number == number), None)
            major, r1, _ = ph.read1ByteTxRx(p, sid, regs["firmware_major"].address)
            minor, r2, _ = ph.read1ByteTxRx(p, sid, regs["firmware_minor"].address)
            ticks, r3, _ = ph.read2ByteTxRx(p, sid, regs["present_position"].address)
            bits, r4, _ = ph.read1ByteTxRx(p, sid, regs["status"].address)
            pos = None
            if r3 == COMM_SUCCESS:
                ticks = decode_sign_magnitude(ticks, table.sign_bits.get("present_position"))
                pos = (model or FeetechModel("generic", number, series)).ticks_to_rad(ticks)
            out.append(
                ScanResult(
                    sid,
                    int(number),
                    model.name if model else None,
                    f"{major}.{minor}" if r1 == r2 == COMM_SUCCESS else "?",
                    pos,
                    status_names(bits) if r4 == COMM_SUCCESS else [],
                )
            )
        return out
    finally:
        close_port(p)


def scan_spec(spec, options) -> tuple[list[ScanResult], str]:
    """``speechact bus scan --bus feetech:PORT[@BAUD]`` (the bus-kind registry's entry)."""
    baud = spec.baud or 1_000_000
    found = scan(
        spec.port,
        baud,
        ids=options.ids or range(0, 253),
        series=options.series or "sts",
        latency_timer_ms=options.latency_ms,
    )
    return found, f"{spec.port} at {baud} baud"
