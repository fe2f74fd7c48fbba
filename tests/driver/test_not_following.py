"""A servo that does not follow its goals is noticed: ``not_following`` and the Bus Watchdog.

Sync writes get no status packet, on a real bus as on the mock, so a servo refusing its goals
(``reject`` in ``sim.faults``) or a tripped Dynamixel Bus Watchdog (the host went quiet past its
period) is seen only in what the bus reads back. The replays are the BEAT2 take of the other
robot tests, on every example robot: the joints that follow are never flagged.
"""

from __future__ import annotations

import io
import threading
import time

import numpy as np
import pytest

import tests.driver.test_robot_sink as trs
from speechact.driver.bus.control import FOLLOW_ERROR_RAD, BusController
from speechact.driver.bus.dynamixel import DynamixelBus
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.sim.dxl_chain import ERR_LIMIT, chain_for_robot
from tests.driver.test_robot_sink import _check_end_state, _check_tracking, _stream

DXL = example_robot_path("dxl_upper_body")
SO101 = example_robot_path("so101_follower")
CAN = example_robot_path("can_mit_arms")


def _console(monkeypatch) -> io.StringIO:
    """What the stream prints (status line, messages) goes here instead of stderr."""
    buf = io.StringIO()
    real = trs.run_stream
    monkeypatch.setattr(trs, "run_stream", lambda *a, **kw: real(*a, out=buf, **kw))
    return buf


def _servos(mock):
    return mock.servos if hasattr(mock, "servos") else mock.motors


@pytest.mark.parametrize(
    "yaml, joint",
    [(DXL, "r_elbow"), (SO101, "shoulder_lift"), (CAN, "r_elbow")],
    ids=["dynamixel", "feetech", "can"],
)
def test_a_servo_refusing_its_goals_is_reported_once_and_its_recovery_too(yaml, joint, monkeypatch):
    robot = load_robot(yaml)
    sid = robot.joint(joint).id
    out = _console(monkeypatch)
    stats, sink, mock, sampler, t0 = _stream(yaml, 4.0, faults=f"reject:{sid}@0.9-2.4")
    bus = next(iter(stats["sinks"]["robot"]["buses"].values()))
    # reported once (the command passing the stuck servo is no recovery), then back once it moved
    assert stats["faults"].get("not_following") == 1, stats["faults"]
    assert bus["not_following"] == 1 and bus["not_following_now"] == []
    assert stats["recoveries"].get("following") == 1, stats["recoveries"]
    err = out.getvalue()
    assert err.count("does not follow its goals") == 1 and f"joint {joint!r} does not follow" in err
    assert f"joint {joint!r} follows its goals again" in err
    assert stats["limit_violations"] == 0 and stats["close_errors"] == []
    if hasattr(mock, "servos"):
        assert _servos(mock)[sid].goals_refused > 0  # the fault really refused goals
        # the driver never sent a goal its own limit registers refuse
        assert all(s.goal_violations == 0 for s in _servos(mock).values())
    _check_end_state(robot, mock)


def test_the_other_joints_of_a_replay_are_never_flagged():
    """No false alarm: every example robot replays the take with nothing injected."""
    for yaml in (DXL, SO101, CAN):
        stats, sink, mock, sampler, t0 = _stream(yaml, 3.0)
        assert "not_following" not in stats["faults"], (yaml, stats["faults"])
        if hasattr(mock, "servos"):
            assert all(s.goals_refused == 0 for s in _servos(mock).values()), yaml


def test_a_stalled_host_trips_the_bus_watchdog_which_is_reported_cleared_and_recovered(monkeypatch):
    """The wire goes quiet for 3 watchdog periods mid-stream (the control thread is held, as by
    a long garbage collection): every servo trips and refuses goals; the driver notices at its
    next tick, clears the watchdogs and restarts the joints from where they stopped."""
    robot = load_robot(DXL)
    real = trs.make_robot_sink

    def with_a_stall(*a, **kw):
        sink, cleanup = real(*a, **kw)

        def hold():
            time.sleep(1.5)
            with sink.controllers["dxl"].bus._lock:  # the control thread blocks: nothing goes out
                time.sleep(0.3)

        threading.Thread(target=hold, name="test-stall", daemon=True).start()
        return sink, cleanup

    monkeypatch.setattr(trs, "make_robot_sink", with_a_stall)
    out = _console(monkeypatch)
    stats, sink, chain, sampler, t0 = _stream(DXL, 3.6)
    assert stats["faults"].get("bus_watchdog") == 1, stats["faults"]
    assert "not_following" not in stats["faults"], stats["faults"]  # recovered before that
    n = len(robot.joints)
    assert f"Bus Watchdog tripped on {n} of {n} servos" in out.getvalue()
    assert all(chain.register(j.id, "bus_watchdog") == 5 for j in robot.joints)  # re-armed
    refused = [s.goals_refused for s in chain.servos.values()]
    assert max(refused) <= 3, refused  # at most the ticks before the next poll
    _check_tracking(robot, sampler, t0 + 2.4, t0 + 3.6, ["l_elbow", "r_shoulder_pitch"])
    _check_end_state(robot, chain)


def _controller(chain, robot):
    bus = DynamixelBus(robot.buses[0], robot.joints, port=chain.path, latency_timer_ms=4.0, retries=4)
    bus_cfg = robot.buses[0]
    return BusController(bus, robot.joints, robot.safety, bus_cfg.control_hz, read_every=bus_cfg.read_every)


def test_follow_bound_comes_from_the_joint_limits():
    robot = load_robot(DXL)
    with chain_for_robot(robot) as chain:
        c = _controller(chain, robot)
        j = robot.joints[0]
        expected = (
            j.max_velocity_rad_s / j.max_acceleration_rad_s2
            + FOLLOW_ERROR_RAD / j.max_velocity_rad_s
            + robot.buses[0].read_every / robot.buses[0].control_hz
        )
        assert c.follow_time_s[0] > expected and c.follow_time_s[0] < expected + 1.0
        assert np.all(c.follow_time_s < 1.0)  # a stuck servo is reported within a second


def test_reject_fault_refuses_goals_with_the_data_limit_error():
    robot = load_robot(DXL)
    with chain_for_robot(robot) as chain:
        s = chain.servos[24]
        assert s.write(116, (2100).to_bytes(4, "little")) == 0
        s.faults["reject"] = 0.0
        assert s.write(116, (2200).to_bytes(4, "little")) == ERR_LIMIT
        assert s.get("goal_position") == 2100 and s.goals_refused == 1 and s.goal_violations == 0


def test_servos_starting_outside_their_limits_get_only_goals_their_limit_registers_take():
    """The start-up goal (the present position, clipped) and every goal after it are inside the
    Min/Max Position Limit registers the driver wrote: none is refused, wherever the servos were."""
    robot = load_robot(DXL)
    initial = {j.name: (j.max_rad + 0.2 if k % 2 else j.min_rad - 0.2) for k, j in enumerate(robot.joints)}
    stats, sink, chain, sampler, t0 = _stream(DXL, 1.5, initial=initial)
    assert stats["limit_violations"] == 0 and stats["close_errors"] == []
    for j in robot.joints:
        s = chain.servos[j.id]
        assert s.goal_violations == 0 and s.goals_refused == 0, j.name
        lo, hi = s.get("min_position_limit"), s.get("max_position_limit")
        assert j.min_rad - 1e-9 <= j.model.ticks_to_rad(lo) and j.model.ticks_to_rad(hi) <= j.max_rad + 1e-9
