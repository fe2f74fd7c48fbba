"""Self-collision capsules from a URDF's collision shapes: geometry, pairs, the guard on the
example (arms through the torso and head stopped short), and the real takes (0 commanded)."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from speechact.errors import InputError
from speechact.model.data.motion import load_body_poses
from speechact.retarget_robot.collision import UrdfCollisionModel, _shape_capsules, segment_distances
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.retarget_robot.retarget import Retargeter
from speechact.retarget_robot.safety import JointLimits, Supervisor
from speechact.retarget_robot.urdf import Shape
from tests.retarget_robot.test_collision import DATA, TAKES, TOL, _check_limits, _pose, _run

EXAMPLE = load_robot(example_robot_path("urdf_upper_body"))


def _inside_capsules(points: np.ndarray, caps) -> np.ndarray:
    """(N,) True where a point lies in at least one (a, b, r) capsule."""
    inside = np.zeros(len(points), dtype=bool)
    for a, b, r in caps:
        d = segment_distances(
            points, points, np.broadcast_to(a, points.shape), np.broadcast_to(b, points.shape)
        )
        inside |= d <= r + 1e-12
    return inside


def test_primitive_capsules_cover_what_they_should():
    rng = np.random.default_rng(0)
    turn = np.eye(4)
    turn[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # z -> x
    turn[:3, 3] = [0.1, 0.2, 0.3]
    # a box 0.12 x 0.20 x 0.30: three capsules of radius 0.06 along its length
    box = Shape("l", "box", turn, size=(0.12, 0.20, 0.30))
    caps = _shape_capsules(box)
    assert len(caps) == 3 and all(r == pytest.approx(0.06) for _, _, r in caps)
    local = rng.uniform(-0.5, 0.5, size=(4000, 3)) * [0.12, 0.20, 0.30]
    pts = local @ turn[:3, :3].T + turn[:3, 3]
    inside = _inside_capsules(pts, caps)
    # most of the box (all but its rounded long edges and the rims of its end faces: about 3/4
    # of this box's volume by sampling) and every face's centre are covered
    assert inside.mean() > 0.7, inside.mean()
    faces = np.array([[s * 0.06, 0, 0] for s in (-1, 1)] + [[0, s * 0.10, 0] for s in (-1, 1)])
    faces = np.vstack([faces, [[0, 0, s * 0.15] for s in (-1, 1)]]) * (1 - 1e-9)
    assert _inside_capsules(faces @ turn[:3, :3].T + turn[:3, 3], caps).all()
    # and nothing sticks out of the box's own bounds (the caps reach the end faces)
    probe = rng.uniform(-1, 1, size=(4000, 3)) * 0.4
    cov = _inside_capsules(probe, caps)
    lp = (probe[cov] - turn[:3, 3]) @ turn[:3, :3]
    assert (np.abs(lp) <= np.array([0.06, 0.10, 0.15]) + 1e-9).all()
    # a cylinder along its z: caps reach its end faces
    cyl = Shape("l", "cylinder", np.eye(4), radius=0.02, length=0.1)
    ((a, b, r),) = _shape_capsules(cyl)
    np.testing.assert_allclose([a, b], [[0, 0, -0.03], [0, 0, 0.03]])
    assert r == 0.02
    sph = Shape("l", "sphere", turn, radius=0.05)
    ((a, b, r),) = _shape_capsules(sph)
    np.testing.assert_allclose(a, turn[:3, 3]) and np.testing.assert_allclose(b, turn[:3, 3])
    assert _shape_capsules(Shape("l", "mesh", np.eye(4), filename="x.stl")) == []


def test_example_capsules_follow_the_urdf_fk_and_pairs_skip_joined_links():
    m = EXAMPLE.safety.collision
    assert isinstance(m, UrdfCollisionModel)
    assert "base_link" in m.links and "l_shoulder_link" not in m.links  # no collision shape there
    pairs = {frozenset(p) for p in m.link_pairs}
    # joined through links without shapes (the shoulder's pitch/roll links): not checked
    assert frozenset(("base_link", "l_upper_arm_yaw_link")) not in pairs
    assert frozenset(("l_forearm_link", "l_hand_link")) not in pairs
    assert frozenset(("base_link", "neck_link")) not in pairs
    for p in [("base_link", "l_forearm_link"), ("base_link", "head_link"), ("head_link", "l_hand_link")]:
        assert frozenset(p) in pairs, p
    rng = np.random.default_rng(2)
    q = rng.uniform(-1.0, 1.0, size=(8, len(EXAMPLE.joints)))
    pts = m.capsule_points(q)
    for k in range(len(q)):
        fk = EXAMPLE.urdf.fk(dict(zip(EXAMPLE.joint_names, q[k])))
        for c, cap in enumerate(m.capsules):
            t = fk[cap.link]
            want = np.array([cap.a, cap.b]) @ t[:3, :3].T + t[:3, 3]
            np.testing.assert_allclose(pts[k, c], want, atol=1e-12)
    # the distance bound: moving one joint by dq moves no capsule end point further than lever * dq
    for i in range(len(EXAMPLE.joints)):
        dq = np.zeros(len(EXAMPLE.joints))
        dq[i] = 1e-3
        moved = np.linalg.norm(m.capsule_points(q + dq) - pts, axis=-1).max()
        assert moved <= m.lever_m[i] * 1e-3 * (1 + 1e-6) + 1e-15, EXAMPLE.joint_names[i]


CROSSINGS = {
    "torso": dict(l_shoulder_pitch=0.3, l_shoulder_roll=-0.2, l_shoulder_yaw=-1.2, l_elbow=2.2),
    "head": dict(l_shoulder_pitch=2.6, l_shoulder_roll=-0.2, l_shoulder_yaw=-1.2, l_elbow=2.2),
    "both": dict(
        l_shoulder_roll=-0.2, l_shoulder_yaw=-1.2, l_elbow=1.8,
        r_shoulder_roll=-0.2, r_shoulder_yaw=-1.2, r_elbow=1.8,
    ),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(CROSSINGS))
def test_arms_through_the_torso_or_head_are_stopped_short(case):
    m = EXAMPLE.safety.collision
    goal = _pose(EXAMPLE, **CROSSINGS[case])
    assert m.clearance(goal[None])[0] < 0  # the pose asked for really crosses a link
    frames = [(i / 30, goal) for i in range(180)] + [(i / 30, m.neutral_rad) for i in range(180, 360)]
    sup, cmds, vs, lim, dt = _run(EXAMPLE, frames, 12.0)
    _check_limits(cmds, dt, lim)
    c = m.clearance(cmds)
    assert c.min() >= m.margin_m - TOL, c.min()
    assert sup.self_collisions_avoided > 0
    np.testing.assert_allclose(vs, np.diff(cmds, axis=0) / dt, atol=1e-9)
    assert c.min() < m.margin_m + 0.02  # stopped short, not held far away
    np.testing.assert_allclose(cmds[-1], m.neutral_rad, atol=1e-6)
    _, raw, _, _, _ = _run(EXAMPLE, frames, 12.0, guard=False)
    assert m.clearance(raw).min() < 0


@pytest.mark.parametrize("name", ["urdf_upper_body", "urdf_upper_body_ik"])
def test_real_takes_command_no_collision(name):
    """The BEAT2 takes through the retargeting (directions, or IK on the URDF), the filter and
    the URDF capsule guard at 300 ms latency: no command within the margin, every limit kept."""
    robot = load_robot(example_robot_path(name))
    m = robot.safety.collision
    lim = JointLimits.from_joints(robot.joints)
    dt = 1.0 / max(b.control_hz for b in robot.buses)
    for take in TAKES if name == "urdf_upper_body" else TAKES[:1]:  # IK: one take (suite time)
        poses = load_body_poses(DATA / take)
        rt = Retargeter(robot)
        targets = np.array([rt(p) for p in poses])
        sup = Supervisor(lim, robot.safety, dt)
        sup.start(lim.neutral_rad, 0.0)
        n, latency, i, cmds = len(poses), 0.3, 0, []
        for k in range(int(((n - 1) / 30 + latency + 0.5) / dt)):
            now = k * dt
            while i < n and i / 30 + 0.1 <= now:
                sup.push(i / 30, targets[i], now, i / 30 + latency)
                i += 1
            cmds.append(sup.tick(now))
        cmds = np.array(cmds)
        c = m.clearance(cmds)
        raw = m.clearance(np.clip(targets, lim.min_rad, lim.max_rad))
        print(
            f"{name} {take}: ticks {len(cmds)}, targets within margin {int((raw < m.margin_m).sum())} "
            f"of {len(raw)}, commands within margin {int((c < m.margin_m - TOL).sum())}, "
            f"self_collisions_avoided {sup.self_collisions_avoided}"
        )
        assert c.min() >= m.margin_m - TOL, c.min()
        _check_limits(np.vstack([lim.neutral_rad, cmds]), dt, lim)


def _yaml(tmp_path, collision: str):
    ex = example_robot_path("urdf_upper_body")
    text = ex.read_text().replace(
        "urdf: urdf/upper_body.urdf", f"urdf: {ex.parent / 'urdf' / 'upper_body.urdf'}"
    )
    start, end = text.index("collision:"), text.index("defaults:")
    p = tmp_path / "r.yaml"
    p.write_text(text[:start] + textwrap.dedent(collision) + text[end:])
    return p


def test_collision_section_with_a_urdf(tmp_path):
    r = load_robot(_yaml(tmp_path, "collision: {margin_m: 0.01, ignore: [[l_hand_link, r_hand_link]]}\n"))
    m = r.safety.collision
    assert m.margin_m == 0.01 and frozenset(("l_hand_link", "r_hand_link")) not in {
        frozenset(p) for p in m.link_pairs
    }
    assert load_robot(_yaml(tmp_path, "collision: {enabled: false}\n")).safety.collision is None
    with pytest.raises(InputError, match=r"'torso'.*capsules come from its URDF's <collision> shapes"):
        load_robot(_yaml(tmp_path, "collision: {torso: {width_m: 0.2}}\n"))
    with pytest.raises(InputError, match=r"'l_shoulder_link' has no collision shapes"):
        load_robot(_yaml(tmp_path, "collision: {ignore: [[l_shoulder_link, base_link]]}\n"))
    with pytest.raises(InputError, match=r"are joined links"):
        load_robot(_yaml(tmp_path, "collision: {ignore: [[l_upper_arm_yaw_link, base_link]]}\n"))
    # a neutral pose inside a link is refused, naming the pair
    with pytest.raises(InputError, match=r"collision: the neutral pose brings \w+ and \w+ within"):
        load_robot(_yaml(tmp_path, "collision: {margin_m: 0.2}\n"))


def test_broad_phase_gives_exact_distances_near_and_lower_bounds_far():
    """pair_distances is exact for every pair that comes near the margin and never above the
    capsules' true distance (the guard decides as if every pair were computed)."""
    from speechact.retarget_robot.collision import BROAD_PHASE_M

    m = EXAMPLE.safety.collision
    rng = np.random.default_rng(11)
    lo = np.array([j.min_rad for j in EXAMPLE.joints])
    hi = np.array([j.max_rad for j in EXAMPLE.joints])
    for _ in range(20):
        q = lo + rng.uniform(0, 1, size=(16, len(lo))) * (hi - lo)
        pts = m.capsule_points(q)
        a, b = pts[:, m._pi], pts[:, m._pj]
        exact = segment_distances(a[..., 0, :], a[..., 1, :], b[..., 0, :], b[..., 1, :]) - m._rsum
        got = m.pair_distances(q)
        assert (got <= exact + 1e-12).all()
        near = exact < m.margin_m + BROAD_PHASE_M
        np.testing.assert_allclose(got[near], exact[near], atol=1e-12)
        assert (got[~near] >= m.margin_m).all()  # a bound stands in only well above the margin
        np.testing.assert_allclose(m.clearance(q), exact.min(axis=1), atol=1e-12)


