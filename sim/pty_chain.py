"""What the simulated serial servo chains (Dynamixel, Feetech) share: a pseudo-terminal behind a
stable symlink, the serving thread, the fault switches and the port vanishing and coming back.

A subclass holds ``servos`` ({id: servo with ``faults``, ``update(now_s, dt_s)``, ``get(name)``,
``torque_on``}) and implements the protocol: ``_take_packet(buf)`` (one framed instruction packet
out of the receive buffer, or None) and ``_handle(pkt, now_s)`` (the replies, each with its
delay). The pty is reached through ``path``, a symlink replaced atomically, so that reconnecting
works like a udev ``/dev/serial/by-id`` name.
"""

from __future__ import annotations

import os
import pty
import select
import tempfile
import threading
import time
import tty
from pathlib import Path

from speechact.sim.base import UNIT_FAULTS, SimBank
from speechact.sim.faults import FaultSchedule

SERVO_FAULTS = UNIT_FAULTS


class PtyChain(SimBank):
    """Servos behind one pseudo-terminal, served by a background thread (see the module docstring).

    Use as a context manager, or ``start()`` and ``close()`` (``sim.base.SimBank``).
    """

    link_prefix = "speechact-chain-"
    link_name = "ttySIM0"
    thread_name = "sim-chain"

    def __init__(
        self,
        *,
        schedule: FaultSchedule | None = None,
        link_dir: str | Path | None = None,
        clock=time.monotonic,
    ) -> None:
        super().__init__(schedule=schedule, clock=clock)
        self.servos: dict = getattr(self, "servos", {})
        self._own_dir = link_dir is None
        self._dir = Path(link_dir) if link_dir else Path(tempfile.mkdtemp(prefix=self.link_prefix))
        self.path = str(self._dir / self.link_name)
        self._master: int | None = None
        self._slave: int | None = None
        self._vanished = False
        self._port_wanted: bool | None = None
        self._port_applied = threading.Event()
        self.goal_log: list[tuple[float, int, int]] | None = None  # (t, id, ticks) when recording

    # ----- lifecycle (``SimBank``)
    def units(self) -> dict:
        """{servo id: servo}."""
        return self.servos

    def _open_link(self) -> None:
        self._open_pty()

    def _started(self) -> None:
        for s in self.servos.values():
            s.last_packet_s = self._t0

    def _close_link(self) -> None:
        self._close_pty()
        try:
            Path(self.path).unlink(missing_ok=True)
            if self._own_dir:
                self._dir.rmdir()
        except OSError:
            pass

    def _open_pty(self) -> None:
        master, slave = pty.openpty()
        tty.setraw(slave)
        self._master, self._slave = master, slave
        link = Path(self.path)
        tmp = link.with_name(link.name + ".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(slave))
        os.replace(tmp, link)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    # ----- faults
    def vanish(self, wait: bool = True) -> None:
        """The port disappears (USB unplugged): the pty closes and its path goes away."""
        self._request_port(False, wait)

    def restore(self, wait: bool = True) -> None:
        """The port comes back (a new pty behind the same path)."""
        self._request_port(True, wait)

    def _request_port(self, present: bool, wait: bool) -> None:
        # Only the serving thread opens and closes the pty, so it never reads a descriptor
        # number that was closed and reused by someone else in between.
        self._port_applied.clear()
        self._port_wanted = present
        if wait and self._thread is not None:
            self._port_applied.wait(timeout=2.0)

    def _apply_port(self) -> None:
        wanted = self._port_wanted
        if wanted is None:
            return
        self._port_wanted = None
        if not wanted and not self._vanished:
            self._vanished = True
            self._close_pty()
            Path(self.path).unlink(missing_ok=True)
            self._count("vanish")
        elif wanted and self._vanished:
            self._open_pty()
            self._vanished = False
            self._count("restore")
        self._port_applied.set()

    @property
    def vanished(self) -> bool:
        """True while the port is gone (its pty closed and its path removed)."""
        return self._vanished

    def _schedule_vanish(self, active: bool) -> None:
        self._port_wanted = not active

    # ----- serving
    def _take_packet(self, buf: bytearray) -> bytes | None:
        raise NotImplementedError

    def _handle(self, pkt: bytes, now: float) -> list[tuple[float, bytes]]:
        raise NotImplementedError

    def _run(self) -> None:
        buf = bytearray()
        last = self._clock()
        while not self._stop.is_set():
            now = self._clock()
            with self._lock:
                self._apply_schedule(now - self._t0)
                self._apply_port()
                for s in self.servos.values():
                    s.update(now, now - last)
                master = self._master
            last = now
            if master is None:
                buf.clear()
                self._stop.wait(0.005)
                continue
            try:
                ready, _, _ = select.select([master], [], [], 0.002)
                if not ready:
                    continue
                chunk = os.read(master, 4096)
            except OSError:
                self._stop.wait(0.005)
                continue
            buf.extend(chunk)
            while True:
                pkt = self._take_packet(buf)
                if pkt is None:
                    break
                with self._lock:
                    replies = self._handle(pkt, self._clock())
                for delay_s, data in replies:
                    if delay_s > 0:
                        time.sleep(delay_s)
                    self._send(data)

    def _send(self, data: bytes) -> None:
        fd = self._master
        if fd is None or not data:
            return
        try:
            os.write(fd, data)
        except OSError:
            pass

    def _renumber(self, s) -> None:
        """After a write of a servo's ID register: file it under its new id (a taken id is refused)."""
        new = s.get("id")
        if new in self.servos:
            s.set("id", s.servo_id)
            return
        del self.servos[s.servo_id]
        s.servo_id = new
        self.servos[new] = s

    def _answering(self, sid: int):
        s = self.servos.get(sid)
        if s is None or "silent" in s.faults:
            return None
        return s

    # ----- inspection (tests, preview, mock-bus status)
    def torque(self) -> dict[int, bool]:
        """{servo id: torque on}. Any thread."""
        with self._lock:
            return {sid: s.torque_on for sid, s in self.servos.items()}

    def positions_rad(self) -> dict[int, float]:
        """Present positions as the host reads them (rad), from each servo's ``position_ticks``."""
        with self._lock:
            return {sid: s.model.ticks_to_rad(round(s.position_ticks)) for sid, s in self.servos.items()}

    def goals_rad(self) -> dict[int, float]:
        """{servo id: goal position rad}, from each servo's Goal Position register. Any thread."""
        with self._lock:
            return {sid: s.model.ticks_to_rad(s.get("goal_position")) for sid, s in self.servos.items()}

    def register(self, servo_id: int, name: str) -> int:
        """Register ``name`` of servo ``servo_id``; ``KeyError`` for an unknown id or name. Any thread."""
        with self._lock:
            return self.servos[servo_id].get(name)

    def packets_heard(self) -> int:
        """Instruction packets the chain has heard (for ``mock-bus``'s status line)."""
        return sum(v for k, v in self.counts.items() if k.startswith("inst_"))


def chain_for_bus(cls, kind: str, robot, bus_name: str | None = None, **kw):
    """A ``cls`` chain with the servos (ids, models) of a robot description's bus of ``kind``."""
    buses = [b for b in robot.buses if b.kind == kind and (bus_name is None or b.name == bus_name)]
    if not buses:
        which = f" {bus_name!r}" if bus_name else ""
        raise ValueError(f"robot {robot.name!r} has no {kind} bus{which}")
    return cls({j.id: j.model.name for j in robot.joints_on(buses[0].name)}, **kw)
