"""Extract the idle motion library (model/assets/idle/beat2_scott_quiet.npz) from the BEAT2 takes.

    python3 scripts/extract_idle.py --data BEAT2_TAKES_DIR [--out model/assets/idle]

Reads the two BEAT2 takes with motion (``2_scott_0_1_1``, ``2_scott_0_2_2``: SMPL-X ``poses`` at
30 fps and the 16 kHz speech), finds the stillest stretches of the speaker's body and writes them,
with their provenance, as the library that ``speechact.model.idle`` plays in non-speech. Run once
by a maintainer; the package and its tests never read the shared data.

What counts as "quiet". The natural source of idle motion is the speaker's body while not
talking: non-speech by the voice-activity detector (``speechact.model.vad``) and, for take
``2_scott_0_1_1``, gaps between the words of its TextGrid. These takes are continuous
monologues: the non-speech runs longer than 0.5 s add up to only a few seconds, and in most of
them the speaker is mid-gesture (summed head + elbow + wrist speed 1.2-4.4 m/s, as fast as in
speech). So the library takes the *stillest* stretches of the takes by motion, speech or not:
2 s windows ranked by their mean summed speed plus a penalty for hands far from the speaker's
usual rest posture (so that crossfades between segments stay small), picked greedily without
overlap. The script prints how many of the chosen frames are non-speech.

Processing, all offline: each take's joint rotations are low-pass filtered (zero-phase 4th-order
Butterworth at ``LOWPASS_HZ``, on hemisphere-aligned quaternions) to remove the mocap's
frame-to-frame jitter (it lowers the chosen windows' summed speed by 5-10 %: most of their
motion is real sway); breathing (0.2-0.4 Hz), weight shifts and gentle head motion pass. The pelvis'
heading (rotation about the vertical) is removed per segment so that the idle body faces +z as
the generated motion does. The jaw and eyes are zeroed (the face generator owns them). The
root height is kept as a deviation from each segment's mean (breathing, knee bob); horizontal
root motion is dropped (the model's root does not move horizontally).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.signal import butter, filtfilt
from scipy.spatial.transform import Rotation

from speechact.driver.audio import load_audio_16k
from speechact.model import metrics, vad
from speechact.model.body import layout
from speechact.model.body.models import load_body_model

TAKES = ("2_scott_0_1_1", "2_scott_0_2_2")
SEGMENT_S = 2.0  # length of each library segment
TARGET_TOTAL_S = 30.0  # stop picking once the library holds this much
MAX_SEGMENT_SPEED_M_S = 0.8  # never take a window whose filtered summed speed is above this
POSTURE_PENALTY_M_S_PER_M = 3.0  # score = speed + this x wrist distance (m) from the rest posture
LOWPASS_HZ = 2.5  # zero-phase low-pass of the joint rotations (removes mocap jitter)
WORD_PAD_S = 0.1  # TextGrid: a frame within this of a word counts as speech
MIN_GAP_S = 0.4  # TextGrid gaps between words longer than this are "quiet" (reported)
SCAN_HOP_FRAMES = 5
FPS = layout.MOTION_FPS


def textgrid_words(path: Path) -> list[tuple[float, float, str]]:
    """(start_s, end_s, word) of the non-empty intervals of a Praat TextGrid's 'words' tier."""
    text = path.read_text(encoding="utf-8", errors="replace")
    tiers = re.split(r'name = "', text)
    words_tier = next((t for t in tiers[1:] if t.startswith('words"')), None)
    if words_tier is None:
        raise SystemExit(f"{path}: no 'words' tier")
    pattern = r"xmin = ([0-9.]+)\s*\n\s*xmax = ([0-9.]+)\s*\n\s*text = \"([^\"]*)\""
    return [(float(a), float(b), w) for a, b, w in re.findall(pattern, words_tier) if w.strip()]


def smooth_rotations(poses: np.ndarray, cutoff_hz: float) -> np.ndarray:
    """(T, 165) axis-angle -> the same, each joint's rotation low-pass filtered (zero phase)."""
    t = poses.shape[0]
    q = Rotation.from_rotvec(poses.reshape(-1, 3).astype(np.float64)).as_quat().reshape(t, -1, 4)
    for i in range(1, t):  # hemisphere alignment: q and -q are one rotation
        flip = (q[i] * q[i - 1]).sum(-1) < 0
        q[i, flip] *= -1
    b, a = butter(4, cutoff_hz / (FPS / 2))
    q = filtfilt(b, a, q, axis=0)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return Rotation.from_quat(q.reshape(-1, 4)).as_rotvec().reshape(t, -1).astype(np.float32)


def remove_heading(global_orient: np.ndarray) -> np.ndarray:
    """(T, 3) pelvis axis-angle -> the same with the segment's mean heading (yaw about +y) removed."""
    r = Rotation.from_rotvec(global_orient.astype(np.float64))
    fwd = r.apply([0.0, 0.0, 1.0])  # the pelvis' forward axis in the world
    yaw = np.arctan2(fwd[:, 0], fwd[:, 2])
    mean_yaw = np.arctan2(np.sin(yaw).mean(), np.cos(yaw).mean())
    return (Rotation.from_rotvec([0.0, -mean_yaw, 0.0]) * r).as_rotvec().astype(np.float32)


