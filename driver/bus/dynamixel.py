"""``DynamixelBus``: Dynamixel X-series servos over Protocol 2.0, on the real ``dynamixel_sdk``.

- Goal positions go out as one GroupSyncWrite of Goal Position (116); present positions come
  back from one Sync Read of Present Position (132). The sync read is sent with dynamixel-sdk's
  ``GroupSyncRead.txPacket`` and each status packet read with ``readRx``, so that the error
  byte of every servo is seen (the hardware-alert bit 0x80 triggers a read of Hardware Error
  Status (70) and a ``ServoError`` with its bits).
- ``open()`` pings every servo (bounded retries), checks its model number, disables torque and
  configures it: Return Delay Time (9) = 0, position control mode, Min/Max Position Limit from
  the joint limits (a hardware backstop; EEPROM is written only when the value differs), Profile
  Velocity/Acceleration from the joint's limits (another backstop), and the Bus Watchdog (98),
  so the servos stop by themselves if this process dies.
- One lock around the port: the control thread and anyone else (status, scan) never interleave.
- A servo that stops answering is reported (``BusTimeout``), dropped from the sync read so it
  does not cost a timeout every tick, and probed every ``probe_interval_s``; a servo with a
  hardware error is rebooted (after a shutdown only a reboot re-enables torque) and re-enabled
  once its error has cleared. The others keep moving meanwhile.
- The port vanishing (USB unplugged) is detected from the I/O error, reported as
  ``BusDisconnected``, and retried every ``reconnect_interval_s``; on success every servo is
  reconfigured (a tripped Bus Watchdog is cleared) and reported as recovered, so the controller
  resumes from their present positions. After ``reconnect_timeout_s`` without the port,
  ``poll`` raises ``BusDisconnected`` and the controller stops cleanly.
- A tripped Bus Watchdog (the host went quiet past its period: a stalled interpreter) makes the
  servos refuse every goal, which a sync write cannot see. After a quiet stretch of half the
  period, and for joints the controller reports not following (``suspect``), ``poll`` reads the
  register, reports a trip as a ``bus_watchdog`` fault, clears it and restarts those joints from
  where they stopped.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

from dynamixel_sdk import (
    BROADCAST_ID,
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from speechact.driver.bus.base import (
    BusError,
    BusTimeout,
    CorruptReply,
    ServoError,
)
from speechact.driver.bus.serial_bus import SdkResult, SerialServo, SerialServoBus
from speechact.driver.bus.serial_port import IO_ERRORS, LatencyTimer, close_port, open_port
from speechact.driver.bus.servo_bus import ServoState
from speechact.protocols.dynamixel import (
    BUS_WATCHDOG_UNIT_MS,
    BY_NAME,
    STATUS_ALERT,
    STATUS_ERRORS,
    hardware_error_names,
    rad_s2_to_profile_acceleration,
    rad_s_to_profile_velocity,
)
from speechact.retarget_robot.actuators import DYNAMIXEL_MODELS, DynamixelModel
from speechact.retarget_robot.description import BusConfig, JointConfig

ADDR = {name: r.address for name, r in BY_NAME.items()}
POSITION_MODE = 3
PROFILE_MARGIN = 1.25  # the servo's own profile is a backstop above the filter's limits
REBOOT_SETTLE_S = 0.1
# Read the Bus Watchdog after the wire was quiet this fraction of its period: a host stall that
# long may have tripped it (the host's and the servos' clocks differ; a check costs one read each).
WATCHDOG_CHECK_FRACTION = 0.5


class LatencyPort(LatencyTimer, PortHandler):
    """dynamixel-sdk's ``PortHandler`` with the adapter's latency timer as a parameter
    (``serial_port.LatencyTimer``): a missing servo costs milliseconds, not ~35 ms."""


@dataclass(kw_only=True)
class _Servo(SerialServo):
    reboot_at_s: float = 0.0  # when the last reboot was sent (state REBOOTING)


@dataclass(frozen=True)
class ScanResult:
    """One servo found by ``scan``."""

    servo_id: int
    model_number: int
    model: str | None
    firmware: int
    position_rad: float | None
    hardware_error: list[str]


class DynamixelBus(SerialServoBus):
    """The joints of one Dynamixel bus. ``port``/``baud`` override the description's; the other
    options are ``SerialServoBus``'s (latency timer, retries, probe and reconnect timing)."""

    kind = "dynamixel"
    models = DYNAMIXEL_MODELS
    port_cls = LatencyPort
    servo_cls = _Servo
    comm_rx_corrupt = COMM_RX_CORRUPT
    sync_read_cls = GroupSyncRead
    present_addr = ADDR["present_position"]
    present_size = 4

    def __init__(self, cfg: BusConfig, joints: Sequence[JointConfig], **options) -> None:
        super().__init__(cfg, joints, **options)
        self._ph = PacketHandler(2.0)
        self._suspects: set[str] = set()
        self.stats["watchdog_trips"] = 0

    def _decode_present(self, s: _Servo, data: list[int]) -> float:
        return s.model.ticks_to_rad(int.from_bytes(bytes(data[:4]), "little", signed=True))

    def _read_present(self, s: _Servo) -> float:
        return s.model.ticks_to_rad(
            self._read(s, ADDR["present_position"], 4, "read present position", signed=True)
        )

    def _reply_error(self, s: _Servo, error: int) -> None:
        if error & STATUS_ALERT:
            self._note_alert(s)

    def _startup_fault(self, s: _Servo) -> ServoError:
        names = hardware_error_names(s.hw_bits)
        return ServoError(
            f"joint {s.name!r} id {s.id}: hardware error {names} persists after a reboot",
            bits=s.hw_bits,
            names=names,
            joint=s.name,
            servo_id=s.id,
        )

    # ----------------------------------------------------------------- low level
    def _status_error(self, s: _Servo, error: int, what: str) -> None:
        if error & STATUS_ALERT:
            self._note_alert(s)
        code = error & 0x7F
        if code:
            raise BusError(
                f"joint {s.name!r} id {s.id}: {what} refused ({STATUS_ERRORS.get(code, code)})",
                joint=s.name,
                servo_id=s.id,
            )

    def _write1(self, s: _Servo, addr: int, value: int, what: str) -> None:
        self._txrx(s, what, self._ph.write1ByteTxRx, addr, value & 0xFF, reads=False)

    def _write4(self, s: _Servo, addr: int, value: int, what: str) -> None:
        self._txrx(s, what, self._ph.write4ByteTxRx, addr, value & 0xFFFFFFFF, reads=False)

    def _read(
        self, s: _Servo, addr: int, size: int, what: str, *, signed: bool = False, tries: int | None = None
    ) -> int:
        fn = {1: self._ph.read1ByteTxRx, 2: self._ph.read2ByteTxRx, 4: self._ph.read4ByteTxRx}[size]
        v = self._txrx(s, what, fn, addr, reads=True, tries=tries)
        if signed and v >= 1 << (8 * size - 1):
            v -= 1 << (8 * size)
        return int(v)

    def _note_alert(self, s: _Servo) -> None:
        """A status packet carried the hardware-alert bit: read and report the error bits once."""
        if s.state in (ServoState.ERROR, ServoState.REBOOTING):
            return
        s.state = ServoState.ERROR  # first: the read below carries the alert bit too
        s.next_probe_s = self._clock() + self.probe_interval_s
        try:
            bits = self._read(s, ADDR["hardware_error_status"], 1, "read hardware error status", tries=1)
        except BusError:
            bits = 0
        s.hw_bits = bits or s.hw_bits or STATUS_ALERT
        names = hardware_error_names(bits) if bits else ["alert"]
        self.log.fault(
            ServoError(
                f"joint {s.name!r} id {s.id}: hardware error {names} (status {bits:#04x}); torque is off",
                bits=bits,
                names=names,
                joint=s.name,
                servo_id=s.id,
            )
        )

    def _configure(self, s: _Servo, *, eeprom: bool) -> None:
        """Torque off, then the registers this driver relies on (EEPROM only when different)."""
        self._write1(s, ADDR["torque_enable"], 0, "torque off")
        bits = self._read(s, ADDR["hardware_error_status"], 1, "read hardware error status")
        if bits:
            self._txrx(s, "reboot", self._ph.reboot, reads=False)
            deadline = self._clock() + 1.0
            while self._ping(s, 1) is None and self._clock() < deadline:
                time.sleep(0.01)
            bits = self._read(s, ADDR["hardware_error_status"], 1, "read hardware error status")
        s.hw_bits = bits
        if eeprom:
            want = {
                "return_delay_time": (1, 0),
                "operating_mode": (1, POSITION_MODE),
                "min_position_limit": (4, s.min_tick),
                "max_position_limit": (4, s.max_tick),
            }
            for name, (size, value) in want.items():
                if self._read(s, ADDR[name], size, f"read {name}") != value:
                    fn = self._write1 if size == 1 else self._write4
                    fn(s, ADDR[name], value, f"write {name}")
        j = s.joint
        self._write4(
            s,
            ADDR["profile_acceleration"],
            rad_s2_to_profile_acceleration(j.max_acceleration_rad_s2 * PROFILE_MARGIN),
            "write profile acceleration",
        )
        self._write4(
            s,
            ADDR["profile_velocity"],
            rad_s_to_profile_velocity(j.max_velocity_rad_s * PROFILE_MARGIN),
            "write profile velocity",
        )
        self._write1(s, ADDR["bus_watchdog"], 0, "clear bus watchdog")
        if self.cfg.bus_watchdog_ms:
            self._write1(
                s, ADDR["bus_watchdog"], self.cfg.bus_watchdog_ms // BUS_WATCHDOG_UNIT_MS, "set bus watchdog"
            )

    def _enable(self, s: _Servo) -> float:
        """Goal = present position, then torque on; returns the present position (rad)."""
        ticks = self._read(s, ADDR["present_position"], 4, "read present position", signed=True)
        goal = min(max(ticks, s.min_tick), s.max_tick)
        self._write4(s, ADDR["goal_position"], goal, "write goal position")
        s.last_goal_ticks = goal
        self._write1(s, ADDR["torque_enable"], 1, "torque on")
        return s.model.ticks_to_rad(ticks)

    # ----------------------------------------------------------------- contract
    def write_positions(self, positions: dict[str, float]) -> None:
        """One sync write of goal positions, each clipped to the servo's tick range; servos in ``error`` or
        ``rebooting`` are skipped (their torque is off). Nothing is sent while the port is down; an I/O
        error is a lost link (reported, retried in ``poll``), never raised."""
        with self._lock:
            if not self._connected:
                return
            gsw = GroupSyncWrite(self._port, self._ph, ADDR["goal_position"], 4)
            for name, rad in positions.items():
                s = self._servos[name]
                if s.state in (ServoState.ERROR, ServoState.REBOOTING):
                    continue  # torque is off there: a goal now would be a jump when it comes back
                ticks = min(max(s.model.rad_to_ticks(rad), s.min_tick), s.max_tick)
                s.last_goal_ticks = ticks
                gsw.addParam(s.id, list((ticks & 0xFFFFFFFF).to_bytes(4, "little")))
            try:
                gsw.txPacket()
                self._note_tx()
                self.stats["sync_writes"] += 1
            except IO_ERRORS as e:
                self._io_lost(e)

    # ----------------------------------------------------------------- the Bus Watchdog
    def suspect(self, joints: list[str]) -> None:
        """Read these joints' Bus Watchdog at the next ``poll`` (see ``poll``). Any thread."""
        with self._lock:
            self._suspects.update(joints)

    def poll(self, now_s: float) -> list[str]:
        """The shared maintenance (``SerialServoBus.poll``), then the Bus Watchdog: after the
        wire was quiet for ``WATCHDOG_CHECK_FRACTION`` of its period (a stalled host: a long
        garbage collection, a slow sink), or for joints the controller saw not following, read
        the servos' Bus Watchdog (98); a tripped one (-1) refuses every goal, silently in a sync
        write: report it, clear it (0, then the period again) and restart those joints from
        where they stopped."""
        back = super().poll(now_s)
        with self._lock:
            if not self._connected or not self._torque_wanted or not self.cfg.bus_watchdog_ms:
                self._suspects.clear()
                return back
            quiet = self._quiet_s()
            stalled = quiet > WATCHDOG_CHECK_FRACTION * self.cfg.bus_watchdog_ms / 1000.0
            check = [
                s
                for s in self._servos.values()
                if s.state == ServoState.OK and (stalled or s.name in self._suspects)
            ]
            self._suspects.clear()
            if not check:
                return back
            try:
                tripped = self._tripped_watchdogs(check)
            except IO_ERRORS as e:
                self._io_lost(e)
                return back
            if tripped:
                names = [s.name for s in tripped]
                self.stats["watchdog_trips"] += 1
                self.log.note(
                    "bus_watchdog",
                    None,
                    f"{self.port_name}: Bus Watchdog tripped on {len(tripped)} of {len(self._servos)} "
                    f"servos ({', '.join(names)}; the wire was quiet up to {1e3 * quiet:.0f} ms, the "
                    f"watchdog is {self.cfg.bus_watchdog_ms} ms): they refused every goal; cleared, "
                    "restarting them from where they stopped",
                )
                back = back + [n for n in names if n not in back]
            return back

    def _tripped_watchdogs(self, servos: list[_Servo]) -> list[_Servo]:
        """Read each servo's Bus Watchdog; clear and re-arm the tripped ones, which are returned."""
        out = []
        value = self.cfg.bus_watchdog_ms // BUS_WATCHDOG_UNIT_MS
        for s in servos:
            try:
                if self._read(s, ADDR["bus_watchdog"], 1, "read bus watchdog", signed=True, tries=1) >= 0:
                    continue
                self._write1(s, ADDR["bus_watchdog"], 0, "clear bus watchdog")
                self._write1(s, ADDR["bus_watchdog"], value, "set bus watchdog")
            except (BusTimeout, CorruptReply):
                continue  # a servo that stopped answering: the sync read marks it silent
            except BusError as e:
                self.log.fault(e)
                continue
            out.append(s)
        return out

    def _torque_off_broadcast(self) -> None:
        self._ph.write1ByteTxOnly(self._port, BROADCAST_ID, ADDR["torque_enable"], 0)

    def _torque_off_confirm(self, s: _Servo) -> bool:
        """A status packet without an error number confirms (a servo in a hardware-error
        state has torque off already; it confirms like the others)."""
        r = SdkResult.of_write(self._ph.write1ByteTxRx(self._port, s.id, ADDR["torque_enable"], 0))
        return r.comm == COMM_SUCCESS and not r.error & 0x7F

    def _probe(self, s: _Servo, now_s: float) -> bool:
        s.next_probe_s = now_s + self.probe_interval_s
        if s.state == ServoState.ERROR:
            try:
                self._txrx(s, "reboot", self._ph.reboot, reads=False, tries=1)
                s.state = ServoState.REBOOTING
                s.reboot_at_s = now_s
                s.next_probe_s = now_s + REBOOT_SETTLE_S
            except BusError:
                pass
            return False
        if self._ping(s, 1) is None:
            return False
        try:
            bits = self._read(s, ADDR["hardware_error_status"], 1, "read hardware error status", tries=1)
            if bits:
                s.state, s.hw_bits = ServoState.ERROR, bits  # still faulted: reboot again at the next probe
                return False
            was = s.state
            if was == ServoState.SILENT and self._still_tracking(s):
                resync = False  # it heard every goal while we could not hear it: carry on
            else:
                self._configure(s, eeprom=False)
                if self._torque_wanted:
                    self._enable(s)
                resync = True
        except BusError:
            return False
        s.state, s.hw_bits = ServoState.OK, 0
        self.log.recovered("recovered", s.name, f"joint {s.name!r} id {s.id} answers again (was {was})")
        return resync

    def _still_tracking(self, s: _Servo) -> bool:
        """Torque on, Bus Watchdog not tripped, and its goal is the last one sent."""
        if not self._torque_wanted or s.last_goal_ticks is None:
            return False
        if self._read(s, ADDR["torque_enable"], 1, "read torque enable", tries=1) != 1:
            return False
        if self._read(s, ADDR["bus_watchdog"], 1, "read bus watchdog", signed=True, tries=1) < 0:
            return False
        goal = self._read(s, ADDR["goal_position"], 4, "read goal position", signed=True, tries=1)
        return abs(goal - s.last_goal_ticks) <= 2

    def _error_text(self, s: _Servo) -> str:
        return ",".join(hardware_error_names(s.hw_bits) or ["alert"])

    def register(self, joint: str, name: str) -> int:
        """Read one control-table register of one joint's servo (diagnostics, tests)."""
        r = BY_NAME[name]
        with self._lock:
            return self._read(self._servos[joint], r.address, r.size, f"read {name}", signed=r.signed)


