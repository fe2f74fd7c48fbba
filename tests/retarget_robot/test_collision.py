"""Self-collision guard: capsule FK, the description's collision section, the guard in the
Supervisor (margin kept, never a jump, limits kept), and the real takes on the example robots."""

from __future__ import annotations

import dataclasses
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from speechact.errors import InputError
from speechact.model.data.motion import load_body_poses
from speechact.model.strict_yaml import load_yaml_file
from speechact.retarget_robot.collision import segment_distances
from speechact.retarget_robot.description import example_robot_path, load_robot, robot_from_dict
from speechact.retarget_robot.retarget import Retargeter, arm_rotation
from speechact.retarget_robot.safety import JointLimits, Supervisor

DATA = Path(__file__).resolve().parent.parent / "data"
TAKES = ("2_scott_0_1_1_body.npz", "2_scott_0_2_2_body.npz")
ROBOTS = ("dxl_upper_body", "can_mit_arms")
DXL = load_robot(example_robot_path("dxl_upper_body"))
ARM = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow")
DOWN = np.array([0.0, -1.0, 0.0])
M = np.diag([-1.0, 1.0, 1.0])
# float64 FK of a few rotations: errors ~1e-15 m; the guard compares against the margin exactly,
# so what is commanded is never below it by more than rounding
TOL = 1e-9


def _check_limits(cmds: np.ndarray, dt: float, lim: JointLimits) -> None:
    """Inside the position limits, within the velocity limit and the acceleration limit (the
    first row a reset at rest); as tests/retarget_robot/test_safety.py's check."""
    assert np.isfinite(cmds).all()
    assert (cmds >= lim.min_rad - 1e-12).all() and (cmds <= lim.max_rad + 1e-12).all()
    v = np.vstack([np.zeros(cmds.shape[1]), np.diff(cmds, axis=0) / dt])
    assert (np.abs(v) <= lim.max_velocity_rad_s * (1 + 1e-9) + 1e-12).all()
    tol = 1e-9 * lim.max_acceleration_rad_s2 + 4e-15 / dt**2
    acc = np.abs(np.diff(v, axis=0)) / dt
    assert (acc <= lim.max_acceleration_rad_s2 + tol).all(), acc.max(axis=0)


def _pose(robot, **angles) -> np.ndarray:
    q = np.array([j.neutral_rad for j in robot.joints])
    for name, v in angles.items():
        q[robot.joint_names.index(name)] = v
    return q


# -- geometry and kinematics ---------------------------------------------------------------------


def test_segment_distance_against_dense_sampling():
    rng = np.random.default_rng(3)
    p1, q1, p2, q2 = (rng.normal(size=(100, 3)) for _ in range(4))
    q2[:20] = p2[:20] + 1e-9  # near-points
    q1[20:40] = p1[20:40] + 2.0 * (q2[20:40] - p2[20:40])  # parallel segments
    d = segment_distances(p1, q1, p2, q2)
    s = np.linspace(0, 1, 201)
    a = p1[:, None] + s[None, :, None] * (q1 - p1)[:, None]
    b = p2[:, None] + s[None, :, None] * (q2 - p2)[:, None]
    dense = np.linalg.norm(a[:, :, None] - b[:, None, :], axis=-1).min(axis=(1, 2))
    # the dense grid is within one grid step (<= |segment| / 200) of the exact minimum, from above
    step = (np.linalg.norm(q1 - p1, axis=1) + np.linalg.norm(q2 - p2, axis=1)) / 200
    assert (d <= dense + 1e-12).all() and (dense - d <= step + 1e-12).all()


