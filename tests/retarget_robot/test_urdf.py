"""URDF-backed robot descriptions: parsing, limits from the URDF, refusals, the shipped example."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from speechact.errors import InputError
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.retarget_robot.retarget import arm_rotation
from speechact.retarget_robot.urdf import load_urdf

EXAMPLE = example_robot_path("urdf_upper_body")
EXAMPLE_URDF = EXAMPLE.parent / "urdf" / "upper_body.urdf"
# SMPL-X axes (x left, y up, z forward) -> the URDF's (x forward, y left, z up)
SMPL_TO_ROS = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

TINY_URDF = """<?xml version="1.0"?>
<robot name="tiny">
  <link name="base"/>
  <link name="a">
    <visual>
      <origin xyz="0 0 0.05"/>
      <geometry><mesh filename="package://gone/a.stl" scale="0.001 0.001 0.001"/></geometry>
    </visual>
    <collision><geometry><cylinder radius="0.02" length="0.1"/></geometry></collision>
  </link>
  <link name="b"/>
  <link name="c"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="a"/><origin xyz="0 0 0.1" rpy="0 0 1.5707963267948966"/>
    <axis xyz="0 0 2"/><limit lower="-1.0" upper="1.5" velocity="3.0" effort="1"/>
  </joint>
  <joint name="j2" type="continuous">
    <parent link="a"/><child link="b"/><origin xyz="0.1 0 0"/><axis xyz="0 1 0"/>
  </joint>
  <joint name="slide" type="prismatic">
    <parent link="b"/><child link="c"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="0.1" velocity="1" effort="1"/>
  </joint>
