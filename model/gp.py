"""G_P: hybrid points -> SMPL-X parameters (SpeechAct §3.1.1, Eq. 4).

Frame-local by design: every layer is a kernel-1 convolution over time (a per-frame MLP with
residual blocks, then a final conv), so G_P has no lookahead and no state; streaming runs
``forward`` on whatever frames the decoder has produced.

Output per frame: 55 joint rotations as 6D (first two matrix columns), converted in-graph
to the BEAT2 165-d axis-angle layout, and the root translation. The points' frame of
reference has the root's horizontal translation removed (``speechact.model.body.points``),
so horizontal translation is not observable from them: G_P predicts only the height, and its
``trans`` is ``(0, trans_y, 0)``; its training target is the ground truth's ``trans_y``.

The jaw (joint 22) is not observable from the points either (the keypoints exclude jaw and
eyes); G_P's jaw output is the training mean, and the runtime takes the jaw from the face
generator instead. G_P's loss includes all 55 joints.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.torch_rotations import sixd_to_aa

IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


@dataclass(frozen=True)
class GPConfig:
    """Sizes of G_P. ``num_points`` must equal the VQ-VAE's."""

    num_points: int
    width: int = 512
    blocks: int = 4

    def __post_init__(self) -> None:
        if self.num_points < 1 or self.width < 1:
            raise InputError(f"gp.num_points and gp.width must be >= 1, got {self.num_points}, {self.width}")
        if self.blocks < 0:
            raise InputError(f"gp.blocks must be >= 0, got {self.blocks}")

    def to_dict(self) -> dict:
        """The fields as a plain dict (saved in checkpoints)."""
        return asdict(self)


class _FrameResBlock(nn.Module):
    def __init__(self, w: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(w, w, 1)
        self.conv2 = nn.Conv1d(w, w, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.silu(self.conv1(F.silu(x))))


class PointsToSMPLX(nn.Module):
    """G_P. ``forward(points (B, T, P, 3))`` -> dict(poses (B, T, 165), trans (B, T, 3),
    rot6d (B, T, 55, 6)).

    Buffers set by the trainer from the training data (``set_normalization``): the points'
    per-coordinate mean and scalar std (the same statistics as the VQ-VAE's) and the mean root
    height ``trans_y_mean`` (m), the offset of the predicted height.
    """

    def __init__(self, cfg: GPConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.inp = nn.Conv1d(cfg.num_points * 3, w, 1)
        self.blocks = nn.Sequential(*[_FrameResBlock(w) for _ in range(cfg.blocks)])
        self.out = nn.Conv1d(w, layout.NUM_JOINTS * 6 + 1, 1)
        # Start at the identity rotation and the mean height: a small residual to learn.
        nn.init.normal_(self.out.weight, std=1e-3)
        nn.init.zeros_(self.out.bias)
        self.register_buffer("identity_6d", torch.tensor(IDENTITY_6D).repeat(layout.NUM_JOINTS))
        self.register_buffer("point_mean", torch.zeros(cfg.num_points * 3))
        self.register_buffer("point_std", torch.ones(()))
        self.register_buffer("trans_y_mean", torch.zeros(()))

    @torch.no_grad()
    def set_normalization(
        self, point_mean: torch.Tensor, point_std: torch.Tensor, trans_y_mean: float
    ) -> None:
        """Set the buffers: point_mean (P*3,), point_std () (the VQ-VAE's), trans_y_mean in metres."""
        self.point_mean.copy_(point_mean)
        self.point_std.copy_(point_std)
        self.trans_y_mean.fill_(float(trans_y_mean))

    def forward(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        """See the class docstring; each frame independently. ``InputError`` on another shape."""
        p = self.cfg.num_points
        if points.ndim != 4 or points.shape[2:] != (p, 3):
            raise InputError(f"G_P points must be (B, T, {p}, 3), got {tuple(points.shape)}")
        b, t = points.shape[:2]
        x = (points.reshape(b, t, p * 3) - self.point_mean) / self.point_std  # (B, T, P*3)
        h = self.blocks(F.silu(self.inp(x.transpose(1, 2))))  # (B, W, T)
        y = self.out(F.silu(h)).transpose(1, 2)  # (B, T, 55*6 + 1)
        rot6d = (y[..., :-1] + self.identity_6d).reshape(b, t, layout.NUM_JOINTS, 6)
        poses = sixd_to_aa(rot6d).reshape(b, t, layout.POSE_DIM)  # (B, T, 165)
        height = y[..., -1:] + self.trans_y_mean  # (B, T, 1)
        zero = torch.zeros_like(height)
        trans = torch.cat([zero, height, zero], -1)  # (B, T, 3)
        return {"poses": poses, "trans": trans, "rot6d": rot6d}