@pytest.mark.parametrize("name", ["dxl_upper_body", "can_mit_arms", "so101_follower"])
def test_capsule_fk_matches_the_retargeting_arm_chain(name):
    """Upper-arm and forearm capsules point along retarget.arm_rotation's segments (the right arm
    mirrored), from the servo angles mapped back to source angles."""
    robot = load_robot(example_robot_path(name))
    m = robot.safety.collision
    rng = np.random.default_rng(0)
    lo = np.array([j.min_rad for j in robot.joints])
    hi = np.array([j.max_rad for j in robot.joints])
    q = rng.uniform(lo, hi, size=(20, len(lo)))
    pts = m.capsule_points(q)
    for s, arm in (("l", "left"), ("r", "right")):
        if s not in m._arm_sides:
            continue
        src = {}
        for j_i, j in enumerate(robot.joints):
            if getattr(j.source, "arm", None) == arm:
                src[j.source.quantity] = (q[:, j_i] - j.offset_rad) / (j.sign * j.scale)
        mir = M if arm == "right" else np.eye(3)
        cu, cf, _ = m._arm_caps[m._arm_sides.index(s)]
        for k in range(len(q)):
            ru, rf = arm_rotation(*(src.get(x, np.zeros(len(q)))[k] for x in ARM))
            for c, r, length in (
                (cu, ru, m.dims["upper_arm.length_m"]),
                (cf, rf, m.dims["forearm.length_m"]),
            ):
                np.testing.assert_allclose(pts[k, c, 1] - pts[k, c, 0], length * (mir @ r @ DOWN), atol=1e-12)