def scan(port: str, baud: int = 1_000_000, *, latency_timer_ms: float = 16.0) -> list[ScanResult]:
    """Broadcast-ping a Dynamixel port; return each servo's id, model and present position."""
    ph = PacketHandler(2.0)
    p = open_port(LatencyPort(port, latency_timer_ms), baud)
    try:
        found, result = ph.broadcastPing(p)
        if result not in (COMM_SUCCESS, COMM_RX_TIMEOUT):
            found = found or {}
        out = []
        for sid in sorted(found):
            number, firmware = found[sid]
            model = next((m for m in DYNAMIXEL_MODELS.values() if m.model_number == number), None)
            ticks, res, _ = ph.read4ByteTxRx(p, sid, ADDR["present_position"])
            hw, res2, _ = ph.read1ByteTxRx(p, sid, ADDR["hardware_error_status"])
            pos = None
            if res == COMM_SUCCESS:
                if ticks >= 1 << 31:
                    ticks -= 1 << 32
                pos = (model or DynamixelModel("generic", number)).ticks_to_rad(ticks)
            out.append(
                ScanResult(
                    sid,
                    number,
                    model.name if model else None,
                    firmware,
                    pos,
                    hardware_error_names(hw) if res2 == COMM_SUCCESS else [],
                )
            )
        return out
    finally:
        close_port(p)


def scan_spec(spec, options) -> tuple[list[ScanResult], str]:
    """``speechact bus scan --bus dynamixel:PORT[@BAUD]`` (the bus-kind registry's entry)."""
    baud = spec.baud or 1_000_000
    return scan(spec.port, baud, latency_timer_ms=options.latency_ms), f"{spec.port} at {baud} baud"
