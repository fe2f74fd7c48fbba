"""The safety layer between retargeted targets and a bus, in joint space (NumPy, no I/O, no clock).

Three pieces, all driven by explicit time stamps so that tests replay them exactly:

- ``SafetyFilter``: one command vector per control tick. Non-finite targets are replaced by
  the joint's last finite target (the command keeps easing toward the last safe value instead
  of stopping dead, which would break the acceleration limit); targets are clipped to the joint
  limits. It follows the target's *trajectory*: given the target's velocity it feeds that
  forward and brakes only the gap between command and target, so a target within the limits is
  followed exactly, with no lag (braking as if the target stood still made a moving joint trail
  by about v / (2 a): 60-70 ms on a 0.3 rad, 2 Hz sine at XM430-W350 limits). The step obeys
  the acceleration and velocity limits and a braking curve for each position limit (exact for
  the discrete steps), so every command it returns is inside [min_rad, max_rad], differs from
  the previous one by at most ``max_velocity_rad_s * dt``, and changes the velocity by at most
  ``max_acceleration_rad_s2 * dt``.
- ``Timeline``: the play-out of 30 fps frames (which may arrive in bursts, e.g. one model window
  of 4 frames at once) onto the control clock: with ``MotionFrame.due_s`` the target at wall time
  t is the pose of stream time t - L exactly (late frames: hold, never extrapolate, counted);
  without, a jitter buffer plays ``t_s + offset`` where ``offset`` tracks the latest arrival.
  Between frames a cubic Hermite curve (continuous velocity), with its velocity and acceleration
  for the filter.
- ``Supervisor``: the phases around the filter. ``waiting`` (hold the present positions until
  the first frame), ``ramp`` (minimum-jerk blend from where the servos are to the live target,
  at least ``startup_ramp_s`` and slow enough for ``ease_speed_fraction`` of the velocity
  limits), ``track``, ``watchdog`` (no frame for ``watchdog_ms``: ease to neutral; frames
  coming back ramp again), ``shutdown`` (ease to neutral, then ``done`` when every joint is
  within ``neutral_tolerance_rad`` and still, or after ``shutdown_timeout_s``). Clamps are
  counted by cause (position, velocity, acceleration) and by phase (ramp, tracking, ease).
  After every filter step, in every phase, the self-collision guard (``retarget_robot.collision``,
  the robot's ``safety.collision`` model) shortens a step that would bring two links closer than
  its margin (between braking and the filter's step, so every limit still holds; the filter
  continues from the command sent), counted in ``self_collisions_avoided``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from speechact.retarget_robot.description import JointConfig, SafetyConfig

CHANGED_TOL_RAD = 1e-3  # a command "changed by the filter" differs from its target by more than this
WAITING, RAMP, TRACK, WATCHDOG, SHUTDOWN, DONE = "waiting", "ramp", "track", "watchdog", "shutdown", "done"
PHASES = (WAITING, RAMP, TRACK, WATCHDOG, SHUTDOWN, DONE)
# Why the filter changed a command (``SafetyFilter.cause``), and the phases clamps are reported by.
CAUSE_POSITION, CAUSE_VELOCITY, CAUSE_ACCELERATION = 1, 2, 3
CAUSES = {CAUSE_POSITION: "position", CAUSE_VELOCITY: "velocity", CAUSE_ACCELERATION: "acceleration"}
CLAMP_PHASES = ("ramp", "tracking", "ease")


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits as arrays, in one bus's (or one robot's) joint order."""

    names: tuple[str, ...]
    min_rad: np.ndarray
    max_rad: np.ndarray
    max_velocity_rad_s: np.ndarray
    max_acceleration_rad_s2: np.ndarray
    neutral_rad: np.ndarray

    @classmethod
    def from_joints(cls, joints: tuple[JointConfig, ...] | list[JointConfig]) -> JointLimits:
        """The limits of ``joints`` (names, min / max rad, velocity rad/s, acceleration rad/s^2, neutral
        rad), in the given order, as float64 arrays."""
        a = lambda key: np.array([getattr(j, key) for j in joints], dtype=np.float64)  # noqa: E731
        return cls(
            tuple(j.name for j in joints),
            a("min_rad"),
            a("max_rad"),
            a("max_velocity_rad_s"),
            a("max_acceleration_rad_s2"),
            a("neutral_rad"),
        )

    def __len__(self) -> int:
        return len(self.names)

    def within(self, q: np.ndarray, eps: float = 1e-9) -> np.ndarray:
        """Mask of joints whose value is inside the limits."""
        return (q >= self.min_rad - eps) & (q <= self.max_rad + eps)


