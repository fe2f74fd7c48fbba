"""The browser viewer's links of a URDF robot: the URDF's shape, posed as its FK says."""

from __future__ import annotations

import numpy as np
import pytest

from speechact.driver.sinks.viewer_scene import URDF_TO_VIEWER, pose_links, robot_links
from speechact.retarget_robot.description import example_robot_path, load_robot

TURNED_URDF = """<?xml version="1.0"?>
<robot name="turned">
  <link name="base">
    <visual><origin rpy="0 0.4 0"/><geometry><box size="0.1 0.2 0.3"/></geometry></visual>
  </link>
  <link name="arm">
    <visual>
      <origin xyz="0 0 0.1" rpy="0.3 0 0"/><geometry><cylinder radius="0.02" length="0.2"/></geometry>
    </visual>
  </link>
  <link name="tip"><visual><geometry><mesh filename="missing.stl"/></geometry></visual></link>
  <link name="end"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="arm"/><origin xyz="0.1 0 0.2" rpy="0.5 -0.2 1.0"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" velocity="3" effort="1"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="arm"/><child link="tip"/><origin xyz="0 0 0.2" rpy="0 0.7 0"/>
    <axis xyz="1 0 0"/><limit lower="-1" upper="1" velocity="3" effort="1"/>
  </joint>
  <joint name="j3" type="fixed">
    <parent link="tip"/><child link="end"/><origin xyz="0.05 0.03 0.1"/>
  </joint>
</robot>
"""


def _check_against_fk(robot, chain, q):
    poses = pose_links(chain, q)
    index = {link["name"]: i for i, link in enumerate(chain["links"])}
    lift = np.asarray(chain["links"][0]["xyz"])
    fk = robot.urdf.fk(q)
    rest = robot.urdf.fk({})
    for link in robot.urdf.links:
        got = poses[index[link]]
        np.testing.assert_allclose(got[:3, 3], URDF_TO_VIEWER @ fk[link][:3, 3] + lift, atol=1e-9)
        # node axes = the link's axes with its rest rotation taken out
        want = URDF_TO_VIEWER @ fk[link][:3, :3] @ rest[link][:3, :3].T @ URDF_TO_VIEWER.T
        np.testing.assert_allclose(got[:3, :3], want, atol=1e-9)


def test_example_links_come_from_the_urdf_and_follow_its_fk():
    robot = load_robot(example_robot_path("urdf_upper_body"))
    chain = robot_links(robot)
    names = [link["name"] for link in chain["links"]]
    assert set(robot.urdf.links) <= set(names) and chain["urdf"] == "speechact_upper_body"
    assert all(link["parent"] < i for i, link in enumerate(chain["links"]))
    assert {link["joint"] for link in chain["links"] if "joint" in link} == set(robot.joint_names)
    shapes = [link["shape"]["type"] for link in chain["links"] if "shape" in link]
    assert shapes.count("cylinder") == 5 and "sphere" in shapes and "box" in shapes
    # standing on the floor: the lowest rest-pose point (the hands) at y = 0; 0.57 m tall
    assert chain["links"][0]["xyz"][1] == pytest.approx(-(0.27 - 0.16 - 0.14 - 0.06), abs=1e-9)
    assert chain["height_m"] == pytest.approx(0.09 + 0.30 + 0.04 + 0.14, abs=0.005)
    rng = np.random.default_rng(3)
    for _ in range(10):
        _check_against_fk(robot, chain, dict(zip(robot.joint_names, rng.uniform(-1.2, 1.2, 10))))
    # the drawn left hand rises forward with shoulder pitch (viewer z = forward)
    i_hand = names.index("l_hand_link")
    down, fwd = pose_links(chain, {"l_shoulder_pitch": 0.0}), pose_links(chain, {"l_shoulder_pitch": 1.5708})
    assert fwd[i_hand, 2, 3] - down[i_hand, 2, 3] > 0.25 and fwd[i_hand, 1, 3] > down[i_hand, 1, 3]


def test_turned_origins_shapes_and_mesh_only_links_are_drawn_where_the_urdf_puts_them(tmp_path):
    (tmp_path / "turned.urdf").write_text(TURNED_URDF)
    (tmp_path / "r.yaml").write_text(
        "name: t\nurdf: turned.urdf\nbuses: {dxl: {kind: dynamixel, port: /dev/null}}\n"
        "collision: {enabled: false}\n"
        "defaults: {model: XM430-W350, max_velocity_rad_s: 2.0, max_acceleration_rad_s2: 20.0}\n"
        "joints:\n  - {name: j1, id: 1, source: null}\n"
    )
    robot = load_robot(tmp_path / "r.yaml")
    chain = robot_links(robot)
    by_name = {link["name"]: link for link in chain["links"]}
    assert by_name["tip"]["joint"] == "urdf:j2"  # a URDF joint the description does not drive
    rods = [n for n in by_name if n.startswith("tip:rod:")]
    assert rods, "a mesh-only link gets a rod to its child joint"
    turned = [n for n in by_name if by_name[n].get("joint", "").startswith("fixed:")]
    assert turned  # the tilted box and cylinder hang under fixed turns
    # the page's JSON rounds lengths to 1e-6 m and axes to 1e-9: over this chain (3 offsets and
    # a rod, each off by at most sqrt(3) * 0.5e-6 m) that is < 4e-6 m
    tol = 4e-6
    rng = np.random.default_rng(5)
    for _ in range(5):
        q = {"j1": float(rng.uniform(-1, 1)), "urdf:j2": float(rng.uniform(-1, 1))}
        poses = pose_links(chain, q)
        fk = robot.urdf.fk({"j1": q["j1"], "j2": q["urdf:j2"]})
        lift = np.asarray(chain["links"][0]["xyz"])
        for link in robot.urdf.links:
            got = poses[[n["name"] for n in chain["links"]].index(link), :3, 3]
            np.testing.assert_allclose(got, URDF_TO_VIEWER @ fk[link][:3, 3] + lift, atol=tol)
        # the cylinder's drawn axis (its holder's y) is the URDF cylinder's z
        k = [n["name"] for n in chain["links"]].index("arm:shape0")
        cyl_axis_urdf = fk["arm"][:3, :3] @ robot.urdf.visuals["arm"][0].origin[:3, :3] @ [0, 0, 1]
        np.testing.assert_allclose(poses[k, :3, 1], URDF_TO_VIEWER @ cyl_axis_urdf, atol=1e-6)
        # the rod ends at the child joint
        rod = by_name[rods[0]]
        kr = [n["name"] for n in chain["links"]].index(rods[0])
        tip_end = poses[kr] @ np.array([0.0, rod["shape"]["length"], 0.0, 1.0])
        np.testing.assert_allclose(tip_end[:3], URDF_TO_VIEWER @ fk["end"][:3, 3] + lift, atol=tol)


