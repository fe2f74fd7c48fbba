"""Pushing audio into a ``MotionEngine`` in irregular blocks, as streaming-equals-offline tests do."""

from __future__ import annotations

import numpy as np


def push_in_blocks(engine, samples: np.ndarray, blocks) -> list:
    """Push ``samples`` in blocks of the given sizes (cycled), then flush; the frames in order."""
    frames, i, k = [], 0, 0
    while i < samples.shape[0]:
        n = blocks[k % len(blocks)]
        frames += engine.push(samples[i : i + n])
        i, k = i + n, k + 1
    frames += engine.flush()
    return frames
