"""Reachy Mini: the SMPL-X -> head pose / body yaw / antennas mapping and the command line (no SDK).

The daemon-backed tests (the SDK against ``reachy-mini-daemon --mockup-sim``) are in
test_reachy_mini_daemon.py.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from speechact.errors import InputError
from speechact.frame import MotionFrame
from speechact.model.body import layout
from speechact.retarget_robot import reachy_mini as rm

DATA = Path(__file__).resolve().parents[1] / "data"
TAKE = DATA / "2_scott_0_1_1_f300-600.npz"
J = layout.JOINT_INDEX
LO = np.array([a.min_rad for a in rm.LIMITS])
HI = np.array([a.max_rad for a in rm.LIMITS])
MAP_LO = np.array([rm.MAP_RANGE[a][0] for a in rm.AXES])
MAP_HI = np.array([rm.MAP_RANGE[a][1] for a in rm.AXES])
DEG = np.pi / 180


def pose_with(**joints) -> np.ndarray:
    p = np.zeros(layout.POSE_DIM)
    for name, aa in joints.items():
        p[3 * J[name] : 3 * J[name] + 3] = aa
    return p


def axis(q: np.ndarray, name: str) -> float:
    return float(q[rm.AXES.index(name)])


def test_neutral_pose_gives_the_sdk_init_pose():
    q = rm.ReachyMiniMapper()(np.zeros(layout.POSE_DIM))
    np.testing.assert_array_equal(q, rm.neutral())
    pose, antennas, body = rm.command_pose(q)
    np.testing.assert_array_equal(pose, np.eye(4))  # the SDK's INIT_HEAD_POSE
    assert antennas == [-0.1745, 0.1745] and body == 0.0  # INIT_ANTENNAS_JOINT_POSITIONS


def test_limits_are_the_sdks_documented_ranges_and_hold_the_mapping():
    lim = {a.name: a for a in rm.LIMITS}
    for name in ("head_roll_rad", "head_pitch_rad"):
        assert lim[name].min_rad == pytest.approx(-40 * DEG) and lim[name].max_rad == pytest.approx(40 * DEG)
    assert lim["head_yaw_rad"].max_rad == pytest.approx(65 * DEG)  # head-body yaw difference
    assert lim["body_yaw_rad"].max_rad == pytest.approx(160 * DEG)
    assert (MAP_LO >= LO).all() and (MAP_HI <= HI).all()
    n = rm.neutral()
    assert ((n >= MAP_LO) & (n <= MAP_HI)).all()
    # the sleeping robot (read back from the daemon at sleep) is inside the limits: the start-up
    # ramp can begin from it
    sleep = np.array([-1.52, 0.10, -5.04, 0.001, 0.538, -0.005, 0.0, -3.05, 3.05])
    assert ((sleep >= LO) & (sleep <= HI)).all()


@pytest.mark.parametrize(
    "joints, name, sign",
    [
        ({"Head": [0.3, 0, 0]}, "head_pitch_rad", +1),  # SMPL-X x > 0 nods down; SDK pitch > 0 looks down
        ({"Neck": [0, 0.3, 0]}, "head_yaw_rad", +1),  # face turns to the body's left
        ({"Head": [0, 0, 0.3]}, "head_roll_rad", +1),  # right ear toward the right shoulder
        ({"Spine2": [0, 0.3, 0]}, "body_yaw_rad", +1),  # the torso turns left
        ({"Spine3": [0.3, 0, 0]}, "head_x_cm", +1),  # leaning forward moves the head forward
        ({"Spine3": [0.3, 0, 0]}, "head_z_cm", -1),  # ... and down
        ({"Spine1": [0, 0, -0.3]}, "head_y_cm", +1),  # leaning to the left (x left, y up: -z roll)
    ],
)
def test_directions(joints, name, sign):
    q = rm.ReachyMiniMapper()(pose_with(**joints))
    assert np.sign(axis(q, name)) == sign
    head = ("head_roll_rad", "head_pitch_rad", "head_yaw_rad")
    if name in head:  # one human axis moves one robot axis
        for a in head:
            if a != name:
                assert abs(axis(q, a)) < 1e-9


def test_small_head_angles_pass_through_with_gain_one():
    q = rm.ReachyMiniMapper()(pose_with(Head=[0.05, 0, 0]))
    # the soft saturation: h tanh(x / h) with h = the mapping range (30 deg), 0.3 % under x here
    h = 30 * DEG
    assert axis(q, "head_pitch_rad") == pytest.approx(h * np.tanh(0.05 / h), abs=1e-12)
    assert axis(q, "head_pitch_rad") == pytest.approx(0.05, rel=4e-3)


def test_antennas_follow_speech_probability_then_mouth_open():
    m = rm.ReachyMiniMapper()
    z = np.zeros(layout.POSE_DIM)
    quiet, loud = m(z, speech_prob=0.0), m(z, speech_prob=1.0)
    assert axis(quiet, "right_antenna_rad") == pytest.approx(-0.1745)
    assert axis(loud, "right_antenna_rad") < axis(quiet, "right_antenna_rad") - 0.3
    assert axis(loud, "left_antenna_rad") > axis(quiet, "left_antenna_rad") + 0.3
    mid = m(z, mouth_open=0.5)
    assert axis(quiet, "left_antenna_rad") < axis(mid, "left_antenna_rad") < axis(loud, "left_antenna_rad")
    # the speaking probability takes precedence over the mouth
    np.testing.assert_array_equal(m(z, speech_prob=0.0, mouth_open=1.0), quiet)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.floats(-np.pi, np.pi), min_size=15, max_size=15),
    st.one_of(st.none(), st.floats(0.0, 1.0)),
)
def test_any_pose_stays_inside_the_mapping_range(values, speech):
    poses = np.zeros(layout.POSE_DIM)
    for k, name in enumerate(("Spine1", "Spine2", "Spine3", "Neck", "Head")):
        poses[3 * J[name] : 3 * J[name] + 3] = values[3 * k : 3 * k + 3]
    q = rm.ReachyMiniMapper()(poses, speech_prob=speech)
    assert np.isfinite(q).all()
    assert ((q >= MAP_LO - 1e-12) & (q <= MAP_HI + 1e-12)).all()


def test_continuous_and_deterministic_on_a_real_take():
    with np.load(TAKE) as z:
        poses = z["poses"]
    m = rm.ReachyMiniMapper()
    a = np.array([m(p) for p in poses])
    b = np.array([rm.ReachyMiniMapper()(p) for p in poses])
    np.testing.assert_array_equal(a, b)
    # small input changes give small output changes (away from gimbal lock, which a human neck
    # does not reach): the mapping is Lipschitz with a modest constant
    rng = np.random.default_rng(0)
    eps = 1e-4
    for p in poses[::10]:
        d = rng.normal(size=p.shape)
        d *= eps / np.abs(d).max()
        assert np.abs(m(p + d) - m(p)).max() < 50 * eps
    # and a real take moves the head
    assert np.ptp(a[:, rm.PITCH]) > 0.1 and np.ptp(a[:, rm.YAW]) > 0.05


def test_soft_limit_is_smooth_and_bounded():
    x = np.linspace(-5, 5, 20001)
    n, lo, hi = np.zeros_like(x), np.full_like(x, -1.0), np.full_like(x, 0.5)
    y = rm.soft_limit(x, n, lo, hi)
    assert (y > -1).all() and (y < 0.5).all()
    dy = np.diff(y) / np.diff(x)
    assert (dy > 0).all() and dy.max() <= 1.0 + 1e-6
    assert np.abs(np.diff(dy)).max() < 1e-3  # no kink at neutral
    # an end equal to neutral is a hard stop on that side
    assert (rm.soft_limit(x, n, lo, n) <= 0).all()
    assert np.isnan(rm.soft_limit(np.array([np.nan]), n[:1], lo[:1], hi[:1])).all()


def test_non_finite_inputs_give_nan_for_what_depends_on_them():
    m = rm.ReachyMiniMapper()
    p = pose_with(Head=[np.nan, 0, 0])
    q = m(p)
    assert np.isnan(q[[rm.ROLL, rm.PITCH, rm.YAW]]).all()
    assert np.isfinite(q[[rm.X, rm.Y, rm.Z, rm.BODY, rm.R_ANT, rm.L_ANT]]).all()
    q = m(pose_with(Spine2=[np.inf, 0, 0]))
    assert np.isnan(q[[rm.X, rm.Y, rm.Z, rm.BODY]]).all() and np.isfinite(q[rm.PITCH])
    frame = MotionFrame(0.0, np.zeros(layout.POSE_DIM), np.zeros(3), np.zeros(layout.EXPRESSION_DIM))
    np.testing.assert_array_equal(m.frame(frame), rm.neutral())


def test_command_pose_is_the_sdks_convention_and_round_trips():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.uniform(LO, HI)
        pose, antennas, body = rm.command_pose(q)
        # the SDK's create_head_pose: Rotation.from_euler("xyz", [roll, pitch, yaw]), metres
        r = Rotation.from_euler("xyz", [q[rm.ROLL], q[rm.PITCH], q[rm.BODY] + q[rm.YAW]]).as_matrix()
        np.testing.assert_allclose(pose[:3, :3], r, atol=1e-12)
        np.testing.assert_allclose(pose[:3, 3], q[:3] / 100.0, atol=1e-15)
        back = rm.axes_from_state(pose, body, antennas)
        np.testing.assert_allclose(back, q, atol=1e-9)


def test_rodrigues_and_euler_match_scipy():
    rng = np.random.default_rng(2)
    for _ in range(200):
        v = rng.normal(size=3)
        np.testing.assert_allclose(rm.aa_to_matrix(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
        a = rng.uniform(-1.5, 1.5, 3)
        np.testing.assert_allclose(rm.euler_xyz(Rotation.from_euler("xyz", a).as_matrix()), a, atol=1e-9)
    np.testing.assert_allclose(rm.aa_to_matrix(np.array([1e-14, 0, 0])), np.eye(3), atol=1e-13)


# ------------------------------------------------------------------ command line


def _args(argv):
    from speechact.driver.sinks import robot

    p = argparse.ArgumentParser()
    robot.add_arguments(p)
    return robot, p.parse_args(argv)


def test_parse_host():
    from speechact.driver.sinks.reachy_mini import parse_host

    assert parse_host(None) == ("localhost", 8000)
    assert parse_host("reachy-mini.local") == ("reachy-mini.local", 8000)
    assert parse_host("10.0.0.5:8123") == ("10.0.0.5", 8123)
    for bad in ("host:", "host:0", "host:99999", ":80", "host:x"):
        with pytest.raises(InputError, match="HOST:PORT"):
            parse_host(bad)


def test_reachy_options_are_checked():
    robot, args = _args(["--reachy-host", "localhost:8000"])
    with pytest.raises(InputError, match="--reachy-host/--reachy-reconnect-s need --robot reachy-mini"):
        robot.from_args(args)
    robot, args = _args(["--robot", "reachy-mini", "--bus", "mock"])
    with pytest.raises(InputError, match="do not apply to --robot reachy-mini"):
        robot.from_args(args)


@pytest.mark.skipif(importlib.util.find_spec("reachy_mini") is not None, reason="the SDK is installed here")
def test_missing_sdk_is_refused_with_the_install_command():
    robot, args = _args(["--robot", "reachy-mini"])
    with pytest.raises(InputError, match=r"speechact\[reachy\]"):
        robot.from_args(args)
