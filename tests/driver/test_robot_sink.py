"""Integration: a BEAT2 recording -> retarget -> safety -> real bus driver -> protocol-level mock.

The checks look at what the simulated servos received on the wire (their goal logs), not at
what the driver says it sent.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from speechact.driver.cli import main
from speechact.driver.sinks.robot import from_args, make_robot_sink
from speechact.driver.sources import MotionFileSource
from speechact.driver.stream import run_stream
from speechact.retarget_robot.description import example_robot_path, load_robot
from tests.conftest import TAKE1

DXL = example_robot_path("dxl_upper_body")
CAN = example_robot_path("can_mit_arms")
HARD_FAULTS = {"timeout", "crc", "disconnect", "overload", "overheating", "mos_overheat", "servo_error"}


class Sampler:
    """Samples the mock's positions and goals every 20 ms in a thread (joined by ``stop``)."""

    def __init__(self, mock):
        self.mock, self.rows = mock, []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="test-sampler")
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            self.rows.append((time.monotonic(), self.mock.positions_rad(), self.mock.goals_rad()))
            self._stop.wait(0.02)

    def stop(self):
        self._stop.set()
        self._t.join(timeout=2.0)


def _stream(yaml, duration_s, *, faults=None, initial=None, bus_options=None):
    """Replay TAKE1 in real time into a robot on the mock bus; returns (stats, sink, mock, sampler, t0)."""
    sink, cleanup = make_robot_sink(yaml, "mock", faults=faults, initial_rad=initial, bus_options=bus_options)
    sink.open()
    mock = next(iter(sink.mocks.values()))
    if hasattr(mock, "goal_log"):
        mock.goal_log = []
    else:
        for m in mock.motors.values():
            m.goal_log = []
    sampler = Sampler(mock)
    t0 = time.monotonic()
    try:
        stats = run_stream(MotionFileSource(TAKE1.with_suffix(".npz")), [sink], duration_s=duration_s)
    finally:
        sampler.stop()
        cleanup()
    return stats, sink, mock, sampler, t0


def _goals_by_joint(robot, mock):
    """{joint: [goal rad, ...]} as the simulated servos received them."""
    out = {j.name: [] for j in robot.joints}
    if hasattr(mock, "goal_log"):
        by_id = {j.id: j for j in robot.joints}
        for _, sid, ticks in mock.goal_log:
            j = by_id[sid]
            out[j.name].append(j.model.ticks_to_rad(ticks))
    else:
        for j in robot.joints:  # commands with kp = 0 exert no position spring: not goals
            out[j.name] = [p for _, p, kp in mock.motors[j.id].goal_log if kp > 0]
    return {k: np.array(v) for k, v in out.items()}


def _goal_times_by_joint(robot, mock):
    """{joint: [time s the simulated servo received each goal, ...]} (as _goals_by_joint)."""
    out = {j.name: [] for j in robot.joints}
    if hasattr(mock, "goal_log"):
        by_id = {j.id: j for j in robot.joints}
        for t, sid, _ in mock.goal_log:
            out[by_id[sid].name].append(t)
    else:
        for j in robot.joints:
            out[j.name] = [t for t, _, kp in mock.motors[j.id].goal_log if kp > 0]
    return {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}


def _check_wire(robot, mock, *, period_s):
    goals = _goals_by_joint(robot, mock)
    times = _goal_times_by_joint(robot, mock)
    for j in robot.joints:
        g = goals[j.name]
        assert len(g) > 50, j.name
        quantum = j.model.rad_per_tick if hasattr(j.model, "rad_per_tick") else 2 * j.model.p_max_rad / 65535
        assert g.min() >= j.min_rad - quantum and g.max() <= j.max_rad + quantum, j.name
        # consecutive goals at most one control period of the velocity limit apart; across a gap
        # in the goals (a servo rebooted after a fault, restarted from where it really is) the
        # limit holds over the gap's own duration
        interval = np.maximum(np.diff(times[j.name]), period_s)
        excess = np.abs(np.diff(g)) - (j.max_velocity_rad_s * interval + 2 * quantum)
        assert excess.max() <= 0, (j.name, np.abs(np.diff(g)).max())
    return goals


