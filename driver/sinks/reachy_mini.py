"""Reachy Mini as a stream sink: MotionFrames -> head pose, body yaw, antennas, through its SDK.

``speechact stream ... --robot reachy-mini [--reachy-host HOST[:PORT]]``. The robot's daemon
(``reachy-mini-daemon``, from the ``reachy-mini`` package; on the wireless version it runs on the
robot) owns the motors; this sink is an SDK client (``reachy_mini.ReachyMini``, which reaches the
daemon over its WebSocket, ``ws://HOST:PORT/ws/sdk``, default port 8000). Installing the SDK:
``pip install 'speechact[reachy]'`` (see the README: it needs PyGObject, which pip can only build
with the system's GObject headers, and GStreamer's introspection data).

The frames are mapped per frame (``retarget_robot.reachy_mini``: head from the SMPL-X neck and
head, body yaw from the spine, antennas from the speaking probability) and then go exactly the
way a servo robot's do: a ``BusController`` (``driver.bus.control``) runs the safety supervisor
(start-up ramp from the present pose, velocity / acceleration / position limits per axis,
watchdog to neutral, constant-latency play-out from ``MotionFrame.due_s``) at ``control_hz`` and
writes each command to a ``ReachyMiniBus``, the ``Bus`` whose "joints" are the nine command axes.
``close()`` eases to neutral (the SDK's init pose), turns the motors off (``disable_motors``,
confirmed from the daemon's status) and disconnects, on every way out.

Without argparse (tests)::

    sink = ReachyMiniSink(host="localhost", port=8000)
    sink.open()
    for frame in frames:
        sink.write(frame)
    sink.close()
    sink.stats()   # bus_writes, bus_hz, clamped, clamps, limit_violations, faults, latency_ms, status

If this process is killed outright (SIGKILL, the OOM killer), the daemon would keep the last
target with the motors on: the SDK's link has no watchdog. So ``open()`` first starts the bus
guard (``driver.bus.guard``, a second process; ``guard=False`` / ``--no-guard``: none): when this
process dies without releasing it, the guard eases the head to the init pose through the daemon's
HTTP API and turns the motors off there (confirmed from ``/api/motors/status``). ``close()``
releases it after its own shutdown, or fires it when its own motors-off could not be sent (the
SDK link lost, the daemon perhaps still there).

A lost link (a daemon restart) is retried for ``RECONNECT_TIMEOUT_S`` and resumed from the new
daemon's present pose; a move the daemon plays itself is followed, not fought (``ReachyMiniBus``).
"""

from __future__ import annotations

import importlib.util
import math
import threading
import time

import numpy as np

from speechact.driver.bus.base import Bus, BusDisconnected, BusError, ReconnectTimer
from speechact.driver.bus.control import BusController
from speechact.driver.bus.guard import Guard, GuardTarget, http_json
from speechact.driver.stream import SinkFailed
from speechact.errors import InputError
from speechact.frame import MotionFrame
from speechact.retarget_robot.reachy_mini import (
    AXES,
    LIMITS,
    SAFETY,
    ReachyMiniMapper,
    axes_from_state,
    command_pose,
    neutral,
)

DEFAULT_HOST = "localhost"
DEFAULT_PORT = 8000  # the daemon's FastAPI port (``reachy-mini-daemon --fastapi-port``)
CONTROL_HZ = 50.0  # the daemon's own control loop runs at 50 Hz (mockup backend: control_frequency)
CONNECT_TIMEOUT_S = 5.0
TORQUE_CONFIRM_TIMEOUT_S = 3.0  # the daemon publishes its status about once a second
RECONNECT_INTERVAL_S = 1.0  # a lost daemon link is retried this often ...
RECONNECT_TIMEOUT_S = 15.0  # ... for this long (a daemon restart), then the stream stops
RECONNECT_CONNECT_S = 2.0  # one attempt's connect timeout (the control loop waits for it)
FIRST_STATE_S = 2.0  # after a reconnect: how long to wait for the daemon's first present pose
MOVE_WAIT_S = 8.0  # ... and for a move of its own to end (a restarted daemon's wake-up)
MOVE_POLL_S = 0.2  # how often a running stream asks the daemon whether it plays a move of its own
GUARD_EASE_MAX_S = 5.0  # the guard's ease to the init pose lasts at most this (unless limits need more)
GUARD_FIRE_TIMEOUT_S = 25.0  # how long close() waits for a fired guard (its own steps: <= ~21 s)
INSTALL_HINT = (
    "the Reachy Mini SDK is not installed: pip install 'speechact[reachy]' (on Debian/Ubuntu first "
    "apt install python3-gi gir1.2-gst-plugins-base-1.0 and use a venv made with "
    "--system-site-packages, or install libgirepository1.0-dev libcairo2-dev so pip can build PyGObject)"
)


