"""Motion metrics of the SpeechAct paper (§4.1): FID_k, BeatAlign, Div-in, Div-out, LVD, LD; and
the believable-motion measures of issue #11: log-kinetic FID, speech / non-speech speed, idle
speed, wrist acceleration, code-window boundary jerk, longest freeze during speech.

NumPy and SciPy only; librosa is imported inside :func:`audio_onsets_s` (onset detection).
Every constant a metric depends on is a module-level name, documented where it is used, and
copied into each evaluation report (:func:`metric_constants`).

Joint positions are (T, 55, 3) metres at 30 fps in SMPL-X joint order, from
``speechact.model.body.models.load_body_model().joints(poses, trans, betas)``. The evaluation
(``speechact.model.evaluate``) passes joints computed with the root translation set to zero
(:data:`TRANSLATION_REMOVED`): BEAT2 speakers walk about the stage, and the body metrics are
about gesture, not locomotion; EMAGE's BEAT2 evaluation zeroes the translation the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import scipy.linalg

from speechact.errors import InputError
from speechact.model.body import layout

MOTION_FPS = layout.MOTION_FPS  # 30
AUDIO_SAMPLE_RATE_HZ = 16000

# --- kinetic features (FID_k) ---
# Velocities are the mean of the backward differences over a window of +-2 frames around each
# frame; accelerations the mean of second differences over the same window (AIST++ / Bailando).
KINETIC_WINDOW_FRAMES = 2
UP_AXIS = 1  # SMPL-X world frame: y up; "horizontal" is the x-z plane
# Fréchet distance: eps added to the diagonal of both covariances before the matrix square root,
# so that rank-deficient covariances (fewer windows than features) still have a real root.
FID_EPS = 1e-6
# Features are z-scored with the real set's mean and std before the distance (as Bailando does);
# std below this floor (a feature that does not vary in the real set) is replaced by the floor,
# in the feature's own unit ((m/s)^2 or m/s^2).
FID_STD_FLOOR = 1e-6
# --- BeatAlign ---
BEAT_SIGMA_S = 0.3  # Gaussian width of the alignment score (BEAT / EMAGE practice)
MOTION_BEAT_ORDER_FRAMES = 7  # a beat is the lowest speed within +-7 frames (+-0.23 s)
MOTION_BEAT_MIN_REL_SPEED = 0.3  # ... and the body is still moving there: > 0.3 x mean speed
STILL_SPEED_M_S = 1e-4  # a joint slower than this on average is not moving at all
ONSET_HOP_SAMPLES = 512  # librosa onset-strength hop at 16 kHz (32 ms)
# BEAT2 / EMAGE's upper body: spine, neck, collars, head, shoulders, elbows, wrists.
UPPER_BODY_JOINTS: tuple[str, ...] = (
    "Spine1", "Spine2", "Spine3", "Neck", "L_Collar", "R_Collar", "Head",
    "L_Shoulder", "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist",
)  # fmt: skip
UPPER_BODY_INDEX = np.array([layout.JOINT_INDEX[n] for n in UPPER_BODY_JOINTS])
# --- Div-out ---
DIV_OUT_MAX_PAIRS = 4000  # more clip pairs than this: a seeded uniform sample of pairs
# --- face ---
# SMPL-X / FLAME static landmarks (51): brows 0-9, nose 10-18, eyes 19-30, mouth 31-50 (outer
# lip 31-42, inner lip 43-50). The jaw line is the 17-point face contour of the frontal bin (0)
# of the model's dynamic-landmark table; the face is posed with only jaw + expression, so the
# head is frontal.
MOUTH_LANDMARKS = tuple(range(31, 51))
FRONTAL_CONTOUR_BIN = 0
TRANSLATION_REMOVED = True
# --- believable motion (issue #11): log-kinetic FID, speech / non-speech speed, smoothness ---
# The joints these measures watch: the head and the two arms' elbows and wrists.
HEAD_ARM_JOINTS: tuple[str, ...] = ("Head", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist")
HEAD_ARM_INDEX = np.array([layout.JOINT_INDEX[n] for n in HEAD_ARM_JOINTS])
WRIST_INDEX = np.array([layout.JOINT_INDEX[n] for n in ("L_Wrist", "R_Wrist")])
# Log-kinetic FID: windows of 2 s every 0.5 s; per joint log(x + floor) of three kinetic means.
# The floor (the same number in each feature's SI unit, (m/s)^2 and m^2/s^3) keeps a still
# joint finite (log 0); with 0.01 the measure reproduces the reference points (the
# held-out tails of the two shipped takes against the rest: 5.6 and 9.3; one pose held still:
# 136; the issue: 5.5-10.3 and 137). It also means that joint motion much slower than ~0.1 m/s
# (the head's vertical motion is mostly that) counts about as "still".
LOG_KINETIC_WINDOW_S = 2.0
LOG_KINETIC_HOP_S = 0.5
LOG_KINETIC_FLOOR = 1e-2
# Speech / non-speech: a frame is speech when the VAD (speechact.model.vad) gives at least
# its threshold; in a non-speech stretch the first second is settling time and not scored.
SETTLE_S = 1.0
# A frame is frozen when the head + elbow + wrist speeds add up to less than this: the issue's
# floor for "alive, not frozen" idle motion (0.015 m/s summed).
FREEZE_SPEED_M_S = 0.015
# Code windows of w_m = 4 frames start at frame 0 (the bundled model's and the paper's w_m).
CODE_WINDOW_FRAMES = 4


def metric_constants() -> dict:
    """Every constant the metrics use, for the report."""
    return {
        "motion_fps": MOTION_FPS,
        "translation_removed": TRANSLATION_REMOVED,
        "kinetic_window_frames": KINETIC_WINDOW_FRAMES,
        "kinetic_up_axis": "y",
        "fid_eps": FID_EPS,
        "fid_std_floor": FID_STD_FLOOR,
        "beat_sigma_s": BEAT_SIGMA_S,
        "motion_beat_order_frames": MOTION_BEAT_ORDER_FRAMES,
        "motion_beat_min_rel_speed": MOTION_BEAT_MIN_REL_SPEED,
        "onset_hop_samples": ONSET_HOP_SAMPLES,
        "audio_sample_rate_hz": AUDIO_SAMPLE_RATE_HZ,
        "upper_body_joints": list(UPPER_BODY_JOINTS),
        "div_out_max_pairs": DIV_OUT_MAX_PAIRS,
        "head_arm_joints": list(HEAD_ARM_JOINTS),
        "log_kinetic_window_s": LOG_KINETIC_WINDOW_S,
        "log_kinetic_hop_s": LOG_KINETIC_HOP_S,
        "log_kinetic_floor": LOG_KINETIC_FLOOR,
        "settle_s": SETTLE_S,
        "freeze_speed_m_s": FREEZE_SPEED_M_S,
        "code_window_frames": CODE_WINDOW_FRAMES,
        "hand_joints": "the 30 finger joints, each minus its wrist",
    }


def _check_joints(joints: np.ndarray, name: str = "joints", min_frames: int = 1) -> np.ndarray:
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 3 or j.shape[2] != 3:
        raise ValueError(f"{name} must be (T, J, 3), got {j.shape}")
    if j.shape[0] < min_frames:
        raise ValueError(f"{name} needs at least {min_frames} frames, got {j.shape[0]}")
    return j


def windows(n_frames: int, size_frames: int, hop_frames: int) -> list[slice]:
    """Fixed windows ``[s, s + size)`` with ``s = 0, hop, 2 hop, ...``; a partial tail is dropped."""
    if size_frames < 1 or hop_frames < 1:
        raise ValueError(f"window size and hop must be >= 1 frame, got {size_frames}, {hop_frames}")
    return [slice(s, s + size_frames) for s in range(0, n_frames - size_frames + 1, hop_frames)]


# ---------------------------------------------------------------------------------------------
# FID_k


def _window_mean(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, first: int) -> np.ndarray:
    """Mean of rows ``x[k - first]`` for k in [lo, hi] (inclusive) per output row; x (K, J, 3)."""
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])  # c[m] = sum of first m rows
    total = c[hi - first + 1] - c[lo - first]
    return total / (hi - lo + 1)[:, None, None]


def kinetic_features(joints: np.ndarray, fps: float = MOTION_FPS) -> np.ndarray:
    """Kinetic features of one clip: (3 J,) = per joint [KE_h, KE_v, EE], joint-major.

    For frame i = 1..T-1 (dt = 1/fps, w = ``KINETIC_WINDOW_FRAMES`` = 2):

    - velocity v_i = mean over k in [i-w, i+w] ∩ [1, T-1] of (x_k - x_{k-1}) / dt;
    - KE_h = mean_i |v_i,horizontal|^2 (x-z plane), KE_v = mean_i (v_i,y)^2, in (m/s)^2
      (no 1/2, no mass: AIST++ / Bailando's "average kinetic energy");
    - acceleration a_i = mean over k in [i-w, i+w] ∩ [1, T-2] of
      ((x_{k+1} - x_k) / dt - (x_k - x_{k-1}) / dt) / dt, and EE = mean_i |a_i| in m/s^2
      ("energy expenditure").

    Both differences are divided by dt before they are subtracted: a widely copied version
    divides only ``x_{k-1}`` by dt (``x_k - x_{k-1} / dt``), which makes EE depend on where the
    body stands. Here a constant offset of all positions leaves every feature unchanged.
    """
    x = _check_joints(joints, min_frames=3)
    t = x.shape[0]
    dt = 1.0 / fps
    w = KINETIC_WINDOW_FRAMES
    i = np.arange(1, t)
    d = (x[1:] - x[:-1]) / dt  # d[k-1]: backward velocity at frame k, k = 1..T-1, (T-1, J, 3)
    v = _window_mean(d, np.maximum(1, i - w), np.minimum(t - 1, i + w), first=1)  # (T-1, J, 3)
    horizontal = [a for a in range(3) if a != UP_AXIS]
    ke_h = (v[..., horizontal] ** 2).sum(-1).mean(0)  # (J,)
    ke_v = (v[..., UP_AXIS] ** 2).mean(0)
    acc = (d[1:] - d[:-1]) / dt  # acc[k-1]: at frame k, k = 1..T-2, (T-2, J, 3)
    a = _window_mean(acc, np.maximum(1, i - w), np.minimum(t - 2, i + w), first=1)
    ee = np.linalg.norm(a, axis=-1).mean(0)
    return np.stack([ke_h, ke_v, ee], axis=1).reshape(-1)  # (J*3,)


def kinetic_feature_names(joint_names: Sequence[str] = layout.JOINT_NAMES) -> list[str]:
    """Names of :func:`kinetic_features`' entries, e.g. ``L_Wrist/KE_h``."""
    return [f"{j}/{f}" for j in joint_names for f in ("KE_h", "KE_v", "EE")]


def frechet_distance(
    mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray, eps: float = FID_EPS
) -> float:
    """|mu1 - mu2|^2 + tr(S1 + S2 - 2 (S1 S2)^(1/2)), S = sigma + eps I (``scipy.linalg.sqrtm``).

    The imaginary part that ``sqrtm`` leaves from round-off is dropped; one larger than 1e-3 of
    the trace means the covariances are not valid and raises ``ValueError``.
    """
    mu1, mu2 = np.atleast_1d(mu1).astype(np.float64), np.atleast_1d(mu2).astype(np.float64)
    s1, s2 = np.atleast_2d(sigma1).astype(np.float64), np.atleast_2d(sigma2).astype(np.float64)
    if mu1.shape != mu2.shape or s1.shape != s2.shape or s1.shape != (mu1.shape[0],) * 2:
        raise ValueError(f"shapes disagree: mu {mu1.shape}/{mu2.shape}, sigma {s1.shape}/{s2.shape}")
    off = eps * np.eye(s1.shape[0])
    s1, s2 = s1 + off, s2 + off
    covmean = scipy.linalg.sqrtm(s1 @ s2)
    if np.iscomplexobj(covmean):
        scale = max(1.0, abs(np.trace(s1)) + abs(np.trace(s2)))
        if np.abs(covmean.imag).max() > 1e-3 * scale:
            raise ValueError("covariance product has no real square root (not a covariance?)")
        covmean = covmean.real
    diff = mu1 - mu2
    return float(max(0.0, diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * np.trace(covmean)))


def fid_k(real: np.ndarray, generated: np.ndarray, normalize: bool = True, eps: float = FID_EPS) -> float:
    """FID_k between kinetic-feature sets (N, F) and (M, F), N, M >= 2.

    With ``normalize`` (the default, as in Bailando), both sets are z-scored with the real set's
    mean and std (std floored at ``FID_STD_FLOOR``), then the Fréchet distance of Gaussians fitted
    to each (sample covariance, ddof 1) is returned.
    """
    r = np.asarray(real, dtype=np.float64)
    g = np.asarray(generated, dtype=np.float64)
    if r.ndim != 2 or g.ndim != 2 or r.shape[1] != g.shape[1]:
        raise ValueError(f"feature sets must be (N, F) and (M, F), got {r.shape} and {g.shape}")
    if r.shape[0] < 2 or g.shape[0] < 2:
        raise ValueError(f"FID needs at least 2 samples per set, got {r.shape[0]} and {g.shape[0]}")
    if normalize:
        mean = r.mean(0)
        std = np.maximum(r.std(0), FID_STD_FLOOR)
        r, g = (r - mean) / std, (g - mean) / std
    return frechet_distance(r.mean(0), np.cov(r, rowvar=False), g.mean(0), np.cov(g, rowvar=False), eps)


# ---------------------------------------------------------------------------------------------
# BeatAlign


def joint_speed(joints: np.ndarray, fps: float = MOTION_FPS) -> np.ndarray:
    """(T, J) speed in m/s: central differences inside, one-sided at the two ends."""
    x = _check_joints(joints, min_frames=2)
    return np.linalg.norm(np.gradient(x, 1.0 / fps, axis=0), axis=-1)


def upper_body_speed_curve(joints: np.ndarray, fps: float = MOTION_FPS) -> np.ndarray:
    """(T,) mean over the upper-body joints of speed / that joint's mean speed over the clip.

    Normalising each joint by its own mean lets the slow trunk count as much as the fast wrists
    (BEAT2 / EMAGE normalise by the training set's mean speed; one clip has only itself). Joints
    that do not move (mean below ``STILL_SPEED_M_S``) are left out; all still -> zeros.
    """
    x = _check_joints(joints, min_frames=2)
    if x.shape[1] != layout.NUM_JOINTS:
        raise ValueError(f"joints must have the {layout.NUM_JOINTS} SMPL-X joints, got {x.shape[1]}")
    s = joint_speed(x[:, UPPER_BODY_INDEX], fps)  # (T, 13)
    mean = s.mean(0)
    moving = mean > STILL_SPEED_M_S
    if not moving.any():
        return np.zeros(x.shape[0])
    return (s[:, moving] / mean[moving]).mean(1)


def motion_beats_s(curve: np.ndarray, fps: float = MOTION_FPS) -> np.ndarray:
    """Times (s) of motion beats: local minima of the speed curve that are the lowest value within
    +-``MOTION_BEAT_ORDER_FRAMES`` and above ``MOTION_BEAT_MIN_REL_SPEED`` (a pause is not a beat).
    """
    from scipy.signal import argrelextrema

    c = np.asarray(curve, dtype=np.float64)
    if c.ndim != 1:
        raise ValueError(f"speed curve must be (T,), got {c.shape}")
    idx = argrelextrema(c, np.less, order=MOTION_BEAT_ORDER_FRAMES)[0]
    idx = idx[c[idx] > MOTION_BEAT_MIN_REL_SPEED]
    return idx / fps


def audio_onsets_s(audio: np.ndarray, sample_rate_hz: int = AUDIO_SAMPLE_RATE_HZ) -> np.ndarray:
    """Audio beats: ``librosa.onset.onset_detect`` on the 16 kHz signal, hop 512, times in s.

    librosa's defaults otherwise (spectral-flux onset strength on a mel spectrogram, its
    peak-picking). The signal is first scaled to peak 1 (the peak picker's delta is absolute).
    """
    try:
        import librosa
    except ImportError as e:  # pragma: no cover - depends on the install
        raise InputError("BeatAlign needs librosa: pip install 'speechact[eval]'") from e

    y = np.asarray(audio, dtype=np.float32).reshape(-1)
    if y.size == 0:
        return np.zeros(0)
    peak = float(np.abs(y).max())
    if peak == 0.0:
        return np.zeros(0)
    return librosa.onset.onset_detect(
        y=y / peak, sr=sample_rate_hz, hop_length=ONSET_HOP_SAMPLES, units="time"
    ).astype(np.float64)


def beat_align_score(
    audio_beats_s: np.ndarray, motion_beats: np.ndarray, sigma_s: float = BEAT_SIGMA_S
) -> float | None:
    """Mean over audio beats of exp(-d^2 / (2 sigma^2)), d = distance (s) to the nearest motion
    beat. No audio beats -> ``None`` (undefined); no motion beats -> 0.
    """
    a = np.asarray(audio_beats_s, dtype=np.float64).reshape(-1)
    m = np.asarray(motion_beats, dtype=np.float64).reshape(-1)
    if sigma_s <= 0:
        raise ValueError(f"sigma_s must be > 0, got {sigma_s}")
    if a.size == 0:
        return None
    if m.size == 0:
        return 0.0
    d = np.abs(a[:, None] - m[None, :]).min(1)
    return float(np.exp(-(d**2) / (2.0 * sigma_s**2)).mean())


def beat_align(
    joints: np.ndarray,
    audio: np.ndarray | None = None,
    *,
    onsets_s: np.ndarray | None = None,
    fps: float = MOTION_FPS,
    sigma_s: float = BEAT_SIGMA_S,
) -> dict:
    """BeatAlign of a motion with its audio (or precomputed onsets): score, beats and the curve.

    Onsets after the last motion frame are dropped. Returns ``{"score", "onsets_s",
    "motion_beats_s", "speed_curve"}``.
    """
    x = _check_joints(joints, min_frames=2)
    if onsets_s is None:
        if audio is None:
            raise ValueError("give audio or onsets_s")
        onsets_s = audio_onsets_s(audio)
    duration_s = x.shape[0] / fps
    onsets = np.asarray(onsets_s, dtype=np.float64)
    onsets = onsets[onsets < duration_s]
    curve = upper_body_speed_curve(x, fps)
    beats = motion_beats_s(curve, fps)
    return {
        "score": beat_align_score(onsets, beats, sigma_s),
        "onsets_s": onsets,
        "motion_beats_s": beats,
        "speed_curve": curve,
    }


# ---------------------------------------------------------------------------------------------
# Diversity


def div_in(joints: np.ndarray) -> float:
    """Div-in (m): mean over all frame pairs t < s of the mean over joints of |x_t,j - x_s,j|.

    How much the pose varies over time within one clip; 0 for a clip that holds one pose.
    """
    x = _check_joints(joints, min_frames=2)
    t = x.shape[0]
    block = max(1, 2_000_000 // (t * x.shape[1] * 3))  # rows per step: ~16 MB of differences
    total = 0.0
    for a in range(0, t, block):
        xa = x[a : a + block]  # (B, J, 3)
        d = np.linalg.norm(xa[:, None] - x[None], axis=-1).mean(-1)  # (B, T)
        rows = np.arange(a, a + xa.shape[0])[:, None]
        total += float(d[np.arange(t)[None, :] > rows].sum())
    return total / (t * (t - 1) / 2)


def clip_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over frames and joints of |a_t,j - b_t,j| (m); clips of equal shape."""
    a = _check_joints(a, "a")
    b = _check_joints(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"clips must have one shape, got {a.shape} and {b.shape}")
    return float(np.linalg.norm(a - b, axis=-1).mean())


def div_out(clips: Sequence[np.ndarray], max_pairs: int = DIV_OUT_MAX_PAIRS, seed: int = 0) -> float:
    """Div-out (m): mean :func:`clip_distance` over pairs of clips generated for different audio.

    All pairs when there are at most ``max_pairs``, else a uniform sample of that many distinct
    pairs drawn with ``seed``. 0 when every clip is the same motion.
    """
    n = len(clips)
    if n < 2:
        raise ValueError(f"Div-out needs at least 2 clips, got {n}")
    shapes = {np.shape(c) for c in clips}
    if len(shapes) != 1:
        raise ValueError(f"Div-out clips must have one shape, got {sorted(shapes)}")
    iu, ju = np.triu_indices(n, k=1)
    if iu.size > max_pairs:
        pick = np.random.default_rng(seed).choice(iu.size, size=max_pairs, replace=False)
        iu, ju = iu[pick], ju[pick]
    return float(np.mean([clip_distance(clips[i], clips[j]) for i, j in zip(iu, ju)]))


# ---------------------------------------------------------------------------------------------
# Face: LVD / LD


def face_params(poses: np.ndarray, expressions: np.ndarray) -> np.ndarray:
    """(T, 103): jaw axis-angle (rad, ``poses[:, 66:69]``) then the 100 expression coefficients."""
    p = np.asarray(poses, dtype=np.float64)
    e = np.asarray(expressions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != layout.POSE_DIM or e.shape != (p.shape[0], layout.EXPRESSION_DIM):
        raise ValueError(f"poses (T, 165) and expressions (T, 100) expected, got {p.shape}, {e.shape}")
    return np.concatenate([p[:, layout.JAW], e], axis=1)


def landmark_distance(pred: np.ndarray, gt: np.ndarray) -> float:
    """LD: mean over frames (and landmarks) of the L2 distance. (T, L, 3) points or (T, D) vectors."""
    p, g = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if p.shape != g.shape or p.ndim not in (2, 3):
        raise ValueError(f"pred and gt must be one shape, (T, L, 3) or (T, D); got {p.shape}, {g.shape}")
    if p.ndim == 2:
        p, g = p[:, None], g[:, None]
    return float(np.linalg.norm(p - g, axis=-1).mean())


def landmark_velocity_difference(pred: np.ndarray, gt: np.ndarray, fps: float = MOTION_FPS) -> float:
    """LVD: mean over frames (and landmarks) of |v_pred - v_gt|, v = frame difference x fps (per s)."""
    p, g = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if p.shape != g.shape or p.ndim not in (2, 3) or p.shape[0] < 2:
        raise ValueError(f"pred and gt must be one shape with >= 2 frames; got {p.shape}, {g.shape}")
    return landmark_distance(np.diff(p, axis=0) * fps, np.diff(g, axis=0) * fps)


class SmplxFaceLandmarks:
    """Jaw-line and lip landmarks of the official SMPL-X face (the user's model file).

    The face is posed with only the jaw rotation and the expression (every other joint at rest,
    no translation, the clip's betas), so the landmarks measure the face, not the head's motion.
    Landmarks: the 20 mouth points of the static landmark set (``MOUTH_LANDMARKS``) and, when the
    file has the dynamic-landmark table, the 17 jaw-line points of its frontal bin. Needs the
    SMPL-X 2020 ``.npz`` (300 shape + 100 expression directions, as BEAT2 uses).
    """

    def __init__(self, body) -> None:
        from speechact.model.body.models import SmplxFileBody

        if not isinstance(body, SmplxFileBody):
            raise InputError("face landmarks need the official SMPL-X model file (SmplxFileBody)")
        path = Path(body.path)
        if path.suffix != ".npz":
            raise InputError(f"{path}: face landmarks are read from the .npz release of SMPL-X")
        try:
            with np.load(path, allow_pickle=False) as z:
                files = set(z.files)
                for key in ("f", "lmk_faces_idx", "lmk_bary_coords", "shapedirs"):
                    if key not in files:
                        raise InputError(f"{path}: SMPL-X file has no {key!r} (needed for face landmarks)")
                faces = np.asarray(z["f"], dtype=np.int64)
                lmk_f = np.asarray(z["lmk_faces_idx"], dtype=np.int64).reshape(-1)
                lmk_b = np.asarray(z["lmk_bary_coords"], dtype=np.float64).reshape(-1, 3)
                n_dirs = int(z["shapedirs"].shape[-1])
                dyn_f = dyn_b = None
                if {"dynamic_lmk_faces_idx", "dynamic_lmk_bary_coords"} <= files:
                    dyn_f = np.asarray(z["dynamic_lmk_faces_idx"], dtype=np.int64)
                    dyn_b = np.asarray(z["dynamic_lmk_bary_coords"], dtype=np.float64)
        except InputError:
            raise
        except Exception as e:
            raise InputError(f"{path}: cannot read the landmark tables ({type(e).__name__}: {e})") from e
        if lmk_f.shape[0] <= max(MOUTH_LANDMARKS) or lmk_b.shape[0] != lmk_f.shape[0]:
            raise InputError(f"{path}: expected 51 static face landmarks, got {lmk_f.shape[0]}")
        if n_dirs <= 300:
            raise InputError(
                f"{path}: has {n_dirs} shape directions and no expression basis after the 300 shape "
                "ones; use SMPLX_NEUTRAL_2020.npz (the model BEAT2 uses)"
            )
        tri = [faces[lmk_f[list(MOUTH_LANDMARKS)]]]
        bary = [lmk_b[list(MOUTH_LANDMARKS)]]
        self.parts = ["lips:20"]
        if dyn_f is not None and dyn_b is not None and dyn_f.ndim == 2 and dyn_b.shape == dyn_f.shape + (3,):
            tri.append(faces[dyn_f[FRONTAL_CONTOUR_BIN]])
            bary.append(dyn_b[FRONTAL_CONTOUR_BIN])
            self.parts.insert(0, f"jaw_line:{dyn_f.shape[1]}")
        tri_all = np.concatenate(tri)  # (L, 3) vertex ids
        self._bary = np.concatenate(bary)  # (L, 3)
        self._vids, inv = np.unique(tri_all, return_inverse=True)
        self._tri = inv.reshape(tri_all.shape)
        self.num_expr = min(n_dirs - 300, layout.EXPRESSION_DIM)
        self.path = path
        from body_models.smplx.numpy import SMPLX

        self._m = SMPLX(model_path=path, flat_hand_mean=False)

    @property
    def num_landmarks(self) -> int:
        """L, the number of face landmarks ``landmarks`` returns."""
        return int(self._bary.shape[0])

    def landmarks(self, poses: np.ndarray, expressions: np.ndarray, betas: np.ndarray) -> np.ndarray:
        """(T, L, 3) landmark positions (m) for BEAT2-layout ``poses``, ``expressions``, ``betas``."""
        fp = face_params(poses, expressions)
        t = fp.shape[0]
        head = np.zeros((t, 3, 3))
        head[:, 0] = fp[:, :3]  # head_pose = jaw, left eye, right eye
        shape = np.zeros(300)
        b = np.asarray(betas, dtype=np.float64).reshape(-1)[:300]
        shape[: b.shape[0]] = b
        verts = np.asarray(
            self._m.forward_vertices(
                body_pose=np.zeros((t, 21, 3)),
                head_pose=head,
                hand_pose=np.zeros((t, 30, 3)),
                pelvis_rotation=np.zeros((t, 3)),
                shape=np.broadcast_to(shape, (t, 300)),
                expression=np.ascontiguousarray(fp[:, 3 : 3 + self.num_expr]),
                global_translation=np.zeros((t, 3)),
                vertex_indices=[int(v) for v in self._vids],
            ),
            dtype=np.float64,
        )  # (T, V', 3)
        return np.einsum("tlkc,lk->tlc", verts[:, self._tri], self._bary)


def face_metrics(
    pred: dict, gt: dict, landmarks: SmplxFaceLandmarks | None = None, fps: float = MOTION_FPS
) -> dict:
    """LD and LVD of the face, on SMPL-X landmarks (``landmarks`` given) or on jaw + expression.

    ``pred``/``gt``: dicts with ``poses`` (T, 165), ``expressions`` (T, 100); ``betas`` (the
    ground truth's are used for both, so the face shape does not count). The result names the
    space it was computed in and the units.
    """
    if landmarks is not None:
        betas = gt.get("betas", np.zeros(10))
        lp = landmarks.landmarks(pred["poses"], pred["expressions"], betas)
        lg = landmarks.landmarks(gt["poses"], gt["expressions"], betas)
        return {
            "space": f"smplx_landmarks({'+'.join(landmarks.parts)})",
            "ld": 1000.0 * landmark_distance(lp, lg),
            "lvd": 1000.0 * landmark_velocity_difference(lp, lg, fps),
            "ld_unit": "mm",
            "lvd_unit": "mm/s",
        }
    fp = face_params(pred["poses"], pred["expressions"])
    fg = face_params(gt["poses"], gt["expressions"])
    return {
        "space": "params(jaw_axis_angle_rad[3]+expression[100])",
        "ld": landmark_distance(fp, fg),
        "lvd": landmark_velocity_difference(fp, fg, fps),
        "ld_unit": "parameter units (L2 over 103 values)",
        "lvd_unit": "parameter units per s",
    }


# ---------------------------------------------------------------------------------------------
# Believable motion (issue #11)


def _head_arm(joints: np.ndarray, name: str = "joints", min_frames: int = 3) -> np.ndarray:
    """(T, 5, 3): the head, elbows and wrists of (T, 55, 3) SMPL-X joints."""
    x = _check_joints(joints, name, min_frames)
    if x.shape[1] != layout.NUM_JOINTS:
        raise ValueError(f"{name} must have the {layout.NUM_JOINTS} SMPL-X joints, got {x.shape[1]}")
    return x[:, HEAD_ARM_INDEX]


def central_velocity_acceleration(x: np.ndarray, fps: float = MOTION_FPS) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration at the inner frames t = 1 .. T-2 of (T, J, 3) positions:
    v_t = (x_{t+1} - x_{t-1}) fps / 2 (m/s), a_t = (x_{t+1} - 2 x_t + x_{t-1}) fps^2 (m/s^2)."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[0] < 3:
        raise ValueError(f"velocity and acceleration need at least 3 frames, got {x.shape[0]}")
    v = (x[2:] - x[:-2]) * (fps / 2.0)  # (T-2, J, 3)
    a = (x[2:] - 2.0 * x[1:-1] + x[:-2]) * fps**2  # (T-2, J, 3)
    return v, a


def log_kinetic_features(window: np.ndarray, fps: float = MOTION_FPS) -> np.ndarray:
    """Log-kinetic features of one window of (W, J, 3) joint positions: (3 J,), joint-major.

    With v_t, a_t of :func:`central_velocity_acceleration` (the window's inner frames), per
    joint: log(mean_t |v_t,horizontal|^2 + floor) (x-z plane), log(mean_t v_t,y^2 + floor),
    log(mean_t |a_t| |v_t| + floor), ``floor = LOG_KINETIC_FLOOR``. No 1/2 and no mass: a
    constant factor is a shift of the log, which the real set's z-scoring removes.
    """
    v, a = central_velocity_acceleration(window, fps)
    horizontal = [i for i in range(3) if i != UP_AXIS]
    ke_h = (v[..., horizontal] ** 2).sum(-1).mean(0)  # (J,) (m/s)^2
    ke_v = (v[..., UP_AXIS] ** 2).mean(0)  # (J,) (m/s)^2
    power = (np.linalg.norm(a, axis=-1) * np.linalg.norm(v, axis=-1)).mean(0)  # (J,) m^2/s^3
    return np.log(np.stack([ke_h, ke_v, power], axis=1) + LOG_KINETIC_FLOOR).reshape(-1)


def log_kinetic_window_features(
    joints: np.ndarray,
    fps: float = MOTION_FPS,
    window_s: float = LOG_KINETIC_WINDOW_S,
    hop_s: float = LOG_KINETIC_HOP_S,
) -> np.ndarray:
    """(N, 15): :func:`log_kinetic_features` of the head, elbows and wrists of (T, 55, 3) joints
    for every window of ``window_s`` every ``hop_s`` (a partial tail is dropped; N may be 0)."""
    x = _head_arm(joints, min_frames=1)
    wins = windows(x.shape[0], int(round(window_s * fps)), int(round(hop_s * fps)))
    if not wins:
        return np.zeros((0, 3 * len(HEAD_ARM_JOINTS)))
    return np.stack([log_kinetic_features(x[w], fps) for w in wins])


def log_kinetic_fid(real: np.ndarray, generated: np.ndarray) -> float:
    """Fréchet distance of log-kinetic window features (N, 15) and (M, 15), z-scored by the real
    set (:func:`fid_k` with ``normalize=True``)."""
    return fid_k(real, generated, normalize=True)


def summed_speed(joints: np.ndarray, fps: float = MOTION_FPS) -> np.ndarray:
    """(T,) m/s: the speeds of the head, both elbows and both wrists added up (central
    differences inside, one-sided at the ends, as :func:`joint_speed`)."""
    return joint_speed(_head_arm(joints, min_frames=2), fps).sum(1)


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of True in a 1-D mask as (start, stop) frame pairs, stop exclusive."""
    m = np.asarray(mask, dtype=bool).reshape(-1)
    edges = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def speech_activity_speeds(
    speed: np.ndarray, speech: np.ndarray, fps: float = MOTION_FPS, settle_s: float = SETTLE_S
) -> dict:
    """Mean summed speed in speech and in non-speech, the first ``settle_s`` of each non-speech
    stretch left out. ``speed`` (T,) m/s, ``speech`` (T,) bool (the VAD's decision per frame).

    Returns ``speech_speed_m_s`` (mean over speech frames), ``idle_speed_m_s`` (mean over the
    settled non-speech frames), ``nonspeech_to_speech_speed_ratio`` (idle / speech: the issue
    wants <= 1/3), ``idle_stretches`` (how many non-speech stretches last longer than the
    settling), ``idle_speed_max_stretch_m_s`` and ``idle_speed_min_stretch_m_s`` (the mean of
    the liveliest and of the stillest settled stretch) and the frame counts. A value that has no
    frames to average is None.
    """
    v = np.asarray(speed, dtype=np.float64).reshape(-1)
    sp = np.asarray(speech, dtype=bool).reshape(-1)
    if v.shape != sp.shape:
        raise ValueError(f"speed and speech must be one length, got {v.shape} and {sp.shape}")
    settle = int(round(settle_s * fps))
    idle = np.zeros_like(sp)
    stretch_means = []
    for a, b in runs(~sp):
        if b - a > settle:
            idle[a + settle : b] = True
            stretch_means.append(float(v[a + settle : b].mean()))
    speech_mean = float(v[sp].mean()) if sp.any() else None
    idle_mean = float(v[idle].mean()) if idle.any() else None
    ratio = None
    if speech_mean is not None and idle_mean is not None and speech_mean > 0:
        ratio = idle_mean / speech_mean
    return {
        "speech_speed_m_s": speech_mean,
        "idle_speed_m_s": idle_mean,
        "nonspeech_to_speech_speed_ratio": ratio,
        "idle_stretches": len(stretch_means),
        "idle_speed_max_stretch_m_s": max(stretch_means) if stretch_means else None,
        "idle_speed_min_stretch_m_s": min(stretch_means) if stretch_means else None,
        "speech_frames": int(sp.sum()),
        "idle_frames": int(idle.sum()),
    }


def longest_freeze_s(
    speed: np.ndarray, speech: np.ndarray, fps: float = MOTION_FPS, threshold_m_s: float = FREEZE_SPEED_M_S
) -> float:
    """Longest run (s) of consecutive speech frames whose summed speed is below the threshold."""
    v = np.asarray(speed, dtype=np.float64).reshape(-1)
    sp = np.asarray(speech, dtype=bool).reshape(-1)
    if v.shape != sp.shape:
        raise ValueError(f"speed and speech must be one length, got {v.shape} and {sp.shape}")
    frozen = runs(sp & (v < threshold_m_s))
    return max((b - a for a, b in frozen), default=0) / fps


def wrist_acceleration_m_s2(joints: np.ndarray, fps: float = MOTION_FPS) -> float:
    """Mean |a| (m/s^2) of both wrists over the inner frames (:func:`central_velocity_acceleration`)."""
    x = _check_joints(joints, min_frames=3)
    if x.shape[1] != layout.NUM_JOINTS:
        raise ValueError(f"joints must have the {layout.NUM_JOINTS} SMPL-X joints, got {x.shape[1]}")
    _, a = central_velocity_acceleration(x[:, WRIST_INDEX], fps)
    return float(np.linalg.norm(a, axis=-1).mean())


def boundary_jerk_ratio(
    joints: np.ndarray, fps: float = MOTION_FPS, window_frames: int = CODE_WINDOW_FRAMES
) -> dict:
    """Acceleration at code-window boundaries against inside the windows.

    Code window k holds frames [k w, (k + 1) w). The second difference a_t (frames t-1, t, t+1)
    straddles a boundary when t is a window's first or last frame (t mod w in {0, w-1}); the
    others (t mod w in 1 .. w-2) see one window only. Returns ``boundary_acc_m_s2`` and
    ``inside_acc_m_s2`` (mean |a| over the head, elbows and wrists at those frames, inner frames
    only) and ``ratio`` = boundary / inside (about 1 for motion that ignores the windows; a
    jump at every boundary makes it large). Needs w >= 3.
    """
    if window_frames < 3:
        raise ValueError(f"window_frames must be >= 3 (a frame inside the window), got {window_frames}")
    x = _head_arm(joints, min_frames=window_frames + 2)
    _, a = central_velocity_acceleration(x, fps)
    mag = np.linalg.norm(a, axis=-1).mean(1)  # (T-2,) at frames t = 1 .. T-2
    phase = np.arange(1, x.shape[0] - 1) % window_frames
    at_boundary = (phase == 0) | (phase == window_frames - 1)
    b, i = float(mag[at_boundary].mean()), float(mag[~at_boundary].mean())
    return {"boundary_acc_m_s2": b, "inside_acc_m_s2": i, "ratio": b / i if i > 0 else None}


# ---------------------------------------------------------------------------------------------
# Hands (issue #16): finger joints relative to their wrist, so that arm motion does not count


# The 30 finger joints (layout.LEFT_HAND / RIGHT_HAND) and the wrist each one hangs from.
FINGER_INDEX = np.arange(25, 55)
FINGER_WRIST_INDEX = np.where(FINGER_INDEX < 40, layout.JOINT_INDEX["L_Wrist"], layout.JOINT_INDEX["R_Wrist"])


def wrist_relative_fingers(joints: np.ndarray) -> np.ndarray:
    """(T, 30, 3) m: every finger joint of (T, 55, 3) SMPL-X joints minus its wrist's position
    (world axes; the hand's own rotation still counts, the arm's travel does not)."""
    x = _check_joints(joints, min_frames=1)
    if x.shape[1] != layout.NUM_JOINTS:
        raise ValueError(f"joints must have the {layout.NUM_JOINTS} SMPL-X joints, got {x.shape[1]}")
    return x[:, FINGER_INDEX] - x[:, FINGER_WRIST_INDEX]


def hand_kinetic_features(joints: np.ndarray, fps: float = MOTION_FPS) -> np.ndarray:
    """(90,) :func:`kinetic_features` of the wrist-relative finger joints: the features of the
    hands-only FID_k (``fid_k`` of two sets of these)."""
    return kinetic_features(wrist_relative_fingers(joints), fps)


def hand_position_error_m(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean over frames and finger joints of |p - g| (m), both wrist-relative; (T, 55, 3) each."""
    p, g = wrist_relative_fingers(pred), wrist_relative_fingers(gt)
    if p.shape != g.shape:
        raise ValueError(f"pred and gt must have the same frames, got {p.shape[0]} and {g.shape[0]}")
    return float(np.linalg.norm(p - g, axis=-1).mean())


def hand_speed_m_s(joints: np.ndarray, fps: float = MOTION_FPS) -> float:
    """Mean speed (m/s) of the wrist-relative finger joints (:func:`joint_speed`)."""
    return float(joint_speed(wrist_relative_fingers(joints), fps).mean())