def analyse_take(data: Path, take: str, body) -> dict:
    d = np.load(data / f"{take}.npz", allow_pickle=False)
    poses = np.asarray(d["poses"], np.float32)
    trans = np.asarray(d["trans"], np.float64)
    betas = np.asarray(d["betas"], np.float64)[:10]
    audio = load_audio_16k(data / f"{take}.wav")
    prob = vad.speech_probabilities(audio)
    n = min(poses.shape[0], prob.shape[0])
    poses, trans, prob = poses[:n], trans[:n], prob[:n]
    speech = prob >= vad.SPEECH_THRESHOLD
    grid = data / f"{take}.TextGrid"
    if grid.is_file():
        words = textgrid_words(grid)
        t = np.arange(n) / FPS
        in_word = np.zeros(n, bool)
        for a, b, _ in words:
            in_word |= (t >= a - WORD_PAD_S) & (t < b + WORD_PAD_S)
        gaps = [b - a for a, b in metrics.runs(~in_word) if (b - a) / FPS > MIN_GAP_S]
        print(f"{take}: {len(words)} words; {len(gaps)} gaps > {MIN_GAP_S} s, {sum(gaps) / FPS:.1f} s in all")
        speech |= in_word
    smooth = smooth_rotations(poses, LOWPASS_HZ)
    joints = body.joints(smooth, np.zeros((n, 3)), betas)
    speed = metrics.summed_speed(joints)
    raw_speed = metrics.summed_speed(body.joints(poses, np.zeros((n, 3)), betas))
    wrist = joints[:, [20, 21]] - joints[:, [16, 17]]  # wrists relative to shoulders (T, 2, 3)
    quiet = [(a, b) for a, b in metrics.runs(~speech) if b - a >= FPS // 2]
    print(
        f"{take}: {n} frames, non-speech {(~speech).mean():.1%}; runs >= 0.5 s: "
        + ", ".join(f"{(b - a) / FPS:.1f} s at {raw_speed[a:b].mean():.2f} m/s" for a, b in quiet)
    )
    return {
        "take": take,
        "poses": smooth,
        "trans_y": trans[:, 1],
        "speech": speech,
        "speed": speed,
        "raw_speed": raw_speed,
        "wrist": wrist,
    }


def pick_segments(takes: list[dict]) -> list[tuple[int, int, int, float]]:
    """Greedy non-overlapping SEGMENT_S windows, lowest score first: (take, start, stop, speed)."""
    w = int(round(SEGMENT_S * FPS))
    cands = []
    for ti, t in enumerate(takes):
        for s in range(0, t["speed"].shape[0] - w + 1, SCAN_HOP_FRAMES):
            cands.append((ti, s, float(t["speed"][s : s + w].mean()), t["wrist"][s : s + w].mean(0)))
    slow = sorted(cands, key=lambda c: c[2])[: max(1, len(cands) // 4)]
    rest = np.median(np.stack([c[3] for c in slow]), axis=0)  # the usual rest posture (2, 3)
    scored = sorted(
        cands,
        key=lambda c: c[2] + POSTURE_PENALTY_M_S_PER_M * float(np.linalg.norm(c[3] - rest, axis=-1).mean()),
    )
    used = [np.zeros(t["speed"].shape[0], bool) for t in takes]
    picks = []
    for ti, s, v, _ in scored:
        if v > MAX_SEGMENT_SPEED_M_S or len(picks) * SEGMENT_S >= TARGET_TOTAL_S:
            continue
        if used[ti][s : s + w].any():
            continue
        used[ti][s : s + w] = True
        picks.append((ti, s, s + w, v))
    return sorted(picks)


def write_npz_atomic(path: Path, **arrays) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    os.close(fd)
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--data", required=True, metavar="DIR", help="folder with the takes 2_scott_0_1_1 and 2_scott_0_2_2"
    )
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "model" / "assets" / "idle"))
    args = ap.parse_args(argv)
    data, out = Path(args.data), Path(args.out)
    body = load_body_model()
    takes = [analyse_take(data, t, body) for t in TAKES]
    picks = pick_segments(takes)
    poses, trans_y, starts, sources = [], [], [], []
    at = 0
    for ti, a, b, v in picks:
        t = takes[ti]
        p = t["poses"][a:b].copy()
        p[:, layout.GLOBAL] = remove_heading(p[:, layout.GLOBAL])
        p[:, layout.JAW] = 0.0
        p[:, layout.EYES] = 0.0
        poses.append(p)
        trans_y.append((t["trans_y"][a:b] - t["trans_y"][a:b].mean()).astype(np.float32))
        starts.append(at)
        at += b - a
        nonspeech = float((~t["speech"][a:b]).mean())
        sources.append({"take": t["take"], "start_frame": a, "stop_frame": b, "speed_m_s": round(v, 3),
                        "raw_speed_m_s": round(float(t["raw_speed"][a:b].mean()), 3),
                        "nonspeech_fraction": round(nonspeech, 2)})  # fmt: skip
    total = at
    frames_nonspeech = sum(s["nonspeech_fraction"] * (s["stop_frame"] - s["start_frame"]) for s in sources)
    print(f"library: {len(picks)} segments, {total / FPS:.1f} s, {frames_nonspeech / total:.0%} non-speech")
    for s in sources:
        print("  ", s)
    provenance = {
        "dataset": "BEAT2 (Liu et al., EMAGE, CVPR 2024), Apache-2.0 per the dataset card",
        "speaker": "2 scott",
        "script": "scripts/extract_idle.py",
        "segment_s": SEGMENT_S,
        "lowpass_hz": LOWPASS_HZ,
        "segments": sources,
    }
    write_npz_atomic(
        out / "beat2_scott_quiet.npz",
        poses=np.concatenate(poses).astype(np.float32),  # (N, 165) axis-angle, BEAT2 layout
        trans_y_m=np.concatenate(trans_y).astype(np.float32),  # (N,) root height - segment mean
        segment_starts=np.array(starts + [total], np.int64),  # (S + 1,) frame bounds
        fps=np.array(FPS, np.int64),
        provenance=np.array(json.dumps(provenance)),
    )
    print(f"wrote {out / 'beat2_scott_quiet.npz'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
