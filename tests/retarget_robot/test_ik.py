"""retarget_robot.ik: the arm IK on the example URDF, and the Retargeter's ``ik:`` arms.

Reaches reachable targets, stays within the limits for any target, follows smooth targets
without flips (singular elbow included), is deterministic (same frames -> same angles, so
offline = streaming), mirrored poses give mirrored angles, and on a real take the robot's
segment directions by FK stay within the issue's goal (median <= 10 deg).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.data.motion import load_body_poses
from speechact.model.strict_yaml import load_yaml_file
from speechact.retarget_robot.description import example_robot_path, load_robot, robot_from_dict
from speechact.retarget_robot.ik import SMPL_TO_REP103, ArmIk, IkWeights, parse_ik_section
from speechact.retarget_robot.kinematics import Chain
from speechact.retarget_robot.retarget import Retargeter

DATA = Path(__file__).resolve().parents[1] / "data"
IK_SECTION = {
    arm: {"shoulder": f"{s}_shoulder_link", "elbow": f"{s}_forearm_link", "wrist": f"{s}_hand_link"}
    for arm, s in (("left", "l"), ("right", "r"))
}


def example_raw() -> tuple[dict, Path]:
    """The URDF example without its ik: section."""
    path = example_robot_path("urdf_upper_body_ik")
    raw = load_yaml_file(path, what="robot description")
    return {k: v for k, v in raw.items() if k != "ik"}, path


def ik_robot(section=None):
    raw, path = example_raw()
    raw = {**raw, "ik": IK_SECTION if section is None else section}
    return robot_from_dict(raw, path=path)


@pytest.fixture(scope="module")
def robot():
    """The shipped example with both arms by IK (config/robots/urdf_upper_body_ik.yaml)."""
    robot = load_robot(example_robot_path("urdf_upper_body_ik"))
    assert [s.arm for s in robot.ik] == ["left", "right"]
    assert robot.ik == ik_robot().ik  # its section is the one these tests vary
    return robot


def arm_chain(robot, side: str) -> Chain:
    links = (f"{side}_shoulder_link", f"{side}_forearm_link", f"{side}_hand_link")
    return Chain(robot.urdf, robot.urdf.root, links[-1], links)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def segments(chain: Chain, q: np.ndarray):
    s, e, w = np.moveaxis(chain.points(q), -2, 0)
    u, f = e - s, w - e
    return u / np.linalg.norm(u, axis=-1, keepdims=True), f / np.linalg.norm(f, axis=-1, keepdims=True)


def test_reaches_reachable_targets(robot):
    chain = arm_chain(robot, "l")
    ik = ArmIk(chain)
    rng = np.random.default_rng(0)
    lo, hi = chain.lower + 0.05, chain.upper - 0.05
    lo[3] = 0.3  # away from the straight elbow, where shoulder yaw is not determined
    for _ in range(40):
        q_true = rng.uniform(lo, hi)
        u, f = segments(chain, q_true)
        start = np.clip(q_true + rng.normal(0.0, 0.25, chain.n), chain.lower, chain.upper)
        res = ik.solve(u, f, start)
        ur, fr = segments(chain, res.q)
        assert angle_deg(ur, u) < 0.01 and angle_deg(fr, f) < 0.01, (q_true, res)
        assert not res.at_limit.any()
        np.testing.assert_allclose(res.q, q_true, atol=1e-3)


def test_far_targets_from_a_cold_start_are_reached(robot):
    """From the neutral pose (a stream's first frame) the nearest basin can be a wrong one against
    a limit: the middle seed gets those; a few frames finish the rest."""
    chain = arm_chain(robot, "l")
    lo = np.array([robot.joint(n).min_rad for n in chain.joint_names])
    hi = np.array([robot.joint(n).max_rad for n in chain.joint_names])
    ik = ArmIk(chain, lower=lo, upper=hi, q_neutral=np.array([0.0, 0.1, 0.0, 0.2]))
    rng = np.random.default_rng(7)
    worst_first, worst = 0.0, 0.0
    for _ in range(60):
        q_true = rng.uniform(lo + 0.05, hi - 0.05)
        q_true[3] = max(q_true[3], 0.3)
        u, f = segments(chain, q_true)
        ik.reset()
        for k in range(4):
            res = ik(u, f)
            ur, fr = segments(chain, res.q)
            e = max(angle_deg(ur, u), angle_deg(fr, f))
            if k == 0:
                worst_first = max(worst_first, e)
        worst = max(worst, e)
    assert worst_first < 3.0 and worst < 0.01, (worst_first, worst)


unit3 = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda v: math.hypot(*v) > 0.1)


@settings(max_examples=60, deadline=None)
@given(unit3, unit3, st.integers(0, 3))
def test_any_target_stays_within_the_limits(robot, u, f, start_kind):
    chain = arm_chain(robot, "l")
    ik = ArmIk(chain, lower=chain.lower + [0.3, 0.0, 0.2, 0.1], upper=chain.upper - [0.5, 0.3, 0.2, 0.1])
    u, f = np.array(u) / np.linalg.norm(u), np.array(f) / np.linalg.norm(f)
    start = [ik.q_neutral, ik.lower, ik.upper, (ik.lower + ik.upper) / 2][start_kind]
    res = ik.solve(u, f, start)
    assert np.all(res.q >= ik.lower) and np.all(res.q <= ik.upper)
    # never worse than where it started
    r0, _ = ik._residual(np.clip(start, ik.lower, ik.upper), u, f, False)
    assert res.cost <= float(r0 @ r0) + 1e-12


def test_a_target_behind_the_pitch_limit_ends_at_the_limit(robot):
    chain = arm_chain(robot, "l")
    ik = ArmIk(chain)
    # straight up and back: pitch would be ~ -2.4 rad, the limit is -0.8
    u = f = np.array([-0.7, 0.0, 0.714])
    res = ik.solve(u / np.linalg.norm(u), f / np.linalg.norm(f), ik.q_neutral)
    assert res.q[0] == chain.lower[0] and res.at_limit[0]
    assert np.all(res.q >= chain.lower) and np.all(res.q <= chain.upper)


def test_follows_a_smooth_trajectory_through_a_straight_elbow_without_flips(robot):
    chain = arm_chain(robot, "l")
    ik = ArmIk(chain)
    t = np.arange(0, 6.0, 1 / 30)
    q_true = np.stack(
        [
            0.8 + 0.7 * np.sin(1.3 * t),
            0.5 + 0.4 * np.sin(0.7 * t + 1),
            0.6 * np.sin(0.9 * t),
            np.clip(0.9 * np.sin(0.5 * t), 0.0, None),  # straight (0) for half the time
        ],
        axis=1,
    )
    us, fs = segments(chain, q_true)
    qs = np.array([ik(u, f).q for u, f in zip(us, fs)])
    ur, fr = segments(chain, qs)
    assert angle_deg(ur, us).max() < 0.05 and angle_deg(fr, fs).max() < 0.05
    steps = np.abs(np.diff(qs, axis=0)).max(axis=0)
    true_steps = np.abs(np.diff(q_true, axis=0)).max(axis=0)
    # pitch, roll and elbow follow the truth; yaw is free while the elbow is straight and must
    # not jump when it bends again (a flip would be ~pi)
    assert np.all(steps[[0, 1, 3]] <= true_steps[[0, 1, 3]] + 1e-3)
    assert steps[2] < 0.25
    bent = q_true[:, 3] > 0.2
    np.testing.assert_allclose(qs[bent], q_true[bent], atol=2e-3)


def test_non_finite_targets_give_nan_and_keep_the_state(robot):
    ik = ArmIk(arm_chain(robot, "l"))
    u = np.array([0.3, 0.2, -0.93])
    ik(u / np.linalg.norm(u), u / np.linalg.norm(u))
    q = ik.q
    res = ik(np.array([np.nan, 0, -1.0]), u)
    assert np.isnan(res.q).all()
    np.testing.assert_array_equal(ik.q, q)


def take_clip(name: str, frames: int) -> np.ndarray:
    return load_body_poses(DATA / name)[300 : 300 + frames]


def human_segments(rt: Retargeter, poses: np.ndarray, arm: str):
    us, fs = [], []
    for p in poses:
        local = Rotation.from_rotvec(p.reshape(layout.NUM_JOINTS, 3)).as_matrix()
        u, f = rt.arm_segments(local, arm)
        us.append(SMPL_TO_REP103 @ u)
        fs.append(SMPL_TO_REP103 @ f)
    return np.array(us), np.array(fs)


@pytest.mark.parametrize("take", ["2_scott_0_1_1_body.npz", "2_scott_0_2_2_body.npz"])
def test_real_take_direction_error_is_within_the_goal(robot, take):
    poses = take_clip(take, 450)
    rt = Retargeter(robot)
    q = np.array([rt(p) for p in poses])
    names = list(robot.joint_names)
    lo = np.array([j.min_rad for j in robot.joints])
    hi = np.array([j.max_rad for j in robot.joints])
    assert np.all(q >= lo) and np.all(q <= hi)  # IK arms and the others: nothing outside limits
    for arm, side in (("left", "l"), ("right", "r")):
        chain = arm_chain(robot, side)
        idx = [names.index(n) for n in chain.joint_names]
        ur, fr = segments(chain, q[:, idx])
        uh, fh = human_segments(rt, poses, arm)
        eu, ef = angle_deg(ur, uh), angle_deg(fr, fh)
        assert np.median(eu) <= 10.0 and np.median(ef) <= 10.0, (arm, np.median(eu), np.median(ef))
        free = ~((q[:, idx] <= lo[idx] + 1e-9) | (q[:, idx] >= hi[idx] - 1e-9)).any(axis=1)
        # where no joint is at a limit the robot takes the human's directions
        assert np.percentile(eu[free], 99) < 1.0 and np.percentile(ef[free], 99) < 1.0, arm
        steps = np.abs(np.diff(q[:, idx], axis=0)).max()
        assert steps < math.radians(30), f"{arm}: a step of {math.degrees(steps):.1f} deg between frames"


def test_same_frames_give_the_same_angles_offline_and_streaming(robot):
    poses = take_clip("2_scott_0_1_1_body.npz", 120)
    a = np.array([Retargeter(robot)(p) for p in poses[:1]])  # a fresh one per stream start
    rt = Retargeter(robot)
    whole = np.array([rt(p) for p in poses])
    np.testing.assert_array_equal(whole[:1], a)
    rt2 = Retargeter(robot)
    first = [rt2(p) for p in poses[:50]]
    rest = [rt2(p) for p in poses[50:]]  # the stream goes on: same state, same answers
    np.testing.assert_array_equal(np.array(first + rest), whole)
    rt2.reset()  # a new stream starts where a fresh retargeter does
    np.testing.assert_array_equal(np.array([rt2(p) for p in poses]), whole)
    assert set(rt.ik_results) == {"left", "right"}


def test_mirrored_poses_give_mirrored_angles(robot):
    poses = take_clip("2_scott_0_2_2_body.npz", 150)
    rt, rtm = Retargeter(robot), Retargeter(robot)
    a = np.array([rt(p) for p in poses])
    b = np.array([rtm(p) for p in layout.mirror_poses(poses)])
    names = list(robot.joint_names)
    for q in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow"):
        np.testing.assert_allclose(b[:, names.index(f"r_{q}")], a[:, names.index(f"l_{q}")], atol=1e-9)


def test_an_arm_not_listed_keeps_the_direction_mapping():
    only_left = ik_robot({"left": IK_SECTION["left"]})
    raw, path = example_raw()
    plain = robot_from_dict(raw, path=path)
    poses = take_clip("2_scott_0_1_1_body.npz", 30)
    a = np.array([Retargeter(only_left)(p) for p in poses])
    b = np.array([Retargeter(plain)(p) for p in poses])
    right = [i for i, n in enumerate(plain.joint_names) if n.startswith("r_")]
    np.testing.assert_array_equal(a[:, right], b[:, right])
    assert [s.arm for s in only_left.ik] == ["left"]


def test_weights_are_read_and_checked():
    sec = {"left": {**IK_SECTION["left"], "weights": {"hand": 0.0, "forearm": 2.0}}}
    spec = ik_robot(sec).ik[0]
    assert spec.weights == IkWeights(upper_arm=1.0, forearm=2.0, hand=0.0)
    assert spec.joints == ("l_shoulder_pitch", "l_shoulder_roll", "l_shoulder_yaw", "l_elbow")


@pytest.mark.parametrize(
    "section,match",
    [
        ({"middle": IK_SECTION["left"]}, "key 'middle' unknown"),
        ({"left": {**IK_SECTION["left"], "reach": 1}}, "key 'reach' unknown"),
        ({"left": {"shoulder": "l_shoulder_link", "elbow": "l_forearm_link"}}, "'wrist' .* is required"),
        ({"left": {**IK_SECTION["left"], "wrist": "l_paw"}}, "URDF link 'l_paw' does not exist"),
        ({"left": {**IK_SECTION["left"], "base": "head_link"}}, "not below link 'head_link'"),
        ({"left": {**IK_SECTION["left"], "weights": {"hand": -1}}}, "'hand' must be a number >= 0"),
        # the right arm's direction joints are not on the left arm's chain
        ({"right": IK_SECTION["left"]}, "'r_shoulder_pitch' .* is not a URDF joint on the chain"),
        ([1, 2], "expected a mapping of arms"),
    ],
)
def test_bad_ik_sections_are_one_line_errors(section, match):
    with pytest.raises(InputError, match=match) as e:
        ik_robot(section)
    assert "\n" not in str(e.value) and "urdf_upper_body_ik.yaml" in str(e.value)


def test_ik_needs_a_urdf_and_plain_servo_angles():
    raw = load_yaml_file(example_robot_path("dxl_upper_body"), what="robot description")
    with pytest.raises(InputError, match="needs the robot's kinematics"):
        robot_from_dict({**raw, "ik": IK_SECTION})
    raw, path = example_raw()
    joints = [{**j, "scale": 0.5} if j["name"] == "l_shoulder_pitch" else j for j in raw["joints"]]
    with pytest.raises(InputError, match="'l_shoulder_pitch': key 'scale' must be 1 for an IK joint"):
        robot_from_dict({**raw, "joints": joints, "ik": IK_SECTION}, path=path)
    robot = robot_from_dict(raw, path=path)
    with pytest.raises(InputError, match="needs the robot's kinematics"):
        parse_ik_section(IK_SECTION, type("NoUrdf", (), {"urdf": None})())
    assert robot.ik == ()


def roll_first_urdf(text: str) -> str:
    """The example URDF with each shoulder's first two joints swapped (roll, then pitch): a layout
    the direction mapping does not assume (benchmarks/ik_fidelity.py --variant roll-first)."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(text)
    joints = {j.get("name"): j for j in root.iter("joint")}
    for side in ("l", "r"):
        a, b = joints[f"{side}_shoulder_pitch"], joints[f"{side}_shoulder_roll"]
        for tag in ("axis", "limit"):
            ea, eb = a.find(tag), b.find(tag)
            ea.attrib, eb.attrib = dict(eb.attrib), dict(ea.attrib)
        a.set("name", f"{side}_shoulder_roll")
        b.set("name", f"{side}_shoulder_pitch")
    return ET.tostring(root, encoding="unicode")


def test_ik_solves_an_arm_the_direction_mapping_does_not_assume(tmp_path):
    raw, path = example_raw()
    (tmp_path / "roll_first.urdf").write_text(roll_first_urdf((path.parent / raw["urdf"]).read_text()))
    robot = robot_from_dict({**raw, "urdf": "roll_first.urdf", "ik": IK_SECTION}, path=tmp_path / "r.yaml")
    chain = arm_chain(robot, "l")
    assert chain.joint_names[:2] == ("l_shoulder_roll", "l_shoulder_pitch")
    poses = take_clip("2_scott_0_1_1_body.npz", 300)
    rt = Retargeter(robot)
    q = np.array([rt(p) for p in poses])
    names = list(robot.joint_names)
    idx = [names.index(n) for n in chain.joint_names]
    ur, fr = segments(chain, q[:, idx])
    uh, fh = human_segments(rt, poses, "left")
    lo = np.array([robot.joint(n).min_rad for n in chain.joint_names])
    hi = np.array([robot.joint(n).max_rad for n in chain.joint_names])
    free = ~((q[:, idx] <= lo + 1e-9) | (q[:, idx] >= hi - 1e-9)).any(axis=1)
    assert free.mean() > 0.9
    assert (
        np.percentile(angle_deg(ur, uh)[free], 99) < 1.0 and np.percentile(angle_deg(fr, fh)[free], 99) < 1.0
    )


def test_other_joints_on_the_chain_move_with_their_own_sources(tmp_path):
    """A forearm roll between elbow and wrist, driven by its own rotation source, with the wrist
    point 2 cm off its axis: the IK solves the arm around the roll's value of each frame."""
    raw, path = example_raw()
    text = (path.parent / raw["urdf"]).read_text()
    fixed = (
        '<joint name="l_wrist_fixed" type="fixed">\n    <parent link="l_forearm_link"/>\n'
        '    <child link="l_hand_link"/>\n    <origin xyz="0 0 -0.14" rpy="0 0 0"/>\n  </joint>'
    )
    assert fixed in text
    text = text.replace(
        fixed,
        '<link name="l_roll_link"/>\n'
        '  <joint name="l_forearm_roll" type="revolute"><parent link="l_forearm_link"/>'
        '<child link="l_roll_link"/><origin xyz="0 0 -0.07" rpy="0 0 0"/><axis xyz="0 0 1"/>'
        '<limit lower="-1.5" upper="1.5" effort="1" velocity="4"/></joint>\n'
        '  <joint name="l_wrist_fixed" type="fixed"><parent link="l_roll_link"/>'
        '<child link="l_hand_link"/><origin xyz="0.02 0 -0.07" rpy="0 0 0"/></joint>',
    )
    (tmp_path / "roll.urdf").write_text(text)
    roll = {
        "name": "l_forearm_roll",
        "id": 15,
        "source": {"rotation": ["L_Elbow"], "order": "YXZ", "axis": "Y"},
    }
    raw = {**raw, "urdf": "roll.urdf", "joints": [*raw["joints"], roll], "ik": IK_SECTION}
    robot = robot_from_dict(raw, path=tmp_path / "r.yaml")
    assert robot.ik[0].joints == ("l_shoulder_pitch", "l_shoulder_roll", "l_shoulder_yaw", "l_elbow")
    chain = arm_chain(robot, "l")
    assert chain.joint_names[-1] == "l_forearm_roll"
    poses = take_clip("2_scott_0_1_1_body.npz", 150)
    rt = Retargeter(robot)
    q = np.array([rt(p) for p in poses])
    names = list(robot.joint_names)
    idx = [names.index(n) for n in chain.joint_names]
    roll_q = q[:, names.index("l_forearm_roll")]
    assert np.ptp(roll_q) > 0.2  # the roll does move in this clip
    uh, fh = human_segments(rt, poses, "left")
    lo = np.array([robot.joint(n).min_rad for n in chain.joint_names])
    hi = np.array([robot.joint(n).max_rad for n in chain.joint_names])
    free = ~((q[:, idx] <= lo + 1e-9) | (q[:, idx] >= hi - 1e-9)).any(axis=1)
    assert free.mean() > 0.9
    _, fr = segments(chain, q[:, idx])
    assert np.percentile(angle_deg(fr, fh)[free], 99) < 0.5
    # with the roll held at 0 instead, the same arm angles miss: the solve did use its value
    q0 = q[:, idx].copy()
    q0[:, -1] = 0.0
    _, fr0 = segments(chain, q0)
    assert angle_deg(fr0, fh)[free].max() > 2.0


def test_ik_angles_go_through_the_same_safety_filter(robot):
    """The IK arms' targets stream through the robot's Supervisor like any joint: every command
    within the joint limits and each tick's step within the velocity limit."""
    from speechact.retarget_robot.safety import TRACK, JointLimits, Supervisor

    poses = take_clip("2_scott_0_2_2_body.npz", 150)
    rt = Retargeter(robot)
    targets = np.array([rt(p) for p in poses])
    lim = JointLimits.from_joints(robot.joints)
    dt = robot.buses[0].period_s
    sup = Supervisor(lim, robot.safety, dt)
    sup.start(lim.neutral_rad, 0.0)
    latency = 0.3
    cmds, tracked, i, k = [lim.neutral_rad.copy()], 0, 0, 0
    while k * dt < len(poses) / 30 + latency:
        now = k * dt
        while i < len(poses) and i / 30 <= now:
            sup.push(i / 30, targets[i], now, i / 30 + latency)
            i += 1
        cmds.append(sup.tick(now))
        tracked += sup.phase == TRACK
        k += 1
    cmds = np.array(cmds)
    assert tracked > 300
    assert np.all(cmds >= lim.min_rad) and np.all(cmds <= lim.max_rad)
    steps = np.abs(np.diff(cmds, axis=0))
    assert np.all(steps <= lim.max_velocity_rad_s * dt * (1 + 1e-9) + 1e-12)