def _viewer_world(links: list[dict], values: dict[str, float]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(origin, rotation) of each of the viewer's links: parent, then xyz, then its joint."""
    from scipy.spatial.transform import Rotation

    out = []
    for link in links:
        o, r = (np.zeros(3), np.eye(3)) if link["parent"] < 0 else out[link["parent"]]
        o = o + r @ np.array(link["xyz"])
        if "joint" in link:
            angle = link["gain"] * (values[link["joint"]] - link["offset_rad"])
            r = r @ Rotation.from_rotvec(np.array(link["axis"]) * angle).as_matrix()
        out.append((o, r))
    return out


def test_capsule_fk_matches_the_viewer_links():
    """The browser viewer's robot (driver.sinks.viewer_scene.robot_links) and the capsules agree:
    shoulder, elbow, wrist and hand points and the head's turn, relative to the neck base."""
    from speechact.driver.sinks.viewer_scene import robot_links

    robot = DXL
    m = robot.safety.collision
    scene = robot_links(robot)
    links = scene["links"]
    by = {link["name"]: i for i, link in enumerate(links)}
    rng = np.random.default_rng(1)
    lo = np.array([j.min_rad for j in robot.joints])
    hi = np.array([j.max_rad for j in robot.joints])
    torso_top = np.array(links[by["torso"]]["xyz"]) + np.array([0.0, m.dims["torso.height_m"], 0.0])
    for _ in range(10):
        q = rng.uniform(lo, hi)
        world = _viewer_world(links, dict(zip(robot.joint_names, q)))
        pts = m.capsule_points(q[None])[0]
        for s, side in (("l", "left"), ("r", "right")):
            cu, cf, ch = m._arm_caps[m._arm_sides.index(s)]
            shoulder = world[by[f"{side}_upper_arm"]][0] - torso_top
            elbow = world[by[f"{side}_forearm"]][0] - torso_top
            hand_o, hand_r = world[by[f"{'L' if s == 'l' else 'R'}_Wrist_hand"]]
            np.testing.assert_allclose(pts[cu, 0], shoulder, atol=1e-4)  # the viewer rounds to 1e-5 m
            np.testing.assert_allclose(pts[cu, 1], elbow, atol=1e-4)
            np.testing.assert_allclose(pts[cf, 1], hand_o - torso_top, atol=1e-4)
            hand_dir = (pts[ch, 1] - pts[ch, 0]) / np.linalg.norm(pts[ch, 1] - pts[ch, 0])
            np.testing.assert_allclose(hand_dir, hand_r @ DOWN, atol=1e-9)
        head_r = world[by["head"]][1]
        head_c = [c for c, cap in enumerate(m.capsules) if cap.link == "head"][1]
        d = pts[head_c, 1] - pts[head_c, 0]
        np.testing.assert_allclose(d / np.linalg.norm(d), head_r @ np.array([0.0, 1.0, 0.0]), atol=1e-9)


def test_pairs_are_the_non_adjacent_links():
    m = DXL.safety.collision
    pairs = {frozenset(p) for p in m.link_pairs}
    for joined in [
        ("torso", "head"),
        ("torso", "l_upper_arm"),
        ("l_upper_arm", "l_forearm"),
        ("l_forearm", "l_hand"),
    ]:
        assert frozenset(joined) not in pairs
    for checked in [("torso", "l_forearm"), ("torso", "r_hand"), ("head", "l_hand"), ("l_hand", "r_hand")]:
        assert frozenset(checked) in pairs
    assert len(pairs) == 28 - 7  # 8 links, 7 joints between them


# -- the description's collision section ---------------------------------------------------------


def _raw(**collision) -> dict:
    raw = load_yaml_file(example_robot_path("dxl_upper_body"), what="robot description")
    if collision:
        raw["collision"] = collision
    return raw


def test_collision_section_overrides_and_validation():
    r = robot_from_dict(_raw(margin_m=0.03, forearm={"radius_m": 0.04}, ignore=[["l_hand", "r_hand"]]))
    m = r.safety.collision
    assert m.margin_m == 0.03 and m.dims["forearm.radius_m"] == 0.04
    assert frozenset(("l_hand", "r_hand")) not in {frozenset(p) for p in m.link_pairs}
    assert robot_from_dict(_raw(enabled=False)).safety.collision is None
    bad = [
        ({"margin": 0.1}, "unknown key 'margin'"),
        ({"margin_m": "0.1"}, "'margin_m' must be a number"),
        ({"margin_m": -0.1}, "'margin_m' must be >= 0"),
        ({"forearm": {"radius": 0.05}}, "forearm: unknown key 'radius'"),
        ({"torso": {"width_m": 0}}, "'width_m' must be > 0"),
        ({"ignore": [["l_hand", "tail"]]}, "link 'tail' is not in this robot"),
        ({"ignore": [["l_hand", "l_forearm"]]}, "joined links"),
        ({"enabled": "yes"}, "'enabled' must be true or false"),
        ({"torso": {"depth_m": 0.4}}, "the neutral pose brings torso and"),
    ]
    for section, message in bad:
        with pytest.raises(InputError, match=message):
            robot_from_dict(_raw(**section))


def test_examples_have_a_clear_neutral_pose():
    for name in ("dxl_upper_body", "can_mit_arms", "so101_follower"):
        m = load_robot(example_robot_path(name)).safety.collision
        assert m.clearance(m.neutral_rad[None])[0] >= m.margin_m


def test_two_buses_check_only_what_each_bus_moves():
    raw = _raw()
    raw["buses"]["head"] = {"kind": "dynamixel", "port": "/dev/ttyUSB1"}
    for j in raw["joints"]:
        if j["name"].startswith(("neck", "mouth")):
            j["bus"] = "head"
        else:
            j["bus"] = "dxl"
    robot = robot_from_dict(raw)
    arms = Supervisor(JointLimits.from_joints(robot.joints_on("dxl")), robot.safety, 0.01)
    head = Supervisor(JointLimits.from_joints(robot.joints_on("head")), robot.safety, 0.01)
    skipped = {frozenset(p) for p in arms.guard.skipped_pairs}
    assert frozenset(("head", "l_hand")) in skipped and frozenset(("torso", "l_hand")) not in skipped
    assert head.guard is None  # every pair with the head has an arm link moved by the other bus


# -- the guard in the supervisor -----------------------------------------------------------------


def _run(robot, targets, t_end: float, *, guard: bool = True, present=None):
    """Frames of the given targets (a list of (t_s, q)), pushed on time; commands per tick."""
    lim = JointLimits.from_joints(robot.joints)
    dt = 1.0 / max(b.control_hz for b in robot.buses)
    safety = robot.safety if guard else dataclasses.replace(robot.safety, collision=None)
    sup = Supervisor(lim, safety, dt)
    start = lim.neutral_rad if present is None else present
    sup.start(start, 0.0)
    cmds, i, vs = [], 0, []
    for k in range(int(t_end / dt)):
        now = k * dt
        while i < len(targets) and targets[i][0] <= now:
            sup.push(targets[i][0], targets[i][1], now)
            i += 1
        cmds.append(sup.tick(now))
        vs.append(sup.filter.v.copy())
    first = np.clip(np.where(np.isfinite(start), start, lim.neutral_rad), lim.min_rad, lim.max_rad)
    return sup, np.vstack([first, cmds]), np.array(vs), lim, dt


CROSSINGS = {
    # left forearm turned in (shoulder yaw) and folded: through the belly
    "torso": dict(l_shoulder_pitch=0.3, l_shoulder_roll=0.0, l_shoulder_yaw=-1.2, l_elbow=2.3),
    # left arm raised in front and folded back: the forearm through the face
    "head": dict(l_shoulder_pitch=2.6, l_shoulder_roll=-0.2, l_shoulder_yaw=-1.2, l_elbow=2.3),
    # both arms in at the sides and folded across: forearms through the torso
    "both": dict(
        l_shoulder_roll=-0.2, l_shoulder_yaw=-1.2, l_elbow=1.8,
        r_shoulder_roll=-0.2, r_shoulder_yaw=-1.2, r_elbow=1.8,
    ),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(CROSSINGS))
def test_arms_through_the_torso_or_head_are_stopped_short(case):
    robot = DXL
    m = robot.safety.collision
    goal = _pose(robot, **CROSSINGS[case])
    assert m.clearance(goal[None])[0] < 0  # the pose asked for really crosses a link
    # there and back: 30 fps frames, 6 s toward the crossing (the start-up ramp to it takes up
    # to 4 s at the ease speed), then 6 s back to neutral
    frames = [(i / 30, goal) for i in range(180)] + [(i / 30, m.neutral_rad) for i in range(180, 360)]
    sup, cmds, vs, lim, dt = _run(robot, frames, 12.0)
    _check_limits(cmds, dt, lim)
    c = m.clearance(cmds)
    assert c.min() >= m.margin_m - TOL, c.min()
    assert sup.self_collisions_avoided > 0
    # the filter's bookkeeping is the command sent: the next step's velocity and acceleration
    # are measured from what the guard let through
    np.testing.assert_allclose(vs, np.diff(cmds, axis=0) / dt, atol=1e-9)
    # it came close (stopped short, not held far away) and went back to neutral
    assert c.min() < m.margin_m + 0.02
    np.testing.assert_allclose(cmds[-1], m.neutral_rad, atol=1e-6)
    # without the guard the same frames are commanded through the link
    _, raw, _, _, _ = _run(robot, frames, 12.0, guard=False)
    assert m.clearance(raw).min() < 0


def test_far_limits_are_stopped_short_by_the_guard():
    """Every joint to its far limit (test_safety's clamp test): the right hand stops short of the
    torso by the margin, every limit holds."""
    robot = DXL
    m = robot.safety.collision
    far = np.array([j.max_rad for j in robot.joints]) + 5.0
    frames = [(k / 30, far) for k in range(300)]
    sup, cmds, _, lim, dt = _run(robot, frames, 10.0)
    _check_limits(cmds, dt, lim)
    assert m.clearance(cmds).min() >= m.margin_m - TOL
    assert sup.self_collisions_avoided > 0


values = st.one_of(st.floats(-3.0, 3.0), st.sampled_from([np.nan, np.inf, 1e6, -1e6]))
N = len(DXL.joints)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    present=st.lists(st.floats(0.0, 1.0), min_size=N, max_size=N),
    frame_values=st.lists(st.lists(values, min_size=N, max_size=N), min_size=1, max_size=12),
    gaps=st.lists(st.floats(0.0, 0.4), min_size=12, max_size=12),
)
def test_property_margin_and_limits_hold_whatever_the_targets(present, frame_values, gaps):
    """Whatever the targets (through links, NaN, inf, far outside the limits) and their timing:
    every limit holds at every tick, and from the first clear command on every command keeps
    the margin."""
    robot = DXL
    m = robot.safety.collision
    lim = JointLimits.from_joints(robot.joints)
    start = lim.min_rad + np.array(present) * (lim.max_rad - lim.min_rad)
    frames, t = [], 0.0
    for i, q in enumerate(frame_values):
        t += gaps[i]
        frames.append((t, np.array(q, dtype=np.float64)))
    # frames' stream times: i / 30 (pushed at their arrival)
    lim_ = JointLimits.from_joints(robot.joints)
    sup = Supervisor(lim_, robot.safety, 0.01)
    sup.start(start, 0.0)
    cmds, i = [sup.filter.q.copy()], 0
    for k in range(300):
        now = k * 0.01
        while i < len(frames) and frames[i][0] <= now:
            sup.push(i / 30, frames[i][1], now)
            i += 1
        cmds.append(sup.tick(now))
    cmds = np.array(cmds)
    _check_limits(cmds, 0.01, lim)
    c = m.clearance(cmds)
    # from the first command that keeps every pair clear (the start, where that is clear) on,
    # every command does; pairs within the margin at a colliding start are excused until they clear
    clear = np.nonzero(c >= m.margin_m)[0]
    if len(clear):
        assert c[clear[0] :].min() >= m.margin_m - TOL, c[clear[0] :].min()


