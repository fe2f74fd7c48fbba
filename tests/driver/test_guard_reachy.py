"""The bus guard's Reachy Mini path without a daemon (the daemon tests kill a real stream: see
tests/driver/test_reachy_mini_daemon.py): the ease it asks for, and a daemon that does not answer."""

from __future__ import annotations

import math
import socket
import time

import numpy as np

from speechact.driver.bus import guard
from speechact.driver.bus.guard import Guard, reachy_ease_s
from speechact.driver.sinks.reachy_mini import GUARD_EASE_MAX_S, guard_target
from speechact.retarget_robot import reachy_mini as rm

EASE = guard_target("localhost", 8000).ease
LIM = {a.name: a for a in rm.LIMITS}


def _peaks(state: dict, duration: float) -> dict[str, float]:
    """Each group's peak speed in a minimum-jerk move of ``duration`` from ``state`` to neutral."""
    pose, (r, l) = state["head_pose"], state["antennas_position"]
    n_r, n_l = EASE["antennas"]
    dist = {
        "m_s": max(abs(pose[k]) for k in "xyz"),
        "head_rad_s": max(abs(pose[k]) for k in ("roll", "pitch", "yaw")),
        "body_rad_s": abs(state["body_yaw"]),
        "antenna_rad_s": max(abs(r - n_r), abs(l - n_l)),
    }
    return {k: guard.MINJERK_PEAK * d / duration for k, d in dist.items()}


def test_the_guard_target_eases_at_the_shutdown_fraction_of_the_limits():
    t = guard_target("::1", 8001)
    assert t.kind == "reachy-mini" and t.url == "http://[::1]:8001" and t.ids == ()
    frac = rm.SAFETY.ease_speed_fraction
    assert math.isclose(EASE["head_rad_s"], frac * LIM["head_yaw_rad"].max_velocity_rad_s)
    assert math.isclose(EASE["m_s_max"], LIM["head_z_cm"].max_velocity_rad_s / 100.0)
    assert math.isclose(EASE["body_rad_s_max"], LIM["body_yaw_rad"].max_velocity_rad_s)
    n = rm.neutral()
    assert EASE["antennas"] == [n[rm.R_ANT], n[rm.L_ANT]] and EASE["max_s"] == GUARD_EASE_MAX_S


def test_the_guard_ease_never_exceeds_the_limits_and_keeps_the_ease_speed_when_it_can():
    rng = np.random.default_rng(0)
    lo = np.array([a.min_rad for a in rm.LIMITS])
    hi = np.array([a.max_rad for a in rm.LIMITS])
    for _ in range(500):
        q = rng.uniform(lo, hi) * rng.choice([0.0, 0.1, 1.0])  # near neutral too
        state = {
            "head_pose": {"x": q[0] / 100, "y": q[1] / 100, "z": q[2] / 100, "roll": q[3], "pitch": q[4],
                          "yaw": q[5] + q[6]},
            "body_yaw": q[6],
            "antennas_position": [q[7], q[8]],
        }  # fmt: skip
        d = reachy_ease_s(state, EASE)
        peaks = _peaks(state, d)
        assert d >= 0.2
        assert all(v <= EASE[k + "_max"] * (1 + 1e-9) for k, v in peaks.items()), (d, peaks)
        if d < EASE["max_s"]:  # not capped: every group at or under its ease speed
            assert all(v <= EASE[k] * (1 + 1e-9) for k, v in peaks.items()), (d, peaks)
        else:  # capped: only as long as the cap, or as the limits need
            assert d == EASE["max_s"] or any(math.isclose(v, EASE[k + "_max"]) for k, v in peaks.items())


def test_a_fired_guard_with_no_daemon_says_so_within_its_bound(capfd):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    g = Guard.start([guard_target("127.0.0.1", port)])
    t0 = time.monotonic()
    assert g.fire(timeout_s=guard.OPEN_RETRY_S + 10.0) == 1
    took = time.monotonic() - t0
    err = capfd.readouterr().err
    assert took < guard.OPEN_RETRY_S + 10.0
    assert "speechact guard: the stream could not turn the robot off itself" in err
    assert f"http://127.0.0.1:{port}: motors off could NOT be sent (the daemon does not answer)" in err


def test_a_released_guard_leaves_quietly(capfd):
    g = Guard.start([guard_target("127.0.0.1", 9)])
    g.release()
    assert g.proc.returncode == 0 and "speechact guard" not in capfd.readouterr().err
