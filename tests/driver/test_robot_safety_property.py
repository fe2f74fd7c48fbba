"""Property: for any frame sequence (NaN, inf, extreme poses), no command outside the limits or
above the velocity (or acceleration) limit reaches a bus: the sink's own frame -> target path,
then the supervisor; and once end to end through the real driver into the pty mock."""

from __future__ import annotations

import time

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from speechact.driver.sinks.robot import frame_targets, make_robot_sink
from speechact.frame import MotionFrame
from speechact.model.body import layout
from speechact.model.body.models import load_body_model
from speechact.model.body.skeleton import skeleton_from_body
from speechact.model.data.motion import load_motion_npz
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.retarget_robot.retarget import Retargeter
from speechact.retarget_robot.safety import JointLimits, Supervisor
from tests.conftest import TAKE1

ROBOTS = {n: load_robot(example_robot_path(n)) for n in ("dxl_upper_body", "can_mit_arms")}
SKELETON = skeleton_from_body(load_body_model())
REAL = load_motion_npz(TAKE1.with_suffix(".npz"))

weird = st.sampled_from([np.nan, np.inf, -np.inf, 1e6, -1e6, 50.0, -50.0, 3.14159, 0.0])


@st.composite
def frame_sequences(draw):
    """Real frames, some corrupted in random joints with NaN/inf/huge values, some replaced wholesale."""
    n = draw(st.integers(3, 25))
    start = draw(st.integers(0, REAL["poses"].shape[0] - n))
    poses = REAL["poses"][start : start + n].astype(np.float64).copy()
    trans = REAL["trans"][start : start + n].astype(np.float64).copy()
    for _ in range(draw(st.integers(0, 12))):
        i = draw(st.integers(0, n - 1))
        if draw(st.booleans()):
            poses[i, draw(st.integers(0, layout.POSE_DIM - 1))] = draw(weird)
        else:
            poses[i] = draw(st.floats(-40, 40)) * np.ones(layout.POSE_DIM)
    if draw(st.booleans()):
        trans[draw(st.integers(0, n - 1))] = draw(weird)
    gaps = draw(st.lists(st.sampled_from([0.0, 1 / 30, 1 / 30, 0.1, 0.45]), min_size=n, max_size=n))
    return poses, trans, gaps


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(sorted(ROBOTS)), seq=frame_sequences(), present_shift=st.floats(-3, 3))
def test_any_frames_give_commands_inside_limits_and_velocity(name, seq, present_shift):
    robot = ROBOTS[name]
    poses, trans, gaps = seq
    hz = robot.buses[0].control_hz
    dt = 1.0 / hz
    lim = JointLimits.from_joints(robot.joints)
    rt = Retargeter(robot)
    sup = Supervisor(lim, robot.safety, dt)
    sup.start(lim.neutral_rad + present_shift, 0.0)
    arrivals = np.cumsum(gaps)
    cmds, i, k = [], 0, 0
    while k * dt < arrivals[-1] + 1.0:
        now = k * dt
        while i < len(poses) and arrivals[i] <= now:
            f = MotionFrame(i / 30, poses[i], trans[i], np.zeros(layout.EXPRESSION_DIM), index=i)
            sup.push(f.t_s, frame_targets(rt, f, SKELETON), now)
            i += 1
        cmds.append(sup.tick(now))
        k += 1
    cmds = np.array(cmds)
    assert np.isfinite(cmds).all()
    assert (cmds >= lim.min_rad - 1e-12).all() and (cmds <= lim.max_rad + 1e-12).all()
    v = np.abs(np.diff(cmds, axis=0)) / dt
    assert (v <= lim.max_velocity_rad_s * (1 + 1e-9)).all()
    # and the acceleration limit, from rest at the (clipped) present position
    first = np.clip(lim.neutral_rad + present_shift, lim.min_rad, lim.max_rad)
    vel = np.diff(np.vstack([first, first, cmds]), axis=0) / dt
    acc = np.abs(np.diff(vel, axis=0)) / dt
    assert (acc <= lim.max_acceleration_rad_s2 * (1 + 1e-9) + 4e-15 / dt**2).all(), acc.max(axis=0)


def test_nan_and_extreme_frames_through_the_real_driver_never_reach_the_wire():
    robot = ROBOTS["dxl_upper_body"]
    sink, cleanup = make_robot_sink(example_robot_path("dxl_upper_body"), "mock")
    rng = np.random.default_rng(0)
    try:
        sink.open()
        chain = sink.mocks["dxl"]
        chain.goal_log = []
        t0 = time.monotonic()
        for i in range(75):
            poses = REAL["poses"][i].astype(np.float64).copy()
            if i % 5 == 1:
                poses[rng.integers(0, layout.POSE_DIM, 6)] = np.nan
            if i % 7 == 3:
                poses[:] = 1e6
            if i % 11 == 5:
                poses[layout.joint_slice("Jaw")] = np.inf
            sink.write(MotionFrame(i / 30, poses, REAL["trans"][i], np.zeros(layout.EXPRESSION_DIM), index=i))
            time.sleep(max(0.0, t0 + (i + 1) / 30 - time.monotonic()))
    finally:
        cleanup()
    stats = sink.stats()
    assert stats["limit_violations"] == 0 and stats["nonfinite_targets"] > 0
    assert stats["buses"]["dxl"]["velocity_violations"] == 0
    by_id = {j.id: j for j in robot.joints}
    last: dict[int, float] = {}
    for _, sid, ticks in chain.goal_log:
        j = by_id[sid]
        rad = j.model.ticks_to_rad(ticks)
        assert j.min_rad - j.model.rad_per_tick <= rad <= j.max_rad + j.model.rad_per_tick, j.name
        if sid in last:
            assert abs(rad - last[sid]) <= j.max_velocity_rad_s * 0.01 + 2 * j.model.rad_per_tick, j.name
        last[sid] = rad
    assert chain.servos[1].goal_violations == 0