def test_yaml_only_robots_keep_their_links():
    robot = load_robot(example_robot_path("dxl_upper_body"))
    chain = robot_links(robot)
    assert "urdf" not in chain and chain["links"][0]["name"] == "base"


class _UrdfRobotSink:
    """Stands in for a robot sink driving the URDF example: the left arm swings, the head pans."""

    name = "urdf"

    def __init__(self):
        import time

        self.robot = load_robot(example_robot_path("urdf_upper_body"))
        self._clock = time.monotonic
        self.t0 = self._clock()

    def last_command_rad(self):
        t = self._clock() - self.t0
        cmd = self.robot.neutral_rad
        cmd.update(l_shoulder_pitch=1.2 + 1.0 * np.sin(2.0 * t), l_elbow=1.2, neck_pan=0.6 * np.sin(t))
        return cmd


def test_urdf_robot_in_headless_chromium():
    """The page draws the URDF robot's links (no page errors) and moves them with the commands."""
    import threading

    from tests.driver.test_viewer_browser import (
        CHROMIUM,
        CHROMIUM_ARGS,
        SHOTS_DIR,
        TIMEOUT_MS,
        TOKEN,
        _in,
        _masks,
    )

    if not CHROMIUM.exists():
        pytest.skip("needs Debian's chromium at /usr/bin/chromium")
    from playwright.sync_api import sync_playwright

    from speechact.driver.sinks.avatar import VIEWER_DIR
    from speechact.driver.sinks.ws import WebSocketSink
    from speechact.driver.sources import MotionFileSource
    from tests.conftest import TAKE1

    fake = _UrdfRobotSink()
    sink = WebSocketSink(
        "127.0.0.1", 0, name="viewer", static_dir=VIEWER_DIR, robot_sinks=[fake], token=TOKEN
    )
    sink.announce = None
    sink.open()
    frames = [b[0] for b in MotionFileSource(TAKE1.with_suffix(".npz"), realtime=False).frames()]
    stop = threading.Event()

    def engine():
        i = 0
        while not stop.wait(1 / 30):
            sink.write(frames[i % len(frames)])
            i += 1

    t = threading.Thread(target=engine, name="test-engine")
    t.start()
    try:
        assert sink._hello_base["robot_links"]["urdf"] == robot_links(fake.robot)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, timeout=TIMEOUT_MS
            )
            try:
                page = browser.new_page(viewport={"width": 1200, "height": 900})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
                page.goto(sink.http_url + "?aa=0&token=" + TOKEN, timeout=TIMEOUT_MS)
                page.wait_for_function(
                    "window.speechact && window.speechact.rendered >= 2", timeout=TIMEOUT_MS
                )
                view = page.locator("#view")
                first = view.screenshot(timeout=TIMEOUT_MS)
                rect = page.evaluate("speechact.robotRect('urdf')")
                n1 = page.evaluate("speechact.rendered")
                page.wait_for_function(f"speechact.rendered > {n1 + 20}", timeout=TIMEOUT_MS)
                page.wait_for_timeout(700)  # the arm swings at 2 rad/s: it has moved
                second = view.screenshot(timeout=TIMEOUT_MS)
                error = page.evaluate("speechact.error")
                if SHOTS_DIR:
                    from pathlib import Path

                    Path(SHOTS_DIR, "viewer-urdf-1.png").write_bytes(first)
                    Path(SHOTS_DIR, "viewer-urdf-2.png").write_bytes(second)
            finally:
                browser.close()
    finally:
        stop.set()
        t.join(5)
        sink.close()
    assert errors == [] and error is None, errors
    assert rect is not None and rect["x1"] > rect["x0"] and rect["y1"] > rect["y0"], rect
    _, steel1 = _masks(first)
    _, steel2 = _masks(second)
    assert _in(steel1, rect).sum() > 300 and _in(steel2, rect).sum() > 300, "the robot is not drawn"
    assert np.logical_xor(steel1, steel2).sum() > 100, "the robot did not move"