# -- the real takes ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ROBOTS)
def test_real_takes_command_no_collision(name):
    """Both BEAT2 takes through the retargeting, the filter and the guard, with due times 300 ms
    after the frames (the live path): no command within the margin (so none colliding), every
    limit kept. The counts (how often the guard acts; what the filter alone would command) are
    printed here and measured by benchmarks/collision_guard.py."""
    robot = load_robot(example_robot_path(name))
    m = robot.safety.collision
    lim = JointLimits.from_joints(robot.joints)
    dt = 1.0 / max(b.control_hz for b in robot.buses)
    for take in TAKES:
        poses = load_body_poses(DATA / take)
        rt = Retargeter(robot)
        targets = np.array([rt(p) for p in poses])
        sup = Supervisor(lim, robot.safety, dt)
        sup.start(lim.neutral_rad, 0.0)
        n, latency, i, cmds = len(poses), 0.3, 0, []
        for k in range(int(((n - 1) / 30 + latency + 0.5) / dt)):
            now = k * dt
            while i < n and i / 30 + 0.1 <= now:  # each frame 200 ms before it is due
                sup.push(i / 30, targets[i], now, i / 30 + latency)
                i += 1
            cmds.append(sup.tick(now))
        cmds = np.array(cmds)
        c = m.clearance(cmds)
        print(
            f"{name} {take}: ticks {len(cmds)}, colliding {int((c < 0).sum())}, within margin "
            f"{int((c < m.margin_m - TOL).sum())}, self_collisions_avoided {sup.self_collisions_avoided}"
        )
        assert c.min() >= m.margin_m - TOL, c.min()
        _check_limits(np.vstack([lim.neutral_rad, cmds]), dt, lim)


