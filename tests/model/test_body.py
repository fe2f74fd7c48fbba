"""SMPL-X layout, rotations, body model FK and hybrid points on the real BEAT2 slice."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from speechact.errors import InputError
from speechact.model.body import layout, rotations
from speechact.model.body.models import KEYPOINT_JOINTS, SmplxFileBody, load_body_model
from speechact.model.body.points import PointSet, farthest_point_sampling, hybrid_points, make_point_set
from speechact.model.data.motion import load_motion_npz
from tests.conftest import TAKE1

finite = st.floats(-3.0, 3.0, allow_nan=False, width=64)


@pytest.fixture(scope="module")
def take():
    return load_motion_npz(TAKE1.with_suffix(".npz"))


@pytest.fixture(scope="module")
def body():
    return load_body_model()


def test_layout_slices_cover_165():
    parts = [layout.GLOBAL, layout.BODY, layout.JAW, layout.EYES, layout.LEFT_HAND, layout.RIGHT_HAND]
    cols = np.concatenate([np.arange(165)[s] for s in parts])
    assert np.array_equal(cols, np.arange(165))
    assert layout.joint_slice("Jaw") == layout.JAW
    assert layout.PARENTS[layout.JOINT_INDEX["L_Wrist"]] == layout.JOINT_INDEX["L_Elbow"]


@settings(max_examples=30, deadline=None)
@given(arrays(np.float64, (4, 165), elements=finite))
def test_mirroring_twice_is_identity(poses):
    np.testing.assert_allclose(layout.mirror_poses(layout.mirror_poses(poses)), poses, atol=0)


def test_mirroring_swaps_sides_of_the_real_take(take, body):
    p, t, b = take["poses"][:5], take["trans"][:5], take["betas"]
    j = body.joints(p, t, b)
    jm = body.joints(layout.mirror_poses(p), layout.mirror_trans(t), b)
    li, ri = layout.JOINT_INDEX["L_Wrist"], layout.JOINT_INDEX["R_Wrist"]
    # The mirrored left wrist is where the right wrist was, reflected in x. The SMPL-X rest
    # skeleton itself is ~1 cm asymmetric (shoulders at x = +0.164 / -0.152 m), and the
    # difference grows along the arm chain, hence 5 cm; a wrong mirror is off by ~0.5 m.
    np.testing.assert_allclose(jm[:, li] * [-1, 1, 1], j[:, ri], atol=0.05)
    assert np.abs(jm[:, li] * [-1, 1, 1] - j[:, li]).max() > 0.1


@settings(max_examples=30, deadline=None)
@given(arrays(np.float64, (6, 3), elements=st.floats(-3.0, 3.0, allow_nan=False)))
def test_rotation_conversions_round_trip(aa):
    m = rotations.aa_to_matrix(aa)
    np.testing.assert_allclose(rotations.sixd_to_matrix(rotations.matrix_to_6d(m)), m, atol=1e-9)
    np.testing.assert_allclose(rotations.quat_to_matrix(rotations.matrix_to_quat(m)), m, atol=1e-9)
    np.testing.assert_allclose(rotations.aa_to_matrix(rotations.matrix_to_aa(m)), m, atol=1e-9)
    np.testing.assert_allclose(
        rotations.aa_to_matrix(rotations.quat_to_aa(rotations.aa_to_quat(aa))), m, atol=1e-9
    )
    np.testing.assert_allclose(np.linalg.norm(rotations.aa_to_quat(aa), axis=-1), 1.0, atol=1e-12)


def test_6d_is_first_two_columns():
    m = rotations.aa_to_matrix(np.array([0.3, -0.2, 0.5]))
    d6 = rotations.matrix_to_6d(m)
    np.testing.assert_allclose(d6, np.concatenate([m[:, 0], m[:, 1]]))


def test_fk_of_real_take_is_plausible(take, body):
    j = body.joints(take["poses"], take["trans"], take["betas"])  # (300, 55, 3)
    assert j.shape == (300, 55, 3)
    head, pelvis = layout.JOINT_INDEX["Head"], layout.JOINT_INDEX["Pelvis"]
    assert (j[:, head, 1] - j[:, pelvis, 1] > 0.4).all(), "head well above pelvis"
    # Gesturing: relative to the pelvis the wrists move a lot, while the pelvis height barely
    # changes (this speaker walks about, so horizontal pelvis motion is not small).
    lw, rw = layout.JOINT_INDEX["L_Wrist"], layout.JOINT_INDEX["R_Wrist"]
    for w in (lw, rw):
        assert (j[:, w] - j[:, pelvis]).std(axis=0).sum() > 3 * j[:, pelvis, 1].std()
    # rigid bones: lengths constant over time
    for name in KEYPOINT_JOINTS[1:22]:
        c = layout.JOINT_INDEX[name]
        bone = np.linalg.norm(j[:, c] - j[:, layout.PARENTS[c]], axis=1)
        assert bone.std() < 1e-5, name


def test_hybrid_points_equal_vertices_at_indices_plus_joints(take, body):
    ps = make_point_set(body, 64)
    assert len(set(ps.indices)) == 64
    p, t, b = take["poses"][:4], take["trans"][:4], take["betas"]
    pts = hybrid_points(body, ps, p, t, b)
    assert pts.shape == (4, 64 + len(KEYPOINT_JOINTS), 3)
    full = body.vertices(p, t, b)  # every vertex, the slow way
    ground = t.astype(np.float64) * [1, 0, 1]
    np.testing.assert_allclose(pts[:, :64], full[:, list(ps.indices)] - ground[:, None], atol=1e-5)
    joints = body.joints(p, t, b)[:, [layout.JOINT_INDEX[n] for n in KEYPOINT_JOINTS]]
    np.testing.assert_allclose(pts[:, 64:], joints - ground[:, None], atol=1e-5)
    assert PointSet.from_dict(ps.to_dict()) == ps


def test_farthest_point_sampling_is_deterministic_and_spread():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3))
    a, b = farthest_point_sampling(pts, 20), farthest_point_sampling(pts, 20)
    assert np.array_equal(a, b)
    chosen = pts[a]
    d = np.linalg.norm(chosen[:, None] - chosen[None], axis=-1) + np.eye(20) * 9
    rand = pts[:20]
    dr = np.linalg.norm(rand[:, None] - rand[None], axis=-1) + np.eye(20) * 9
    assert d.min() > dr.min()


def test_smplx_file_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="SMPLX_NEUTRAL.npz: SMPL-X model file not found"):
        SmplxFileBody(tmp_path / "SMPLX_NEUTRAL.npz")
    bad = tmp_path / "SMPLX_NEUTRAL.npz"
    np.savez(bad, nothing=np.zeros(3))
    with pytest.raises(InputError, match="not a usable SMPL-X model file"):
        SmplxFileBody(bad)
    txt = tmp_path / "model.txt"
    txt.write_text("x")
    with pytest.raises(InputError, match="expected an SMPL-X"):
        SmplxFileBody(txt)


def test_smplx_file_backend_gives_55_joints_and_vertices(tmp_path, take):
    """The user-supplied SMPL-X path, on a small file in the SMPL-X layout (the real one cannot
    be redistributed), through the real body-models loader."""
    from tests.model.test_metrics import make_fake_smplx_npz

    path = make_fake_smplx_npz(tmp_path / "SMPLX_NEUTRAL.npz")
    body = load_body_model(path)
    p, t = take["poses"][:3], take["trans"][:3]
    j = body.joints(p, t, take["betas"])
    assert j.shape == (3, 55, 3) and np.isfinite(j).all()
    v = body.vertices(p, t, take["betas"], np.array([0, 5, 7]))
    assert v.shape == (3, 3, 3)
    np.testing.assert_allclose(v, body.vertices(p, t, take["betas"])[:, [0, 5, 7]], atol=1e-6)
    # translation moves everything rigidly
    j2 = body.joints(p, t + np.float32([0.5, 0, 0]), take["betas"])
    np.testing.assert_allclose(j2 - j, np.broadcast_to([0.5, 0, 0], j.shape), atol=1e-5)