_N = len(EXAMPLE.joints)
_values = st.one_of(st.floats(-3.0, 3.0), st.sampled_from([np.nan, np.inf, 1e6, -1e6]))


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    present=st.lists(st.floats(0.0, 1.0), min_size=_N, max_size=_N),
    frame_values=st.lists(st.lists(_values, min_size=_N, max_size=_N), min_size=1, max_size=12),
    gaps=st.lists(st.floats(0.0, 0.4), min_size=12, max_size=12),
)
def test_property_margin_and_limits_hold_with_urdf_capsules(present, frame_values, gaps):
    """As test_collision's property test, on the URDF capsules: whatever the targets, every limit
    holds and from the first clear command on every command keeps the margin (this also checks
    the guard's distance bound, which skips the kinematics, against the URDF's levers)."""
    m = EXAMPLE.safety.collision
    lim = JointLimits.from_joints(EXAMPLE.joints)
    start = lim.min_rad + np.array(present) * (lim.max_rad - lim.min_rad)
    frames, t = [], 0.0
    for i, q in enumerate(frame_values):
        t += gaps[i]
        frames.append((t, np.array(q, dtype=np.float64)))
    sup = Supervisor(lim, EXAMPLE.safety, 0.01)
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
    clear = np.nonzero(c >= m.margin_m)[0]
    if len(clear):
        assert c[clear[0] :].min() >= m.margin_m - TOL, c[clear[0] :].min()
