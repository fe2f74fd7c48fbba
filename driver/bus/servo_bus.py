"""``ServoBus``: the lifecycle that every servo bus shares, whatever its protocol.

A servo bus is a link (a serial port, a CAN interface) to a set of servos, one record per joint
(``ServoRecord``, its state a ``ServoState``). This base owns what does not depend on the wire:

- ``open()``: connect, then the driver's handshake (every servo answers, is the model the
  description says, is configured); any failure turns torque off on every servo (some may have
  been enabled already), closes the link again and raises;
- losing the link (``_lost``: reported once as ``BusDisconnected``), reconnecting it in
  ``poll`` every ``reconnect_interval_s`` (``ReconnectTimer``), bringing each servo back, and
  giving up after ``reconnect_timeout_s`` (``poll`` raises ``BusDisconnected``);
- ``poll`` while connected: probe the servos that are not ``ok`` when their probe is due
  (at most one per ``probe_spacing_s`` where a probe that times out is expensive);
- ``health()``, ``link_state()``, ``connected``;
- torque off (``set_torque(False)``): to every servo, whatever its state, within
  ``torque_off_timeout_s`` (plus at most one reply timeout), reopening a lost link once without
  waiting; joints that never confirmed are left in ``torque_off_unconfirmed``;
- ``close()``: torque off first whenever the last word to the servos was not a torque-off (so a
  bus closed by any path leaves its servos limp, not only the controller's ``finally``), then
  the link is closed. Idempotent.

A driver implements only its protocol hooks:

- ``_connect()`` (raise ``BusDisconnected``) / ``_disconnect()`` (quietly): the link;
- ``_handshake()``: after ``_connect`` in ``open``;
- ``_restore(servo, now_s) -> bool``: after a reconnect, bring one servo back (True = it is);
- ``_probe(servo, now_s) -> bool``: a servo that is not ``ok``; True = restart it from where
  it is (the controller resyncs it);
- ``_torque_on()``, ``_torque_off(servos) -> unconfirmed servos`` (and optionally
  ``_torque_off_prepare()``);
- ``read_positions`` / ``write_positions`` (the contract), ``_error_text(servo)`` for
  ``health``, and the names ``link_name``, ``link_word``, ``lost_phrase``, ``io_lost_word``,
  ``io_errors``.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

from speechact.driver.bus.base import Bus, BusDisconnected, BusError, ReconnectTimer
from speechact.retarget_robot.description import BusConfig, JointConfig

# The default for the last word to the servos: the shutdown path must end, even with servos that
# stopped answering (each costs one reply timeout per round) or a port that hangs.
TORQUE_OFF_TIMEOUT_S = 2.0


class ServoState(StrEnum):
    """What the bus knows about one servo. A ``StrEnum``: ``health()`` reports its value."""

    OK = "ok"  # answers and follows its goals
    SILENT = "silent"  # stopped answering: left out of the rounds, probed
    ERROR = "error"  # reports a fault (hardware bits, a motor error state): its torque is off
    REBOOTING = "rebooting"  # a reboot was sent (Dynamixel); probed again once it has settled


@dataclass(kw_only=True)
class ServoRecord:
    """One servo of a bus: its joint, model, state and when it is next probed."""

    joint: JointConfig
    model: object
    state: ServoState = ServoState.OK
    next_probe_s: float = 0.0

    @property
    def id(self) -> int:
        """The servo's bus id (the joint's ``id``)."""
        return self.joint.id

    @property
    def name(self) -> str:
        """The joint's name."""
        return self.joint.name


