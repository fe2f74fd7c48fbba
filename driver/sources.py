"""Frame sources that need no model: replay of a BEAT2-layout recording."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from speechact.frame import MotionFrame
from speechact.model.body import layout
from speechact.model.data.motion import FACE_TRACKS, load_motion_npz


class MotionFileSource:
    """Replays ``poses``/``trans``/``expressions`` of an .npz at 30 fps, with the face tracks a
    stream's ``--record`` wrote (visemes, blink, mouth_open, speech_prob) where the file has them.

    realtime: sleep so frame n leaves at n/30 s after the start; else as fast as possible.
    """

    def __init__(self, path: str | Path, *, realtime: bool = True, clock=time.monotonic, sleep=time.sleep):
        self.path = Path(path)
        self.motion = load_motion_npz(self.path, with_face=True)
        self.realtime = realtime
        self._clock, self._sleep = clock, sleep
        self._sent = 0

    def frames(self) -> Iterator[list[MotionFrame]]:
        """Yield one frame per batch, frame n at n/30 s after the first (``realtime``), with
        ``origin_s`` the clock when it was handed out."""
        m = self.motion
        t0 = self._clock()
        for i in range(m["poses"].shape[0]):
            t_s = i / layout.MOTION_FPS
            if self.realtime:
                delay = t0 + t_s - self._clock()
                if delay > 0:
                    self._sleep(delay)
            self._sent += 1
            yield [
                MotionFrame(
                    t_s=t_s,
                    poses=m["poses"][i],
                    trans=m["trans"][i],
                    expressions=m["expressions"][i],
                    index=i,
                    origin_s=self._clock(),
                    **self._face(i),
                )
            ]

    def _face(self, i: int) -> dict:
        """Frame i's recorded face and voice activity (a stream's ``--record``), where it has them."""
        out = {}
        for key in FACE_TRACKS:
            track = self.motion.get(key)
            if track is None or np.isnan(track[i]).any():
                continue
            out[key] = float(track[i]) if track.ndim == 1 else track[i]
        return out

    def close(self) -> None:
        """Nothing to release: the file was read whole by the constructor."""

    def stats(self) -> dict:
        """``kind``, ``path`` and the number of ``frames`` handed out."""
        return {"kind": "motion-file", "path": str(self.path), "frames": self._sent}


def frames_to_arrays(frames: list[MotionFrame]) -> dict[str, np.ndarray]:
    """Stack frames into the BEAT2 layout arrays."""
    if not frames:
        return {
            "poses": np.zeros((0, layout.POSE_DIM), np.float32),
            "trans": np.zeros((0, 3), np.float32),
            "expressions": np.zeros((0, layout.EXPRESSION_DIM), np.float32),
        }
    return {
        "poses": np.stack([f.poses for f in frames]).astype(np.float32),
        "trans": np.stack([f.trans for f in frames]).astype(np.float32),
        "expressions": np.stack([f.expressions for f in frames]).astype(np.float32),
    }