def _clip(x, lo, hi):
    """np.clip without its per-call overhead (a few microseconds, 10 calls a tick)."""
    return np.minimum(np.maximum(x, lo), hi)


def _v_stop(dist: np.ndarray, accel: np.ndarray, dt: float) -> np.ndarray:
    """The fastest speed from which a joint still stops within ``dist``, braking by ``accel * dt``
    per control step: the largest v whose steps v, v - a dt, v - 2 a dt, ... (while > 0) cover at
    most ``dist``. Exact for the discrete steps: from v = (m + f) a dt (m whole, 0 <= f < 1) they
    cover a dt^2 (m + 1)(m / 2 + f). Braking by a dt from a speed on or under this curve lands on
    or under it again one step later (the curve is closed under one step), so a command kept
    under it always stops in time without exceeding ``accel``."""
    u = accel * dt * dt
    x = np.maximum(dist, 0.0) / u
    m = np.floor((np.sqrt(1.0 + 8.0 * x) - 1.0) / 2.0)
    m = np.where(m * (m + 1.0) / 2.0 > x, m - 1.0, m)  # rounding of the square root
    f = _clip(x / (m + 1.0) - m / 2.0, 0.0, 1.0)
    return (m + f) * accel * dt


class SafetyFilter:
    """Position, velocity and acceleration limits on every command; NaN/inf -> hold.

    dt_s: the control period. ``reset(q)`` sets the starting command (clipped into the limits);
    ``step(target, speed_scale, target_velocity, target_acceleration)`` returns the next command.

    Trajectory following: with ``target_velocity`` (the target's own velocity at this tick, a
    backward difference over one period), the filter plans *relative to the moving target*: it
    feeds the target's velocity forward and brakes only the gap between command and target (so a
    feasible target is followed exactly, with no lag, and an infeasible one is caught up with as
    fast as the limits allow, without overshoot). Without it the target is taken as standing
    still (the behaviour before trajectory following: a moving joint trails by about v/(2a)).

    Guarantees, whatever the inputs: every command is inside [min_rad, max_rad]; it differs from
    the previous one by at most ``max_velocity_rad_s * dt``; its velocity differs from the
    previous velocity by at most ``max_acceleration_rad_s2 * dt`` (``speed_scale`` < 1 scales
    the plan, but slowing down to the scaled speed uses the full acceleration, never a jump);
    and the joint is never so fast that it could not stop at a position limit.

    After each step: ``changed`` (the command differs from the requested target by more than
    ``CHANGED_TOL_RAD``), ``held`` (target not finite), ``cause`` (per joint: 0 = not changed,
    else why: ``CAUSE_POSITION`` target outside the limits or braking for a limit,
    ``CAUSE_VELOCITY``, ``CAUSE_ACCELERATION`` the acceleration limit or the braking curve) and
    ``hard_cause`` (the same codes where the *unscaled* limits bound the step: what overrides a
    slowed plan such as the ease to neutral).
    """

    def __init__(self, limits: JointLimits, dt_s: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self.limits = limits
        self.dt_s = float(dt_s)
        n = len(limits)
        self.q = limits.neutral_rad.copy()
        self.v = np.zeros(n)
        self.last_safe = self.q.copy()
        self.changed = np.zeros(n, dtype=bool)  # last step: command differs from the target
        self.held = np.zeros(n, dtype=bool)  # last step: target was not finite
        self.cause = np.zeros(n, dtype=np.int8)
        self.hard_cause = np.zeros(n, dtype=np.int8)
        self._a_hard2 = np.concatenate([limits.max_acceleration_rad_s2] * 2)

    def reset(self, q_rad: np.ndarray, joints: np.ndarray | None = None) -> None:
        """Start from ``q_rad`` (e.g. present positions), at rest. ``joints``: only these indices."""
        lim = self.limits
        idx = slice(None) if joints is None else joints
        q = np.asarray(q_rad, dtype=np.float64)
        q = np.where(np.isfinite(q), q, lim.neutral_rad[idx] if joints is not None else lim.neutral_rad)
        q = np.clip(q, lim.min_rad[idx], lim.max_rad[idx])
        self.q[idx] = q
        self.v[idx] = 0.0
        self.last_safe[idx] = q

    def step(
        self,
        target_rad: np.ndarray,
        speed_scale: float = 1.0,
        target_velocity: np.ndarray | None = None,
        target_acceleration: np.ndarray | None = None,
    ) -> np.ndarray:
        """The next command (a new array) toward ``target_rad``; velocity/acceleration scaled.

        target_velocity, target_acceleration (rad/s, rad/s^2, optional): the target's own motion
        at this tick; non-finite entries count as 0.
        """
        lim, dt = self.limits, self.dt_s
        lo, hi = lim.min_rad, lim.max_rad
        t = np.array(target_rad, dtype=np.float64)
        bad = ~np.isfinite(t)
        t[bad] = self.last_safe[bad]
        self.last_safe[~bad] = t[~bad]
        requested = t.copy()
        t = _clip(t, lo, hi)
        outside = t != requested
        v_hard, a_hard = lim.max_velocity_rad_s, lim.max_acceleration_rad_s2
        vmax = v_hard * speed_scale
        amax = a_hard * speed_scale
        if target_velocity is None:
            vt = np.zeros_like(t)
        else:
            vt = np.array(target_velocity, dtype=np.float64)
            vt[bad | ~np.isfinite(vt)] = 0.0
            vt = _clip(vt, -vmax, vmax)
            # a target held at a limit does not move on past it
            vt[((t >= hi) & (vt > 0)) | ((t <= lo) & (vt < 0))] = 0.0
        a_rel = amax
        if target_acceleration is not None:
            at = np.abs(np.array(target_acceleration, dtype=np.float64))
            at[bad | ~np.isfinite(at)] = 0.0
            # what is left to close the gap while also following the target's own acceleration
            a_rel = _clip(amax - at, 0.25 * amax, amax)
        # The gap to close beyond moving with the target this step, braked so that the command
        # meets the target at the target's velocity (relative braking curve).
        q, v = self.q, self.v
        gap = t - q - vt * dt
        dist = np.abs(gap)
        v_des = vt + np.sign(gap) * np.minimum(dist / dt, _v_stop(dist, a_rel, dt))
        v1 = _clip(v_des, v - amax * dt, v + amax * dt)
        v2 = _clip(v1, -vmax, vmax)
        # slowing down to a scaled speed never brakes harder than the real limit
        v3 = _clip(v2, v - a_hard * dt, v + a_hard * dt)
        # never so fast that the joint could not stop at a position limit (both sides at once)
        n = len(q)
        room = _v_stop(np.concatenate([q - lo, hi - q]), self._a_hard2, dt)
        v4 = _clip(v3, -room[:n], room[n:])
        q_new = _clip(q + v4 * dt, lo, hi)
        self.v = (q_new - q) / dt
        self.q = q_new
        self.changed = np.abs(q_new - requested) > CHANGED_TOL_RAD
        self.held = bad
        braked = v4 != v3
        why = np.where(
            outside | braked, CAUSE_POSITION, np.where(v2 != v1, CAUSE_VELOCITY, CAUSE_ACCELERATION)
        )
        self.cause = np.where(self.changed, why, 0).astype(np.int8)
        self.hard_cause = np.where(braked, CAUSE_POSITION, np.where(v3 != v2, CAUSE_ACCELERATION, 0)).astype(
            np.int8
        )
        return q_new.copy()


def _hermite(t0, p0, m0, t1, p1, m1, tau):
    """Cubic Hermite between (t0, p0) and (t1, p1) with end tangents m0, m1 (per second)."""
    h = t1 - t0
    s = (tau - t0) / h
    s2, s3 = s * s, s * s * s
    return (
        (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * h * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * h * m1
    )


class Timeline:
    """Jitter buffer + interpolation of frame targets onto the control clock.

    push(t_s, q, arrival_s, due_s): a frame's stream time, its target vector, when it arrived
    (host monotonic seconds) and, optionally, when it is due (``MotionFrame.due_s``).

    Play-out: the target at host time ``now`` is the pose of stream time ``tau = now - offset``.

    - With due times (a constant-latency stream), ``offset = due_s - t_s`` exactly: the command
      at wall time t is the pose of audio time t - L, whatever the arrival jitter. A frame that
      comes after its due time is counted (``late_frames``); while the next frame is missing the
      last one is held (never extrapolated) and each such tick is counted (``starved_ticks``).
    - Without (``due_s`` None): the offset follows the largest recent ``arrival_s - t_s`` plus one
      frame period (interpolating toward the next frame needs it to be there: one frame, 33 ms,
      of added latency): it rises at once when frames come later than expected, and falls slowly
      (``relax``, seconds per second) when they come early, so play-out never jumps forward.

    Between frames the target is a cubic Hermite curve through the frames (tangents from the
    neighbouring frames, one-sided at the ends of what has arrived), so its
    velocity is continuous: a joint can follow it exactly where the limits allow.
    ``sample(now)`` gives (tau, target); ``sample_motion(now, dt)`` also gives the target's
    velocity and acceleration over the last control periods (backward differences on the curve).
    """

    def __init__(self, n: int, *, window: int = 45, relax: float = 0.02, period_s: float = 1 / 30) -> None:
        self.n = n
        self.period_s = period_s
        self.window = window
        self.relax = relax
        self.frames: deque[tuple[float, np.ndarray]] = deque()
        self._late: deque[float] = deque(maxlen=window)
        self.offset_s: float | None = None
        self.due_offset_s: float | None = None
        self._last_sample_s: float | None = None
        self.last_arrival_s: float | None = None
        self.late_frames = 0
        self.starved_ticks = 0
        self._curve: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def clear(self) -> None:
        """Forget every frame and the play-out offset (a new stream starts over); the late-frame and
        starved-tick counters are kept."""
        self.frames.clear()
        self._curve = None
        self._late.clear()
        self.offset_s = None
        self.due_offset_s = None
        self._last_sample_s = None

    def push(self, t_s: float, q: np.ndarray, arrival_s: float, due_s: float | None = None) -> None:
        """Add the frame of stream time ``t_s`` (``q``: targets, rad) that arrived at host time
        ``arrival_s``. With ``due_s`` the offset becomes ``due_s - t_s`` (and a frame arriving after its
        due time is counted late); without, the offset rises at once to the largest recent lateness plus
        one period. A stream time that goes back clears the timeline first."""
        if self.frames and t_s <= self.frames[-1][0]:
            self.clear()  # the stream clock went back (a new stream): start over
        if self.frames:
            self.period_s = min(max(t_s - self.frames[-1][0], 1e-3), 1.0)
        self.frames.append((float(t_s), np.asarray(q, dtype=np.float64)))
        self._curve = None
        self.last_arrival_s = arrival_s
        if due_s is not None and np.isfinite(due_s):
            self.due_offset_s = float(due_s) - float(t_s)
            self.offset_s = self.due_offset_s
            if arrival_s > due_s:
                self.late_frames += 1
            return
        self.due_offset_s = None
        # Interpolating toward frame k+1 needs it to have arrived: play t_s one period late.
        self._late.append(arrival_s - t_s + self.period_s)
        target = max(self._late)
        if self.offset_s is None or target > self.offset_s:
            self.offset_s = target

    def _advance(self, now_s: float) -> float:
        """tau for ``now_s`` (moves the relaxing offset of arrival-based play-out)."""
        if self.due_offset_s is not None:
            self._last_sample_s = now_s
            return now_s - self.due_offset_s
        if self._last_sample_s is not None:
            dt = max(0.0, now_s - self._last_sample_s)
            floor = max(self._late) if self._late else self.offset_s
            self.offset_s = max(floor, self.offset_s - self.relax * dt)
        self._last_sample_s = now_s
        return now_s - self.offset_s

    def _drop_played(self, tau_keep: float) -> None:
        # keep two frames at or before tau_keep: the tangent at the current segment's start
        frames = self.frames
        while len(frames) >= 3 and frames[2][0] <= tau_keep:
            frames.popleft()
            self._curve = None

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(times (F,), targets (F, n), tangents (F, n)), rebuilt only when the frames change.

        Tangents: central differences (one-sided at the ends; where the central one is not
        finite, a finite one-sided one)."""
        if self._curve is None:
            t = np.array([f[0] for f in self.frames])
            p = np.array([f[1] for f in self.frames])
            with np.errstate(invalid="ignore", over="ignore"):
                if len(t) == 1:
                    m = np.zeros_like(p)
                else:
                    sec = (p[1:] - p[:-1]) / (t[1:] - t[:-1])[:, None]  # (F-1, n)
                    m = np.empty_like(p)
                    m[0], m[-1] = sec[0], sec[-1]
                    if len(t) > 2:
                        central = (p[2:] - p[:-2]) / (t[2:] - t[:-2])[:, None]
                        one_sided = np.where(np.isfinite(sec[1:]), sec[1:], sec[:-1])
                        m[1:-1] = np.where(np.isfinite(central), central, one_sided)
            self._curve = (t, p, m)
        return self._curve

    def _at_many(self, taus: np.ndarray) -> tuple[np.ndarray, bool]:
        """(targets at each tau (k, n), True when taus[0] is past the last frame in: held)."""
        t, p, m = self._arrays()
        held = bool(taus[0] > t[-1])
        if len(t) == 1:
            return np.repeat(p[:1], len(taus), axis=0), held
        i = np.minimum(np.maximum(np.searchsorted(t, taus, side="right") - 1, 0), len(t) - 2)
        x = np.minimum(np.maximum(taus, t[0]), t[-1])[:, None]  # hold outside what has arrived
        t0, t1 = t[i][:, None], t[i + 1][:, None]
        p0, p1, m0, m1 = p[i], p[i + 1], m[i], m[i + 1]
        if not (np.isfinite(m0).all() and np.isfinite(m1).all()):
            sec = (p1 - p0) / (t1 - t0)
            m0 = np.where(np.isfinite(m0), m0, sec)
            m1 = np.where(np.isfinite(m1), m1, sec)
        # at a frame's own time the curve is exactly that frame's value (s = 0 or 1)
        return _hermite(t0, p0, m0, t1, p1, m1, x), held

    def _at(self, tau: float) -> tuple[np.ndarray, bool]:
        """(target at tau, True when tau is past the last frame that has arrived: held)."""
        q, held = self._at_many(np.array([tau]))
        return q[0], held

    def sample(self, now_s: float) -> tuple[float, np.ndarray] | None:
        """(stream time, target) to command at ``now_s``; None before the first frame."""
        out = self.sample_motion(now_s, None)
        return None if out is None else (out[0], out[1])

    def sample_motion(
        self, now_s: float, dt_s: float | None
    ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray] | None:
        """(tau, target, velocity, acceleration) at ``now_s``; the motion from backward differences
        over ``dt_s`` (zeros when ``dt_s`` is None). None before the first frame."""
        if not self.frames or self.offset_s is None:
            return None
        tau = self._advance(now_s)
        h = dt_s or 0.0
        self._drop_played(tau - 2.0 * h)
        with np.errstate(invalid="ignore", over="ignore"):  # inf targets become NaN: held downstream
            qs, held = self._at_many(np.array([tau, tau - h, tau - 2.0 * h]))
            if held:
                self.starved_ticks += 1
            q, q1, q2 = qs
            if not h:
                z = np.zeros(self.n)
                return tau, q, z, z
            v = (q - q1) / h
            a = (q - 2.0 * q1 + q2) / (h * h)
        return tau, q, v, a


def min_jerk(s: float) -> float:
    """0 -> 1 with zero velocity and acceleration at both ends."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def min_jerk_rate(s: float) -> float:
    """d min_jerk / ds."""
    s = min(max(s, 0.0), 1.0)
    return 30.0 * s * s * (1.0 - s) * (1.0 - s)


class Supervisor:
    """Start-up ramp, tracking, watchdog and shutdown around one ``SafetyFilter``.

    All methods take the host time ``now_s`` explicitly; the control loop calls ``tick`` once
    per period and sends the returned command to the bus. While ramping and tracking the filter
    follows the target's trajectory (its velocity and acceleration from the timeline).

    Clamps (joint-commands the filter changed) are counted by cause (``clamps_by_cause``:
    position, velocity, acceleration) and by phase (``clamps_by_phase``): ``ramp`` and
    ``tracking`` count commands that differ from the target; ``ease`` (watchdog and shutdown,
    whose own plan is slowed to ``ease_speed_fraction``) counts steps where the unscaled limits
    had to override that plan (braking from full speed, a position limit). ``clamped`` is the
    tracking count alone.
    """

    def __init__(
        self,
        limits: JointLimits,
        safety: SafetyConfig,
        dt_s: float,
        *,
        follow_trajectory: bool = True,
    ) -> None:
        self.limits = limits
        self.safety = safety
        self.follow_trajectory = follow_trajectory  # False: targets taken as standing still (benchmarks)
        self.filter = SafetyFilter(limits, dt_s)
        self.guard = self._make_guard(getattr(safety, "collision", None))
        self.self_collisions_avoided = 0  # ticks whose command the self-collision guard shortened
        self.timeline = Timeline(len(limits))
        self.phase = WAITING
        self._phase_start_s = 0.0
        self._ramp_from = limits.neutral_rad.copy()
        self._ramp_s = safety.startup_ramp_s
        self.tau_s: float | None = None  # stream time of the last command
        self.shutdown_timed_out = False
        self.clamped = 0  # joint-commands the filter changed while tracking
        self.nan_held = 0  # joint-commands whose target was NaN/inf
        self.watchdog_trips = 0
        self.phase_counts = {p: 0 for p in PHASES}
        self.clamps_by_cause = {name: 0 for name in CAUSES.values()}
        self.clamps_by_phase = {p: 0 for p in CLAMP_PHASES}

    def _make_guard(self, model):
        """The self-collision guard of these joints (None without a model, or none to check)."""
        if model is None or not model.enabled or not set(self.limits.names) <= set(model.joint_names):
            return None
        from speechact.retarget_robot.collision import CollisionGuard

        guard = CollisionGuard(model, self.limits.names)
        return guard if guard.active else None

    def _step(self, target, speed_scale=1.0, velocity=None, acceleration=None) -> np.ndarray:
        """One filter step, then the self-collision guard (``retarget_robot.collision``): a step
        that would bring two links closer than the margin is shortened (between braking and the
        filter's step, so every limit still holds) and the filter continues from the command sent."""
        f = self.filter
        q0, v0 = f.q, f.v
        cmd = f.step(target, speed_scale, velocity, acceleration)
        if self.guard is None:
            return cmd
        lim = self.limits
        safe, acted = self.guard.apply(
            q0, v0, cmd, lim.max_acceleration_rad_s2, f.dt_s, lim.min_rad, lim.max_rad
        )
        if acted:
            self.self_collisions_avoided += 1
            f.q = safe.copy()
            f.v = (safe - q0) / f.dt_s
            return safe.copy()
        return cmd

    @property
    def late_frames(self) -> int:
        """Frames that arrived after their due time (constant-latency play-out)."""
        return self.timeline.late_frames

    @property
    def starved_ticks(self) -> int:
        """Ticks that held the last frame because the next one had not arrived."""
        return self.timeline.starved_ticks

    def _count_clamps(self, phase: str, codes: np.ndarray) -> int:
        n = int(np.count_nonzero(codes))
        if n:
            self.clamps_by_phase[phase] += n
            for code, name in CAUSES.items():
                self.clamps_by_cause[name] += int(np.count_nonzero(codes == code))
        return n

    def start(self, present_rad: np.ndarray, now_s: float) -> None:
        """Begin from the servos' present positions (holding them until the first frame)."""
        self.filter.reset(present_rad)
        self._set_phase(WAITING, now_s)

    def resync(self, joints: np.ndarray, present_rad: np.ndarray) -> None:
        """Some joints were re-enabled (fault recovery): continue them from where they are, at rest."""
        self.filter.reset(present_rad, joints=np.asarray(joints))

    def push(self, t_s: float, target_rad: np.ndarray, now_s: float, due_s: float | None = None) -> None:
        """A new frame's target (stream time ``t_s``) arrived at ``now_s``; ``due_s``: when it is
        to be presented (``MotionFrame.due_s``; None = play out from the arrival times)."""
        self.timeline.push(t_s, target_rad, now_s, due_s)
        if self.phase in (WAITING, WATCHDOG):
            self._begin_ramp(now_s)

    def begin_shutdown(self, now_s: float) -> None:
        """Start easing every joint to neutral (phase ``shutdown``; ``done`` follows once they are there,
        or after ``shutdown_timeout_s``). A no-op once shutting down or done."""
        if self.phase not in (SHUTDOWN, DONE):
            self._set_phase(SHUTDOWN, now_s)

    @property
    def done(self) -> bool:
        """True once the shutdown ease has finished (phase ``done``)."""
        return self.phase == DONE

    def _set_phase(self, phase: str, now_s: float) -> None:
        self.phase = phase
        self._phase_start_s = now_s

    def _begin_ramp(self, now_s: float) -> None:
        self._ramp_from = self.filter.q.copy()
        self._set_phase(RAMP, now_s)
        self._ramp_s = None  # sized on the first ramp tick, when the target is known

    def tick(self, now_s: float) -> np.ndarray:
        """The next command (inside the limits, within the velocity limit of the previous one)."""
        s = self.safety
        lim = self.limits
        frac = s.ease_speed_fraction
        last_arrival = self.timeline.last_arrival_s
        if self.phase in (RAMP, TRACK) and (
            last_arrival is None or now_s - last_arrival > s.watchdog_ms / 1000.0
        ):
            self.watchdog_trips += 1
            self._set_phase(WATCHDOG, now_s)
        elif self.phase == WAITING and now_s - self._phase_start_s > s.watchdog_ms / 1000.0:
            self.watchdog_trips += 1
            self._set_phase(WATCHDOG, now_s)
        self.phase_counts[self.phase] += 1

        if self.phase == WAITING:
            return self._step(self.filter.q, 1.0)
        if self.phase in (WATCHDOG, SHUTDOWN):
            cmd = self._step(lim.neutral_rad, frac)
            self._count_clamps("ease", self.filter.hard_cause)
            if self.phase == SHUTDOWN:
                still = np.abs(self.filter.v) < s.neutral_tolerance_rad / max(self.filter.dt_s, 1e-3)
                at = np.abs(cmd - lim.neutral_rad) <= s.neutral_tolerance_rad
                if (at & still).all():
                    self._set_phase(DONE, now_s)
                elif now_s - self._phase_start_s > s.shutdown_timeout_s:
                    self.shutdown_timed_out = True
                    self._set_phase(DONE, now_s)
            return cmd
        if self.phase == DONE:
            return self._step(self.filter.q, frac)

        sampled = self.timeline.sample_motion(now_s, self.filter.dt_s)
        assert sampled is not None  # RAMP and TRACK begin with a frame
        self.tau_s, live, live_v, live_a = sampled
        if not self.follow_trajectory:
            live_v = live_a = None
        nonfinite = ~np.isfinite(live)
        self.nan_held += int(nonfinite.sum())
        if self.phase == RAMP:
            safe_live = np.where(nonfinite, self._ramp_from, np.clip(live, lim.min_rad, lim.max_rad))
            if self._ramp_s is None:
                need = np.abs(safe_live - self._ramp_from) / (frac * lim.max_velocity_rad_s)
                self._ramp_s = max(s.startup_ramp_s, float(need.max()) * 1.875)  # min-jerk peak speed
            x = (now_s - self._phase_start_s) / self._ramp_s
            a = min_jerk(x)
            target = self._ramp_from + a * (safe_live - self._ramp_from)
            target[nonfinite] = np.nan
            rate = min_jerk_rate(x) / self._ramp_s if x < 1.0 else 0.0
            if self.follow_trajectory:
                velocity = rate * (safe_live - self._ramp_from) + a * live_v
                cmd = self._step(target, 1.0, velocity, a * live_a)
            else:
                cmd = self._step(target, 1.0)
            self._count_clamps("ramp", np.where(nonfinite, 0, self.filter.cause))
            if a >= 1.0:
                self._set_phase(TRACK, now_s)
            return cmd
        cmd = self._step(live, 1.0, live_v, live_a)
        self.clamped += self._count_clamps("tracking", np.where(nonfinite, 0, self.filter.cause))
        return cmd