def _check_end_state(robot, mock):
    assert not any(mock.torque().values())
    by_id = {j.id: j for j in robot.joints}
    for sid, p in mock.positions_rad().items():
        j = by_id[sid]
        assert p == pytest.approx(j.neutral_rad, abs=robot.safety.neutral_tolerance_rad + 0.02), j.name


def _check_tracking(robot, sampler, t_from, t_to, joints):
    by_name = {j.name: j.id for j in robot.joints}
    errs = {n: [] for n in joints}
    goals = {n: [] for n in joints}
    for t, pos, goal in sampler.rows:
        if t_from <= t <= t_to:
            for n in joints:
                errs[n].append(abs(pos[by_name[n]] - goal[by_name[n]]))
                goals[n].append(goal[by_name[n]])
    for n in joints:
        assert len(errs[n]) > 10
        assert np.median(errs[n]) < 0.06, (n, np.median(errs[n]))
        assert np.ptp(goals[n]) > 0.02, n  # the joint really moved with the recording


@pytest.mark.parametrize("yaml, hz", [(DXL, 100), (CAN, 200)])
def test_recording_drives_the_mock_and_ends_at_neutral_with_torque_off(yaml, hz):
    robot = load_robot(yaml)
    initial = {j.name: float(np.clip(j.neutral_rad + 0.3, j.min_rad, j.max_rad)) for j in robot.joints}
    stats, sink, mock, sampler, t0 = _stream(yaml, 3.5, initial=initial)
    assert stats["close_errors"] == [] and stats["reason"] == "duration reached"
    assert stats["limit_violations"] == 0
    # the self-collision guard's count reaches the stats (per bus and summed); the take's start
    # moves clear of every link, so the guard has nothing to avoid there
    per_bus = [s["self_collisions_avoided"] for s in stats["sinks"][sink.name]["buses"].values()]
    assert stats["self_collisions_avoided"] == sum(per_bus) >= 0
    assert not HARD_FAULTS & set(stats["faults"]), stats["faults"]
    assert stats["bus_hz"] == pytest.approx(hz, rel=0.05)
    assert stats["bus_writes"] > 3.0 * hz
    assert 0 < stats["latency_ms"]["p50"] < 100
    goals = _check_wire(robot, mock, period_s=1.0 / hz)
    for j in robot.joints:  # the start-up ramp begins where the servos were
        assert goals[j.name][0] == pytest.approx(initial[j.name], abs=0.01), j.name
    _check_tracking(robot, sampler, t0 + 2.2, t0 + 3.5, ["l_elbow", "r_shoulder_pitch"])
    _check_end_state(robot, mock)
    bus_stats = next(iter(stats["sinks"]["robot"]["buses"].values()))
    assert bus_stats["phase"] == "done" and bus_stats["torque_off"] and not bus_stats["shutdown_timed_out"]
    assert sink.last_command_rad().keys() == set(robot.joint_names)


def test_dynamixel_faults_are_survived_and_recovered():
    robot = load_robot(DXL)
    # A servo that answers 40 ms late holds the whole bus up (as on a real chain): keep it apart
    # from the CRC window, or the corrupted replies would be lost in its timeouts.
    faults = "late:13=40@1.0-1.2,silent:3@1.5-2.0,overload:12@1.6-2.2,crc:14@2.3-2.6"
    stats, sink, chain, sampler, t0 = _stream(DXL, 3.8, faults=faults)
    f = stats["faults"]
    assert f.get("timeout", 0) >= 1 and f.get("overload") == 1 and f.get("crc", 0) >= 1
    assert stats["recoveries"].get("recovered", 0) >= 3 and "recovered" not in f, stats["recoveries"]
    assert stats["limit_violations"] == 0 and stats["close_errors"] == []
    _check_wire(robot, chain, period_s=0.01)
    _check_tracking(robot, sampler, t0 + 1.5, t0 + 2.2, ["r_elbow", "neck_tilt"])  # the others kept moving
    _check_end_state(robot, chain)
    assert chain.servos[12].rebooted >= 1


