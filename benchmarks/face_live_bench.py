"""Cost of the face stage (speechact.model.face_live) per frame and per second of audio.

The audio is the real speech under tests/data, tiled to --seconds, fed in 20 ms blocks as the
live driver does; each frame's face step (visemes, blinks, gaze, mouth) is timed with the
real motion of a BEAT2 take (its head moves, so gaze and blink suppression do real work).
Prints one JSON line: per-frame p50/p99/max (ms), the share of one core at 30 fps, the audio
analysis cost per block, and the latency the stage adds (0: a frame's analysis window ends at
its own last sample, before its MFCC frame is complete).

    python benchmarks/face_live_bench.py [--seconds 60]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import soundfile as sf

from speechact.model import face_live
from speechact.model.body import layout

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"
BLOCK_SAMPLES = 320  # 20 ms


def real_speech(seconds: float) -> np.ndarray:
    parts = []
    for path in sorted(DATA.glob("*.wav")):
        x, sr = sf.read(str(path), dtype="float32")
        assert sr == 16000 and x.ndim == 1, path
        parts.append(x)
    x = np.concatenate(parts)
    return np.tile(x, int(np.ceil(seconds * 16000 / x.shape[0])))[: int(seconds * 16000)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="audio length (default 60)")
    args = ap.parse_args()
    x = real_speech(args.seconds)
    poses = np.load(DATA / "2_scott_0_1_1_f300-600.npz")["poses"].astype(np.float32)
    face = face_live.FaceLive(seed=0)
    feed_s, frame_s = [], []
    done = 0
    for i in range(0, x.shape[0], BLOCK_SAMPLES):
        t0 = time.perf_counter()
        face.feed(x[i : i + BLOCK_SAMPLES])
        feed_s.append(time.perf_counter() - t0)
        ready = (min(i + BLOCK_SAMPLES, x.shape[0]) * layout.MOTION_FPS) // 16000
        while done < ready:
            t0 = time.perf_counter()
            face.frame(poses[done % poses.shape[0]], 0.9)
            frame_s.append(time.perf_counter() - t0)
            done += 1
    per_frame_ms = np.array(frame_s) * 1e3
    per_block_ms = np.array(feed_s) * 1e3
    total_s = float(np.sum(frame_s) + np.sum(feed_s))
    print(
        json.dumps(
            {
                "bench": "face_live",
                "audio_s": args.seconds,
                "frames": done,
                "frame_ms": {
                    "p50": float(np.percentile(per_frame_ms, 50)),
                    "p99": float(np.percentile(per_frame_ms, 99)),
                    "max": float(per_frame_ms.max()),
                },
                "feed_ms_per_20ms_block": {
                    "p50": float(np.percentile(per_block_ms, 50)),
                    "p99": float(np.percentile(per_block_ms, 99)),
                },
                "core_share_at_30fps": total_s / args.seconds,
                "added_latency_ms": 0.0,
                "python": platform.python_version(),
                "machine": platform.machine(),
            }
        )
    )


if __name__ == "__main__":
    main()
