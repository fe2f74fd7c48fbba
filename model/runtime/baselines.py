"""Baselines for the evaluation, through the model's own decoder: random codebook codes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.runtime.generate import OFFLINE_PIECE_WINDOWS, _runner_for
from speechact.model.runtime.runner import Runner, _zeros_state


def decode_random_codes(
    model: Runner | str | Path | None, frames: int, *, seed: int = 0
) -> dict[str, np.ndarray]:
    """Uniform random codebook codes through the causal decoder and G_P: dict(poses (frames, 165),
    trans (frames, 3), expressions (frames, 100) zeros). The jaw is G_P's (the training mean):
    no audio, no face. The evaluation's random-codes baseline."""
    if isinstance(frames, bool) or not isinstance(frames, int | np.integer) or frames < 1:
        raise InputError(f"frames must be an integer >= 1, got {frames!r}")
    runner = _runner_for(model)
    meta = runner.meta
    windows = -(-int(frames) // meta.w_m)
    codes = np.random.Generator(np.random.PCG64(int(seed))).integers(0, meta.num_codes, windows)
    _, cache, _ = _zeros_state(meta)
    poses, trans = [], []
    for a in range(0, windows, OFFLINE_PIECE_WINDOWS):
        points, cache = runner.decode(codes[a : a + OFFLINE_PIECE_WINDOWS], cache)
        p, t = runner.points_to_smplx(points)
        poses.append(np.asarray(p, np.float32))
        trans.append(np.asarray(t, np.float32))
    return {
        "poses": np.concatenate(poses)[:frames],
        "trans": np.concatenate(trans)[:frames],
        "expressions": np.zeros((int(frames), layout.EXPRESSION_DIM), np.float32),
    }
