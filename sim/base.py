"""``SimBank``: the lifecycle every simulated bus shares (the pty servo chains of ``pty_chain``
and the MIT motors of ``mit_motors``), so that each mock holds only its protocol and dynamics.

- ``start()`` opens the link (``_open_link``: a pty, a python-can bus), notes the start time and
  runs ``_run`` in a (non-daemon) thread; ``close()`` stops and joins it (bounded) and closes the
  link (``_close_link``); a context manager too;
- the fault switches: ``set_fault(kind, unit_id, active, value)`` over ``units()`` (the servos or
  motors by id, each with a ``faults`` dict) for the kinds in ``fault_kinds``, and a fault
  schedule (``sim.faults``) applied by ``_apply_schedule`` ("vanish" goes to ``_schedule_vanish``);
- ``counts`` (``_count``), ``elapsed_s()``, ``packets_heard()`` (for ``mock-bus``'s status line).
"""

from __future__ import annotations

import threading
import time

from speechact.sim.faults import FaultSchedule

UNIT_FAULTS = ("silent", "mute", "overload", "overheat", "crc", "late", "reject")
JOIN_TIMEOUT_S = 5.0


class SimBank:
    """Simulated units behind one link, served by a background thread (module docstring)."""

    fault_kinds: tuple[str, ...] = UNIT_FAULTS
    thread_name = "sim-bank"

    def __init__(self, *, schedule: FaultSchedule | None = None, clock=time.monotonic) -> None:
        self.schedule = schedule or FaultSchedule()
        self._clock = clock
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = clock()
        self.counts: dict[str, int] = {}

    # ----- what a mock implements
    def units(self) -> dict:
        """{id: unit}; each unit has a ``faults`` dict."""
        raise NotImplementedError

    def _open_link(self) -> None:
        raise NotImplementedError

    def _close_link(self) -> None:
        raise NotImplementedError

    def _run(self) -> None:
        raise NotImplementedError

    def _schedule_vanish(self, active: bool) -> None:
        raise NotImplementedError

    def _started(self) -> None:
        """After the start time is set, before the thread runs."""

    def packets_heard(self) -> int:
        """How many packets or commands the units have taken, for ``mock-bus``'s status line; each mock
        defines it."""
        raise NotImplementedError

    # ----- lifecycle
    def start(self):
        """Open the link, note the start time (``elapsed_s`` and the fault schedule count from here) and
        serve it from a (non-daemon) thread; returns ``self``. Errors opening the link propagate."""
        self._open_link()
        self._t0 = self._clock()
        self._started()
        self._thread = threading.Thread(target=self._run, name=self.thread_name, daemon=False)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread (joined for at most ``JOIN_TIMEOUT_S``) and close the link. Safe to call more
        than once."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=JOIN_TIMEOUT_S)
            self._thread = None
        self._close_link()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ----- faults
    def set_fault(self, kind: str, unit_id: int, active: bool = True, value: float = 0.0) -> None:
        """Turn a fault of one servo / motor on or off (``late``: ``value`` ms of reply delay)."""
        if kind not in self.fault_kinds:
            raise ValueError(f"unknown fault {kind!r}; known: {self.fault_kinds}")
        with self._lock:
            u = self.units()[unit_id]
            if active:
                u.faults[kind] = value
            else:
                u.faults.pop(kind, None)

    def _apply_schedule(self, t: float) -> None:
        for kind, target, value, active in self.schedule.changes(t):
            if kind == "vanish":
                self._schedule_vanish(active)
            elif target is None:
                for uid in list(self.units()):
                    self.set_fault(kind, uid, active, value)
            elif target in self.units():
                self.set_fault(kind, target, active, value)

    # ----- inspection
    def _count(self, key: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1

    def elapsed_s(self) -> float:
        """Seconds since ``start`` (since construction before it)."""
        return self._clock() - self._t0
