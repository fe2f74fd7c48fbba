"""The ``Bus`` contract every servo bus meets (real Dynamixel, real CAN, and their mocks).

A bus talks to the servos of one robot bus in *joint* terms: names and radians (the servo's
angle, 0 = centre), never ticks or CAN ids. Calls::

    bus.open()                      # connect, check every servo answers, configure them
    bus.read_positions() -> {joint: rad}   # joints that answered this time
    bus.write_positions({joint: rad})      # goal positions (one sync write / one CAN round)
    bus.set_torque(True | False)    # torque on holds the present position first
    bus.poll(now_s) -> [joint, ...] # maintenance: probe silent servos, reboot faulted ones,
                                    # reconnect a vanished port; returns joints that came back
                                    # away from their last command (to restart from present)
    bus.suspect([joint, ...])       # these do not follow their goals: diagnose at the next poll
    bus.close()

Faults that affect single servos never raise from ``read_positions`` / ``write_positions``:
the other servos keep moving. They are recorded as typed errors (``BusTimeout``,
``ServoError`` with its bits, ``CorruptReply``) in ``take_events()`` and counted in
``fault_counts``; recoveries (a servo answering again, a port reconnected) are events too but
are counted apart, in ``recovery_counts``, so that a fault that healed is still one fault.
Whole-bus failures raise: ``BusDisconnected`` once the port has been gone for longer than the
reconnect budget, ``BusTimeout`` from ``open()`` when a servo is missing.

``set_torque(False)`` is the last word to the servos and never trusts the bus's own idea of
which servos are alive: it addresses every servo (one by one and, where the protocol has one,
by broadcast), repeats, and leaves the joints that never confirmed in
``torque_off_unconfirmed`` (all of them when the port is gone), for the caller to report.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field


class BusError(RuntimeError):
    """Base of all bus errors. ``kind`` names the fault for the stats (``faults`` by kind)."""

    kind = "bus"

    def __init__(self, message: str, *, joint: str | None = None, servo_id: int | None = None) -> None:
        super().__init__(message)
        self.joint = joint
        self.servo_id = servo_id


class BusTimeout(BusError):
    """A servo (or every servo) did not answer in time."""

    kind = "timeout"


class CorruptReply(BusError):
    """A reply arrived damaged (bad CRC, wrong length, unknown id)."""

    kind = "crc"


class ServoError(BusError):
    """A servo reports a hardware error; ``bits`` is its raw error value, ``names`` the decoded bits."""

    kind = "servo_error"

    def __init__(self, message: str, *, bits: int, names: list[str], **kw) -> None:
        super().__init__(message, **kw)
        self.bits = bits
        self.names = names
        if names:
            self.kind = names[0]


class BusDisconnected(BusError):
    """The port or interface is gone (USB unplugged, interface down)."""

    kind = "disconnect"


FAULT, RECOVERY, INFO = "fault", "recovery", "info"


@dataclass
class BusEvent:
    """One thing that happened on a bus: a ``fault`` (``error`` set for typed errors), a
    ``recovery`` (a servo or the port is back) or ``info`` (a reconnect attempt)."""

    kind: str
    joint: str | None
    message: str
    error: BusError | None = None
    level: str = FAULT


@dataclass
class FaultLog:
    """Thread-safe fault counters and a bounded event queue, shared by the bus implementations.

    Every occurrence is counted; a repeating (kind, joint) is queued as an event at most once
    per ``repeat_s`` so a fault that lasts does not flood the log.
    """

    counts: dict[str, int] = field(default_factory=dict)
    recoveries: dict[str, int] = field(default_factory=dict)
    events: list[BusEvent] = field(default_factory=list)
    max_events: int = 1000
    repeat_s: float = 1.0
    _last: dict = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def fault(self, err: BusError) -> None:
        """Count a typed error under its ``kind`` and queue it as a fault event (at most once per
        ``repeat_s`` for the same kind and joint). Any thread."""
        self._add(BusEvent(err.kind, err.joint, str(err), err))

    def note(self, kind: str, joint: str | None, message: str) -> None:
        """A fault without a typed error (e.g. a late reply): counted with the faults."""
        self._add(BusEvent(kind, joint, message))

    def recovered(self, kind: str, joint: str | None, message: str) -> None:
        """Something came back (``recovered``, ``reconnect``): counted apart from the faults."""
        self._add(BusEvent(kind, joint, message, level=RECOVERY))

    def info(self, kind: str, joint: str | None, message: str) -> None:
        """Worth telling the operator (a reconnect attempt), counted nowhere."""
        self._add(BusEvent(kind, joint, message, level=INFO))

    def _add(self, ev: BusEvent) -> None:
        now = time.monotonic()
        with self._lock:
            if ev.level == FAULT:
                self.counts[ev.kind] = self.counts.get(ev.kind, 0) + 1
            elif ev.level == RECOVERY:
                self.recoveries[ev.kind] = self.recoveries.get(ev.kind, 0) + 1
            key = (ev.kind, ev.joint)
            if now - self._last.get(key, -1e9) < self.repeat_s:
                return
            self._last[key] = now
            self.events.append(ev)
            if len(self.events) > self.max_events:
                del self.events[: len(self.events) - self.max_events]

    def take(self) -> list[BusEvent]:
        """The queued events, oldest first, and an empty queue (each event is returned once). Any thread."""
        with self._lock:
            out, self.events = self.events, []
            return out

    def snapshot(self) -> dict[str, int]:
        """A copy of the fault counts, {kind: n}. Any thread."""
        with self._lock:
            return dict(self.counts)

    def recovery_snapshot(self) -> dict[str, int]:
        """A copy of the recovery counts, {kind: n}. Any thread."""
        with self._lock:
            return dict(self.recoveries)


class ReconnectTimer:
    """When a lost link is retried and when to give up, for the buses' ``poll``.

    ``lost()`` when a connected link fails (the outage's start is kept if a reconnect attempt
    fails again); ``due(now_s, what)`` is True at most every ``interval_s`` and raises
    ``BusDisconnected`` once the link has been gone longer than ``timeout_s``; ``back()`` when
    the link works again.
    """

    def __init__(self, interval_s: float, timeout_s: float, clock) -> None:
        self.interval_s = interval_s
        self.timeout_s = timeout_s
        self._clock = clock
        self.since: float | None = None
        self._next_s = 0.0
        self.attempts = 0

    def lost(self) -> None:
        """The link failed: start the outage clock (kept if an outage is already running) and wait
        ``interval_s`` before the next attempt."""
        now = self._clock()
        if self.since is None:
            self.since = now
        self._next_s = now + self.interval_s

    def due(self, now_s: float, what: str) -> bool:
        """True when a reconnect attempt is due at ``now_s`` (then counted in ``attempts`` and the next one
        scheduled ``interval_s`` later). Raises ``BusDisconnected`` (``what`` and the outage's length)
        once the link has been gone longer than ``timeout_s``."""
        if self.since is not None and now_s - self.since > self.timeout_s:
            raise BusDisconnected(f"{what} for {now_s - self.since:.1f} s; giving up")
        if now_s < self._next_s:
            return False
        self._next_s = now_s + self.interval_s
        self.attempts += 1
        return True

    def gone_s(self, now_s: float) -> float:
        """How long the link has been gone (0 while it works)."""
        return 0.0 if self.since is None else now_s - self.since

    def back(self) -> None:
        """The link works again: clear the outage and the attempt count."""
        self.since = None
        self.attempts = 0


class Bus(ABC):
    """One bus of a robot, in joint names and radians. See the module docstring."""

    kind: str = "bus"
    joint_names: tuple[str, ...] = ()

    def __init__(self) -> None:
        self.log = FaultLog()
        self.torque_off_unconfirmed: tuple[str, ...] = ()
        self.torque_off_sent = False  # the last torque-off reached the wire (the port was there)

    @abstractmethod
    def open(self) -> None:
        """Connect, check that every servo answers and is the model described, configure them
        (torque stays off). Raises ``BusDisconnected`` (the port or interface cannot be opened),
        ``BusTimeout`` (servos that did not answer, named), ``ServoError`` (a servo reports a
        hardware error) or ``BusError`` (a wrong model); the link is closed again then."""

    @abstractmethod
    def close(self) -> None:
        """Turn torque off unless the last word to the servos was a torque-off (bounded in time,
        like ``set_torque(False)``), then close the link. Idempotent; does not raise bus errors."""

    @abstractmethod
    def read_positions(self) -> dict[str, float]:
        """{joint: rad} of the servos that answered this time (none while the link is down).
        Single-servo faults are events, not exceptions; a lost link is reported and retried."""

    @abstractmethod
    def write_positions(self, positions: dict[str, float]) -> None:
        """Goal positions (one sync write / one CAN round), each clipped to the servo's tick or
        command range; servos that are not ``ok`` are skipped. Never raises for single-servo
        faults; an I/O error is a lost link (reported, retried in ``poll``)."""

    @abstractmethod
    def set_torque(self, enabled: bool) -> None:
        """On: hold the present positions. Off: sent to every servo whatever its state, repeated;
        joints that did not confirm are left in ``torque_off_unconfirmed``."""

    def poll(self, now_s: float) -> list[str]:
        """Maintenance between ticks; returns joints that recovered (resync them). Raises
        ``BusDisconnected`` once the link has been gone longer than its reconnect budget.
        Default: none."""
        return []

    def suspect(self, joints: list[str]) -> None:
        """The controller saw these joints not follow their goals (``not_following``): look at
        them at the next ``poll`` (a driver that can ask the servo why; default: nothing)."""
        return None

    @abstractmethod
    def health(self) -> dict[str, str]:
        """{joint: "ok" | "silent" | error names} for the status line and the stats."""

    @property
    def connected(self) -> bool:
        """False while the link (port or interface) is lost and being retried; the base bus is always
        connected."""
        return True

    @property
    def fault_counts(self) -> dict[str, int]:
        """{kind: n} of every fault so far (recoveries are not counted here); a copy."""
        return self.log.snapshot()

    @property
    def recovery_counts(self) -> dict[str, int]:
        """{kind: n} of every recovery so far (a servo answering again, a port reconnected); a copy."""
        return self.log.recovery_snapshot()

    def link_state(self, now_s: float) -> str | None:
        """None while the link works; otherwise a short phrase for the status line."""
        return None if self.connected else "link lost"

    def take_events(self) -> list[BusEvent]:
        """The faults, recoveries and info events since the last call, oldest first; each is returned once."""
        return self.log.take()

    def __enter__(self) -> Bus:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
