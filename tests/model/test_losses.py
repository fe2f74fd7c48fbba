"""VQ-VAE stage losses: per-part point weights, code-window-boundary acceleration, the
excess-acceleration term for random-code transitions, G_P's rotation smoothness; the stage
training with them on the tiny recipe."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import yaml

from speechact.errors import InputError
from speechact.model import checkpoint as ckpt
from speechact.model import losses
from speechact.model.body.models import load_body_model
from speechact.model.body.points import make_point_set
from speechact.model.train import train_stage
from speechact.model.train_config import VQVAETrain
from tests.model.test_train import OVERFIT, flat_beat2

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _old_reconstruction_loss(recon, target, alpha_vel, alpha_acc):
    """Eq. 2 as it was written before the options: the default must stay exactly this."""
    points = F.l1_loss(recon, target)
    vel_r, vel_t = recon[:, 1:] - recon[:, :-1], target[:, 1:] - target[:, :-1]
    vel = F.l1_loss(vel_r, vel_t)
    acc = F.l1_loss(vel_r[:, 1:] - vel_r[:, :-1], vel_t[:, 1:] - vel_t[:, :-1])
    return points + alpha_vel * vel + alpha_acc * acc


def test_default_reconstruction_loss_is_unchanged():
    g = torch.Generator().manual_seed(0)
    recon, target = torch.randn(2, 12, 5, 3, generator=g), torch.randn(2, 12, 5, 3, generator=g)
    out = losses.reconstruction_loss(recon, target, 0.5, 2.0)
    assert torch.equal(out["rec"], _old_reconstruction_loss(recon, target, 0.5, 2.0))
    assert float(out["acc_boundary"]) == 0.0


def test_point_weights_by_hand():
    target = torch.zeros(1, 3, 2, 3)
    recon = target.clone()
    recon[:, :, 0] = 1.0  # point 0 off by 1 m in every coordinate and frame, point 1 exact
    w = torch.tensor([1.0, 3.0])
    out = losses.reconstruction_loss(recon, target, 1.0, 1.0, point_weights=w)
    assert float(out["points"]) == pytest.approx(1.0 * 1 / 4)  # (1 * 1 + 3 * 0) / (1 + 3)
    assert float(out["vel"]) == 0.0 and float(out["acc"]) == 0.0  # a constant offset
    assert float(losses.reconstruction_loss(recon, target, 1.0, 1.0)["points"]) == pytest.approx(0.5)


def test_part_weights_default_is_the_plain_mean():
    parts = np.array([0, 1, 2, 1])
    assert losses.part_point_weights(parts, 1.0, 1.0, 1.0) is None
    np.testing.assert_array_equal(losses.part_point_weights(parts, 1.0, 4.0, 0.5), [1.0, 4.0, 0.5, 4.0])


def test_boundary_frames_follow_the_metric():
    # a_t for t = 1 .. 8 with w_m = 4: boundaries where t mod 4 is 0 or 3 -> t = 3, 4, 7, 8
    mask = losses.boundary_frames(10, 4)
    assert mask.tolist() == [False, False, True, True, False, False, True, True]


def test_boundary_acceleration_sees_a_jump_between_code_windows():
    target = torch.zeros(1, 8, 1, 3)
    recon = target.clone()
    recon[:, 4:, 0, 0] = 1.0  # a 1 m step from code window 0 (frames 0-3) to window 1 (4-7)
    out = losses.reconstruction_loss(recon, target, 0.0, 0.0, boundary_acc_weight=2.0, w_m=4)
    # second differences of x: +1 at t = 3, -1 at t = 4, both boundary frames (t = 3, 4 of 1 .. 6);
    # mean |.| over the 2 boundary frames x 3 coordinates = 2 / 6
    assert float(out["acc_boundary"]) == pytest.approx(2 / 6)
    assert float(out["rec"]) == pytest.approx(float(out["points"]) + 2.0 * 2 / 6)


def test_boundary_excess_counts_a_jump_and_not_real_acceleration():
    target = torch.zeros(1, 8, 1, 3)
    jump = target.clone()
    jump[:, 4:, 0, 0] = 1.0  # 1 m step between code windows 0 and 1: |a| = 1 at t = 3 and t = 4
    out = losses.reconstruction_loss(jump, target, 0.0, 0.0, boundary_excess_weight=2.0, w_m=4)
    assert float(out["excess_boundary"]) == pytest.approx(1.0)  # both boundary frames, 1 point
    assert float(out["rec"]) == pytest.approx(float(out["points"]) + 2.0)
    # a reconstruction that accelerates exactly as hard as the real motion pays nothing there
    same = losses.reconstruction_loss(jump, jump.clone(), 0.0, 0.0, boundary_excess_weight=2.0, w_m=4)
    assert float(same["excess_boundary"]) == 0.0
    assert float(losses.reconstruction_loss(jump, target, 1.0, 1.0)["excess_boundary"]) == 0.0  # off


def test_excess_acceleration_counts_only_what_real_motion_does_not():
    t = torch.arange(10, dtype=torch.float32)
    ref = torch.zeros(1, 10, 2, 3)
    ref[0, :, :, 0] = (0.01 * t**2)[:, None]  # constant acceleration 0.02 m/frame^2
    assert float(losses.excess_acceleration_loss(ref, ref)) == 0.0
    assert float(losses.excess_acceleration_loss(torch.zeros_like(ref), ref)) == 0.0  # stiller: free
    spike = ref.clone()
    spike[0, 5, 0, 0] += 0.1  # a 0.1 m spike on point 0 at frame 5
    # point 0's |a| at t = 4, 5, 6: 0.02 + 0.1, |0.02 - 0.2|, 0.02 + 0.1 -> excess 0.10, 0.16, 0.10;
    # the mean is over 8 frames x 2 points
    assert float(losses.excess_acceleration_loss(spike, ref)) == pytest.approx((0.16 + 0.2) / 16, rel=1e-5)
    w = torch.tensor([0.0, 1.0])  # only point 1 counts, and it is exact
    assert float(losses.excess_acceleration_loss(spike, ref, w)) == 0.0


def test_gp_rotation_smoothness_is_off_by_default_and_sees_jitter():
    poses = torch.zeros(1, 6, 165)
    trans = torch.zeros(1, 6, 3)
    rot6d = losses.aa_to_6d(poses.reshape(1, 6, 55, 3))
    jitter = rot6d.clone()
    jitter[0, 3] += 0.01  # one frame off by 0.01 in every 6D value
    pred = {"rot6d": jitter, "trans": trans}
    a = losses.gp_loss(pred, poses, trans)
    b = losses.gp_loss(pred, poses, trans, acc_weight=10.0)
    assert float(a["rot_acc"]) == 0.0 and float(a["gp"]) == pytest.approx(
        float(a["rot"]) + float(a["height"])
    )
    # second differences: 0.01, -0.02, 0.01 at t = 2, 3, 4 of t = 1 .. 4: mean 0.04 / 4
    assert float(b["rot_acc"]) == pytest.approx(0.04 / 4, rel=1e-5)
    assert float(b["gp"]) == pytest.approx(float(a["gp"]) + 10.0 * 0.01, rel=1e-5)


def test_point_parts_of_the_mannequin():
    body = load_body_model()
    ps = make_point_set(body, 64)
    parts = losses.point_parts(body, ps)
    k = len(ps.indices)
    assert parts.shape == (ps.num_points,)
    kp = dict(zip(ps.keypoints, parts[k:]))
    assert kp["L_Index1"] == kp["R_Thumb3"] == losses.PART_HANDS
    assert kp["L_Wrist"] == kp["Head"] == kp["Pelvis"] == losses.PART_BODY
    assert sum(v == losses.PART_HANDS for v in kp.values()) == 30
    surf = parts[:k]
    assert (surf == losses.PART_HANDS).sum() >= 2 and (surf == losses.PART_FACE).sum() >= 2
    # hand surface points sit lower than the face's and far to the sides (arms out in the rest pose)
    rest = body.rest_vertices()[np.asarray(ps.indices)]
    assert np.abs(rest[surf == losses.PART_HANDS, 0]).min() > np.abs(rest[surf == losses.PART_FACE, 0]).max()


@pytest.mark.parametrize(
    "changes, key",
    [
        ({"random_code_prob": 1.5}, "random_code_prob"),
        ({"boundary_acc_weight": -1.0}, "boundary_acc_weight"),
        ({"boundary_excess_weight": -1.0}, "boundary_excess_weight"),
        (
            {"points_body_weight": 0.0, "points_hands_weight": 0.0, "points_face_weight": 0.0},
            "points_body_weight",
        ),
    ],
)
def test_bad_vqvae_loss_settings_name_the_key(changes, key):
    with pytest.raises(InputError, match=key):
        VQVAETrain(**changes)


def test_vqvae_stage_trains_with_the_smoothness_and_part_options(tmp_path):
    data = flat_beat2(tmp_path / "data")
    recipe = {
        **OVERFIT,
        "vqvae": {
            **OVERFIT["vqvae"],
            "max_steps": 3,
            "alpha_acc": 20.0,
            "boundary_acc_weight": 10.0,
            "boundary_excess_weight": 10.0,
            "random_code_prob": 0.5,
            "random_code_weight": 100.0,
            "gp_acc_weight": 5.0,
            "points_hands_weight": 3.0,
        },
    }
    cfg = tmp_path / "r.yaml"
    cfg.write_text(yaml.safe_dump(recipe))
    path = train_stage("vqvae", data, tmp_path / "run", config=cfg, progress=False)
    blob = ckpt.load_checkpoint(path, "vqvae")
    m = blob["metrics"]
    assert m["train_smooth"] >= 0.0
    for key in (
        "val_hands_l1_m",
        "val_body_l1_m",
        "val_face_l1_m",
        "val_boundary_acc_ratio",
        "val_acc_ratio",
    ):
        assert np.isfinite(m[key]), key
    assert m["val_random_boundary_acc_ratio"] > 0.0
    assert blob["config"]["recipe"]["vqvae"]["points_hands_weight"] == 3.0
