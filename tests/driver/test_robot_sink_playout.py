"""Constant-latency play-out on the real driver and the pty mock: frames that carry
``MotionFrame.due_s`` are commanded at their due time (the command at wall time t is the pose of
audio time t - L), not one frame period plus jitter after they arrive."""

from __future__ import annotations

import time

import numpy as np

from speechact.driver.sinks.robot import make_robot_sink
from speechact.frame import MotionFrame
from speechact.model.body import layout
from speechact.model.data.motion import load_motion_npz
from speechact.retarget_robot.description import example_robot_path
from tests.conftest import TAKE1

DXL = example_robot_path("dxl_upper_body")
REAL = load_motion_npz(TAKE1.with_suffix(".npz"))
L_S = 0.25


def _play(n_frames: int, *, due: bool, burst: int = 4):
    """Frames written in bursts of ``burst`` (one model window) in real time; returns sink stats."""
    sink, cleanup = make_robot_sink(DXL, "mock")
    try:
        sink.open()
        t0 = time.monotonic()
        for i in range(0, n_frames, burst):
            time.sleep(max(0.0, t0 + (i + burst) / 30 - time.monotonic()))  # the window has ended
            for k in range(i, min(i + burst, n_frames)):
                sink.write(
                    MotionFrame(
                        k / 30,
                        REAL["poses"][k].astype(np.float64),
                        REAL["trans"][k].astype(np.float64),
                        np.zeros(layout.EXPRESSION_DIM),
                        index=k,
                        due_s=t0 + k / 30 + L_S if due else None,
                    )
                )
        time.sleep(L_S + 0.1)
    finally:
        cleanup()
    return sink.stats()


def test_frames_with_due_times_are_commanded_at_their_due_time():
    s = _play(120, due=True)
    bus = s["buses"]["dxl"]
    period_ms = 1000.0 / 100
    due = bus["due_error_ms"]
    assert due["n"] > 60, due  # (frames played while tracking; the ramp plays the first second)
    # the first write that plays a frame comes at or after its due time, within about a period;
    # the median tolerates a busy host (a late loop tick), not a play-out a frame late
    assert due["p50"] is not None and 0.0 <= due["p50"] <= 2.5 * period_ms, due
    lat = s["latency_ms"]["p50"]  # from the frame's arrival (written at the end of its window)
    assert lat <= 1000.0 * L_S + 2.5 * period_ms, s["latency_ms"]
    # written >= 117 ms before their due time: late only where the host stalled that long
    assert 0 <= s["late_frames"] <= 120 // 8, s["late_frames"]
    assert s["limit_violations"] == 0 and s["velocity_violations"] == 0
    assert s["acceleration_violations"] == 0
    assert "clamp" in s["status"] and "start" in s["status"] and "ease" in s["status"]
    for key in ("by_cause", "by_phase"):
        assert set(s["clamps"][key]) == set(bus["clamps"][key])


def test_frames_without_due_times_play_as_before():
    s = _play(60, due=False)
    bus = s["buses"]["dxl"]
    assert bus["due_error_ms"]["n"] == 0 and s["late_frames"] == 0
    assert s["limit_violations"] == 0 and s["acceleration_violations"] == 0
