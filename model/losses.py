"""Training losses of the VQ-VAE, G_P and the face generator (paper Eq. 2-4, §3.2).

The translator's cross-entropy and contrastive loss (Eq. 5) live with the translator
(``speechact.model.translator``).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from speechact.model.body import layout
from speechact.model.torch_rotations import aa_to_6d

# Point parts for per-part loss weights (``point_parts``): body, hands, face region.
PART_BODY, PART_HANDS, PART_FACE = 0, 1, 2
PART_NAMES = ("body", "hands", "face")
HAND_JOINTS = tuple(range(25, 55))  # the 30 finger joints (layout.LEFT_HAND / RIGHT_HAND)
# A surface point belongs to the part of its nearest joint in the rest pose: the fingers and
# wrists for the hands (the back of the hand is nearest the wrist), the head, jaw and eyes for
# the face region; every other joint for the body.
HAND_SURFACE_JOINTS = HAND_JOINTS + (layout.JOINT_INDEX["L_Wrist"], layout.JOINT_INDEX["R_Wrist"])
FACE_SURFACE_JOINTS = tuple(layout.JOINT_INDEX[n] for n in ("Head", "Jaw", "L_Eye", "R_Eye"))


def point_parts(body, point_set) -> np.ndarray:
    """(P,) part of every hybrid point: ``PART_BODY``, ``PART_HANDS`` or ``PART_FACE``.

    Keypoints: the finger joints are hands, all others body. Surface points: the part of the
    nearest of the 55 joints in the rest pose (``HAND_SURFACE_JOINTS``, ``FACE_SURFACE_JOINTS``).
    """
    rest_v = np.asarray(body.rest_vertices(), np.float64)[np.asarray(point_set.indices, np.int64)]  # (K, 3)
    rest_j = np.asarray(body.joints(np.zeros((1, layout.POSE_DIM)), np.zeros((1, 3)), np.zeros(10)))[0]
    nearest = np.linalg.norm(rest_v[:, None] - rest_j[None], axis=-1).argmin(1)  # (K,)
    surf = np.full(nearest.shape[0], PART_BODY, np.int64)
    surf[np.isin(nearest, HAND_SURFACE_JOINTS)] = PART_HANDS
    surf[np.isin(nearest, FACE_SURFACE_JOINTS)] = PART_FACE
    kp = np.array(
        [PART_HANDS if layout.JOINT_INDEX[n] in HAND_JOINTS else PART_BODY for n in point_set.keypoints],
        np.int64,
    )
    return np.concatenate([surf, kp])


def part_point_weights(parts: np.ndarray, body: float, hands: float, face: float) -> np.ndarray | None:
    """(P,) float32 loss weight of every point from its part, or None when all three are 1
    (the plain mean over points)."""
    if body == hands == face == 1.0:
        return None
    return np.array([body, hands, face], np.float32)[np.asarray(parts)]


def _l1(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor | None) -> torch.Tensor:
    """Mean |a - b| over (B, T, P, 3); with point weights w (P,): sum_p w_p mean_p / sum_p w_p."""
    if w is None:
        return F.l1_loss(a, b)
    per_point = (a - b).abs().mean(dim=(0, 1, 3))  # (P,)
    return (per_point * w).sum() / w.sum()


def boundary_frames(frames: int, w_m: int, device=None) -> torch.Tensor:
    """(frames - 2,) bool: second differences a_t (frames t-1, t, t+1; t = 1 .. frames-2) that
    straddle a code-window boundary, t mod w_m in {0, w_m - 1} (``metrics.boundary_jerk_ratio``)."""
    phase = torch.arange(1, frames - 1, device=device) % w_m
    return (phase == 0) | (phase == w_m - 1)


def reconstruction_loss(
    recon: torch.Tensor,
    target: torch.Tensor,
    alpha_vel: float,
    alpha_acc: float,
    *,
    point_weights: torch.Tensor | None = None,
    boundary_acc_weight: float = 0.0,
    boundary_excess_weight: float = 0.0,
    w_m: int = 4,
) -> dict[str, torch.Tensor]:
    """Eq. 2: L1 on points + alpha_vel * L1 on velocities + alpha_acc * L1 on accelerations.

    recon, target: (B, T, P, 3) metres, frame 0 at a code-window start. Velocities and
    accelerations are first and second differences over frames (m/frame, m/frame^2: at 30 fps
    a wrist moving at 0.3 m/s is 0.01 m/frame, 3.5 m/s^2 is 0.004 m/frame^2, so these terms are
    one and two orders of magnitude below the points' L1 at equal weights).
    point_weights (P,): per-point weights of all three terms (None: the plain mean).
    boundary_acc_weight: an extra L1 on the accelerations that straddle code-window boundaries
    (``boundary_frames``), where the causal decoder's upsampling puts its jumps;
    boundary_excess_weight: ``excess_acceleration_loss`` at those frames only (a jump costs,
    matching the real motion's acceleration does not, so gesture energy is not pulled down).
    Returns dict(rec, points, vel, acc, acc_boundary, excess_boundary).
    """
    w = point_weights
    points = _l1(recon, target, w)
    vel_r, vel_t = recon[:, 1:] - recon[:, :-1], target[:, 1:] - target[:, :-1]
    vel = _l1(vel_r, vel_t, w)
    acc_r, acc_t = vel_r[:, 1:] - vel_r[:, :-1], vel_t[:, 1:] - vel_t[:, :-1]  # (B, T-2, P, 3)
    acc = _l1(acc_r, acc_t, w)
    rec = points + alpha_vel * vel + alpha_acc * acc
    if boundary_acc_weight > 0 and acc_r.shape[1] > 0:
        at = boundary_frames(recon.shape[1], w_m, recon.device)
        acc_b = _l1(acc_r[:, at], acc_t[:, at], w)
        rec = rec + boundary_acc_weight * acc_b
    else:
        acc_b = torch.zeros((), device=recon.device)
    if boundary_excess_weight > 0 and acc_r.shape[1] > 0:
        at = boundary_frames(recon.shape[1], w_m, recon.device)
        ex_b = excess_acceleration_loss(recon, target, w, frames=at)
        rec = rec + boundary_excess_weight * ex_b
    else:
        ex_b = torch.zeros((), device=recon.device)
    return {
        "rec": rec,
        "points": points,
        "vel": vel,
        "acc": acc,
        "acc_boundary": acc_b,
        "excess_boundary": ex_b,
    }


def excess_acceleration_loss(
    pred: torch.Tensor,
    reference: torch.Tensor,
    point_weights: torch.Tensor | None = None,
    frames: torch.Tensor | None = None,
) -> torch.Tensor:
    """Smoothness-only term: mean over frames and points of relu(|a_pred| - |a_ref|), a = second
    difference (m/frame^2), |.| the 3-D norm. Zero while ``pred`` accelerates no harder than
    ``reference`` at each point and frame; no pull towards any particular pose.

    pred, reference: (B, T, P, 3) metres; point_weights (P,) as in ``reconstruction_loss``;
    frames: (T-2,) bool, only those second differences count (``boundary_frames``).
    """

    def acc_norm(x: torch.Tensor) -> torch.Tensor:
        return (x[:, 2:] - 2.0 * x[:, 1:-1] + x[:, :-2]).norm(dim=-1)  # (B, T-2, P)

    excess = F.relu(acc_norm(pred) - acc_norm(reference).detach())  # (B, T-2, P)
    if frames is not None:
        excess = excess[:, frames]
    if point_weights is None:
        return excess.mean()
    per_point = excess.mean(dim=(0, 1))
    return (per_point * point_weights).sum() / point_weights.sum()


def gp_loss(
    pred: dict[str, torch.Tensor],
    poses: torch.Tensor,
    trans: torch.Tensor,
    trans_weight: float = 1.0,
    acc_weight: float = 0.0,
) -> dict[str, torch.Tensor]:
    """Eq. 4: L1 between G_P's 6D rotations and the ground truth's (all 55 joints), plus
    ``trans_weight`` times L1 on the root height (the only observable translation), plus
    ``acc_weight`` times L1 between the second frame differences of the two 6D sequences
    (G_P is frame-local: this asks it to map smooth points to rotations that are as smooth as
    the real ones, where an ill-conditioned per-frame map would turn small point changes into
    joint jitter).

    pred: G_P's output; poses (B, T, 165) axis-angle; trans (B, T, 3) m.
    Returns dict(gp, rot, height, rot_acc).
    """
    b, t = poses.shape[:2]
    target6d = aa_to_6d(poses.reshape(b, t, layout.NUM_JOINTS, 3))  # (B, T, 55, 6)
    rot = F.l1_loss(pred["rot6d"], target6d)
    height = F.l1_loss(pred["trans"][..., 1], trans[..., 1])
    total = rot + trans_weight * height
    if acc_weight > 0 and t >= 3:
        p6, t6 = pred["rot6d"], target6d
        rot_acc = F.l1_loss(
            p6[:, 2:] - 2.0 * p6[:, 1:-1] + p6[:, :-2], t6[:, 2:] - 2.0 * t6[:, 1:-1] + t6[:, :-2]
        )
        total = total + acc_weight * rot_acc
    else:
        rot_acc = torch.zeros((), device=poses.device)
    return {"gp": total, "rot": rot, "height": height, "rot_acc": rot_acc}


def face_loss(
    pred: dict[str, torch.Tensor],
    jaw: torch.Tensor,
    expressions: torch.Tensor,
    jaw_weight: float = 1.0,
    expr_weight: float = 1.0,
) -> dict[str, torch.Tensor]:
    """§3.2: L2 (mean squared) on expressions, L1 on the jaw's axis-angle.

    jaw (B, T, 3) rad, expressions (B, T, 100). Returns dict(face, expr, jaw).
    """
    expr = F.mse_loss(pred["expressions"], expressions)
    jaw_l1 = F.l1_loss(pred["jaw"], jaw)
    return {"face": expr_weight * expr + jaw_weight * jaw_l1, "expr": expr, "jaw": jaw_l1}
