"""Safety filter, timeline and supervisor: limits always hold; ramp, watchdog and shutdown behave."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from speechact.retarget_robot.description import SafetyConfig, example_robot_path, load_robot
from speechact.retarget_robot.safety import (
    DONE,
    RAMP,
    SHUTDOWN,
    TRACK,
    WAITING,
    WATCHDOG,
    JointLimits,
    SafetyFilter,
    Supervisor,
    Timeline,
)

DT = 0.01
ROBOT = load_robot(example_robot_path("dxl_upper_body"))
LIMITS = JointLimits.from_joints(ROBOT.joints)
N = len(LIMITS)


def _check(cmds: np.ndarray, dt: float = DT, lim: JointLimits = LIMITS, *, at_rest: bool = False) -> None:
    """Inside the limits, within the velocity limit and within the acceleration limit at every
    step; ``at_rest``: the first row is a reset position (velocity 0 before it)."""
    assert np.isfinite(cmds).all()
    assert (cmds >= lim.min_rad - 1e-12).all() and (cmds <= lim.max_rad + 1e-12).all()
    if len(cmds) > 1:
        v = np.diff(cmds, axis=0) / dt
        assert (np.abs(v) <= lim.max_velocity_rad_s * (1 + 1e-9) + 1e-12).all(), np.abs(v).max(axis=0)
        if at_rest:
            v = np.vstack([np.zeros(cmds.shape[1]), v])
        # rounding: q is a sum of steps, so v carries ~1e-16 * |q| / dt of error per step
        tol = 1e-9 * lim.max_acceleration_rad_s2 + 4e-15 / dt**2
        acc = np.abs(np.diff(v, axis=0)) / dt
        assert (acc <= lim.max_acceleration_rad_s2 + tol).all(), (
            acc.max(axis=0),
            lim.max_acceleration_rad_s2,
        )


def test_filter_respects_velocity_and_acceleration_and_stops_at_target():
    f = SafetyFilter(LIMITS, DT)
    f.reset(LIMITS.neutral_rad)
    target = LIMITS.neutral_rad + 0.8 * (LIMITS.max_rad - LIMITS.neutral_rad)
    cmds = np.array([f.step(target) for _ in range(400)])
    _check(cmds)
    v = np.diff(np.vstack([LIMITS.neutral_rad, cmds]), axis=0) / DT
    acc = np.abs(np.diff(np.vstack([np.zeros(N), v]), axis=0)) / DT
    assert (acc <= LIMITS.max_acceleration_rad_s2 * (1 + 1e-6)).all()
    np.testing.assert_allclose(cmds[-1], target, atol=1e-9)
    overshoot = (cmds - target) * np.sign(target - LIMITS.neutral_rad)
    assert overshoot.max() < 1e-3


def test_filter_holds_last_safe_target_on_nan_and_inf():
    f = SafetyFilter(LIMITS, DT)
    f.reset(LIMITS.neutral_rad)
    good = np.clip(LIMITS.neutral_rad + 0.1, LIMITS.min_rad, LIMITS.max_rad)
    for _ in range(200):
        f.step(good)
    bad = good.copy()
    bad[0], bad[1] = np.nan, np.inf
    for _ in range(50):
        out = f.step(bad)
    assert f.held[0] and f.held[1] and not f.held[2:].any()
    np.testing.assert_allclose(out, good, atol=1e-9)


def test_out_of_range_targets_are_clamped_and_counted():
    # the filter's clamping alone: every joint at its far limit brings the right hand within the
    # self-collision margin of the torso, where the guard stops short (tests/retarget_robot/
    # test_collision.py::test_far_limits_are_stopped_short_by_the_guard)
    sup = Supervisor(LIMITS, dataclasses.replace(ROBOT.safety, collision=None), DT)
    sup.start(LIMITS.neutral_rad, 0.0)
    t = 0.0
    far = LIMITS.max_rad + 5.0
    cmds = []
    for k in range(1000):  # the ramp to the far limits takes ~5.5 s at ease speed
        t = k * DT
        if k % 3 == 0:
            sup.push(k * DT, far, t)
        cmds.append(sup.tick(t))
    _check(np.array(cmds))
    assert sup.phase == TRACK
    np.testing.assert_allclose(cmds[-1], LIMITS.max_rad, atol=1e-9)
    assert sup.clamped > 0


def _run(sup, frames, t_end, shutdown_at=None, dt=DT):
    """frames: list of (arrival_s, t_s, q). Returns commands (ticks,) and phases."""
    frames = sorted(frames, key=lambda f: f[0])
    cmds, phases, i, k = [], [], 0, 0
    while True:
        now = k * dt
        if now > t_end:
            break
        while i < len(frames) and frames[i][0] <= now:
            sup.push(frames[i][1], frames[i][2], frames[i][0])
            i += 1
        if shutdown_at is not None and now >= shutdown_at:
            sup.begin_shutdown(now)
        cmds.append(sup.tick(now))
        phases.append(sup.phase)
        k += 1
        if sup.done:
            break
    return np.array(cmds), phases


values = st.one_of(
    st.floats(-3.0, 3.0),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e6, -1e6, 1e300]),
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    present=st.lists(st.floats(-4.0, 4.0), min_size=N, max_size=N),
    frame_values=st.lists(st.lists(values, min_size=N, max_size=N), min_size=1, max_size=40),
    gaps=st.lists(st.floats(0.0, 0.5), min_size=40, max_size=40),
    shutdown_at=st.one_of(st.none(), st.floats(0.0, 4.0)),
)
def test_no_command_outside_limits_or_above_velocity(present, frame_values, gaps, shutdown_at):
    """Property: whatever the frames (NaN, inf, extreme) and their timing, commands stay safe."""
    sup = Supervisor(LIMITS, ROBOT.safety, DT)
    sup.start(np.array(present), 0.0)
    frames, t_arr = [], 0.0
    for i, q in enumerate(frame_values):
        t_arr += gaps[i]
        frames.append((t_arr, i / 30.0, np.array(q, dtype=np.float64)))
    cmds, _ = _run(sup, frames, t_end=6.0, shutdown_at=shutdown_at)
    first = np.clip(
        np.where(np.isfinite(present), present, LIMITS.neutral_rad), LIMITS.min_rad, LIMITS.max_rad
    )
    _check(np.vstack([first, cmds]), at_rest=True)  # position, velocity and acceleration


def test_startup_ramp_from_present_position():
    present = np.clip(LIMITS.neutral_rad - 0.4, LIMITS.min_rad, LIMITS.max_rad)
    target = np.clip(LIMITS.neutral_rad + 0.3, LIMITS.min_rad, LIMITS.max_rad)
    sup = Supervisor(LIMITS, ROBOT.safety, DT)
    sup.start(present, 0.0)
    frames = [(0.2 + i / 30, i / 30, target) for i in range(150)]
    cmds, phases = _run(sup, frames, t_end=5.0)
    _check(cmds)
    np.testing.assert_allclose(cmds[0], present, atol=1e-9)  # holds the present position first
    assert phases[0] == WAITING and RAMP in phases and phases[-1] == TRACK
    ramp_ticks = phases.count(RAMP)
    assert ramp_ticks * DT >= ROBOT.safety.startup_ramp_s - DT
    np.testing.assert_allclose(cmds[-1], target, atol=1e-6)
    peak = (np.abs(np.diff(cmds[: phases.index(TRACK)], axis=0)) / DT).max(axis=0)
    assert (peak <= ROBOT.safety.ease_speed_fraction * LIMITS.max_velocity_rad_s * 1.05 + 1e-9).all()


def test_watchdog_eases_to_neutral_and_resumes():
    target = np.clip(LIMITS.neutral_rad + 0.3, LIMITS.min_rad, LIMITS.max_rad)
    sup = Supervisor(LIMITS, ROBOT.safety, DT)
    sup.start(LIMITS.neutral_rad, 0.0)
    frames = [(i / 30, i / 30, target) for i in range(60)]  # 2 s of frames, then silence
    frames += [(6.0 + i / 30, 6.0 + i / 30, target) for i in range(90)]  # back after 4 s
    cmds, phases = _run(sup, frames, t_end=9.0)
    _check(cmds)
    gap_end = int(5.9 / DT)
    assert phases[gap_end] == WATCHDOG
    np.testing.assert_allclose(cmds[gap_end], LIMITS.neutral_rad, atol=ROBOT.safety.neutral_tolerance_rad)
    first_watchdog = phases.index(WATCHDOG)
    silence = (first_watchdog * DT) - (59 / 30)
    assert silence == pytest.approx(ROBOT.safety.watchdog_ms / 1000.0, abs=2 * DT)
    assert phases[-1] == TRACK and sup.watchdog_trips == 1
    np.testing.assert_allclose(cmds[-1], target, atol=1e-6)


def test_shutdown_reaches_neutral_then_done():
    target = np.clip(LIMITS.neutral_rad + 0.5, LIMITS.min_rad, LIMITS.max_rad)
    sup = Supervisor(LIMITS, ROBOT.safety, DT)
    sup.start(LIMITS.neutral_rad, 0.0)
    frames = [(i / 30, i / 30, target) for i in range(300)]
    cmds, phases = _run(sup, frames, t_end=20.0, shutdown_at=3.0)
    _check(cmds)
    assert phases[-1] == DONE and SHUTDOWN in phases and not sup.shutdown_timed_out
    assert np.abs(cmds[-1] - LIMITS.neutral_rad).max() <= ROBOT.safety.neutral_tolerance_rad


def test_shutdown_times_out_when_it_cannot_reach_neutral():
    slow = SafetyConfig(shutdown_timeout_s=0.2, ease_speed_fraction=0.05)
    target = np.clip(LIMITS.neutral_rad + 0.5, LIMITS.min_rad, LIMITS.max_rad)
    sup = Supervisor(LIMITS, slow, DT)
    sup.start(target, 0.0)
    cmds, phases = _run(sup, [], t_end=5.0, shutdown_at=0.0)
    assert phases[-1] == DONE and sup.shutdown_timed_out
    assert len(cmds) <= int(0.2 / DT) + 3


def test_timeline_smooths_bursts_of_frames():
    """Frames in bursts of 4 every 133 ms (one model window) play out evenly at the control rate."""
    tl = Timeline(1)
    out, sent = [], 0
    for k in range(int(3.0 / DT)):
        now = k * DT
        while (sent // 4 + 1) * 4 / 30 <= now + 1e-9:  # window sent//4 has ended: its 4 frames arrive
            for i in range(sent, sent + 4):
                tl.push(i / 30, np.array([i / 30]), now)
            sent += 4
        s = tl.sample(now)
        if s is not None:
            out.append(s[1][0])
    out = np.array(out[60:])
    steps = np.diff(out)
    assert (steps >= -1e-12).all()  # never goes backwards
    assert steps.max() < 2.5 * DT  # no jumps: the 1 unit/s ramp moves ~DT per tick
    assert steps.mean() == pytest.approx(DT, rel=0.1)


def test_timeline_interpolates_between_frames():
    tl = Timeline(2)
    tl.push(0.0, np.array([0.0, 1.0]), 10.0)
    tl.push(1 / 30, np.array([1.0, 1.0]), 10.0)  # burst: offset follows the first frame
    tau, q = tl.sample(10.0 + 1.5 / 30)  # played one frame late, so frame 1 is there to aim at
    assert tau == pytest.approx(0.5 / 30)
    np.testing.assert_allclose(q, [0.5, 1.0])


def _one_joint(v: float, a: float, lo: float = -1.0, hi: float = 1.0) -> JointLimits:
    return JointLimits(("j",), np.array([lo]), np.array([hi]), np.array([v]), np.array([a]), np.zeros(1))


def _sine_response(freq_hz, amp, lim, *, follow=True, latency_s=0.2, t_end=6.0):
    """A 30 fps sine played out with due times (latency L): (commands, stream times, gain, lag s)."""
    sup = Supervisor(lim, SafetyConfig(), DT, follow_trajectory=follow)
    sup.start(np.zeros(len(lim)), 0.0)
    frames = [
        (i / 30, np.full(len(lim), amp * np.sin(2 * np.pi * freq_hz * i / 30)))
        for i in range(int(t_end * 30))
    ]
    cmds, taus, i = [], [], 0
    for k in range(int(t_end / DT)):
        now = k * DT
        while i < len(frames) and frames[i][0] + latency_s - 0.1 <= now:  # each 100 ms before due
            sup.push(frames[i][0], frames[i][1], now, frames[i][0] + latency_s)
            i += 1
        cmds.append(sup.tick(now))
        taus.append(np.nan if sup.tau_s is None else sup.tau_s)
    cmds, taus = np.array(cmds), np.array(taus)
    t = np.arange(len(cmds)) * DT
    sel = (t > 3.0) & (t < t_end - 0.5)
    assert sup.phase == TRACK and np.allclose(taus[sel], t[sel] - latency_s, atol=1e-9)  # t - L exactly
    w = 2 * np.pi * freq_hz * taus[sel]
    coef = np.linalg.lstsq(np.c_[np.sin(w), np.cos(w)], cmds[sel, 0], rcond=None)[0]
    gain = float(np.hypot(*coef)) / amp
    lag_s = float(np.arctan2(-coef[1], coef[0])) / (2 * np.pi * freq_hz)
    err = float(np.abs(cmds[sel, 0] - amp * np.sin(w)).max())
    return cmds, gain, lag_s, err


@pytest.mark.parametrize("freq_hz", [1.0, 2.0, 3.0])
def test_sine_is_followed_without_lag_or_amplitude_loss_where_the_limits_allow(freq_hz):
    """0.3 rad sine, limits 10 % above its peak velocity and acceleration at 3 Hz: gain 1, no lag.

    Before trajectory following (targets taken as standing still) the same limits gave a lag of
    several ms to tens of ms and a visible error: that mode is run as the control."""
    amp = 0.3
    w3 = 2 * np.pi * 3.0
    lim = _one_joint(1.1 * amp * w3, 1.1 * amp * w3 * w3)
    cmds, gain, lag_s, err = _sine_response(freq_hz, amp, lim)
    _check(cmds, lim=lim)
    # What is left is the play-out curve's own error: a cubic through 30 fps samples with
    # central-difference tangents is within about amp (w h)^3 / 40 of the sine between frames.
    h = 1 / 30
    interp = amp * (2 * np.pi * freq_hz * h) ** 3 / 30
    assert abs(gain - 1.0) < 0.01 and abs(lag_s) < 0.5e-3, (gain, lag_s)
    assert err <= interp, (np.degrees(err), np.degrees(interp))
    _, gain_old, lag_old, err_old = _sine_response(freq_hz, amp, lim, follow=False)
    assert lag_old > 1e-3 and err_old > 20 * err, (lag_old, err_old)


@pytest.mark.parametrize("freq_hz", [2.0, 3.0])
def test_sine_beyond_the_limits_is_clamped_safely(freq_hz):
    """An XM430-W350 joint (4 rad/s, 40 rad/s^2) asked for a 0.3 rad sine at 2 and 3 Hz (peak
    acceleration 47 and 107 rad/s^2): never outside a limit. Catching up with a target that
    turns faster than the joint can, the command overshoots the sine's peaks a little (2 Hz:
    ~15 %), never a limit."""
    lim = _one_joint(4.0, 40.0, -0.5, 0.5)
    cmds, gain, _, _ = _sine_response(freq_hz, 0.3, lim)
    _check(cmds, lim=lim)
    assert np.abs(cmds).max() <= 0.3 * 1.2
    assert 0.3 < gain < 1.05


def test_due_times_play_out_exactly_late_frames_hold_and_are_counted():
    tl = Timeline(1)
    L = 0.25
    # a ramp of 1 rad/s: every interpolation (linear or cubic) is exact on it
    for i in range(6):
        tl.push(i / 30, np.array([i / 30]), arrival_s=i / 30 + 0.05 * (i % 3), due_s=i / 30 + L)
    for now in np.linspace(L, L + 5 / 30, 11):
        tau, q = tl.sample(now)
        assert tau == pytest.approx(now - L, abs=1e-12) and q[0] == pytest.approx(now - L, abs=1e-12)
    assert tl.late_frames == 0 and tl.starved_ticks == 0
    # frame 6 is late: past frame 5 the last one is held (not extrapolated), and each tick counted
    for k, now in enumerate(L + 5 / 30 + np.array([0.01, 0.02, 0.03])):
        tau, q = tl.sample(now)
        assert tau == pytest.approx(now - L) and q[0] == pytest.approx(5 / 30)
        assert tl.starved_ticks == k + 1
    tl.push(6 / 30, np.array([6 / 30]), arrival_s=6 / 30 + L + 0.02, due_s=6 / 30 + L)  # after its due time
    assert tl.late_frames == 1
    tau, q = tl.sample(L + 6 / 30)
    assert q[0] == pytest.approx(6 / 30)  # back on time, t - L exactly


def test_due_times_ignore_arrival_jitter():
    """Bursts of 4 frames with random delays: the stream time played is now - L at every tick."""
    rng = np.random.default_rng(3)
    sup = Supervisor(LIMITS, ROBOT.safety, DT)
    sup.start(LIMITS.neutral_rad, 0.0)
    L = 0.3
    frames = []
    for i in range(240):
        arrival = (i // 4 + 1) * 4 / 30 + rng.uniform(0.0, 0.06)
        frames.append((arrival, i / 30, LIMITS.neutral_rad + 0.2 * np.sin(i / 10)))
    frames.sort(key=lambda f: f[0])
    cmds, taus = [], []
    i = 0
    for k in range(int(8.0 / DT)):
        now = k * DT
        while i < len(frames) and frames[i][0] <= now:
            sup.push(frames[i][1], frames[i][2], frames[i][0], frames[i][1] + L)
            i += 1
        cmds.append(sup.tick(now))
        if sup.phase == TRACK:
            taus.append((now, sup.tau_s))
    _check(np.vstack([LIMITS.neutral_rad, cmds]), at_rest=True)
    assert taus and all(tau == pytest.approx(now - L, abs=1e-9) for now, tau in taus)
    assert sup.late_frames == 0 and sup.starved_ticks == 0


def test_clamps_are_counted_by_cause_and_phase():
    """A too-fast target while tracking, a target outside the limits, and an ease from full speed."""
    lim = _one_joint(2.0, 20.0, -0.5, 0.5)
    sup = Supervisor(lim, SafetyConfig(startup_ramp_s=0.2, watchdog_ms=200.0), DT)
    sup.start(np.zeros(1), 0.0)
    cmds = []
    k = 0
    for k in range(400):  # 4 s: a 1.5 Hz, 0.4 rad sine needs 3.8 rad/s and 36 rad/s^2
        now = k * DT
        if k % 3 == 0:
            sup.push(now, np.array([0.4 * np.sin(2 * np.pi * 1.5 * now)]), now, now + 0.1)
        cmds.append(sup.tick(now))
    by_cause, by_phase = dict(sup.clamps_by_cause), dict(sup.clamps_by_phase)
    assert by_phase["tracking"] == sup.clamped > 0
    assert by_cause["velocity"] > 0 and by_cause["acceleration"] > 0 and by_cause["position"] == 0
    for k in range(400, 600):  # a target beyond max_rad
        now = k * DT
        if k % 3 == 0:
            sup.push(now, np.array([0.9]), now, now + 0.1)
        cmds.append(sup.tick(now))
    assert sup.clamps_by_cause["position"] > 0
    for k in range(600, 700):  # a fast sine again, then silence: the watchdog eases from speed
        now = k * DT
        if k % 3 == 0:
            sup.push(now, np.array([0.4 * np.sin(2 * np.pi * 1.5 * now)]), now, now + 0.1)
        cmds.append(sup.tick(now))
    ease_before = sup.clamps_by_phase["ease"]
    for k in range(700, 1000):
        cmds.append(sup.tick(k * DT))
    assert sup.watchdog_trips >= 1
    assert sup.clamps_by_phase["ease"] > ease_before  # braking from tracking speed at the real limit
    _check(np.vstack([np.zeros(1), cmds]), lim=lim, at_rest=True)
    assert sum(sup.clamps_by_cause.values()) == sum(sup.clamps_by_phase.values())


def test_slowing_to_the_ease_speed_never_jumps_in_velocity():
    """The watchdog trips while a joint moves at full speed: it brakes at the full acceleration
    limit to the ease speed instead of dropping to it in one tick (an acceleration spike)."""
    lim = _one_joint(4.0, 40.0, -2.0, 2.0)
    sup = Supervisor(lim, SafetyConfig(startup_ramp_s=0.1, watchdog_ms=100.0), DT)
    sup.start(np.array([-1.5]), 0.0)
    cmds = []
    for k in range(300):
        now = k * DT
        if k % 3 == 0 and now < 1.2:
            sup.push(now, np.array([-1.5 + 3.0 * min(1.0, max(0.0, now - 0.5))]), now, now + 0.05)
        cmds.append(sup.tick(now))
    _check(np.vstack([[-1.5], cmds]), lim=lim, at_rest=True)
