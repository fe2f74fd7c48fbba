"""Clip mode: one generated clip scored next to the ground truth and the baselines
(``evaluate_clip``), and the per-row scoring the dataset mode shares.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from speechact.errors import InputError
from speechact.model import metrics
from speechact.model.evaluate.baselines import _SHUFFLED_SOURCE, mean_pose_motion, shuffled_segments_motion
from speechact.model.evaluate.believable import RealReference, motion_measures, speech_mask, vad_info
from speechact.model.evaluate.motion import Motion, generated_motion, joints_of

REPORT_FORMAT = "speechact-eval/1"
CLIP_WINDOW_S = 2.0
CLIP_HOP_S = 0.5
DIV_IN_CLIP_S = 10.0
ROWS = ("generated", "ground_truth", "mean_pose", "random_codes")
METRIC_KEYS = ("fid_k", "beat_align", "div_in_m", "div_out_m", "ld", "lvd")
# Hands (issue #16), on the finger joints relative to their wrist: FID_k of their kinetic features,
# mean position error to the ground truth (mm), mean speed (m/s).
HAND_KEYS = ("fid_k_hands", "hand_err_mm", "hand_speed_m_s")


def _features(joints: np.ndarray, wins: Sequence[slice]) -> np.ndarray:
    return np.stack([metrics.kinetic_features(joints[w]) for w in wins]) if wins else np.zeros((0, 0))


def _fid(real: np.ndarray, gen: np.ndarray) -> float | None:
    if real.shape[0] < 2 or gen.shape[0] < 2:
        return None
    return metrics.fid_k(real, gen)


@dataclass
class _Scored:
    """What the rows, the table and the plots need of one motion."""

    joints: np.ndarray
    motion: Motion
    features: np.ndarray  # kinetic features of the FID windows / clips
    beat: dict  # metrics.beat_align output (clip mode) or the first clip's (dataset mode)
    hand_features: np.ndarray | None = None  # metrics.hand_kinetic_features of the same windows


def _clip_row(
    s: _Scored,
    ref: _Scored | None,
    onsets_s: np.ndarray,
    div_in_wins: Sequence[slice],
    div_out_wins: Sequence[slice],
    face_lm,
) -> dict:
    row: dict = {}
    row["fid_k"] = _fid(ref.features, s.features) if ref is not None else None
    row["beat_align"] = s.beat["score"]
    row["div_in_m"] = float(np.mean([metrics.div_in(s.joints[w]) for w in div_in_wins]))
    row["div_out_m"] = (
        metrics.div_out([s.joints[w] for w in div_out_wins]) if len(div_out_wins) >= 2 else None
    )
    if ref is not None:
        f = metrics.face_metrics(s.motion.as_dict(), ref.motion.as_dict(), face_lm)
        row["ld"], row["lvd"] = f["ld"], f["lvd"]
    else:
        row["ld"] = row["lvd"] = None
    row["motion_beats"] = int(len(s.beat["motion_beats_s"]))
    row.update(_hand_row([s.joints], [ref.joints] if ref is not None else None, s.hand_features, ref))
    return row


def _hand_row(
    joints: Sequence[np.ndarray],
    gt: Sequence[np.ndarray] | None,
    features: np.ndarray | None,
    ref: _Scored | np.ndarray | None,
) -> dict:
    """The ``HAND_KEYS`` of one motion: clips of (T, 55, 3) joints, the ground truth's clips (or
    None), the hand features of its FID samples and the real ones (a ``_Scored`` or an array)."""
    real = ref.hand_features if isinstance(ref, _Scored) else ref
    frames = np.array([j.shape[0] for j in joints], np.float64)
    speed = np.array([metrics.hand_speed_m_s(j) for j in joints])
    err = None
    if gt is not None:
        e = np.array([metrics.hand_position_error_m(j, g) for j, g in zip(joints, gt)])
        err = 1000.0 * float((e * frames).sum() / frames.sum())
    fid = _fid(real, features) if real is not None and features is not None else None
    return {
        "fid_k_hands": fid,
        "hand_err_mm": err,
        "hand_speed_m_s": float((speed * frames).sum() / frames.sum()),
    }


def _face_info(face_lm) -> dict:
    if face_lm is not None:
        return {
            "space": f"smplx_landmarks({'+'.join(face_lm.parts)})",
            "model_file": str(face_lm.path),
            "ld_unit": "mm",
            "lvd_unit": "mm/s",
        }
    return {
        "space": "params(jaw_axis_angle_rad[3]+expression[100])",
        "model_file": None,
        "ld_unit": "parameter units (L2 over 103 values)",
        "lvd_unit": "parameter units per s",
        "why": "no SMPL-X model file given (--smplx): LD/LVD on the jaw + expression parameters",
    }


def _check_window(window_s: float, hop_s: float) -> tuple[int, int]:
    size = int(round(window_s * metrics.MOTION_FPS))
    hop = int(round(hop_s * metrics.MOTION_FPS))
    if size < 3:
        raise InputError(f"--window-s must be at least 0.1 s (3 frames), got {window_s}")
    if hop < 1:
        raise InputError(f"--hop-s must be at least one frame (1/30 s), got {hop_s}")
    return size, hop


def evaluate_clip(
    pred: Motion,
    audio: np.ndarray,
    gt: Motion | None = None,
    *,
    body=None,
    face_landmarks=None,
    window_s: float = CLIP_WINDOW_S,
    hop_s: float = CLIP_HOP_S,
    seed: int = 0,
    random_codes: Callable[[int, int], dict] | None = None,
    inputs: dict | None = None,
    reference: RealReference | None = None,
    speech: np.ndarray | None = None,
) -> tuple[dict, dict]:
    """Score one generated clip (and the baselines when ``gt`` is given). Returns (report, plot data).

    ``audio``: 16 kHz mono for the clip's time; ``pred`` and ``gt`` are trimmed to the shorter of
    the two (the report says how many frames were scored).
    ``reference``: the real motion for the log-kinetic FID and the wrist-acceleration ratio
    (default: the ground truth, when given). ``speech``: (frames,) bool speech decision per
    frame (default: the VAD on ``audio``, :func:`speech_mask`).
    """
    from speechact.model.body.models import load_body_model

    body = load_body_model() if body is None else body
    size, hop = _check_window(window_s, hop_s)
    t = pred.frames if gt is None else min(pred.frames, gt.frames)
    if t < size:
        raise InputError(
            f"the clip has {t} frames ({t / metrics.MOTION_FPS:.2f} s); the metric windows need at least "
            f"{size} frames ({window_s} s)"
        )
    pred = pred.cut(slice(0, t))
    gt = gt.cut(slice(0, t)) if gt is not None else None
    fid_wins = metrics.windows(t, size, hop)
    div_out_wins = metrics.windows(t, size, size)
    div_in_size = int(round(DIV_IN_CLIP_S * metrics.MOTION_FPS))
    div_in_wins = metrics.windows(t, div_in_size, div_in_size) if t >= div_in_size else [slice(0, t)]
    onsets = metrics.audio_onsets_s(audio)

    def score(m: Motion) -> _Scored:
        j = joints_of(body, m)
        hands = np.stack([metrics.hand_kinetic_features(j[w]) for w in fid_wins])
        return _Scored(j, m, _features(j, fid_wins), metrics.beat_align(j, onsets_s=onsets), hands)

    rows: dict[str, dict] = {}
    notes: list[str] = []
    gen = score(pred)
    ref = score(gt) if gt is not None else None
    sp = speech_mask(audio, t) if speech is None else np.asarray(speech, bool).reshape(-1)[:t]
    if sp.shape[0] != t:
        raise InputError(f"speech mask has {sp.shape[0]} frames for a clip of {t}")
    if reference is None and ref is not None:
        reference = RealReference.from_joints([ref.joints], "ground truth")
    rows["generated"] = _clip_row(gen, ref, onsets, div_in_wins, div_out_wins, face_landmarks)
    scored = {"generated": gen}
    if ref is not None:
        rows["ground_truth"] = _clip_row(ref, ref, onsets, div_in_wins, div_out_wins, face_landmarks)
        mean = score(mean_pose_motion(gt))
        rows["mean_pose"] = _clip_row(mean, ref, onsets, div_in_wins, div_out_wins, face_landmarks)
        if random_codes is not None:
            rc = generated_motion(random_codes(t, seed), gt.betas, "decode_random_codes").cut(slice(0, t))
            source = "model_decoder(decode_random_codes)"
        else:
            rc = shuffled_segments_motion(gt, seed)
            source = _SHUFFLED_SOURCE.format(seed=seed) + "; no model given)"
        rs = score(rc)
        rows["random_codes"] = _clip_row(rs, ref, onsets, div_in_wins, div_out_wins, face_landmarks)
        rows["random_codes"]["source"] = source
        scored.update(ground_truth=ref, mean_pose=mean, random_codes=rs)
    else:
        notes.append("no --gt: FID_k, LD, LVD and the baselines need the ground truth")
    for k, sc in scored.items():
        rows[k].update(motion_measures([(sc.joints, sp)], reference))
    if reference is None:
        notes.append("no real motion (--gt or --real): fid_lk and wrist_acc_ratio need one")
    if len(fid_wins) <= gen.features.shape[1]:
        notes.append(
            f"FID_k: {len(fid_wins)} windows for {gen.features.shape[1]} features: the covariances are "
            "rank-deficient; compare FID_k only between reports with the same windows"
        )
    if onsets.size == 0:
        notes.append("no audio onsets detected: BeatAlign is undefined (null)")
    report = {
        "format": REPORT_FORMAT,
        "mode": "clip",
        "inputs": dict(inputs or {}),
        "frames": t,
        "duration_s": t / metrics.MOTION_FPS,
        "body_model": body.name,
        "windows": {
            "fid_k": {
                "size_s": size / metrics.MOTION_FPS,
                "hop_s": hop / metrics.MOTION_FPS,
                "count": len(fid_wins),
            },
            "div_out": {
                "size_s": size / metrics.MOTION_FPS,
                "hop_s": size / metrics.MOTION_FPS,
                "count": len(div_out_wins),
            },
            "div_in": {
                "size_s": (div_in_wins[0].stop - div_in_wins[0].start) / metrics.MOTION_FPS,
                "count": len(div_in_wins),
            },
            "beat_align": "whole clip",
            "face": "whole clip",
        },
        "audio_onsets": int(onsets.size),
        "speech": {**vad_info(), "speech_fraction": float(sp.mean()) if t else None},
        "real_reference": None if reference is None else reference.source,
        "face": _face_info(face_landmarks),
        "constants": metrics.metric_constants(),
        "rows": rows,
        "notes": notes,
    }
    return report, _plot_data(scored, onsets)


def _plot_data(scored: dict[str, _Scored], onsets: np.ndarray) -> dict:
    return {
        "onsets_s": onsets,
        "curves": {k: v.beat["speed_curve"] for k, v in scored.items() if k in ("generated", "ground_truth")},
        "beats": {
            k: v.beat["motion_beats_s"] for k, v in scored.items() if k in ("generated", "ground_truth")
        },
        "features": {k: v.features for k, v in scored.items() if k in ("generated", "ground_truth")},
    }
