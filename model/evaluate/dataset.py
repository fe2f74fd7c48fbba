"""Dataset mode: the test split of a BEAT2 folder cut into 10 s clips, each generated and scored
(``evaluate_dataset``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from speechact.errors import InputError
from speechact.model import metrics
from speechact.model.evaluate.baselines import _SHUFFLED_SOURCE, mean_pose_motion, shuffled_segments_motion
from speechact.model.evaluate.believable import RealReference, motion_measures, speech_mask, vad_info
from speechact.model.evaluate.clip import REPORT_FORMAT, ROWS, _face_info, _fid, _hand_row, _Scored
from speechact.model.evaluate.generator import (
    GENERATE_CALL,
    _runtime_function,
    runtime_generate,
    runtime_random_codes,
)
from speechact.model.evaluate.motion import Motion, generated_motion, joints_of

DATASET_CLIP_S = 10.0


def dataset_clips(
    data_dir: str | Path, clip_s: float = DATASET_CLIP_S, max_clips: int | None = None
) -> list[tuple[str, Motion, np.ndarray]]:
    """The test split cut into non-overlapping ``clip_s`` clips: (name, ground truth, 16 kHz audio)."""
    from speechact.model.data.beat2 import scan_beat2
    from speechact.model.data.motion import SAMPLES_PER_FRAME

    takes = scan_beat2(data_dir)
    test = [t for t in takes if t.split == "test"]
    if not test:
        raise InputError(f"{data_dir}: no takes in the test split")
    size = int(round(clip_s * metrics.MOTION_FPS))
    if size < 3:
        raise InputError(f"--clip-s must be at least 0.1 s, got {clip_s}")
    clips = []
    for take in test:
        d = take.load()
        m = Motion.from_dict(d)
        for w in metrics.windows(m.frames, size, size):
            a = d["audio"][round(w.start * SAMPLES_PER_FRAME) : round(w.stop * SAMPLES_PER_FRAME)]
            clips.append((f"{take.name}@{take.frame_start + w.start}", m.cut(w), a))
            if max_clips is not None and len(clips) >= max_clips:
                return clips
    return clips


def evaluate_dataset(
    data_dir: str | Path,
    *,
    model_dir: str | Path | None = None,
    generate: Callable[[np.ndarray, int], dict] | None = None,
    body=None,
    face_landmarks=None,
    clip_s: float = DATASET_CLIP_S,
    max_clips: int | None = None,
    speaker: str | None = None,
    seed: int = 0,
    temperature: float = 0.0,
    progress: bool = True,
    reference: RealReference | None = None,
    idle: bool = True,
    hold=None,
) -> tuple[dict, dict]:
    """Generate motion for every test clip and score it against the ground truth.

    The motion comes from ``generate(audio, seed) -> dict`` when given, else from the model in
    ``model_dir`` through :func:`runtime_generate` (clip ``i`` is generated with ``seed + i``).
    ``reference``: the real motion for the log-kinetic FID and the wrist-acceleration ratio
    (default: the test clips' ground truth). ``idle=False``: the model without the runtime's
    idle stage (:func:`runtime_generate`). ``hold``: the code hold (None: the model's own).
    """
    from tqdm import tqdm

    from speechact.model.body.models import load_body_model

    rand = None
    if generate is None:
        if model_dir is None:
            raise InputError("give a model directory (--model DIR)")
        model_dir = Path(model_dir)
        if not model_dir.is_dir():
            raise InputError(f"{model_dir}: model directory not found")
        if not Path(data_dir).is_dir():
            raise InputError(f"{data_dir}: data folder not found")
        _runtime_function("generate_offline", "speechact eval --model")  # fail before loading data
        rand = runtime_random_codes(model_dir)
    body = load_body_model() if body is None else body
    clips = dataset_clips(data_dir, clip_s, max_clips)
    if len(clips) < 2:
        raise InputError(
            f"{data_dir}: the test split gives {len(clips)} clip(s) of {clip_s} s; need at least 2"
        )
    if generate is None:

        def generate(audio: np.ndarray, clip_seed: int) -> dict:
            return runtime_generate(
                model_dir,
                audio,
                speaker=speaker,
                seed=clip_seed,
                temperature=temperature,
                idle=idle,
                hold=hold,
            )

    gt_all = Motion(
        np.concatenate([m.poses for _, m, _ in clips]),
        np.concatenate([m.trans for _, m, _ in clips]),
        np.concatenate([m.expressions for _, m, _ in clips]),
        clips[0][1].betas,
    )
    per: dict[str, list] = {k: [] for k in ROWS}
    first: dict[str, _Scored] = {}
    onsets_first = None
    for i, (name, gt, audio) in enumerate(tqdm(clips, desc="eval", unit="clip", disable=not progress)):
        g = generated_motion(generate(audio, seed + i), gt.betas, f"generator for {name}")
        t = min(g.frames, gt.frames)
        if t < 3:
            raise InputError(f"{name}: the model gave {g.frames} frames for {gt.frames} of audio")
        gt_c = gt.cut(slice(0, t))
        if rand is not None:
            rc = generated_motion(rand(t, seed + i), gt.betas, "decode_random_codes").cut(slice(0, t))
        else:
            rc = shuffled_segments_motion(gt_c, seed + i)
        motions = {
            "generated": g.cut(slice(0, t)),
            "ground_truth": gt_c,
            "mean_pose": mean_pose_motion(gt_all, t),
            "random_codes": rc,
        }
        onsets = metrics.audio_onsets_s(audio)
        sp = speech_mask(audio, t)
        for k, m in motions.items():
            j = joints_of(body, m)
            b = metrics.beat_align(j, onsets_s=onsets)
            f = metrics.face_metrics(m.as_dict(), gt_c.as_dict(), face_landmarks)
            per[k].append(
                {
                    "joints": j,
                    "features": metrics.kinetic_features(j),
                    "beat_align": b["score"],
                    "div_in_m": metrics.div_in(j),
                    "ld": f["ld"],
                    "lvd": f["lvd"],
                    "speech": sp,
                }
            )
            if i == 0:
                first[k] = _Scored(j, m, np.zeros((0, 0)), b)
        if i == 0:
            onsets_first = onsets
    t_min = min(p["joints"].shape[0] for p in per["ground_truth"])
    real_feats = np.stack([p["features"] for p in per["ground_truth"]])
    gt_joints = [p["joints"] for p in per["ground_truth"]]
    real_hands = np.stack([metrics.hand_kinetic_features(j) for j in gt_joints])
    if reference is None:
        reference = RealReference.from_joints([p["joints"] for p in per["ground_truth"]], "ground truth")
    rows = {}
    for k in ROWS:
        ps = per[k]
        ba = [p["beat_align"] for p in ps if p["beat_align"] is not None]
        rows[k] = {
            "fid_k": _fid(real_feats, np.stack([p["features"] for p in ps])),
            "beat_align": float(np.mean(ba)) if ba else None,
            "div_in_m": float(np.mean([p["div_in_m"] for p in ps])),
            "div_out_m": metrics.div_out([p["joints"][:t_min] for p in ps], seed=seed),
            "ld": float(np.mean([p["ld"] for p in ps])),
            "lvd": float(np.mean([p["lvd"] for p in ps])),
            **motion_measures([(p["joints"], p["speech"]) for p in ps], reference),
            **_hand_row(
                [p["joints"] for p in ps],
                gt_joints,
                np.stack([metrics.hand_kinetic_features(p["joints"]) for p in ps]),
                real_hands,
            ),
        }
    rows["random_codes"]["source"] = (
        "model_decoder(decode_random_codes)"
        if rand is not None
        else _SHUFFLED_SOURCE.format(seed=f"{seed}+clip index") + "; the runtime has no decode_random_codes)"
    )
    rows["mean_pose"]["source"] = "mean of the test clips' ground-truth parameters"
    notes = []
    if len(clips) <= real_feats.shape[1]:
        notes.append(
            f"FID_k: {len(clips)} clips for {real_feats.shape[1]} features: "
            "the covariances are rank-deficient"
        )
    report = {
        "format": REPORT_FORMAT,
        "mode": "dataset",
        "inputs": {
            "model": None if model_dir is None else str(model_dir),
            "data": str(data_dir),
            "speaker": speaker,
            "seed": seed,
            "temperature": temperature,
            "idle": idle,
            "hold": None if hold is None else {"bias": hold.bias, "repeats": hold.repeats},
        },
        "clips": len(clips),
        "clip_s": clip_s,
        "body_model": body.name,
        "speech": {
            **vad_info(),
            "speech_fraction": float(np.mean(np.concatenate([p["speech"] for p in per["generated"]]))),
        },
        "real_reference": reference.source,
        "windows": {
            "fid_k": f"one {clip_s} s clip per sample",
            "div_out": f"pairs of {clip_s} s clips",
            "div_in": f"per {clip_s} s clip, mean",
            "beat_align": "per clip, mean",
            "face": "per clip, mean",
        },
        "face": _face_info(face_landmarks),
        "constants": metrics.metric_constants(),
        "generator": GENERATE_CALL if model_dir is not None else "injected generate(audio, seed)",
        "rows": rows,
        "notes": notes,
    }
    plot = {
        "onsets_s": onsets_first,
        "curves": {k: first[k].beat["speed_curve"] for k in ("generated", "ground_truth")},
        "beats": {k: first[k].beat["motion_beats_s"] for k in ("generated", "ground_truth")},
        "features": {
            "generated": np.stack([p["features"] for p in per["generated"]]),
            "ground_truth": real_feats,
        },
    }
    return report, plot