</robot>
"""


def _yaml(tmp_path: Path, joints: str, urdf: str = "tiny.urdf", extra: str = "") -> Path:
    text = textwrap.dedent(
        """\
        name: t
        urdf: {urdf}
        buses: {{dxl: {{kind: dynamixel, port: /dev/null}}}}
        collision: {{enabled: false}}
        defaults: {{model: XM430-W350, max_velocity_rad_s: 2.0, max_acceleration_rad_s2: 20.0}}
        {extra}joints:
        """
    ).format(urdf=urdf, extra=extra)
    p = tmp_path / "robot.yaml"
    p.write_text(text + textwrap.indent(textwrap.dedent(joints), "  "))
    return p


@pytest.fixture
def tiny(tmp_path):
    (tmp_path / "tiny.urdf").write_text(TINY_URDF)
    return tmp_path


def test_tiny_urdf_parses_tree_axes_limits_and_a_missing_mesh(tiny):
    u = load_urdf(tiny / "tiny.urdf")
    assert u.name == "tiny" and u.root == "base" and u.links == ("base", "a", "b", "c")
    j1 = u.joints["j1"]
    assert (j1.lower_rad, j1.upper_rad, j1.velocity_rad_s) == (-1.0, 1.5, 3.0)
    np.testing.assert_allclose(j1.axis, [0, 0, 1])  # normalised
    assert u.joints["j2"].lower_rad is None and u.joints["j2"].type == "continuous"
    assert u.rotary_joints == ("j1", "j2")
    assert u.chain("c") == ("j1", "j2", "slide")
    (mesh,) = u.visuals["a"]
    assert mesh.kind == "mesh" and mesh.filename.endswith("a.stl") and mesh.size == (0.001,) * 3
    (cyl,) = u.collisions["a"]
    assert cyl.kind == "cylinder" and (cyl.radius, cyl.length) == (0.02, 0.1)
    # FK by hand: j1 turns about z (after the origin's 90 deg yaw), b sits 0.1 along a's x
    t = u.fk({"j1": 0.5, "slide": 0.05})
    yaw = np.pi / 2 + 0.5
    np.testing.assert_allclose(t["b"][:3, 3], [0.1 * np.cos(yaw), 0.1 * np.sin(yaw), 0.1], atol=1e-12)
    np.testing.assert_allclose(t["c"][:3, 3], t["b"][:3, 3] + 0.05 * t["b"][:3, 0], atol=1e-12)
    batch = u.fk_batch(np.array([[0.5, 0.05], [0.0, 0.0]]), ["j1", "slide"])
    np.testing.assert_allclose(batch[0, u.link_index("c")], t["c"], atol=1e-12)


def test_example_urdf_fk_matches_the_retargetings_arm_model():
    """The example's axes follow retarget.arm_rotation: FK of the same angles gives the same
    upper-arm and forearm directions (right arm: the mirror image)."""
    u = load_urdf(EXAMPLE_URDF)
    rng = np.random.default_rng(7)
    q = rng.uniform(-1.5, 1.5, size=(64, 4))
    for side, mirror in (("l", 1.0), ("r", -1.0)):
        names = [f"{side}_shoulder_pitch", f"{side}_shoulder_roll", f"{side}_shoulder_yaw", f"{side}_elbow"]
        poses = u.fk_batch(q, names)
        s, e, w = (poses[:, u.link_index(f"{side}_{n}_link"), :3, 3] for n in ("shoulder", "forearm", "hand"))
        for k in range(len(q)):
            r_up, r_fore = arm_rotation(*q[k])
            want_u = SMPL_TO_ROS @ r_up @ [0.0, -1.0, 0.0]
            want_f = SMPL_TO_ROS @ r_fore @ [0.0, -1.0, 0.0]
            want_u[1] *= mirror
            want_f[1] *= mirror
            np.testing.assert_allclose((e[k] - s[k]) / 0.16, want_u, atol=1e-9)
            np.testing.assert_allclose((w[k] - e[k]) / 0.14, want_f, atol=1e-9)


def test_example_description_takes_limits_from_the_urdf():
    robot = load_robot(EXAMPLE)
    u = robot.urdf
    assert u is not None and u.name == "speechact_upper_body"
    assert set(robot.joint_names) == set(u.rotary_joints)
    pan = robot.joint("neck_pan")
    assert (pan.min_rad, pan.max_rad) == (-1.4, 1.4)
    assert robot.limit_origin["neck_pan"] == {"min_rad": "urdf", "max_rad": "urdf"}
    elbow = robot.joint("l_elbow")
    assert (elbow.min_rad, elbow.max_rad) == (0.0, 2.2)  # the YAML narrows the URDF's 2.3
    assert robot.limit_origin["l_elbow"] == {"min_rad": "urdf", "max_rad": "yaml"}
    for j in robot.joints:  # every limit inside the URDF's, every speed within it
        uj = u.joints[j.name]
        assert uj.lower_rad <= j.min_rad < j.max_rad <= uj.upper_rad
        assert j.max_velocity_rad_s <= uj.velocity_rad_s
    # a copy with another bus keeps the URDF
    assert robot.with_bus("dxl", port="/dev/ttyUSB9").urdf is u


def test_yaml_limit_wider_than_the_urdf_is_refused_in_one_line(tiny):
    p = _yaml(tiny, "- {name: j1, id: 1, max_rad: 1.8, source: null}\n")
    with pytest.raises(InputError) as e:
        load_robot(p)
    msg = str(e.value)
    assert "\n" not in msg
    for word in (str(p), "tiny.urdf", "'j1'", "max_rad", "1.8", "1.5"):
        assert word in msg, (word, msg)
    p = _yaml(tiny, "- {name: j1, id: 1, min_rad: -1.2, source: null}\n")
    with pytest.raises(InputError, match=r"'min_rad' -1.2 is wider than the URDF's lower limit -1"):
        load_robot(p)


def test_narrower_limits_and_continuous_joints_with_yaml_limits_load(tiny):
    p = _yaml(
        tiny,
        """\
        - {name: j1, id: 1, min_rad: -0.5, source: null}
        - {name: j2, id: 2, min_rad: -2.0, max_rad: 2.0, source: null}
        """,
    )
    r = load_robot(p)
    assert (r.joint("j1").min_rad, r.joint("j1").max_rad) == (-0.5, 1.5)
    assert r.limit_origin["j1"] == {"min_rad": "yaml", "max_rad": "urdf"}
    assert r.limit_origin["j2"] == {"min_rad": "yaml", "max_rad": "yaml"}


@pytest.mark.parametrize(
    "joints, words",
    [
        ("- {name: elbow, id: 1, source: null}\n", ["'elbow'", "not a joint of the URDF", "['j1', 'j2']"]),
        ("- {name: slide, id: 1, source: null}\n", ["'slide'", "prismatic", "revolute"]),
        ("- {name: j2, id: 1, source: null}\n", ["'j2'", "no lower limit", "continuous", "'min_rad'"]),
        ("- {name: j1, id: 1, max_velocity_rad_s: 3.5, source: null}\n", ["'j1'", "3.5", "velocity limit 3"]),
    ],
)
def test_joints_the_urdf_cannot_back_are_refused(tiny, joints, words):
    p = _yaml(tiny, joints)
    with pytest.raises(InputError) as e:
        load_robot(p)
    msg = str(e.value)
    assert msg.startswith(str(p)) and "\n" not in msg
    for w in words:
        assert w in msg, (w, msg)


@pytest.mark.parametrize(
    "text, words",
    [
        ("<robot name='x'><link name='a'>", ["not valid XML"]),
        ("<robo name='x'/>", ["<robot>"]),
        ("<robot><link name='a'/></robot>", ["'name'"]),
        (
            "<!DOCTYPE r [<!ENTITY e 'boom'>]><robot name='x'><link name='&e;'/></robot>",
            ["DTD or entities"],
        ),
        (
            "<robot name='x'><link name='a'/><link name='b'/><joint name='j' type='revolute'>"
            "<parent link='a'/><child link='b'/><axis xyz='0 0 1'/></joint></robot>",
            ["'j'", "<limit"],
        ),
        (
            "<robot name='x'><link name='a'/><link name='b'/><joint name='j' type='hinge'>"
            "<parent link='a'/><child link='b'/></joint></robot>",
            ["'hinge'"],
        ),
        ("<robot name='x'><link name='a'/><link name='b'/></robot>", ["one root link"]),
        (
            "<robot name='x'><link name='a'/><joint name='j' type='fixed'>"
            "<parent link='a'/><child link='zz'/></joint></robot>",
            ["'zz'", "not defined"],
        ),
    ],
)
def test_bad_urdf_files_are_one_line_errors_naming_the_file(tmp_path, text, words):
    f = tmp_path / "bad.urdf"
    f.write_text(text)
    with pytest.raises(InputError) as e:
        load_urdf(f)
    msg = str(e.value)
    assert str(f) in msg and "\n" not in msg
    for w in words:
        assert w in msg, (w, msg)


def test_missing_urdf_file_names_the_yaml_and_the_urdf(tmp_path):
    p = _yaml(tmp_path, "- {name: j1, id: 1, source: null}\n", urdf="nowhere.urdf")
    with pytest.raises(InputError, match=r"robot.yaml: .*nowhere.urdf: URDF file not found"):
        load_robot(p)


def test_yaml_only_robots_do_not_import_the_urdf_parser():
    code = (
        "import sys\n"
        "from speechact.retarget_robot.description import example_robot_path, load_robot\n"
        "for n in ('dxl_upper_body', 'can_mit_arms', 'so101_follower'):\n"
        "    load_robot(example_robot_path(n))\n"
        "assert 'yourdfpy' not in sys.modules and 'trimesh' not in sys.modules\n"
        "load_robot(example_robot_path('urdf_upper_body'))\n"
        "assert 'yourdfpy' in sys.modules and 'torch' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_example_streams_a_real_take_on_the_mock_bus_within_the_urdf_limits():
    from speechact.driver.sinks.robot import make_robot_sink
    from speechact.driver.sources import MotionFileSource
    from speechact.driver.stream import run_stream
    from tests.conftest import TAKE1

    robot = load_robot(EXAMPLE)
    sink, cleanup = make_robot_sink(EXAMPLE, "mock")
    sink.open()
    chain = next(iter(sink.mocks.values()))
    chain.goal_log = []
    try:
        stats = run_stream(MotionFileSource(TAKE1.with_suffix(".npz")), [sink], duration_s=2.5)
    finally:
        cleanup()
    assert stats["reason"] == "duration reached" and stats["close_errors"] == []
    assert stats["limit_violations"] == 0 and stats["bus_writes"] > 150
    by_id = {j.id: j for j in robot.joints}
    goals: dict[str, list[float]] = {j.name: [] for j in robot.joints}
    for _, sid, ticks in chain.goal_log:
        goals[by_id[sid].name].append(by_id[sid].model.ticks_to_rad(ticks))
    for j in robot.joints:
        g = np.array(goals[j.name])
        q = j.model.rad_per_tick
        assert len(g) > 50 and j.min_rad - q <= g.min() and g.max() <= j.max_rad + q, j.name
    assert np.ptp(goals["l_elbow"]) > 0.02 and np.ptp(goals["r_shoulder_pitch"]) > 0.02
    assert not any(chain.torque().values())  # ended at neutral, torque off
    for sid, p in chain.positions_rad().items():
        assert p == pytest.approx(by_id[sid].neutral_rad, abs=robot.safety.neutral_tolerance_rad + 0.02)


def test_without_yourdfpy_a_urdf_description_says_what_to_install(tmp_path):
    code = (
        "import sys\n"
        "sys.modules['yourdfpy'] = None  # as if not installed\n"
        "from speechact.errors import InputError\n"
        "from speechact.retarget_robot.description import example_robot_path, load_robot\n"
        "load_robot(example_robot_path('dxl_upper_body'))\n"
        "try:\n"
        "    load_robot(example_robot_path('urdf_upper_body'))\n"
        "except InputError as e:\n"
        "    print(e)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, timeout=120, capture_output=True, text=True
    )
    line = out.stdout.strip()
    assert "urdf_upper_body.yaml" in line and "urdf: urdf/upper_body.urdf" in line, line
    assert "pip install 'speechact[urdf]'" in line and "\n" not in line


def test_ik_example_names_the_urdf_links_of_both_arms():
    robot = load_robot(example_robot_path("urdf_upper_body_ik"))
    assert robot.urdf is not None and [a.arm for a in robot.ik] == ["left", "right"]
    assert robot.joint_names == load_robot(EXAMPLE).joint_names
    assert load_robot(EXAMPLE).ik == ()


def test_mesh_files_are_found_or_reported_missing_never_loaded(tmp_path):
    pkg = tmp_path / "my_robot"
    (pkg / "urdf").mkdir(parents=True)
    (pkg / "meshes").mkdir()
    (pkg / "meshes" / "a.stl").write_text("not a real mesh: never read")
    text = TINY_URDF.replace("package://gone/a.stl", "package://my_robot/meshes/a.stl")
    text = text.replace(
        '<link name="b"/>',
        '<link name="b"><visual><geometry><mesh filename="b.dae"/></geometry></visual></link>',
    )
    (pkg / "urdf" / "r.urdf").write_text(text)
    u = load_urdf(pkg / "urdf" / "r.urdf")
    assert u.mesh_files() == {"package://my_robot/meshes/a.stl": pkg / "meshes" / "a.stl", "b.dae": None}
