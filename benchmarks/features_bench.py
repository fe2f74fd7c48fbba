"""MFCC cost per second of audio: streaming (several block sizes) vs offline.

Prints one JSON line per configuration. The audio is the real speech under tests/data, tiled
to --seconds. Streaming pushes blocks of --block-ms like the live driver does; each push is
timed (p50/p99/max). ``max_abs_diff_vs_offline`` checks that streaming gave the offline
features.

    python benchmarks/features_bench.py [--seconds 60] [--repeats 3] [--block-ms 7 20 100]
        [--framing causal|centered]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import soundfile as sf

from speechact.model.features import (
    SAMPLE_RATE_HZ,
    MfccConfig,
    MfccStream,
    lookahead_samples,
    mfcc_frames,
)

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"


def real_speech(seconds: float) -> np.ndarray:
    parts = []
    for path in sorted(DATA.glob("*.wav")):
        x, sr = sf.read(str(path), dtype="float32")
        assert sr == SAMPLE_RATE_HZ and x.ndim == 1, path
        parts.append(x)
    x = np.concatenate(parts)
    n = int(seconds * SAMPLE_RATE_HZ)
    return np.tile(x, -(-n // x.shape[0]))[:n]


def bench_offline(x: np.ndarray, cfg: MfccConfig, repeats: int) -> tuple[dict, np.ndarray]:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        feats = mfcc_frames(x, cfg)
        best = min(best, time.perf_counter() - t0)
    audio_s = x.shape[0] / SAMPLE_RATE_HZ
    return {
        "mode": "offline",
        "audio_s": audio_s,
        "frames": int(feats.shape[0]),
        "compute_s": best,
        "ms_per_audio_s": 1e3 * best / audio_s,
        "rtf": best / audio_s,
    }, feats


def bench_stream(x: np.ndarray, cfg: MfccConfig, block_ms: float, repeats: int, ref: np.ndarray) -> dict:
    block = max(1, round(block_ms * SAMPLE_RATE_HZ / 1000))
    stream = MfccStream(cfg)
    best, best_push = np.inf, None
    for _ in range(repeats):
        stream.reset()
        push_s = np.empty(-(-x.shape[0] // block))
        out = []
        t0 = time.perf_counter()
        for i in range(push_s.shape[0]):
            p0 = time.perf_counter()
            out.append(stream.push(x[i * block : (i + 1) * block]))
            push_s[i] = time.perf_counter() - p0
        out.append(stream.flush())
        total = time.perf_counter() - t0
        if total < best:
            best, best_push, feats = total, push_s, np.concatenate(out)
    audio_s = x.shape[0] / SAMPLE_RATE_HZ
    return {
        "mode": "stream",
        "block_ms": block_ms,
        "block_samples": block,
        "audio_s": audio_s,
        "frames": int(feats.shape[0]),
        "compute_s": best,
        "ms_per_audio_s": 1e3 * best / audio_s,
        "rtf": best / audio_s,
        "push_us": {
            "p50": float(np.percentile(best_push, 50) * 1e6),
            "p99": float(np.percentile(best_push, 99) * 1e6),
            "max": float(best_push.max() * 1e6),
        },
        "max_abs_diff_vs_offline": float(np.abs(feats - ref).max()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="audio length (default 60 s)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per configuration; the fastest counts")
    ap.add_argument(
        "--block-ms", type=float, nargs="+", default=[7.0, 20.0, 100.0], help="stream block sizes"
    )
    ap.add_argument(
        "--framing",
        choices=("causal", "centered"),
        default="causal",
        help="MFCC framing (default causal, as config/model/*.yaml; centered: models before it)",
    )
    args = ap.parse_args()
    cfg = MfccConfig(framing=args.framing)
    x = real_speech(args.seconds)
    common = {
        "bench": "mfcc",
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "numpy": np.__version__,
        "lookahead_ms": 1e3 * lookahead_samples(cfg) / SAMPLE_RATE_HZ,
        "config": cfg.to_dict(),
    }
    offline, ref = bench_offline(x, cfg, args.repeats)
    print(json.dumps({**common, **offline}))
    for block_ms in args.block_ms:
        print(json.dumps({**common, **bench_stream(x, cfg, block_ms, args.repeats, ref)}))


if __name__ == "__main__":
    main()
