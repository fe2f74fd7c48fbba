"""Peak memory of recording and of ``generate`` against stream length: it should stay flat.

Each measurement runs in a fresh child process, and its peak resident set (``ru_maxrss`` from
``os.wait4``) is reported in MB. Rows (``"case"``), one JSON line each, for every --lengths-min:

- ``recorder_npz`` / ``recorder_bvh``: synthetic 30 fps frames (random poses, the BEAT2 layout)
  written through ``NpzRecorder`` / ``BvhRecorder`` and closed: the recorder alone, no model.
- ``generate``: ``speechact generate AUDIO -o OUT.npz`` with the bundled model, AUDIO being the
  bundled speech looped to the length (16 kHz int16 WAV, written in blocks).
- ``stream``: ``speechact stream --audio AUDIO --fast --record OUT.npz --quiet`` (the recorder in
  the stream loop, with everything the loop itself keeps per frame).

``peak_rss_mb`` is the child's peak; ``growth_mb`` the difference to the shortest length's
peak for the same case. With --lengths-min 10 120 (the default: 10 min and 2 h) the run takes a
few minutes (about 1.5 min of engine time per hour of audio per case on one core), and needs
about 1.5 GB of disk in --work-dir (default: a temporary folder, removed afterwards).

    python benchmarks/recording_memory.py [--lengths-min 10 120] [--cases recorder_npz generate]
        [--work-dir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CASES = ("recorder_npz", "recorder_bvh", "generate", "stream")
SPEECH = Path(__file__).resolve().parents[1] / "driver" / "assets" / "speech"

RECORDER_CHILD = """
import sys
import numpy as np
from speechact.driver.sinks.bvh import BvhRecorder
from speechact.driver.sinks.recorder import NpzRecorder
from speechact.frame import MotionFrame

kind, out, frames = sys.argv[1], sys.argv[2], int(sys.argv[3])
rng = np.random.default_rng(0)
# a pool of distinct frames, reused: the benchmark itself must not grow with the length
pool = [
    MotionFrame(0.0, (0.3 * rng.standard_normal(165)).astype(np.float32),
                rng.standard_normal(3).astype(np.float32), rng.standard_normal(100).astype(np.float32))
    for _ in range(64)
]
rec = (NpzRecorder if kind == "npz" else BvhRecorder)(out)
rec.open()
for i in range(frames):
    rec.write(pool[i % 64])
rec.close()
assert rec.written is not None and rec.frames == frames
"""


def run_child(cmd: list[str]) -> dict:
    """Run ``cmd``; its wall time and peak RSS (MB). Raises if it fails."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = p.stderr.read()
    _, status, usage = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    wall_s = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])} ... failed ({p.returncode}): {err.decode()[-2000:]}")
    # ru_maxrss is in KiB on Linux, bytes on macOS
    scale = 1 if sys.platform == "darwin" else 1024
    return {"peak_rss_mb": round(usage.ru_maxrss * scale / 1e6, 1), "wall_s": round(wall_s, 1)}


def long_speech(path: Path, minutes: float) -> Path:
    """The bundled speech looped to ``minutes``, written block by block (16 kHz int16 WAV)."""
    import numpy as np
    import soundfile as sf

    if path.is_file():
        return path
    x, sr = sf.read(str(next(SPEECH.glob("*.wav"))), dtype="float32")
    assert sr == 16000 and x.ndim == 1
    total = int(minutes * 60 * sr)
    with sf.SoundFile(str(path), "w", samplerate=sr, channels=1, subtype="PCM_16") as f:
        done = 0
        while done < total:
            piece = x[: min(x.shape[0], total - done)]
            f.write(np.asarray(piece))
            done += piece.shape[0]
    return path


def measure(case: str, minutes: float, work: Path) -> dict:
    frames = int(round(minutes * 60 * 30))
    cli = [sys.executable, "-m", "speechact.driver.cli"]
    if case.startswith("recorder_"):
        kind = case.split("_")[1]
        out = work / f"rec_{minutes:g}.{kind}"
        row = run_child([sys.executable, "-c", RECORDER_CHILD, kind, str(out), str(frames)])
    else:
        audio = long_speech(work / f"speech_{minutes:g}min.wav", minutes)
        out = work / f"{case}_{minutes:g}.npz"
        if case == "generate":
            row = run_child([*cli, "generate", str(audio), "-o", str(out), "--quiet"])
        else:
            row = run_child(
                [*cli, "stream", "--audio", str(audio), "--fast", "--record", str(out), "--quiet"]
            )
    size_mb = round(out.stat().st_size / 1e6, 1)
    out.unlink()
    return {"case": case, "minutes": minutes, "frames": frames, "file_mb": size_mb, **row}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lengths-min", type=float, nargs="+", default=[10.0, 120.0])
    ap.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    ap.add_argument("--work-dir", type=Path)
    args = ap.parse_args()
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="recording-memory-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        for case in args.cases:
            first = None
            for minutes in sorted(args.lengths_min):
                row = measure(case, minutes, work)
                first = row["peak_rss_mb"] if first is None else first
                row["growth_mb"] = round(row["peak_rss_mb"] - first, 1)
                row["machine"] = platform.machine()
                print(json.dumps(row), flush=True)
    finally:
        if args.work_dir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