def parse_host(text: str | None) -> tuple[str, int]:
    """``HOST[:PORT]`` -> (host, port); None -> the local daemon."""
    if not text:
        return DEFAULT_HOST, DEFAULT_PORT
    host, sep, port = text.rpartition(":")
    if not sep:
        return text, DEFAULT_PORT
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not host or not 0 < p < 65536:
        raise InputError(f"--reachy-host {text!r}: expected HOST or HOST:PORT (port 1-65535)")
    return host, p


class ReachyMiniBus(Bus):
    """The Reachy Mini daemon as a ``Bus`` over the nine command axes (``AXES``; cm and rad).

    ``client_factory(host, port, timeout_s)`` makes the SDK client (default: ``reachy_mini.
    ReachyMini`` without media, automatic body yaw off so that the body yaw is ours).

    A lost link (the daemon restarts, the network drops) is reported once and retried in
    ``poll`` every ``reconnect_interval_s`` for ``reconnect_timeout_s``, then ``poll`` raises
    ``BusDisconnected`` (the stream stops). A reconnect waits until the daemon plays no move of its
    own (``/api/move/running``: a restarted daemon's wake-up ignores our targets while it plays,
    and would leave the head elsewhere than where we resumed), then for its present pose, turns
    the motors on again if they were (the SDK pins the targets to the present pose first) and
    hands every axis back to the controller, which continues from that pose at rest within the
    limits (no jump to where the lost link left the command).

    While the daemon plays a move of its own (its dashboard, another app's ``goto``: the daemon
    ignores our targets meanwhile; a thread asks ``/api/move/running`` every ``MOVE_POLL_S``),
    ``poll`` hands every axis back at each tick, so the controller's command follows the head;
    when the move ends our targets take over from where it left the head, not with a jump.
    """

    kind = "reachy-mini"
    joint_names = AXES
    # the controller's message when motors-off could not be sent (driver.bus.control)
    torque_off_unsent_text = (
        "motors off could NOT be sent (the link to the daemon is lost): a daemon that still runs "
        "holds the last target with the motors on, one that died leaves them holding their last "
        "position; turn them off from the daemon (its dashboard, or `curl -X POST "
        "http://HOST:PORT/api/motors/set_mode/disabled`) or cut the robot's power"
    )

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        connect_timeout_s: float = CONNECT_TIMEOUT_S,
        torque_confirm_timeout_s: float = TORQUE_CONFIRM_TIMEOUT_S,
        client_factory=None,
        reconnect_interval_s: float = RECONNECT_INTERVAL_S,
        reconnect_timeout_s: float = RECONNECT_TIMEOUT_S,
        clock=time.monotonic,
    ) -> None:
        super().__init__()
        self._reconnect = ReconnectTimer(reconnect_interval_s, reconnect_timeout_s, clock)
        self._clock = clock
        self.host, self.port = host, int(port)
        self.connect_timeout_s = connect_timeout_s
        self.torque_confirm_timeout_s = torque_confirm_timeout_s
        self._factory = client_factory or _sdk_client
        self.mini = None
        self._lost = False
        self._attempt: _Attempt | None = None
        self.daemon_move = False  # the daemon plays a move of its own (``_watch_moves``)
        self._held = False
        self._watcher: threading.Thread | None = None
        self._watch_stop = threading.Event()
        self._torque_on = False
        self.servo_ids = ()  # no servo ids: the daemon addresses the motors

    @property
    def where(self) -> str:
        """``reachy-mini daemon at HOST:PORT``, for messages."""
        return f"reachy-mini daemon at {self.host}:{self.port}"

    def open(self) -> None:
        """Connect to the daemon (motors stay as they are) and start the thread that watches for its own
        moves. Raises ``BusDisconnected`` naming the daemon when it cannot be reached."""
        try:
            self.mini = self._factory(self.host, self.port, self.connect_timeout_s)
        except (ConnectionError, TimeoutError, OSError) as e:
            raise BusDisconnected(
                f"{self.where}: cannot connect ({e}); is the daemon running? "
                "(`reachy-mini-daemon`, or `reachy-mini-daemon --mockup-sim` for a simulated robot)"
            ) from None
        self._lost = False
        self._reconnect.back()
        self._watch_stop.clear()
        if self._watcher is None or not self._watcher.is_alive():
            self._watcher = threading.Thread(target=self._watch_moves, name="reachy-mini-moves", daemon=True)
            self._watcher.start()

    def _watch_moves(self) -> None:
        """Whether the daemon plays a move of its own (``daemon_move``), every ``MOVE_POLL_S``."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        url = f"http://{host}:{self.port}/api/move/running"
        while not self._watch_stop.wait(MOVE_POLL_S):
            try:
                self.daemon_move = bool(http_json(url))
            except (OSError, ValueError):
                self.daemon_move = False  # no answer: the link's own loss handling decides

    def close(self) -> None:
        """Disconnect; motors off first if they are still on (an open() cut short, e.g. by Ctrl-C
        between motors-on and the control thread's start: the thread's own torque-off never ran)."""
        if self.mini is not None and self._torque_on and not self._lost:
            self.set_torque(False)
        self._watch_stop.set()
        mini, self.mini = self.mini, None
        _disconnect(mini)
        attempt, self._attempt = self._attempt, None
        if attempt is not None:  # a reconnect under way: its client is not ours to keep
            attempt.abandon()

    def read_positions(self) -> dict[str, float]:
        """{axis: value} of the daemon's present pose (cm and rad); empty while the link is lost or before
        its first state message."""
        if self.mini is None or self._lost:
            return {}
        return _present(self.mini)

    def write_positions(self, positions: dict[str, float]) -> None:
        """One target to the daemon; a lost link is reported once and retried in ``poll``."""
        if self.mini is None:
            raise BusDisconnected(f"{self.where}: not connected")
        if self._lost:
            return  # nothing reaches the daemon until poll() reconnects
        q = np.array([positions[a] for a in AXES], dtype=np.float64)
        pose, antennas, body_yaw = command_pose(q)
        try:
            self.mini.set_target(head=pose, antennas=antennas, body_yaw=body_yaw)
        except Exception as e:  # ConnectionError, or the WebSocket's own ConnectionClosed
            self._link_lost(e)

    def _link_lost(self, e: BaseException) -> None:
        if not self._lost:
            self.log.fault(BusDisconnected(f"{self.where}: link lost ({type(e).__name__}: {e})"))
            self._reconnect.lost()
        self._lost = True

    def poll(self, now_s: float) -> list[str]:
        """Every axis while the daemon plays a move of its own and once after it (resync from
        the head). While the link is lost: a reconnect attempt when one is due, in a thread (the
        control loop keeps its rate); raises ``BusDisconnected`` once the link has been gone longer
        than ``reconnect_timeout_s``; returns every axis once a new link has the present pose."""
        if self.mini is None:
            return []
        if not self._lost:
            if self.daemon_move:  # our targets are ignored: follow the head (resync every tick)
                if not self._held:
                    self._held = True
                    self.log.info("daemon_move", None, f"{self.where}: the daemon plays a move of its own")
                return list(AXES)
            if self._held:
                self._held = False
                self.log.info("daemon_move", None, f"{self.where}: its move ended; continuing from there")
                return list(AXES)
            return []
        r = self._reconnect
        attempt = self._attempt
        if attempt is None:
            if r.due(now_s, f"{self.where}: link lost"):
                self.log.info(
                    "reconnect_attempt",
                    None,
                    f"{self.where}: reconnecting (attempt {r.attempts}, gone {r.gone_s(now_s):.1f} s "
                    f"of {r.timeout_s:.1f} s allowed)",
                )
                self._attempt = _Attempt(self._factory, self.host, self.port)
            return []
        if not attempt.done.is_set():
            if r.gone_s(now_s) > r.timeout_s:
                raise BusDisconnected(f"{self.where}: link lost for {r.gone_s(now_s):.1f} s; giving up")
            return []
        self._attempt = None
        if attempt.mini is None:
            return []
        old, self.mini = self.mini, attempt.mini
        _disconnect(old)
        self._lost = False
        try:
            if self._torque_on:
                self.mini.enable_motors()  # the SDK pins every target to the present pose first
        except Exception as e:
            self._link_lost(e)
            return []
        r.back()
        self.log.recovered("reconnect", None, f"{self.where}: reconnected; continuing from the present pose")
        return list(AXES)

    def set_torque(self, enabled: bool) -> None:
        """On: the daemon's motors on (the SDK pins every target to the present pose first);
        ``BusDisconnected`` if not connected. Off: the motors off, then wait up to
        ``torque_confirm_timeout_s`` for a daemon status that says so; every axis stays in
        ``torque_off_unconfirmed`` unless it does. A lost link is not an error for off (nothing reaches
        the daemon; ``torque_off_sent`` says whether the request went out)."""
        if enabled:
            if self.mini is None:
                raise BusDisconnected(f"{self.where}: not connected")
            self._torque_on = True
            self.mini.enable_motors()  # the SDK pins every target to the present pose first
            return
        self._torque_on = False
        self.torque_off_sent = False
        self.torque_off_unconfirmed = AXES
        if self.mini is None or self._lost:
            return  # nothing reaches the daemon (the bus guard can try its HTTP API)
        try:
            self.mini.disable_motors()
            self.torque_off_sent = True
        except Exception:  # the link is gone: nothing reaches the daemon
            return
        if self._motors_disabled():
            self.torque_off_unconfirmed = ()

    def _motors_disabled(self) -> bool:
        """Wait for a daemon status that says the motors are off (``motor_control_mode``)."""
        deadline = time.monotonic() + self.torque_confirm_timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                status = self.mini.client.get_status(wait=True, timeout=left)
            except Exception:  # any SDK failure here: unconfirmed (reported), never raised from torque-off
                return False
            mode = getattr(getattr(status, "backend_status", None), "motor_control_mode", None)
            if getattr(mode, "value", mode) == "disabled":
                return True

    def health(self) -> dict[str, str]:
        """Every axis ``ok`` while connected, ``silent`` otherwise (the daemon reports no per-motor faults
        here)."""
        state = "ok" if self.connected else "silent"
        return {a: state for a in AXES}

    @property
    def connected(self) -> bool:
        """True while there is a client and the daemon link is not lost."""
        return self.mini is not None and not self._lost

    def link_state(self, now_s: float) -> str | None:
        """``daemon link lost`` while it is, else None."""
        return "daemon link lost" if self._lost else None


def _present(mini) -> dict[str, float]:
    """The daemon's present pose as {axis: value} ({} before its first state message)."""
    try:
        head, antennas = mini.get_current_joint_positions()
        pose = mini.get_current_head_pose()
    except (ConnectionError, AssertionError):  # the SDK asserts when nothing was received yet
        return {}
    q = axes_from_state(pose, float(head[0]), antennas)  # head joint 0 is the body rotation
    if not np.isfinite(q).all():
        return {}
    return dict(zip(AXES, q.tolist()))


