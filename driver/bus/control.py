"""The control-rate loop of one bus: targets in, safety-filtered commands out, at ``control_hz``.

``BusController.start()`` opens the bus, reads the present positions, enables torque (each
servo holds where it is) and starts a thread that, every period:

    drain new targets -> bus.poll (faults, reconnect) -> supervisor.tick -> check limits ->
    bus.write_positions -> (every read_every ticks) bus.read_positions

``push`` hands a frame's target to the thread and returns at once. ``stop()`` starts the
shutdown (ease to neutral) and ``join()`` waits for it; the thread then disables torque and
closes the bus, in ``finally``, whatever ended the loop (done, a fatal bus error, an exception).
The limit check at the write point is independent of the filter: ``limit_violations`` counts
commands outside the joint limits that reached the bus, ``velocity_violations`` and
``acceleration_violations`` steps above the velocity and acceleration limits (the filter makes
all three 0; joints restarted from their own position after a fault are not counted that tick).

A servo that does not follow its goals (they are refused: a tripped Bus Watchdog, limit registers
that disagree; torque lost without an error bit) is invisible to a sync write, which gets no
status packet. The loop sees it in what it reads back: a joint more than ``FOLLOW_ERROR_RAD`` from
its command that makes no progress toward it (less than ``FOLLOW_PROGRESS`` of that distance) for
longer than its limits allow a following servo (``follow_time_s``: reach full speed, cover the
gap, one read interval, ``FOLLOW_SLACK_S``) is reported once as a ``not_following`` fault (an
operator message, counted in the faults and in ``not_following``) and handed to the bus to
diagnose (``Bus.suspect``); it is reported again only after it followed in between. A slow or
loaded servo is not flagged: it keeps closing the gap, and any progress restarts the wait.

Shutdown never waits on replies that stopped: once the ease has begun, ``bus.poll`` (probing
silent servos, reconnecting) is no longer called and only servos that still answer are read, so
the ease runs at the control rate; torque-off then goes to every servo (``Bus.set_torque``) and
``torque_off`` is True only if every one confirmed. The bus's events (faults, recoveries,
reconnect attempts) are kept as operator messages, ``take_messages()``.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

from speechact.driver.bus.base import FAULT, Bus, BusDisconnected
from speechact.retarget_robot.description import JointConfig, SafetyConfig
from speechact.retarget_robot.safety import DONE, SHUTDOWN, JointLimits, Supervisor

RATE_WINDOW_S = 1.0  # the status line's bus rate is measured over this last stretch
# A servo this far from its command must be closing the gap (above the steady error of a servo
# holding against gravity, a few degrees, and the lag of one that follows: it makes progress).
FOLLOW_ERROR_RAD = 0.08
FOLLOW_PROGRESS = 0.5  # moving this fraction of FOLLOW_ERROR_RAD toward the goal is progress
FOLLOW_SLACK_S = 0.3  # the servo's own response, reply latency, a loaded host's late reads


def _pct(values, q) -> float | None:
    return float(np.percentile(np.asarray(values), q)) if len(values) else None


class BusController:
    """One bus, its joints' safety supervisor, and the thread that runs them."""

    def __init__(
        self,
        bus: Bus,
        joints: tuple[JointConfig, ...] | list[JointConfig],
        safety: SafetyConfig,
        control_hz: float,
        *,
        read_every: int = 1,
        name: str = "bus",
        clock=time.monotonic,
    ) -> None:
        self.bus = bus
        self.name = name
        self.joints = tuple(joints)
        self.names = tuple(j.name for j in self.joints)
        self.limits = JointLimits.from_joints(self.joints)
        self.safety = safety
        self.period_s = 1.0 / float(control_hz)
        self.read_every = max(1, int(read_every))
        self.supervisor = Supervisor(self.limits, safety, self.period_s)
        self._clock = clock
        self._inbox: deque = deque(maxlen=256)
        self._inbox_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._state_lock = threading.Lock()
        self._last_cmd: np.ndarray | None = None
        self._present: dict[str, float] = {}
        self.writes = 0
        self.limit_violations = 0
        self.velocity_violations = 0
        self.acceleration_violations = 0
        self._last_v: np.ndarray | None = None
        self.deadline_misses = 0
        self.dropped_targets = 0
        self._first_write_s: float | None = None
        self._last_write_s: float | None = None
        self._latency_s: deque = deque(maxlen=20000)
        self._period_err_s: deque = deque(maxlen=20000)
        self._tracking_rad: deque = deque(maxlen=20000)
        self._due_error_s: deque = deque(maxlen=20000)
        self._pending: deque = deque(maxlen=512)
        self.resyncs = 0
        self.settle_s = 1.0
        self.settle_timed_out = False
        self.error: str | None = None
        self.torque_off_ok: bool | None = None
        self.torque_off_unconfirmed: tuple[str, ...] = ()
        self.started = False
        self._messages: deque = deque(maxlen=200)
        self._write_times: deque = deque(maxlen=4096)
        n = len(self.names)
        v, a = self.limits.max_velocity_rad_s, self.limits.max_acceleration_rad_s2
        # the longest a following servo can stay FOLLOW_ERROR_RAD away without closing in
        self.follow_time_s = v / a + FOLLOW_ERROR_RAD / v + self.read_every * self.period_s + FOLLOW_SLACK_S
        self.not_following = 0  # episodes reported (each joint once until it follows again)
        self._nf_since = np.full(n, np.nan)  # when the joint's present gap opened (or last closed in)
        self._nf_from = np.zeros(n)  # its position then
        self._nf_dir = np.zeros(n)  # the goal's side then
        self._nf_flagged = np.zeros(n, dtype=bool)
        self._nf_at = np.zeros(n)  # where a flagged joint was when it was flagged

    # --------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Open the bus and enable torque where the servos are; then run the loop in a thread."""
        self.bus.open()
        try:
            present = self.bus.read_positions()
            missing = [n for n in self.names if n not in present]
            if missing:
                raise BusDisconnected(f"bus {self.name!r}: no present position from {missing}")
            q0 = np.array([present[n] for n in self.names])
            self.bus.set_torque(True)
            self.supervisor.start(q0, self._clock())
        except BaseException:
            self.bus.close()
            raise
        self._present = dict(present)
        self.started = True
        self._thread = threading.Thread(target=self._run, name=f"robot-bus-{self.name}", daemon=False)
        self._thread.start()

    def push(
        self,
        t_s: float,
        target_rad: np.ndarray,
        arrival_s: float,
        origin_s: float | None,
        due_s: float | None = None,
    ) -> None:
        """Queue one frame's target (this bus's joint order). Never blocks.

        due_s: when the frame is to be presented (``MotionFrame.due_s``, this controller's clock);
        None = play out from the arrival times."""
        with self._inbox_lock:
            if len(self._inbox) == self._inbox.maxlen:
                self.dropped_targets += 1
            self._inbox.append((t_s, np.asarray(target_rad, dtype=np.float64), arrival_s, origin_s, due_s))

    def stop(self) -> None:
        """Begin the shutdown: ease to neutral, then torque off (asynchronous; see ``join``)."""
        self._stop.set()

    def join(self, timeout_s: float) -> bool:
        """Wait for the loop to end; True if it did."""
        if self._thread is None:
            return True
        self._thread.join(timeout=timeout_s)
        alive = self._thread.is_alive()
        if not alive:
            self._thread = None
        return not alive

    @property
    def running(self) -> bool:
        """True while the loop's thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    # --------------------------------------------------------------- the loop
    def _run(self) -> None:
        sup, bus = self.supervisor, self.bus
        next_t = self._clock()
        last_start = None
        done_at = None
        present: dict[str, float] = {}
        tick = 0
        try:
            while True:
                now = self._clock()
                if last_start is not None:
                    with self._state_lock:
                        self._period_err_s.append(now - last_start - self.period_s)
                last_start = now
                with self._inbox_lock:
                    batch = list(self._inbox)
                    self._inbox.clear()
                for t_s, q, arrival, origin, due in batch:
                    sup.push(t_s, q, arrival, due)
                    self._pending.append((t_s, origin if origin is not None else arrival, due))
                if self._stop.is_set():
                    sup.begin_shutdown(now)
                easing_out = sup.phase in (SHUTDOWN, DONE)
                back = bus.poll(now) if not easing_out else []
                self._collect_events()
                resynced = self._resync(back) if back else []
                cmd = sup.tick(now)
                outside = ~self.limits.within(cmd)
                self.limit_violations += int(outside.sum())
                if self._last_cmd is not None:
                    fast = np.abs(cmd - self._last_cmd) > self.limits.max_velocity_rad_s * self.period_s * (
                        1 + 1e-9
                    )
                    fast[resynced] = False  # restarted from the servo's own position on purpose
                    self.velocity_violations += int(fast.sum())
                    v = (cmd - self._last_cmd) / self.period_s
                    if self._last_v is not None:
                        amax = self.limits.max_acceleration_rad_s2
                        jerky = np.abs(v - self._last_v) > amax * self.period_s * (1 + 1e-6) + 1e-9
                        jerky[resynced] = False
                        self.acceleration_violations += int(jerky.sum())
                    # the filter restarted them at rest and has taken its first step since: their
                    # velocity is that step's (booking 0 would count the next step as a jump)
                    v[resynced] = self.supervisor.filter.v[resynced]
                    self._last_v = v
                bus.write_positions(dict(zip(self.names, cmd.tolist())))
                w = self._clock()
                if bus.connected:  # a write to a lost port reached nothing
                    self.writes += 1
                    if self._first_write_s is None:
                        self._first_write_s = w
                    self._last_write_s = w
                    with self._state_lock:
                        self._write_times.append(w)
                with self._state_lock:
                    self._last_cmd = cmd
                tau = sup.tau_s
                while self._pending and tau is not None and self._pending[0][0] <= tau + 1e-9:
                    _, origin, due = self._pending.popleft()
                    with self._state_lock:
                        self._latency_s.append(w - origin)
                        if due is not None:
                            self._due_error_s.append(w - due)
                if sup.phase != "track" and sup.phase != "ramp":
                    self._pending.clear()
                present = {}
                if tick % self.read_every == 0 or sup.phase == DONE:
                    present = bus.read_positions()
                    if present:
                        with self._state_lock:
                            self._present.update(present)
                        err = [abs(present[n] - c) for n, c in zip(self.names, cmd) if n in present]
                        if err:
                            with self._state_lock:
                                self._tracking_rad.append(max(err))
                        self._check_following(now, present, cmd)
                tick += 1
                if sup.phase == DONE:
                    # The commands are at neutral; let the servos get there before torque goes off.
                    if done_at is None:
                        done_at = now
                    if self._settled(present):
                        break
                    if now - done_at > self.settle_s:
                        self.settle_timed_out = True
                        break
                next_t += self.period_s
                delay = next_t - self._clock()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -self.period_s:
                    self.deadline_misses += 1
                    next_t = self._clock()
        except BusDisconnected as e:
            self.error = f"bus lost: {e}"
            self._say(f"{self.error}")
        except Exception as e:  # keep the finally below: torque must go off
            self.error = f"{type(e).__name__}: {e}"
            self._say(f"control loop failed: {self.error}")
        finally:
            try:
                bus.set_torque(False)
                self.torque_off_unconfirmed = tuple(bus.torque_off_unconfirmed)
                self.torque_off_ok = not self.torque_off_unconfirmed
            except Exception as e:
                self.torque_off_unconfirmed = self.names
                self.torque_off_ok = False
                self.error = self.error or f"torque off failed: {e}"
            if self.torque_off_unconfirmed:
                miss = self.torque_off_unconfirmed
                what = "any servo" if len(miss) == len(self.names) else ", ".join(miss)
                if bus.torque_off_sent:
                    msg = (
                        f"torque off sent to every servo but NOT confirmed by {what} ({len(miss)} of "
                        f"{len(self.names)}): check that they are limp, or cut their power"
                    )
                else:  # the bus may say what the servos do then (default: our servo buses)
                    msg = getattr(bus, "torque_off_unsent_text", None) or (
                        "torque off could NOT be sent (the port is gone): the servos hold their last "
                        "goal (the Bus Watchdog / motor timeout stopped them); cut their power"
                    )
                self.error = f"{self.error}; {msg}" if self.error else msg
                self._say(msg)
            self._collect_events()
            try:
                bus.close()
            except Exception as e:
                self.error = self.error or f"close failed: {e}"

    def _say(self, text: str) -> None:
        self._messages.append(f"bus {self.name!r}: {text}")

    def _collect_events(self) -> None:
        for ev in self.bus.take_events():
            tag = "fault" if ev.level == FAULT else ev.level
            self._messages.append(f"bus {self.name!r} {tag}: {ev.message}")

    def take_messages(self) -> list[str]:
        """Operator messages since the last call: bus faults, recoveries, reconnect attempts,
        the give-up and unconfirmed torque-off (each already rate-limited per kind and joint)."""
        out = []
        while self._messages:
            out.append(self._messages.popleft())
        return out

    def recent_hz(self) -> float:
        """Bus writes per second over the last ``RATE_WINDOW_S`` (0 when writes stopped)."""
        now = self._clock()
        with self._state_lock:
            recent = [w for w in self._write_times if now - w <= RATE_WINDOW_S]
        if len(recent) < 2 or now - recent[-1] > 5 * self.period_s:
            return 0.0
        return (len(recent) - 1) / (recent[-1] - recent[0]) if recent[-1] > recent[0] else 0.0

    def _check_following(self, now: float, present: dict[str, float], cmd: np.ndarray) -> None:
        """Flag joints that stay far from their command without closing in (module docstring)."""
        since, start, side = self._nf_since, self._nf_from, self._nf_dir
        suspects = []
        for i, n in enumerate(self.names):
            p = present.get(n)
            if p is None:
                continue  # silent: reported by the bus already
            gap = cmd[i] - p
            if abs(gap) <= FOLLOW_ERROR_RAD:
                since[i] = np.nan
                # flagged: back only once it moved (a command passing a stuck servo is no sign)
                if self._nf_flagged[i] and abs(p - self._nf_at[i]) >= FOLLOW_PROGRESS * FOLLOW_ERROR_RAD:
                    self._nf_flagged[i] = False
                    self.bus.log.recovered(
                        "following", n, f"joint {n!r} follows its goals again ({abs(gap):.3f} rad away)"
                    )
                continue
            if np.isnan(since[i]) or (p - start[i]) * side[i] >= FOLLOW_PROGRESS * FOLLOW_ERROR_RAD:
                since[i], start[i], side[i] = now, p, np.sign(gap)
                continue
            if not self._nf_flagged[i] and now - since[i] > self.follow_time_s[i]:
                suspects.append((i, n, p, gap))
        if not suspects:
            return
        health = self.bus.health()
        flagged = []
        for i, n, p, gap in suspects:
            if health.get(n, "ok") != "ok":
                continue  # a servo in a hardware-error state (torque off) is reported as that
            self._nf_flagged[i] = True
            self._nf_at[i] = p
            self.not_following += 1
            flagged.append(n)
            self.bus.log.note(
                "not_following",
                n,
                f"joint {n!r} does not follow its goals: at {p:+.3f} rad, goal {cmd[i]:+.3f} rad "
                f"({abs(gap):.3f} rad away, no progress for {now - since[i]:.2f} s; a following servo "
                f"closes in within {self.follow_time_s[i]:.2f} s): goals refused or torque lost?",
            )
        if flagged:
            self.bus.suspect(flagged)

    def _settled(self, present: dict[str, float] | None) -> bool:
        """Every answering servo within the neutral tolerance of its neutral angle."""
        if not present:
            return False
        tol = self.safety.neutral_tolerance_rad
        return all(
            abs(present[n] - self.limits.neutral_rad[i]) <= tol
            for i, n in enumerate(self.names)
            if n in present
        )

    def _resync(self, joints: list[str]) -> list[int]:
        """Joints that came back (reboot, reconnect) continue from where they really are."""
        present = self.bus.read_positions()
        idx = [i for i, n in enumerate(self.names) if n in joints and n in present]
        if idx:
            self.supervisor.resync(np.array(idx), np.array([present[self.names[i]] for i in idx]))
            self.resyncs += len(idx)
            self._nf_since[idx] = np.nan  # its command restarts where it is
            self._nf_at[idx] = np.inf  # and it counts as following again once it is close
        return idx

    # --------------------------------------------------------------- state
    def last_command(self) -> dict[str, float] | None:
        """{joint: rad} of the last command written to the bus, or None before the first. Any thread."""
        with self._state_lock:
            if self._last_cmd is None:
                return None
            return dict(zip(self.names, self._last_cmd.tolist()))

    def latencies_s(self) -> list[float]:
        """Frame origin (or arrival) to the first bus write that played the frame, seconds."""
        with self._state_lock:
            return list(self._latency_s)

    def present(self) -> dict[str, float]:
        """{joint: rad}: the latest position read back from each joint (from ``start`` on). Any thread."""
        with self._state_lock:
            return dict(self._present)

    def stats(self) -> dict:
        """The loop's counters and timings for the run's stats: writes and bus rate, clamps, limit /
        velocity / acceleration violations, faults and recoveries, health, latency, due-time error,
        period jitter and tracking error percentiles (``_ms`` / ``_rad`` keys). Any thread."""
        span = (self._last_write_s or 0.0) - (self._first_write_s or 0.0)
        with self._state_lock:  # the loop appends from its thread
            lat = list(self._latency_s)
            per = [abs(x) for x in self._period_err_s]
            trk = list(self._tracking_rad)
            due = list(self._due_error_s)
        sup = self.supervisor
        return {
            "kind": self.bus.kind,
            "joints": len(self.names),
            "phase": sup.phase,
            "bus_writes": self.writes,
            "bus_hz": (self.writes - 1) / span if span > 0 else 0.0,
            "clamped": sup.clamped,
            "clamps": {"by_cause": dict(sup.clamps_by_cause), "by_phase": dict(sup.clamps_by_phase)},
            "late_frames": sup.late_frames,
            "starved_ticks": sup.starved_ticks,
            "nan_held": sup.nan_held,
            "self_collisions_avoided": sup.self_collisions_avoided,
            "limit_violations": self.limit_violations,
            "velocity_violations": self.velocity_violations,
            "acceleration_violations": self.acceleration_violations,
            "resyncs": self.resyncs,
            "watchdog_trips": sup.watchdog_trips,
            "not_following": self.not_following,
            "not_following_now": [n for n, f in zip(self.names, self._nf_flagged) if f],
            "shutdown_timed_out": sup.shutdown_timed_out,
            "settle_timed_out": self.settle_timed_out,
            "deadline_misses": self.deadline_misses,
            "dropped_targets": self.dropped_targets,
            "recent_hz": self.recent_hz(),
            "faults": self.bus.fault_counts,
            "recoveries": self.bus.recovery_counts,
            "link": self.bus.link_state(self._clock()),
            "health": self.bus.health(),
            "latency_ms": {
                "p50": None if not lat else _pct(lat, 50) * 1e3,
                "p99": None if not lat else _pct(lat, 99) * 1e3,
                "n": len(lat),
            },
            # first bus write that played a frame with a due time, minus that due time: within
            # one control period when play-out follows the due times (constant latency)
            "due_error_ms": {
                "p50": None if not due else _pct(due, 50) * 1e3,
                "p99": None if not due else _pct(due, 99) * 1e3,
                "n": len(due),
            },
            "period_jitter_ms": {
                "p50": None if not per else _pct(per, 50) * 1e3,
                "p99": None if not per else _pct(per, 99) * 1e3,
            },
            "tracking_error_rad": {
                "p50": _pct(trk, 50),
                "p99": _pct(trk, 99),
                "max": max(trk) if trk else None,
            },
            "torque_off": self.torque_off_ok,
            "torque_off_unconfirmed": list(self.torque_off_unconfirmed),
            "running": self.running,
            "error": self.error,
        }
