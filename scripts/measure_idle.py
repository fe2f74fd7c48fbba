"""Measure the idle / voice-following stage on shipped audio, before (idle=False) and after.

    python3 scripts/measure_idle.py [--model DIR] [--audio X.wav ...] [--json OUT]

Numbers for the model card (issue #11): the room-noise clip of ``speechact eval --noise-test``
per stretch (``speechact.model.evaluate.noise_test_speeds``), the resumption time at speech
onsets, the expressiveness scaling, loudness following (one half of the clip 12 dB down) and
the jaw in non-speech. Speeds are the summed head + elbow + wrist speeds of
``speechact.model.metrics`` (translation removed, as in the evaluation).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from speechact.driver.audio import load_audio_16k
from speechact.model import evaluate, metrics
from speechact.model.body import layout
from speechact.model.body.models import load_body_model
from speechact.model.runtime import generate_offline

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_AUDIO = [
    ROOT / "tests/data/2_scott_0_3_3_s10-20.wav",
    ROOT / "tests/data/sense_and_sensibility_01_austen_64kb-0890.wav",
]
HEAD_ARM = metrics.HEAD_ARM_INDEX
_BODY = None


def joints(motion: dict) -> np.ndarray:
    global _BODY
    if _BODY is None:
        _BODY = load_body_model()
    p = motion["poses"]
    return _BODY.joints(p, np.zeros((p.shape[0], 3)), np.zeros(10))


def noise_test(model, speech: np.ndarray, **kw) -> dict:
    clip, parts = evaluate.room_noise_clip(speech)
    m = generate_offline(model, clip, **kw)
    j = joints(m)
    out = evaluate.noise_test_speeds(j, parts)
    out["longest_still_nonspeech_s"] = max(
        (p["longest_still_s"] for p in out["parts"] if p["kind"] != "speech"), default=None
    )
    jaw = np.linalg.norm(m["poses"][:, layout.JAW], axis=1)
    fps = layout.MOTION_FPS
    sp, ns = [], []
    for p in parts:
        a, b = int(round(p["start_s"] * fps)), int(round(p["end_s"] * fps))
        (sp if p["kind"] == "speech" else ns).append(jaw[a + (0 if p["kind"] == "speech" else fps) : b])
    out["jaw_rad_speech"] = float(np.concatenate(sp).mean())
    out["jaw_rad_nonspeech"] = float(np.concatenate(ns).mean())
    out["resumption"] = resumption(m, j, parts) if "gesture_weight" in m else None
    return out


def resumption(m: dict, j: np.ndarray, parts: list[dict]) -> dict:
    """Per speech piece after a non-speech stretch: frames from the VAD's onset to full
    activity (weight stops rising), and from the piece's start to the summed speed passing 1/3
    of the speech mean."""
    fps = layout.MOTION_FPS
    v = metrics.summed_speed(j)
    w, prob = m["gesture_weight"], m["speech_prob"]
    speech_mean = np.mean(
        [v[int(p["start_s"] * fps) : int(p["end_s"] * fps)].mean() for p in parts if p["kind"] == "speech"]
    )
    vad_lag, full, fast = [], [], []
    for k, p in enumerate(parts):
        if p["kind"] != "speech" or k == 0:
            continue
        a, b = int(round(p["start_s"] * fps)), int(round(p["end_s"] * fps))
        on = np.flatnonzero(prob[a:b] >= 0.5)
        if not on.size:
            continue
        onset = a + int(on[0])
        vad_lag.append((onset - a) / fps)
        # full activity: the envelope reaches 1 ATTACK_S after onset; w then follows the gain only
        rise = np.flatnonzero(np.diff(w[onset : onset + 15]) <= 0)
        full.append(float(rise[0] + 1 if rise.size else 15) / fps)
        above = np.flatnonzero(v[a:b] > speech_mean / 3)
        fast.append(float(above[0]) / fps if above.size else None)
    return {"vad_onset_lag_s": vad_lag, "onset_to_full_weight_s": full, "start_to_speed_s": fast}


def expressiveness(model, speech: np.ndarray) -> dict:
    prob = None
    ref = generate_offline(model, speech, expressiveness=0.0)
    j0 = joints(ref)
    out = {}
    curves = {}
    for e in (0.0, 0.5, 1.0, 1.5):
        m = generate_offline(model, speech, expressiveness=e)
        j = joints(m)
        prob = m["speech_prob"] >= 0.5
        v = metrics.summed_speed(j)
        amp = np.linalg.norm(j[:, HEAD_ARM] - j0[:, HEAD_ARM], axis=-1).mean(1)  # (T,) m from idle
        out[str(e)] = {"speech_speed_m_s": float(v[prob].mean()), "amplitude_m": float(amp[prob].mean())}
        curves[e] = amp
    base = curves[1.0]
    for e in (0.5, 1.5):
        c = curves[e]
        out[str(e)]["amplitude_ratio_to_1"] = out[str(e)]["amplitude_m"] / out["1.0"]["amplitude_m"]
        out[str(e)]["correlation_with_1"] = float(np.corrcoef(c, base)[0, 1])
        lags = range(-6, 7)
        xc = [np.corrcoef(np.roll(c, k)[6:-6], base[6:-6])[0, 1] for k in lags]
        out[str(e)]["best_lag_frames"] = int(list(lags)[int(np.argmax(xc))])
    return out


def loudness(model, speech: np.ndarray) -> dict:
    n = speech.shape[0] // 2
    out = {}
    for name, idle in (("after", True), ("before", False)):
        rows = {}
        for which in ("none", "first", "second"):
            x = speech.copy()
            if which == "first":
                x[:n] *= 10 ** (-12 / 20)
            elif which == "second":
                x[n:] *= 10 ** (-12 / 20)
            m = generate_offline(model, x, idle=idle)
            v = metrics.summed_speed(joints(m))
            sp = m["speech_prob"] >= 0.5
            h = v.shape[0] // 2
            rows[which] = {
                "first_half_m_s": float(v[:h][sp[:h]].mean()),
                "second_half_m_s": float(v[h:][sp[h:]].mean()),
            }
        out[name] = rows
    return out


def smoothness(model, speech: np.ndarray) -> dict:
    """evaluate.motion_measures on the clip (speech by the VAD), against the shipped real takes."""
    real = []
    for take in ("2_scott_0_1_1_body.npz", "2_scott_0_2_2_body.npz"):
        d = np.load(ROOT / "tests/data" / take)
        poses = np.zeros((d["poses"].shape[0], layout.POSE_DIM), np.float32)
        poses[:, :66] = d["poses"]
        real.append(joints({"poses": poses}))
    ref = evaluate.RealReference.from_joints(real, "shipped takes")
    out = {}
    for name, idle in (("before", False), ("after", True)):
        m = generate_offline(model, speech, idle=idle)
        j = joints(m)
        r = evaluate.motion_measures([(j, m["speech_prob"] >= 0.5)], ref)
        out[name] = {k: r[k] for k in ("fid_lk", "wrist_acc_m_s2", "wrist_acc_ratio", "boundary_jerk_ratio",
                                       "speech_speed_m_s", "longest_freeze_s")}  # fmt: skip
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=None)
    ap.add_argument("--audio", nargs="*", default=[str(a) for a in DEFAULT_AUDIO])
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    report = {}
    for wav in args.audio:
        x = load_audio_16k(wav)
        r = {
            "noise_after": noise_test(args.model, x),
            "noise_before": noise_test(args.model, x, idle=False),
            "expressiveness": expressiveness(args.model, x),
            "loudness": loudness(args.model, x),
            "smoothness": smoothness(args.model, x),
        }
        report[Path(wav).name] = r
        print(f"== {Path(wav).name}")
        for k in ("noise_before", "noise_after"):
            nt = r[k]
            stretches = {p["kind"]: round(p["speed_m_s"], 3) for p in nt["parts"] if p["kind"] != "speech"}
            print(
                f"  {k}: speech {nt['speech_speed_m_s']:.2f} m/s,"
                f" worst ratio {nt['worst_stretch_to_speech_ratio']:.3f},"
                f" stillest {nt['stillest_stretch_m_s']:.3f} m/s,"
                f" longest still {nt['longest_still_nonspeech_s']:.2f} s,"
                f" jaw speech {nt['jaw_rad_speech']:.3f} / non-speech {nt['jaw_rad_nonspeech']:.3f} rad"
            )
            print(f"    stretches {stretches}")
            if nt["resumption"]:
                print(f"    resumption {nt['resumption']}")
        print(f"  expressiveness {json.dumps(r['expressiveness'])}")
        print(f"  loudness {json.dumps(r['loudness'])}")
        print(f"  smoothness {json.dumps(r['smoothness'])}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
