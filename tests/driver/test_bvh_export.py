"""BVH export: parsed back by an independent reader (bvhio), FK against the project's body model."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest

from speechact.driver.sinks.bvh import BvhRecorder, save_bvh
from speechact.errors import InputError
from speechact.frame import MotionFrame
from speechact.model.body import layout
from speechact.model.body.models import load_body_model
from speechact.model.body.rotations import aa_to_matrix
from speechact.model.body.skeleton import default_skeleton, skeleton_from_body
from speechact.model.data.motion import load_motion_npz
from tests.conftest import TAKE1, TAKE2

with warnings.catch_warnings():  # bvhio imports PyGLM the way PyGLM now warns about
    warnings.simplefilter("ignore", PendingDeprecationWarning)
    import bvhio


@pytest.fixture(scope="module")
def take():
    return load_motion_npz(TAKE1.with_suffix(".npz"))


def bvhio_world_positions_m(path) -> tuple[list[str], np.ndarray]:
    """Joint names and (T, J, 3) world positions in metres, computed by bvhio alone."""
    root = bvhio.readAsHierarchy(str(path))
    joints = [j for j, _, _ in root.layout()]
    n = bvhio.readAsBvh(str(path)).FrameCount
    out = np.zeros((n, len(joints), 3))
    for f in range(n):
        root.loadPose(f)
        out[f] = [list(j.PositionWorld) for j in joints]
    return [j.Name for j in joints], out / 100.0  # the file is in centimetres


def test_round_trip_matches_the_body_model_fk_to_1mm(tmp_path, take):
    path = save_bvh(tmp_path / "take.bvh", take["poses"], take["trans"], take["betas"])
    bvh = bvhio.readAsBvh(str(path))
    assert bvh.FrameCount == 300
    assert bvh.FrameTime == pytest.approx(1 / 30, abs=1e-6)
    names, pos = bvhio_world_positions_m(path)
    assert len(names) == 55 and sorted(names) == sorted(layout.JOINT_NAMES)
    fk = load_body_model().joints(take["poses"], take["trans"], take["betas"])  # (300, 55, 3)
    fk = fk[:, [layout.JOINT_INDEX[n] for n in names]]
    err_mm = np.abs(pos - fk).max() * 1e3
    assert err_mm < 1.0, f"max joint error {err_mm:.3f} mm"
    # Not a trivially still skeleton: the hands really move across the take.
    assert np.ptp(fk[:, names.index("R_Wrist")], axis=0).max() > 0.05


def test_second_take_and_neutral_shape(tmp_path):
    m = load_motion_npz(TAKE2.with_suffix(".npz"))
    path = save_bvh(tmp_path / "t2.bvh", m["poses"][:40], m["trans"][:40])  # betas default: zeros
    names, pos = bvhio_world_positions_m(path)
    fk = load_body_model().joints(m["poses"][:40], m["trans"][:40], np.zeros(10))
    assert np.abs(pos - fk[:, [layout.JOINT_INDEX[n] for n in names]]).max() < 1e-3


def test_channels_are_zyx_degrees_and_rest_is_the_t_pose(tmp_path):
    """One joint rotated: its channels read back as R = Rz @ Ry @ Rx; the others stay at zero."""
    skel = default_skeleton()
    poses = np.zeros((2, layout.POSE_DIM))
    poses[:, layout.HANDS] = -skel.hand_mean_aa.reshape(-1)  # flat hands: the T-pose
    aa = np.array([0.3, -0.5, 0.8])
    poses[1, layout.joint_slice("L_Shoulder")] = aa
    path = save_bvh(tmp_path / "one.bvh", poses, np.zeros((2, 3)))
    text = path.read_text()
    assert "CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation" in text
    assert text.count("CHANNELS 3 Zrotation Yrotation Xrotation") == 54
    rows = np.array(
        [list(map(float, line.split())) for line in text.split("Frame Time:")[1].splitlines()[1:]]
    )
    assert rows.shape == (2, 6 + 54 * 3)
    np.testing.assert_allclose(rows[0, 3:], 0.0, atol=1e-4)  # T-pose: every rotation zero
    np.testing.assert_allclose(rows[0, :3], skel.rest_joints_m[0] * 100, atol=1e-4)
    bvh = bvhio.readAsBvh(str(path))
    order = [j.Name for j, _, _ in bvh.Root.layout()]
    col = 3 + 3 * order.index("L_Shoulder")
    z, y, x = np.radians(rows[1, col : col + 3])

    def rot(axis, a):
        c, s = np.cos(a), np.sin(a)
        return {
            "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
        }[axis]

    np.testing.assert_allclose(rot("z", z) @ rot("y", y) @ rot("x", x), aa_to_matrix(aa), atol=1e-6)
    others = np.delete(rows[1, 3:].reshape(-1, 3), order.index("L_Shoulder"), axis=0)
    np.testing.assert_allclose(others, 0.0, atol=1e-4)


def test_skeleton_fk_equals_body_model(take):
    body = load_body_model()
    skel = skeleton_from_body(body, take["betas"])
    pos, _ = skel.forward(take["poses"], take["trans"])
    np.testing.assert_allclose(pos, body.joints(take["poses"], take["trans"], take["betas"]), atol=1e-9)
    rng = np.random.default_rng(0)
    poses, trans = rng.normal(0, 0.4, (8, layout.POSE_DIM)), rng.normal(0, 1, (8, 3))
    np.testing.assert_allclose(
        skel.forward(poses, trans)[0], body.joints(poses, trans, take["betas"]), atol=1e-9
    )


@pytest.mark.parametrize(
    "poses, trans, match",
    [
        (np.zeros((5, 160)), np.zeros((5, 3)), r"poses must be \(T, 165\)"),
        (np.zeros((5, 165)), np.zeros((4, 3)), r"trans must be \(5, 3\)"),
        (np.zeros((0, 165)), np.zeros((0, 3)), "no frames"),
        (np.where(np.arange(165) == 7, np.nan, 0.0)[None].repeat(3, 0), np.zeros((3, 3)), "NaN/inf"),
    ],
)
def test_bad_input_is_rejected_and_nothing_is_written(tmp_path, poses, trans, match):
    with pytest.raises(InputError, match=match):
        save_bvh(tmp_path / "bad.bvh", poses, trans)
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_the_old_file(tmp_path, take, monkeypatch):
    path = save_bvh(tmp_path / "keep.bvh", take["poses"][:3], take["trans"][:3])
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savetxt", boom)
    with pytest.raises(OSError, match="disk full"):
        save_bvh(path, take["poses"], take["trans"])
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["keep.bvh"]


def test_recorder_sink_and_stream_command(tmp_path, take):
    rec = BvhRecorder(tmp_path / "rec.bvh")
    rec.open()
    for i in range(10):
        rec.write(MotionFrame(i / 30, take["poses"][i], take["trans"][i], take["expressions"][i], index=i))
    rec.close()
    assert bvhio.readAsBvh(str(rec.written)).FrameCount == 10

    out = tmp_path / "stream.bvh"
    cmd = [sys.executable, "-m", "speechact.driver.cli", "stream", "--motion", str(TAKE1.with_suffix(".npz"))]
    cmd += ["--fast", "--quiet", "--record", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    bvh = bvhio.readAsBvh(str(out))
    assert bvh.FrameCount == 300 and bvh.FrameTime == pytest.approx(1 / 30, abs=1e-6)
