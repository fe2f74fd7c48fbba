"""``speechact robot check``: the per-joint report, the preview PNG, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from speechact.driver.cli import main
from speechact.retarget_robot.description import example_robot_path, load_robot
from tests.conftest import TAKE1

EXAMPLES = sorted(p.stem for p in Path(example_robot_path("dxl_upper_body")).parent.glob("*.yaml"))
TAKE = str(TAKE1.with_suffix(".npz"))
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _json(capsys, argv) -> dict:
    rc = main(["robot", "check", *argv, "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    return json.loads(out.out)


def test_urdf_example_table_names_where_each_limit_came_from(capsys):
    rc = main(["robot", "check", str(example_robot_path("urdf_upper_body")), "--motion", TAKE])
    out = capsys.readouterr().out
    assert rc == 0
    assert "urdf: " in out and "upper_body.urdf" in out and "10 revolute joints" in out
    rows = {line.split()[0]: line for line in out.splitlines() if line.startswith(("neck_", "l_", "r_"))}
    assert len(rows) == 10
    assert "-1.400 urdf" in rows["neck_pan"] and "+1.400 urdf" in rows["neck_pan"]
    assert "+0.000 urdf" in rows["l_elbow"] and "+2.200 yaml" in rows["l_elbow"]
    assert "direction left elbow" in rows["l_elbow"] and "XL430-W250" in rows["l_elbow"]
    assert "frame" in out and "2_scott_0_1_1_f300-600.npz" in out
    assert "self-collision guard: margin 0.02 m" in out and "base_link" in out
    assert "not checked (no box/cylinder/sphere <collision>): l_shoulder_link, r_shoulder_link" in out


def test_report_matches_the_retargeter_and_flags_clipping(capsys):
    """The test pose's angles are the retargeter's for that frame; clipping names the limit and the
    commanded value is the limit (SO-101's elbow meets its +-1.6 rad in this take)."""
    from speechact.model.data.motion import load_body_poses
    from speechact.retarget_robot.retarget import Retargeter

    path = example_robot_path("so101_follower")
    rep = _json(capsys, [str(path), "--motion", TAKE, "--frame", "110"])
    assert rep["test_frame"] == 110 and rep["frames"] == 300
    robot = load_robot(path)
    rt = Retargeter(robot)
    poses = load_body_poses(TAKE)
    q = np.array([rt(p) for p in poses])
    rows = {r["name"]: r for r in rep["joints"]}
    for k, j in enumerate(robot.joints):
        assert rows[j.name]["test_rad"] == pytest.approx(q[110, k], abs=1e-9)
        outside = ((q[:, k] < j.min_rad) | (q[:, k] > j.max_rad)).mean()
        assert rows[j.name]["outside_fraction"] == pytest.approx(outside)
    elbow = rows["elbow_flex"]
    assert elbow["test_rad"] > elbow["max_rad"] and elbow["clipped"] == "max"
    assert elbow["commanded_rad"] == elbow["max_rad"] and elbow["outside_fraction"] > 0.05
    assert rows["gripper"]["source"].startswith("none") and rows["gripper"]["clipped"] is None
    assert rep["test_command_rad"]["elbow_flex"] == elbow["max_rad"]


def test_default_test_pose_is_the_frame_farthest_from_neutral_of_the_bundled_motion(capsys):
    rep = _json(capsys, [str(example_robot_path("dxl_upper_body"))])
    assert rep["motion"] == "the bundled BEAT2 idle motion" and rep["frames"] == 780
    rep2 = _json(capsys, [str(example_robot_path("dxl_upper_body")), "--frame", "0"])
    far = {r["name"]: r for r in rep["joints"]}
    near = {r["name"]: r for r in rep2["joints"]}

    def spread(rows):
        return sum(
            ((r["test_rad"] - r["neutral_rad"]) / (r["max_rad"] - r["min_rad"])) ** 2 for r in rows.values()
        )

    assert spread(far) >= spread(near)


@pytest.mark.parametrize("name", EXAMPLES)
def test_every_example_checks_and_previews(tmp_path, capsys, name):
    out = tmp_path / "p.png"
    rep = _json(capsys, [str(example_robot_path(name)), "--motion", TAKE, "--preview", str(out)])
    assert rep["preview"] == str(out)
    data = out.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 20_000
    assert not [p for p in tmp_path.iterdir() if p.name != "p.png"]  # no temporary left behind
    from PIL import Image

    with Image.open(out) as im:
        assert im.size == (1000, 560)
        px = np.asarray(im.convert("RGB"), dtype=np.int16)
    # the robot is drawn in both halves (shaded shapes, not only the white axes panes)
    for half in (px[:, :500], px[:, 500:]):
        coloured = (np.abs(half - half.mean(axis=2, keepdims=True)).max(axis=2) > 25).sum()
        dark = (half.max(axis=2) < 120).sum()
        assert coloured + dark > 2000, name
    robot = load_robot(example_robot_path(name))
    assert [r["name"] for r in rep["joints"]] == list(robot.joint_names)
    assert (rep.get("urdf") is not None) == (robot.urdf is not None)


def test_the_preview_replaces_an_old_file_whole(tmp_path, capsys):
    out = tmp_path / "p.png"
    out.write_bytes(b"old")
    _json(capsys, [str(example_robot_path("urdf_upper_body")), "--preview", str(out)])
    assert out.read_bytes().startswith(PNG_MAGIC)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["{tmp}/none.yaml"], ["none.yaml", "not found"]),
        (["{bad_yaml}"], ["bad.yaml", "'wheel'", "unknown key"]),
        (["{wide_yaml}"], ["wide.yaml", "'neck_pan'", "max_rad", "1.6", "1.4", "upper_body.urdf"]),
        (["{dxl}", "--motion", "{tmp}/nope.npz"], ["--motion", "nope.npz", "no such file"]),
        (["{dxl}", "--motion", "{not_npz}"], ["--motion", "x.npz"]),
        (["{dxl}", "--motion", TAKE, "--frame", "300"], ["--frame 300", "0..299"]),
        (["{dxl}", "--preview", "{tmp}/no/dir/p.png"], ["--preview", "does not exist"]),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, words):
    ex = example_robot_path("urdf_upper_body")
    bad = tmp_path / "bad.yaml"
    bad.write_text(example_robot_path("dxl_upper_body").read_text() + "wheel: 1\n")
    wide = tmp_path / "wide.yaml"
    text = ex.read_text().replace(
        "urdf: urdf/upper_body.urdf", f"urdf: {ex.parent / 'urdf' / 'upper_body.urdf'}"
    )
    wide.write_text(text.replace("{name: neck_pan,  id: 1,", "{name: neck_pan,  id: 1, max_rad: 1.6,"))
    not_npz = tmp_path / "x.npz"
    not_npz.write_text("not a zip")
    subs = {
        "{tmp}": str(tmp_path),
        "{bad_yaml}": str(bad),
        "{wide_yaml}": str(wide),
        "{dxl}": str(example_robot_path("dxl_upper_body")),
        "{not_npz}": str(not_npz),
    }
    args = []
    for a in argv:
        for k, v in subs.items():
            a = a.replace(k, v)
        args.append(a)
    rc = main(["robot", "check", *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("speechact robot: error: ") and "\n" not in err, err
    for w in words:
        assert w in err, (w, err)


def test_help_has_an_example(capsys):
    with pytest.raises(SystemExit) as e:
        main(["robot", "check", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "speechact robot check config/robots/urdf_upper_body.yaml" in out and "--preview" in out
    assert main(["robot"]) == 2  # no subcommand: the help, and a failure status


def test_limits_narrowed_by_a_lerobot_calibration_say_so(tmp_path, capsys):
    from tests.retarget_robot.test_feetech_description import _cal, _raw, _write

    (tmp_path / "arm.json").write_text(json.dumps(_cal(gripper={"range_min": 1500, "range_max": 2600})))
    raw = _raw()
    raw["calibration"] = "arm.json"
    rep = _json(capsys, [str(_write(tmp_path, raw)), "--frame", "0"])
    rows = {r["name"]: r for r in rep["joints"]}
    assert rows["gripper"]["min_from"] == rows["gripper"]["max_from"] == "calibration"
    assert rows["shoulder_pan"]["min_from"] == "calibration"  # 900 ticks: inside the YAML's -1.8 rad


def test_a_urdf_with_missing_meshes_checks_and_previews(tmp_path, capsys):
    from tests.retarget_robot.test_urdf_viewer import TURNED_URDF

    (tmp_path / "turned.urdf").write_text(TURNED_URDF)
    (tmp_path / "r.yaml").write_text(
        "name: t\nurdf: turned.urdf\nbuses: {dxl: {kind: dynamixel, port: /dev/null}}\n"
        "defaults: {model: XM430-W350, max_velocity_rad_s: 2.0, max_acceleration_rad_s2: 20.0}\n"
        "joints:\n  - {name: j1, id: 1, source: {rotation: [Neck, Head], order: YXZ, axis: Y}}\n"
    )
    out = tmp_path / "p.png"
    rc = main(["robot", "check", str(tmp_path / "r.yaml"), "--preview", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and out.read_bytes().startswith(PNG_MAGIC)
    assert "1 mesh file(s), 0 found, not loaded" in text and "not driven: j2" in text
