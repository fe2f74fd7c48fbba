"""G_P (points -> SMPL-X) and the torch rotation conventions it relies on."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from speechact.errors import InputError
from speechact.model import torch_rotations as tr
from speechact.model.body import layout
from speechact.model.body import rotations as npr
from speechact.model.body.models import load_body_model
from speechact.model.body.points import make_point_set
from speechact.model.data.beat2 import Beat2Windows, scan_beat2
from speechact.model.gp import GPConfig, PointsToSMPLX
from speechact.model.losses import gp_loss
from tests.conftest import TAKE1, TAKE2

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def axis_angles(n: int = 500, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    aa = rng.normal(size=(n, 3)) * 1.2
    aa[:10] *= 1e-5  # tiny angles take the Taylor branch
    aa[10] = 0.0
    axes = rng.normal(size=(10, 3))
    aa[11:21] = axes / np.linalg.norm(axes, axis=1, keepdims=True) * (np.pi - 1e-3)  # near pi
    return aa


def test_torch_rotations_match_the_numpy_conventions():
    aa = axis_angles()
    m_np = npr.aa_to_matrix(aa)
    m = tr.aa_to_matrix(torch.from_numpy(aa))
    np.testing.assert_allclose(m.numpy(), m_np, atol=1e-12)
    np.testing.assert_allclose(tr.matrix_to_6d(m).numpy(), npr.matrix_to_6d(m_np), atol=1e-12)
    np.testing.assert_allclose(tr.matrix_to_6d(m).numpy()[:, :3], m_np[:, :, 0], atol=1e-12)  # first column
    d6 = np.random.default_rng(1).normal(size=(200, 6))
    np.testing.assert_allclose(
        tr.sixd_to_matrix(torch.from_numpy(d6)).numpy(), npr.sixd_to_matrix(d6), atol=1e-12
    )
    back = tr.matrix_to_aa(m).numpy()
    np.testing.assert_allclose(npr.aa_to_matrix(back), m_np, atol=1e-9)  # same rotation
    np.testing.assert_allclose(back[:11], aa[:11], atol=1e-12)  # and the same vector away from pi
    q = tr.matrix_to_quat(m).numpy()
    np.testing.assert_allclose(npr.quat_to_matrix(q), m_np, atol=1e-9)
    assert (q[:, 3] >= 0).all()


def test_rotation_gradients_are_finite_at_the_identity():
    x = torch.zeros(4, 3, requires_grad=True)
    (tr.sixd_to_aa(tr.aa_to_6d(x)).sum() + tr.aa_to_matrix(x).sum()).backward()
    assert torch.isfinite(x.grad).all()


def test_gp_is_frame_local_and_outputs_the_beat2_layout():
    torch.manual_seed(0)
    g = PointsToSMPLX(GPConfig(num_points=12, width=32, blocks=2)).eval()
    for p in g.out.parameters():  # a visible output, not the near-identity start
        torch.nn.init.normal_(p, std=0.1)
    pts = torch.randn(2, 10, 12, 3)
    out = g(pts)
    assert out["poses"].shape == (2, 10, layout.POSE_DIM)
    assert out["trans"].shape == (2, 10, 3)
    assert out["rot6d"].shape == (2, 10, layout.NUM_JOINTS, 6)
    assert torch.equal(out["trans"][..., [0, 2]], torch.zeros(2, 10, 2))  # height only (see module doc)
    changed = pts.clone()
    changed[:, 6] += 1.0
    out2 = g(changed)
    diff = (out2["poses"] - out["poses"]).abs().amax(dim=(0, 2))  # per frame
    assert diff[6] > 1e-3
    assert torch.equal(diff[:6], torch.zeros(6)) and torch.equal(diff[7:], torch.zeros(3))


def test_gp_starts_at_the_identity_pose_and_mean_height():
    g = PointsToSMPLX(GPConfig(num_points=12, width=16, blocks=1))
    g.set_normalization(torch.zeros(36), torch.ones(()), 0.9)
    out = g(torch.randn(1, 3, 12, 3))
    assert out["poses"].abs().max() < 0.05
    torch.testing.assert_close(out["trans"][..., 1], torch.full((1, 3), 0.9), atol=0.05, rtol=0)


def test_gp_rejects_points_of_the_wrong_shape():
    g = PointsToSMPLX(GPConfig(num_points=12, width=16, blocks=1))
    with pytest.raises(InputError, match=r"\(B, T, 12, 3\)"):
        g(torch.zeros(1, 3, 13, 3))
    with pytest.raises(InputError, match="gp.num_points"):
        GPConfig(num_points=0)


def test_gp_overfits_real_beat2_windows(tmp_path):
    body = load_body_model()
    ps = make_point_set(body, 16)
    for src in (TAKE1, TAKE2):
        for ext in (".npz", ".wav"):
            (tmp_path / (src.name + ext)).write_bytes(src.with_suffix(ext).read_bytes())
    takes = [t for t in scan_beat2(tmp_path) if t.split == "train"]
    ds = Beat2Windows(takes, 32, 64, point_set=ps, body=body)
    batch = {
        k: torch.from_numpy(np.stack([ds[i][k] for i in range(len(ds))]))
        for k in ("points", "poses", "trans")
    }
    assert batch["points"].shape == (8, 32, ps.num_points, 3)
    torch.manual_seed(0)
    g = PointsToSMPLX(GPConfig(num_points=ps.num_points, width=64, blocks=2))
    flat = batch["points"].reshape(-1, ps.num_points * 3)
    g.set_normalization(flat.mean(0), (flat - flat.mean(0)).std(), float(batch["trans"][..., 1].mean()))
    opt = torch.optim.Adam(g.parameters(), lr=3e-3)
    losses = []
    for _ in range(150):
        loss = gp_loss(g(batch["points"]), batch["poses"], batch["trans"])["gp"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 4, (losses[0], losses[-1])
