"""The report's baselines: one pose held still, and shuffled pieces of the ground truth (the
substitute for random codebook codes when no model offers them).
"""

from __future__ import annotations

import math

import numpy as np

from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.evaluate.motion import Motion

SHUFFLE_SEGMENT_FRAMES = 30  # 1 s pieces of the ground truth for the random-codes substitute
SHUFFLE_BLEND_FRAMES = 4  # joins faded over one code's length (w_m = 4 frames)
_SHUFFLED_SOURCE = (
    f"gt_segments_shuffled (substitute for random codebook codes: {SHUFFLE_SEGMENT_FRAMES}-frame pieces of "
    "the ground truth drawn uniformly with replacement, seed {seed}, joins faded over "
    f"{SHUFFLE_BLEND_FRAMES} frames"
)


def mean_pose_motion(ref: Motion, frames: int | None = None) -> Motion:
    """The reference's mean pose, expression and translation, held for ``frames`` frames."""
    t = ref.frames if frames is None else frames
    rep = lambda a: np.repeat(a.mean(0, keepdims=True), t, axis=0)  # noqa: E731
    return Motion(rep(ref.poses), rep(ref.trans), rep(ref.expressions), ref.betas)


def shuffled_segments_motion(
    ref: Motion,
    seed: int = 0,
    segment_frames: int = SHUFFLE_SEGMENT_FRAMES,
    blend_frames: int = SHUFFLE_BLEND_FRAMES,
) -> Motion:
    """Pieces of ``segment_frames`` frames of ``ref``, drawn uniformly with replacement (seeded)
    and joined; at each join the jump to the previous piece's last frame is faded out over
    ``blend_frames`` frames (parameters shifted by a linearly vanishing offset), so the motion is
    continuous but its order has nothing to do with the audio."""
    t = ref.frames
    if t < segment_frames:
        raise InputError(f"ground truth has {t} frames; the shuffled baseline needs >= {segment_frames}")
    rng = np.random.default_rng(seed)
    params = np.concatenate([ref.poses, ref.trans, ref.expressions], axis=1)  # (T, 165 + 3 + 100)
    fade = 1.0 - (np.arange(blend_frames) + 1.0) / (blend_frames + 1.0)  # (B,) from ~1 to ~0
    pieces: list[np.ndarray] = []
    for start in rng.integers(0, t - segment_frames + 1, size=math.ceil(t / segment_frames)):
        piece = params[start : start + segment_frames].copy()
        if pieces:
            jump = pieces[-1][-1] - piece[0]
            n = min(blend_frames, segment_frames)
            piece[:n] += fade[:n, None] * jump[None]  # (n, 1) * (1, 268): the jump fades out
        pieces.append(piece)
    out = np.concatenate(pieces)[:t]
    p, tr = layout.POSE_DIM, layout.POSE_DIM + 3
    return Motion(out[:, :p], out[:, p:tr], out[:, tr:], ref.betas)