class _Attempt:
    """One reconnect attempt in a thread: a new SDK client that has the present pose (the
    controller resyncs from it) once the daemon plays no move of its own, or None. Bounded:
    connect timeout + ``MOVE_WAIT_S`` + ``FIRST_STATE_S``."""

    def __init__(self, factory, host: str, port: int) -> None:
        self.mini = None
        self.done = threading.Event()
        self._lock = threading.Lock()
        self._abandoned = False
        self._factory, self._host, self._port = factory, host, port
        threading.Thread(target=self._run, name="reachy-mini-reconnect", daemon=True).start()

    def _run(self) -> None:
        mini = None
        try:
            mini = self._factory(self._host, self._port, RECONNECT_CONNECT_S)
            host = f"[{self._host}]" if ":" in self._host else self._host
            deadline = time.monotonic() + MOVE_WAIT_S
            while http_json(f"http://{host}:{self._port}/api/move/running"):
                if time.monotonic() > deadline:
                    raise TimeoutError("the daemon's own move did not end")
                time.sleep(0.1)
            deadline = time.monotonic() + FIRST_STATE_S
            while not _present(mini):
                if time.monotonic() > deadline:
                    raise TimeoutError("no present pose after connecting")
                time.sleep(0.05)
        except Exception:  # not up yet (refused, not ready, timed out)
            _disconnect(mini)
            mini = None
        with self._lock:
            drop = mini if self._abandoned else None  # the bus closed meanwhile
            self.mini = None if self._abandoned else mini
            self.done.set()
        _disconnect(drop)

    def abandon(self) -> None:
        """The bus closes: a client this attempt made (or makes later) is disconnected."""
        with self._lock:
            self._abandoned = True
            mini, self.mini = self.mini, None
        _disconnect(mini)


