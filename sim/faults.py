"""Fault schedules for the simulated buses: ``--faults SPEC`` of ``speechact mock-bus``.

SPEC is a comma-separated list of ``KIND[:ID][=VALUE][@START[-END]]`` (times in seconds since
the mock started; no ``@`` = from the start; no ``-END`` = until the end):

- ``silent:3@2-4``   servo/motor 3 stops answering from 2 s to 4 s (and ignores instructions)
- ``mute:3@2``       servo/motor 3 still obeys every instruction but sends no reply (a broken
  return line, a transceiver that only receives): the case where shutdown must not wait on reads
- ``overload:5@1-2`` hardware error: overload (Dynamixel bit 5; Damiao state 0xE)
- ``overheat:5@1``   hardware error: overheating (Dynamixel bit 2; Damiao state 0xB)
- ``crc:2@3-3.5``    servo 2's replies arrive with a corrupted CRC (CAN: malformed replies)
- ``late:4=25@1-2``  servo 4's replies arrive 25 ms late
- ``reject:4@1-3``   servo 4 refuses every goal (Dynamixel: data-limit error, Feetech: the goal
  is not taken, CAN: the command is ignored) and holds where it is, while it answers everything
  else: the servo that does not follow, which a sync write (no status packet) cannot reveal
- ``vanish@5-6``     the port vanishes (USB unplugged) and comes back (CAN: the bus goes silent)

Without ``:ID`` a servo fault applies to every servo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from speechact.errors import InputError

FAULT_KINDS = ("silent", "mute", "overload", "overheat", "crc", "late", "reject", "vanish")


@dataclass
class TimedFault:
    """One fault of a schedule: ``kind`` on servo/motor ``target`` (None: all) with ``value`` from
    ``start_s`` until ``end_s`` (seconds since the mock started); ``active`` is whether it is applied
    now."""

    kind: str
    target: int | None
    value: float
    start_s: float
    end_s: float
    active: bool = False

    def wanted(self, t_s: float) -> bool:
        """True when the fault should be on at ``t_s`` (start inclusive, end exclusive)."""
        return self.start_s <= t_s < self.end_s


class FaultSchedule:
    """Timed faults; ``changes(t)`` yields (kind, target, value, active) when a fault turns on/off."""

    def __init__(self, faults: list[TimedFault] | None = None) -> None:
        self.faults = list(faults or [])

    @classmethod
    def parse(cls, spec: str | None) -> FaultSchedule:
        """The schedule of a ``--faults`` SPEC (module docstring); empty for None or ''. ``InputError``
        naming the item and the SPEC when an item is malformed."""
        if not spec:
            return cls()
        out = []
        for item in spec.split(","):
            item = item.strip()
            if item:
                out.append(_parse_item(item, spec))
        return cls(out)

    def changes(self, t_s: float):
        """Yield (kind, target, value, active) for each fault that turns on or off at ``t_s`` since the
        last call, and record its new state."""
        for f in self.faults:
            want = f.wanted(t_s)
            if want != f.active:
                f.active = want
                yield f.kind, f.target, f.value, want

    def __bool__(self) -> bool:
        return bool(self.faults)


def _parse_item(item: str, spec: str) -> TimedFault:
    where = f"--faults {spec!r}: item {item!r}"
    head, _, when = item.partition("@")
    head, _, value_s = head.partition("=")
    kind, _, target_s = head.partition(":")
    kind = kind.strip().lower()
    if kind not in FAULT_KINDS:
        raise InputError(f"{where}: unknown fault {kind!r}; known: {', '.join(FAULT_KINDS)}")
    target = None
    if target_s:
        if kind == "vanish":
            raise InputError(f"{where}: 'vanish' takes no id (the whole port vanishes)")
        try:
            target = int(target_s)
        except ValueError:
            raise InputError(f"{where}: id {target_s!r} is not an integer") from None
    value = 0.0
    if kind == "late":
        if not value_s:
            raise InputError(f"{where}: 'late' needs a delay, e.g. late:3=25 (ms)")
        value = _number(value_s, where, "delay")
        if value <= 0:
            raise InputError(f"{where}: delay must be > 0 ms")
    elif value_s:
        raise InputError(f"{where}: only 'late' takes =VALUE")
    start, end = 0.0, math.inf
    if when:
        a, dash, b = when.partition("-")
        start = _number(a, where, "start time")
        if dash:
            end = _number(b, where, "end time")
            if end <= start:
                raise InputError(f"{where}: end time must be after the start time")
    return TimedFault(kind, target, value, start, end)


def _number(text: str, where: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{where}: {what} {text!r} is not a number") from None
    if not math.isfinite(v) or v < 0:
        raise InputError(f"{where}: {what} must be a finite number >= 0, got {text!r}")
    return v
