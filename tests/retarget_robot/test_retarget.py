"""Retargeting: rotation mapping (neck+head combined), arm direction mapping, singular poses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from speechact.model.body import layout
from speechact.model.body.models import load_body_model
from speechact.model.data.motion import load_motion_npz
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.retarget_robot.retarget import ArmState, Retargeter, arm_angles, arm_rotation
from tests.conftest import TAKE1

DOWN = np.array([0.0, -1.0, 0.0])


@pytest.fixture(scope="module")
def dxl():
    return load_robot(example_robot_path("dxl_upper_body"))


def _pose(**joints_aa) -> np.ndarray:
    p = np.zeros(layout.POSE_DIM)
    for name, aa in joints_aa.items():
        p[layout.joint_slice(name)] = aa
    return p


def _arm_points(pitch, roll, yaw, elbow, *, mirror=False, torso=None, upper=0.28, fore=0.25):
    torso = np.eye(3) if torso is None else torso
    ru, rf = arm_rotation(pitch, roll, yaw, elbow)
    s = np.array([0.18, 1.4, 0.0])
    e_loc, w_loc = upper * (ru @ DOWN), upper * (ru @ DOWN) + fore * (rf @ DOWN)
    if mirror:
        m = np.diag([-1.0, 1.0, 1.0])
        s, e_loc, w_loc = m @ s, m @ e_loc, m @ w_loc
    return s, s + torso @ e_loc, s + torso @ w_loc


def _joints_with_arms(left, right, torso=None) -> np.ndarray:
    torso = np.eye(3) if torso is None else torso
    j = np.zeros((layout.NUM_JOINTS, 3))
    for names, angles, mirror in (
        (("L_Shoulder", "L_Elbow", "L_Wrist"), left, False),
        (("R_Shoulder", "R_Elbow", "R_Wrist"), right, True),
    ):
        pts = _arm_points(*angles, mirror=mirror, torso=torso)
        for n, p in zip(names, pts):
            j[layout.JOINT_INDEX[n]] = p
    return j


def test_neck_combines_neck_and_head(dxl):
    rt = Retargeter(dxl)
    q = rt.as_dict(rt(_pose(Neck=[0, 0.3, 0], Head=[0, 0.2, 0]), _joints_with_arms((0.1,) * 4, (0.1,) * 4)))
    assert q["neck_pan"] == pytest.approx(0.5, abs=1e-9)
    assert q["neck_tilt"] == pytest.approx(0.0, abs=1e-9)
    r = Rotation.from_euler("YXZ", [0.4, 0.25, -0.1])
    half = Rotation.from_rotvec(r.as_rotvec() / 2)  # neck and head share the rotation
    q = rt.as_dict(
        rt(_pose(Neck=half.as_rotvec(), Head=half.as_rotvec()), _joints_with_arms((0.1,) * 4, (0.1,) * 4))
    )
    assert (q["neck_pan"], q["neck_tilt"], q["neck_roll"]) == pytest.approx((0.4, 0.25, -0.1), abs=1e-9)


def test_jaw_opens_mouth_with_scale(dxl):
    rt = Retargeter(dxl)
    q = rt.as_dict(rt(_pose(Jaw=[0.12, 0, 0]), _joints_with_arms((0.1,) * 4, (0.1,) * 4)))
    assert q["mouth"] == pytest.approx(2.0 * 0.12, abs=1e-9)


@settings(max_examples=150, deadline=None)
@given(
    pitch=st.floats(-1.2, 2.0),
    roll=st.floats(-0.6, 1.2),
    yaw=st.floats(-1.4, 1.4),
    elbow=st.floats(0.35, 2.4),
    torso_rv=st.tuples(*[st.floats(-0.6, 0.6)] * 3),
)
def test_direction_mapping_inverts_the_arm_model(pitch, roll, yaw, elbow, torso_rv):
    """Joint positions made by the documented arm chain (in any torso orientation) give its angles back."""
    torso = Rotation.from_rotvec(torso_rv).as_matrix()
    for mirror in (False, True):
        s, e, w = _arm_points(pitch, roll, yaw, elbow, mirror=mirror, torso=torso)
        state = ArmState()
        state.pitch, state.yaw = pitch + 0.05, yaw - 0.05  # a nearby previous frame
        a = arm_angles(s, e, w, torso, mirror=mirror, state=state)
        assert a["shoulder_roll"] == pytest.approx(roll, abs=1e-6)
        assert a["elbow"] == pytest.approx(elbow, abs=1e-6)
        assert a["shoulder_pitch"] == pytest.approx(pitch, abs=1e-6)
        assert a["shoulder_yaw"] == pytest.approx(yaw, abs=1e-6)


ARMS_POSE = dict(
    L_Shoulder=[0.3, 0.4, -0.9],
    L_Elbow=[0.2, -1.1, 0.1],
    R_Shoulder=[-0.2, 0.1, 1.0],
    R_Elbow=[0.1, 0.7, 0.0],
)
ARM_PARTS = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow")


def test_torso_frame_comes_from_the_spine_rotations(dxl):
    """Turning the whole body (pelvis) or the upper spine (Spine3, where the collars hang) leaves
    the arm angles unchanged: they are read in the torso frame."""
    rt = Retargeter(dxl)
    base = rt.as_dict(rt(_pose(**ARMS_POSE)))
    turn = Rotation.from_rotvec([0.1, 0.8, -0.2])
    rt.reset()
    turned = rt.as_dict(rt(_pose(Pelvis=turn.as_rotvec(), **ARMS_POSE)))
    rt.reset()
    bent = rt.as_dict(rt(_pose(Spine3=turn.as_rotvec(), **ARMS_POSE)))
    for name in base:
        if "shoulder" in name or "elbow" in name:
            assert turned[name] == pytest.approx(base[name], abs=1e-6), name
            assert bent[name] == pytest.approx(base[name], abs=1e-6), name


def test_arm_directions_follow_the_rest_relative_segments(dxl):
    """The angles are those of the arm chain that reproduces the rotated symmetric rest segments."""
    from speechact.model.body.skeleton import default_skeleton
    from speechact.retarget_robot.retarget import symmetric_rest_directions

    rt = Retargeter(dxl)
    p = _pose(**ARMS_POSE)
    q = rt.as_dict(rt(p))
    rest = symmetric_rest_directions(default_skeleton())
    local = Rotation.from_rotvec(p.reshape(-1, 3)).as_matrix()
    for arm, side, mirror in (("left", "L", np.eye(3)), ("right", "R", np.diag([-1.0, 1.0, 1.0]))):
        r_up = local[layout.JOINT_INDEX[f"{side}_Collar"]] @ local[layout.JOINT_INDEX[f"{side}_Shoulder"]]
        r_fore = r_up @ local[layout.JOINT_INDEX[f"{side}_Elbow"]]
        u, f = mirror @ r_up @ rest[arm][0], mirror @ r_fore @ rest[arm][1]
        pre = side.lower()
        ru, rf = arm_rotation(*(q[f"{pre}_{k}"] for k in ARM_PARTS))
        np.testing.assert_allclose(ru @ DOWN, u, atol=1e-9)
        np.testing.assert_allclose(rf @ DOWN, f, atol=1e-9)


def test_zero_pose_gives_the_same_angles_on_both_arms(dxl):
    """The bundled body's rest skeleton is asymmetric (read from joint positions: l_elbow 22.7 deg,
    r_elbow 6.9 deg at the zero pose); rest-relative retargeting gives both arms the same angles."""
    q = Retargeter(dxl).as_dict(Retargeter(dxl)(_pose()))
    for part in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow"):
        assert q[f"l_{part}"] == pytest.approx(q[f"r_{part}"], abs=1e-9), part


def test_singular_poses_hold_instead_of_jumping():
    """Sweep the arm through 'straight sideways' and 'elbow straight': no NaN, no jumps."""
    state = ArmState()
    prev = None
    for roll in np.linspace(1.2, np.pi / 2, 40):  # up to pointing straight out sideways
        a = arm_angles(*_arm_points(0.7, roll, 0.4, 0.8), np.eye(3), mirror=False, state=state)
        assert all(np.isfinite(v) for v in a.values())
        if prev is not None:
            assert abs(a["shoulder_pitch"] - prev["shoulder_pitch"]) < 0.05
        prev = a
    assert a["shoulder_pitch"] == pytest.approx(0.7, abs=0.1)  # held near its last well-defined value
    state, prev = ArmState(), None
    for elbow in np.linspace(0.6, 0.0, 40):  # straighten the elbow: yaw becomes undefined
        a = arm_angles(*_arm_points(0.3, 0.2, 0.9, elbow), np.eye(3), mirror=False, state=state)
        assert all(np.isfinite(v) for v in a.values())
        if prev is not None:
            assert abs(a["shoulder_yaw"] - prev["shoulder_yaw"]) < 0.1
        prev = a
    assert a["elbow"] == pytest.approx(0.0, abs=1e-6)


def test_non_finite_input_gives_nan_only_where_it_matters(dxl):
    rt = Retargeter(dxl)
    p = _pose()
    p[layout.joint_slice("Jaw")] = np.nan
    q = rt.as_dict(rt(p, _joints_with_arms((0.3,) * 4, (0.3,) * 4)))
    assert np.isnan(q["mouth"])
    assert np.isfinite(q["neck_pan"]) and np.isfinite(q["l_elbow"])
    p = _pose(L_Shoulder=[0.1, 0.2, -0.8], R_Shoulder=[0.1, -0.2, 0.8])
    p[layout.joint_slice("L_Elbow")] = np.inf  # arm directions come from the rotations
    q = rt.as_dict(rt(p))
    assert np.isnan(q["l_elbow"]) and np.isfinite(q["r_elbow"])


def test_real_take_gives_smooth_plausible_angles(dxl):
    m = load_motion_npz(TAKE1.with_suffix(".npz"))
    joints = load_body_model().joints(m["poses"], m["trans"], m["betas"])
    rt = Retargeter(dxl)
    q = np.array([rt(m["poses"][i], joints[i]) for i in range(len(joints))])
    assert np.isfinite(q).all()
    names = list(dxl.joint_names)
    elbows = q[:, [names.index("l_elbow"), names.index("r_elbow")]]
    assert 0.2 < elbows.mean() < 2.0  # a speaker's elbows are bent, not straight or folded
    assert np.abs(np.diff(q, axis=0)).max() < 0.5  # 30 fps: no frame-to-frame jumps
    assert q[:, names.index("neck_pan")].std() > 0.01  # the head really moves


def test_mirrored_take_swaps_left_and_right(dxl):
    m = load_motion_npz(TAKE1.with_suffix(".npz"))
    poses, trans = m["poses"], m["trans"]
    body = load_body_model()
    mp, mt = layout.mirror_poses(poses), layout.mirror_trans(trans)
    j, mj = body.joints(poses, trans, m["betas"]), body.joints(mp, mt, m["betas"])
    rt, rtm = Retargeter(dxl), Retargeter(dxl)
    a = np.array([rt(poses[i], j[i]) for i in range(len(poses))])
    b = np.array([rtm(mp[i], mj[i]) for i in range(len(poses))])
    names = list(dxl.joint_names)
    np.testing.assert_allclose(a[:, names.index("neck_pan")], -b[:, names.index("neck_pan")], atol=1e-6)
    # Rest-relative (symmetric rest segments): mirrored poses give the mirrored arm's angles,
    # exactly (float64 rounding through a few 3x3 products and inverse trig: 1e-9 is ample),
    # shoulder yaw included; the dxl description gives both arms the same signs.
    for part in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow"):
        for x, y in (("l", "r"), ("r", "l")):
            np.testing.assert_allclose(
                a[:, names.index(f"{x}_{part}")], b[:, names.index(f"{y}_{part}")], atol=1e-9, err_msg=part
            )
    assert a[:, names.index("l_shoulder_yaw")].std() > 0.05  # the take really moves it