def _disconnect(mini) -> None:
    if mini is None:
        return
    try:
        mini.__exit__(None, None, None)  # media (none) and the WebSocket client
    except Exception:
        try:
            mini.client.disconnect()
        except Exception:
            pass


def guard_target(host: str, port: int) -> GuardTarget:
    """What the bus guard needs to turn the motors off after this process is gone: the daemon's
    HTTP address and the ease to the init pose at the normal shutdown's speeds."""
    frac = SAFETY.ease_speed_fraction
    v = {a.name: a.max_velocity_rad_s for a in LIMITS}
    speeds = {
        "m_s": min(v["head_x_cm"], v["head_y_cm"], v["head_z_cm"]) / 100.0,
        "head_rad_s": min(v["head_roll_rad"], v["head_pitch_rad"], v["head_yaw_rad"]),
        "body_rad_s": v["body_yaw_rad"],
        "antenna_rad_s": min(v["right_antenna_rad"], v["left_antenna_rad"]),
    }
    ease = {k: x * frac for k, x in speeds.items()}
    ease.update({k + "_max": x for k, x in speeds.items()})
    n = neutral()
    ease["antennas"] = [float(n[AXES.index("right_antenna_rad")]), float(n[AXES.index("left_antenna_rad")])]
    ease["max_s"] = GUARD_EASE_MAX_S
    url_host = f"[{host}]" if ":" in host else host
    return GuardTarget("reachy-mini", (), url=f"http://{url_host}:{port}", ease=ease)