def test_documented_collision_section_loads():
    """The ``collision:`` example in retarget_robot.description's docstring is a valid section."""
    import yaml

    from speechact.retarget_robot import description

    doc = description.__doc__
    block = doc[doc.index("    collision:\n") :].split('"""')[0]
    section = yaml.safe_load(textwrap.dedent(block))["collision"]
    m = robot_from_dict(_raw(**section)).safety.collision
    assert m.margin_m == section["margin_m"] and m.dims["hand.length_m"] == section["hand"]["length_m"]
    assert frozenset(("l_hand", "r_hand")) not in {frozenset(p) for p in m.link_pairs}


def test_a_colliding_start_moves_out_then_is_guarded():
    """Servos that start inside the margin (present positions in a colliding pose) are not held
    there: the pairs already too close are excused until they clear it, then guarded."""
    robot = DXL
    m = robot.safety.collision
    start = _pose(robot, **CROSSINGS["torso"])
    assert m.clearance(start[None])[0] < 0
    goal = _pose(robot, **CROSSINGS["head"])  # neutral first, then through the head
    frames = [(i / 30, m.neutral_rad) for i in range(180)] + [(i / 30, goal) for i in range(180, 400)]
    sup, cmds, _, lim, dt = _run(robot, frames, 13.0, present=start)
    _check_limits(cmds, dt, lim)
    c = m.clearance(cmds)
    clear = np.nonzero(c >= m.margin_m)[0]
    assert len(clear) and c[clear[0] :].min() >= m.margin_m - TOL
    at_neutral = np.abs(cmds[: int(6.0 / dt)] - m.neutral_rad).max(axis=1) < 1e-3
    assert at_neutral.any()  # it got out and reached neutral before the head crossing
    assert sup.self_collisions_avoided > 0  # and the head crossing was stopped short