def test_dynamixel_port_vanishing_mid_stream_reconnects():
    robot = load_robot(DXL)
    stats, sink, chain, sampler, t0 = _stream(DXL, 3.2, faults="vanish@1.6-1.9")
    assert stats["faults"].get("disconnect") == 1 and stats["recoveries"].get("reconnect") == 1
    assert stats["limit_violations"] == 0 and stats["close_errors"] == []
    _check_tracking(robot, sampler, t0 + 2.5, t0 + 3.2, ["l_elbow"])
    _check_end_state(robot, chain)


def test_port_gone_for_good_stops_cleanly_and_the_servos_stop_themselves():
    t_start = time.monotonic()
    opts = {"reconnect_timeout_s": 1.0}
    stats, sink, chain, sampler, t0 = _stream(DXL, 3.0, faults="vanish@1.5", bus_options=opts)
    assert time.monotonic() - t_start < 15.0  # no hang
    assert stats["close_errors"] and "bus lost" in stats["close_errors"][0]
    bus_stats = stats["sinks"]["robot"]["buses"]["dxl"]
    assert bus_stats["error"].startswith("bus lost") and bus_stats["torque_off"] is False
    # the Bus Watchdog (100 ms) stopped every servo when the host went quiet
    assert all(chain.register(j.id, "bus_watchdog") == -1 for j in load_robot(DXL).joints)


def test_can_faults_are_survived_and_recovered():
    robot = load_robot(CAN)
    faults = "silent:2@1.4-1.8,overheat:3@1.4-1.7,vanish@2.2-2.9"  # quiet > vanish_s (0.5 s)
    stats, sink, bank, sampler, t0 = _stream(CAN, 3.8, faults=faults)
    f = stats["faults"]
    assert f.get("timeout", 0) >= 1 and f.get("mos_overheat") == 1, f
    assert f.get("disconnect") == 1 and stats["recoveries"].get("reconnect") == 1, stats["recoveries"]
    assert stats["recoveries"].get("recovered", 0) >= 2, stats["recoveries"]
    assert stats["limit_violations"] == 0 and stats["close_errors"] == []
    _check_wire(robot, bank, period_s=1 / 200)
    _check_tracking(robot, sampler, t0 + 1.4, t0 + 1.9, ["r_elbow"])
    _check_end_state(robot, bank)


def test_stream_cli_writes_robot_stats_at_the_top_level(tmp_path, capsys):
    out = tmp_path / "stats.json"
    rc = main(
        ["stream", "--motion", str(TAKE1.with_suffix(".npz")), "--robot", str(DXL), "--bus", "mock",
         "--duration", "2", "--stats-json", str(out), "--quiet"]
    )  # fmt: skip
    assert rc == 0
    s = json.loads(out.read_text())
    for key in ("bus_writes", "bus_hz", "clamped", "limit_violations", "faults", "latency_ms"):
        assert key in s, key
    assert s["limit_violations"] == 0 and s["bus_writes"] > 100
    assert s["latency_ms"]["p50"] is not None and s["latency_ms"]["p99"] >= s["latency_ms"]["p50"]
    assert "robot" in s["sinks"]["robot"]["status"]


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--bus", "mock"], ["--robot"]),
        (["--robot", "{DXL}", "--bus", "serial:/dev/x"], ["--bus", "dynamixel:PORT"]),
        (["--robot", "{DXL}", "--bus", "can:socketcan:can0"], ["dynamixel"]),
        (["--robot", "{DXL}", "--bus", "mock", "--bus-faults", "melt:3"], ["melt"]),
        (["--robot", "{DXL}", "--bus", "dynamixel:/dev/speechact-no-such-port"], ["no-such-port"]),
    ],
)
def test_stream_cli_bad_robot_options_give_one_line_errors(argv, words, capsys):
    argv = [a.replace("{DXL}", str(DXL)) for a in argv]
    rc = main(["stream", "--motion", str(TAKE1.with_suffix(".npz")), "--duration", "1", "--quiet", *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)


def test_from_args_without_robot_is_empty():
    class A:
        robot = bus = bus_faults = None

    assert from_args(A()) == []