def _sdk_client(host: str, port: int, timeout_s: float):
    try:
        from reachy_mini import ReachyMini
    except ImportError as e:
        raise InputError(f"--robot reachy-mini: {INSTALL_HINT} ({e})") from None
    local = host in ("localhost", "127.0.0.1", "::1")
    return ReachyMini(
        host=host,
        port=port,
        connection_mode="localhost_only" if local else "network",
        timeout=timeout_s,
        automatic_body_yaw=False,
        media_backend="no_media",
        log_level="WARNING",
    )


def _pct_ms(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p99": None}
    a = np.asarray(values) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


class ReachyMiniSink:
    """Reachy Mini as a stream sink (see the module docstring). Pass ``bus`` to inject one (then
    no guard: it only reaches a real daemon); ``guard=False``: no bus guard (``--no-guard``);
    ``reconnect_timeout_s``: how long a lost daemon link is retried (``--reachy-reconnect-s``)."""

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        bus: Bus | None = None,
        control_hz: float = CONTROL_HZ,
        name: str = "robot",
        clock=time.monotonic,
        guard: bool = True,
        reconnect_timeout_s: float = RECONNECT_TIMEOUT_S,
    ) -> None:
        self.name = name
        self.robot = None  # no servo description (the viewer draws none)
        if bus is None and importlib.util.find_spec("reachy_mini") is None:
            raise InputError(f"--robot reachy-mini: {INSTALL_HINT}")  # before anything starts
        if not (math.isfinite(reconnect_timeout_s) and reconnect_timeout_s >= 0):
            raise InputError(f"--reachy-reconnect-s must be a number >= 0, got {reconnect_timeout_s!r}")
        injected = bus is not None
        self.bus = bus if injected else ReachyMiniBus(host, port, reconnect_timeout_s=reconnect_timeout_s)
        self.mapper = ReachyMiniMapper()
        self.control_hz = control_hz
        self._clock = clock
        self.controller: BusController | None = None
        self.frames_in = 0
        self.nonfinite_targets = 0
        self._map_s: list[float] = []
        self.close_error: str | None = None
        self._opened = False
        self._closed = False
        self._guard_target = guard_target(host, port) if guard and not injected else None
        self.guard: Guard | None = None

    def open(self) -> None:
        """Start the bus guard, connect to the daemon, read the present pose, motors on, start
        the control thread."""
        if self._opened:
            return
        if self._guard_target is not None:
            self.guard = Guard.start([self._guard_target])
        ctrl = BusController(self.bus, LIMITS, SAFETY, self.control_hz, name="reachy-mini", clock=self._clock)
        try:
            ctrl.start()
        except BusError as e:
            self._end_guard(ctrl)
            raise InputError(f"--robot reachy-mini: {e}") from None
        # any other exception (Ctrl-C at start-up): the bus's close() turns the motors off, and
        # the guard stays armed until this process ends (it finds them off, or turns them off)
        self.controller = ctrl
        self._opened = True

    def _end_guard(self, ctrl: BusController) -> None:
        """Release the guard when the motors are off; fire it when our motors-off failed."""
        g, self.guard = self.guard, None
        if g is None:
            return
        if ctrl.torque_off_ok or not ctrl.started:
            g.release()
        else:
            g.fire(GUARD_FIRE_TIMEOUT_S)

    def write(self, frame: MotionFrame) -> None:
        """Map the frame (about 0.1 ms) and queue it for the control thread; never blocks."""
        c = self.controller
        if c is None:
            raise SinkFailed("reachy-mini: write before open")
        if c.started and not c.running and c.error:
            raise SinkFailed(f"reachy-mini: {c.error}")
        arrival = self._clock()
        t0 = time.perf_counter()
        q = self.mapper.frame(frame)
        if len(self._map_s) < 100000:
            self._map_s.append(time.perf_counter() - t0)
        if not np.isfinite(q).all():
            self.nonfinite_targets += 1
        self.frames_in += 1
        c.push(frame.t_s, q, arrival, frame.origin_s, frame.due_s)

    def close(self) -> None:
        """Ease to neutral, motors off, disconnect (the control thread's ``finally``); joins."""
        if self._closed:
            return
        self._closed = True
        c = self.controller
        if c is None:
            return
        c.stop()
        if not c.join(SAFETY.shutdown_timeout_s + c.settle_s + TORQUE_CONFIRM_TIMEOUT_S + 3.0):
            self.close_error = "reachy-mini: control thread did not stop"  # the guard stays armed
        else:
            if c.error:
                self.close_error = f"reachy-mini: {c.error}"
            self._end_guard(c)
        if self.close_error:
            raise BusError(self.close_error)

    def take_messages(self) -> list[str]:
        """The controller's operator messages since the last call (bus faults, recoveries, reconnect
        attempts); empty before the start."""
        return self.controller.take_messages() if self.controller else []

    def last_command_rad(self) -> dict[str, float] | None:
        """The latest command sent (after safety), {axis: value}; None before the first."""
        return self.controller.last_command() if self.controller else None

    def present_rad(self) -> dict[str, float]:
        """The latest present pose read back, {axis: value} (cm and rad); empty before the start."""
        return self.controller.present() if self.controller else {}

    def stats(self) -> dict:
        """The run's robot stats in the same keys as ``RobotSink.stats`` (top-level totals, the status
        line, counters, the controller's stats); a ``not started`` status before the start. Any thread."""
        s = self.controller.stats() if self.controller else None
        if s is None:
            return {"robot": "reachy-mini", "status": "robot reachy-mini: not started", "top_level": {}}
        top = {
            "bus_writes": s["bus_writes"],
            "bus_hz": s["bus_hz"],
            "clamped": s["clamped"],
            "clamps": s["clamps"],
            "limit_violations": s["limit_violations"],
            "self_collisions_avoided": 0,
            "faults": dict(s["faults"]),
            "recoveries": dict(s["recoveries"]),
            "torque_off": bool(self.controller.torque_off_ok) if not self.controller.running else False,
            "latency_ms": {"p50": s["latency_ms"]["p50"], "p99": s["latency_ms"]["p99"]},
        }
        return {
            **top,
            "robot": "reachy-mini",
            "status": self._status_line(s),
            "frames_in": self.frames_in,
            "nonfinite_targets": self.nonfinite_targets,
            "velocity_violations": s["velocity_violations"],
            "acceleration_violations": s["acceleration_violations"],
            "late_frames": s["late_frames"],
            "starved_ticks": s["starved_ticks"],
            "watchdog_trips": s["watchdog_trips"],
            "retarget_ms": _pct_ms(self._map_s),
            "buses": {"reachy-mini": s},
            "close_error": self.close_error,
            "top_level": top,
        }

    def _status_line(self, s: dict) -> str:
        lat = s["latency_ms"]["p50"]
        lat_s = f"{lat:.0f}ms" if lat is not None else "-"
        cause, phase = s["clamps"]["by_cause"], s["clamps"]["by_phase"]
        line = (
            f"reachy-mini {s['phase']} {s['recent_hz']:.0f}Hz lat {lat_s} clamp {s['clamped']} "
            f"(pos {cause.get('position', 0)} vel {cause.get('velocity', 0)} "
            f"acc {cause.get('acceleration', 0)}; "
            f"start {phase.get('ramp', 0)} ease {phase.get('ease', 0)})"
        )
        if s["link"]:
            line += f" [{s['link']}]"
        if self.controller is not None and not self.controller.running and self.controller.error:
            line += f" [STOPPED: {self.controller.error[:60]}]"
        return line