class ServoBus(Bus):
    """The shared lifecycle of a servo bus (see the module docstring). The options every driver
    takes (``**lifecycle`` in theirs): ``probe_interval_s``, ``reconnect_interval_s``,
    ``reconnect_timeout_s``, ``torque_off_timeout_s`` and ``clock``."""

    link_word = "link"  # the status line: "<link_word> lost 1.2s, reconnecting (try 3)"
    lost_phrase = "link gone"  # the give-up: "<link_name>: <lost_phrase> for 5.0 s; giving up"
    io_lost_word = "link lost"  # an I/O error: "<link_name>: <io_lost_word> (OSError: ...)"
    io_errors: tuple[type[BaseException], ...] = (OSError,)
    probe_spacing_s = 0.0  # > 0: at most one probe this often (a probe that times out is costly)
    default_probe_interval_s = 0.5  # a servo that is not ok is probed this often

    def __init__(
        self,
        cfg: BusConfig,
        *,
        probe_interval_s: float | None = None,
        reconnect_interval_s: float = 0.25,
        reconnect_timeout_s: float = 5.0,
        torque_off_timeout_s: float = TORQUE_OFF_TIMEOUT_S,
        clock=time.monotonic,
    ) -> None:
        super().__init__()
        if cfg.kind != self.kind:
            raise ValueError(f"bus {cfg.name!r} is {cfg.kind}, not {self.kind}")
        if not torque_off_timeout_s > 0:
            raise ValueError(f"torque_off_timeout_s must be > 0 s, got {torque_off_timeout_s}")
        self.cfg = cfg
        self.probe_interval_s = (
            self.default_probe_interval_s if probe_interval_s is None else probe_interval_s
        )
        self.torque_off_timeout_s = float(torque_off_timeout_s)
        self._clock = clock
        self._reconnect = ReconnectTimer(reconnect_interval_s, reconnect_timeout_s, clock)
        self._servos: dict[str, ServoRecord] = {}
        self._lock = threading.RLock()
        self._connected = False
        self._closed = False
        self._opened = False  # open() succeeded at least once
        self._torque_wanted = False
        self._torque_off_current = False  # the last word to the servos was a torque-off
        self._torque_off_deadline_s = math.inf
        self._next_probe_any_s = 0.0

    def _add_servos(self, records: Sequence[ServoRecord]) -> None:
        self._servos = {r.name: r for r in records}
        self.joint_names = tuple(self._servos)
        self.servo_ids = tuple(r.id for r in records)

    @staticmethod
    def _check_model(j: JointConfig, kind: str) -> None:
        """A joint's model must be of this bus's family: an error, not an assert (real input)."""
        if getattr(j.model, "kind", None) != kind:
            raise ValueError(f"joint {j.name!r}: {getattr(j.model, 'name', j.model)} is not a {kind} model")

    # ----------------------------------------------------------------- protocol hooks
    @property
    def link_name(self) -> str:
        """The link's name for messages (a port, a CAN channel); each protocol defines it."""
        raise NotImplementedError

    def _connect(self) -> None:
        raise NotImplementedError

    def _disconnect(self) -> None:
        raise NotImplementedError

    def _handshake(self) -> None:
        raise NotImplementedError

    def _restore(self, s: ServoRecord, now_s: float) -> bool:
        raise NotImplementedError

    def _probe(self, s: ServoRecord, now_s: float) -> bool:
        raise NotImplementedError

    def _torque_on(self) -> None:
        raise NotImplementedError

    def _torque_off_prepare(self) -> None:
        """Before the torque-off rounds, while the link may still be up (e.g. zero gains)."""

    def _torque_off(self, servos: list[ServoRecord]) -> list[ServoRecord]:
        raise NotImplementedError

    def _error_text(self, s: ServoRecord) -> str:
        """What ``health`` shows after ``error:`` for a servo in ``ERROR`` ("" = just "error")."""
        return ""

    # ----------------------------------------------------------------- the link
    def _drop(self) -> None:
        self._connected = False
        self._disconnect()

    def _lost(self, why: str) -> None:
        """The link failed: report once, close it, retry in ``poll``."""
        if self._connected:
            self.log.fault(BusDisconnected(f"{self.link_name}: {why}"))
            self._reconnect.lost()
        self._drop()

    def _io_lost(self, e: BaseException) -> None:
        self._lost(f"{self.io_lost_word} ({type(e).__name__}: {e})")

    @property
    def connected(self) -> bool:
        """False while the link is lost and being retried."""
        return self._connected

    def _time_left_s(self) -> float:
        """Until the running torque-off's deadline (inf outside a torque-off)."""
        return self._torque_off_deadline_s - self._clock()

    # ----------------------------------------------------------------- lifecycle
    def open(self) -> None:
        """Connect, then the driver's handshake; on any failure the link is closed and it raises
        (``BusTimeout`` naming the servos that did not answer, ``ServoError``, ``BusError``)."""
        with self._lock:
            self._closed = False
            self._connect()
            self._reconnect.back()
            self._torque_wanted = False
            try:
                self._handshake()
            except BaseException:
                self._abandon_open()
                raise
            self._opened = True
            self._torque_off_current = False

    def _abandon_open(self) -> None:
        """A failed handshake may have left some servos enabled (MIT motors entered, servos
        configured): torque off to every one, bounded like any torque-off, then drop the link."""
        try:
            if self._connected:
                self.set_torque(False)
        except Exception:  # noqa: BLE001 - the handshake's own error is the one to raise
            pass
        finally:
            self._drop()

    def close(self) -> None:
        """Torque off (within ``torque_off_timeout_s``) unless the last word to the servos was a
        torque-off already, then close the link. Safe to repeat; never raises a bus error."""
        with self._lock:
            try:
                if self._opened and not self._closed and not self._torque_off_current:
                    self.set_torque(False)
            finally:
                self._closed = True
                self._drop()

    def set_torque(self, enabled: bool) -> None:
        """On: each healthy servo holds its present position. Off: to every servo whatever its
        state, bounded by ``torque_off_timeout_s``; who never confirmed is left in
        ``torque_off_unconfirmed`` (every joint when the link is gone)."""
        with self._lock:
            self._torque_wanted = bool(enabled)
            if enabled:
                self._torque_off_current = False
                if self._connected:
                    try:
                        self._torque_on()
                    except self.io_errors as e:
                        self._io_lost(e)
                return
            self._torque_off_deadline_s = self._clock() + self.torque_off_timeout_s
            try:
                self.torque_off_unconfirmed = tuple(s.name for s in self._torque_off_everywhere())
            finally:
                self._torque_off_deadline_s = math.inf
            self._torque_off_current = True

    def _torque_off_everywhere(self) -> list[ServoRecord]:
        servos = list(self._servos.values())
        if self._connected:
            try:
                self._torque_off_prepare()
            except self.io_errors as e:
                self._io_lost(e)
        if not self._reopen_for_torque_off():
            return servos
        try:
            return self._torque_off(servos)
        except self.io_errors as e:
            self._io_lost(e)  # the link failed midway: nobody's confirmation can be trusted
            return servos

    def _reopen_for_torque_off(self) -> bool:
        """Before the last torque-off: one attempt, no waiting, to reopen a link that was lost
        (a replugged adapter; a CAN bus that went quiet still carries frames to motors that
        cannot answer). True if the link is there. Resets ``torque_off_sent``."""
        self.torque_off_sent = False
        if not self._connected and not self._closed:
            try:
                self._connect()
            except BusDisconnected:
                pass
        return self._connected

    # ----------------------------------------------------------------- maintenance
    def poll(self, now_s: float) -> list[str]:
        """Reconnect a lost link, or probe the servos that are not ``ok`` (never blocks long).
        Returns the joints that came back, for the controller to restart from their present
        positions. Raises ``BusDisconnected`` once the link has been gone too long."""
        with self._lock:
            if self._closed:
                return []
            if not self._connected:
                return self._try_reconnect(now_s)
            try:
                return self._maintain(now_s)
            except self.io_errors as e:
                self._io_lost(e)
                return []

    def _maintain(self, now_s: float) -> list[str]:
        """Probe the servos whose probe is due, longest waiting first (one per
        ``probe_spacing_s`` when that is set)."""
        if now_s < self._next_probe_any_s:
            return []
        due = [s for s in self._servos.values() if s.state != ServoState.OK and now_s >= s.next_probe_s]
        if not due:
            return []
        due.sort(key=lambda s: s.next_probe_s)
        if self.probe_spacing_s > 0:
            due = due[:1]  # the longest waiting; the others at later polls
            self._next_probe_any_s = now_s + self.probe_spacing_s
        return [s.name for s in due if self._probe(s, now_s)]

    def _try_reconnect(self, now_s: float) -> list[str]:
        r = self._reconnect
        if not r.due(now_s, f"{self.link_name}: {self.lost_phrase}"):
            return []
        self.log.info(
            "reconnect_attempt",
            None,
            f"{self.link_name}: reconnecting (attempt {r.attempts}, gone {r.gone_s(now_s):.1f} s "
            f"of {r.timeout_s:.1f} s allowed)",
        )
        try:
            self._connect()
        except BusDisconnected:
            return []
        back = []
        try:
            for s in self._servos.values():
                try:
                    if self._restore(s, now_s):
                        back.append(s.name)
                except BusError as e:
                    self.log.fault(e)
        except self.io_errors as e:
            self._io_lost(e)
            return []
        if not back:
            self._drop()
            return []
        self._after_reconnect()
        r.back()
        self.log.recovered("reconnect", None, f"{self.link_name}: reconnected; {len(back)} servos back")
        return back

    def _after_reconnect(self) -> None:
        """After a reconnect brought servos back (a driver's own link state)."""

    # ----------------------------------------------------------------- state
    def link_state(self, now_s: float) -> str | None:
        """None while the link works or after ``close``; otherwise how long it has been gone and the
        reconnect attempt, for the status line."""
        if self._connected or self._closed:
            return None
        r = self._reconnect
        return f"{self.link_word} lost {r.gone_s(now_s):.1f}s, reconnecting (try {r.attempts})"

    def health(self) -> dict[str, str]:
        """{joint: "ok" | "silent" | "rebooting" | "error[:names]"}; "closed" / "disconnected"
        for every joint while the link is down."""
        with self._lock:
            if not self._connected:
                return {n: "closed" if self._closed else "disconnected" for n in self._servos}
            out = {}
            for s in self._servos.values():
                text = self._error_text(s) if s.state == ServoState.ERROR else ""
                out[s.name] = f"error:{text}" if text else s.state.value
            return out
