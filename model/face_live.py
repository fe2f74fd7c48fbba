"""A living face on the live path (NumPy only): visemes, blinks, gaze and mouth openness per frame.

The engine's face generator gives the jaw and 100 FLAME expressions; this stage adds what an
avatar or a robot head needs on top, computed causally from the audio and the motion so far
(``speechact.model.runtime.MotionEngine`` and ``generate_offline`` both run it, one frame at a
time, so offline = streaming holds bit for bit):

- **Visemes** (VRM's A, I, U, E, O in [0, 1]): a causal formant analysis of the audio. Each
  frame's last ``ANALYSIS_WINDOW_SAMPLES`` (32 ms, ending at the frame's last sample: it is
  complete when the frame's own audio is, long before the frame's MFCC, so it adds no
  latency) -> pre-emphasis, Hamming window, LPC of order ``LPC_ORDER`` (autocorrelation
  method), the poles of the LPC filter -> the first two formants F1, F2 -> a soft vowel
  classification against the five vowels' mean formants (``VOWEL_FORMANTS_HZ``) on the Bark
  scale -> smoothed posteriors, scaled by the frame's loudness (``mouth`` below, before the
  shape factor). Silence gives zeros.
- **Mouth openness** (``mouth_open`` in [0, 1]) for robot mouths: loudness against the
  speaker's own running level, so that speech uses most of the range whoever speaks:
  ``L = clip((level_dB - (ref_dB - MOUTH_RANGE_DB)) / MOUTH_RANGE_DB, 0, 1)`` where ``ref_dB``
  is a causal running estimate of the ``MOUTH_REF_QUANTILE`` quantile of the speaker's levels
  over speech frames (a stochastic-approximation quantile tracker, ``MOUTH_REF_STEP_DB`` per
  frame), times a speech gate (the voice-activity probability when the engine has one, and
  the level against a running noise floor), times a vowel-shape factor (open vowels open the
  mouth more than /i/ and /u/), with a fast attack and a slower release. Vowels -- the loud
  part of each syllable -- open it; consonants, pauses and silence close it.
  Why not the model's jaw: the bundled face generator's jaw correlates only weakly with the
  speech level (r = 0.32, 0.34 and -0.02 on the three test clips), and BEAT2 speakers open the
  jaw by only 0.02-0.05 rad, so a jaw-driven servo barely moves (issue #12 item 7).
- **Blinks** (``blink`` = (left, right) eyelid closure in [0, 1], 1 = closed): a renewal
  process with the literature's rates and durations (see ``BLINK_*``), deterministic: each
  blink's duration and the interval to the next are drawn from a generator seeded with
  (seed, the frame index where the blink starts), so the same audio gives the same blinks in
  any chunking. A blink that falls due while the head turns fast (> ``HEAD_FAST_RAD_S``) waits
  until it slows down, at most ``BLINK_MAX_POSTPONE_S``.
- **Gaze**: the SMPL-X eye joints' local rotations (``poses`` of L_Eye, R_Eye, replacing the
  model's near-zero values): fixations on the listener's face (where the head faces on
  average, a ~3 s running mean, at ``LISTENER_DISTANCE_M``, the eyes converging on it) held
  against faster head motion (the vestibulo-ocular reflex), small saccades between points of
  the face, gaze aversion that is more frequent while speaking than while listening, and a
  slow idle drift; bounded to the eye-in-head ranges ``EYE_YAW_MAX_RAD``,
  ``EYE_PITCH_UP_MAX_RAD``, ``EYE_PITCH_DOWN_MAX_RAD``.
  Saccade times and targets are seeded by (seed, frame index) like the blinks.

Cost (``benchmarks/face_live_bench.py``): about 0.045 ms of CPU per frame at the median for
blinks, gaze and mouth (plain float arithmetic: a frame's few 3x3 rotations cost more as NumPy
arrays than their arithmetic) and, in ``feed``, the LPC and the roots of a degree-16 polynomial
(one LAPACK eigenvalue call per voiced frame, batched over the frames of a feed), 1 % of one
core at 30 fps. Latency added: none (everything a frame uses is complete at the frame's end,
before its MFCC frame).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import replace

import numpy as np

from speechact.frame import VISEME_NAMES, MotionFrame
from speechact.model.body import layout
from speechact.model.features import SAMPLE_RATE_HZ

__all__ = [
    "VISEME_NAMES",
    "FaceLive",
    "face_arrays",
    "lpc_formants_hz",
]

FPS = layout.MOTION_FPS

# --- visemes: formant analysis ---------------------------------------------------------------
ANALYSIS_WINDOW_SAMPLES = 512  # 32 ms: two to four glottal periods, short enough for one vowel
PRE_EMPHASIS = 0.97
LPC_ORDER = 16  # 2 poles per kHz of the 8 kHz band plus a few for the glottal/radiation tilt
FORMANT_MIN_HZ = 180.0
FORMANT_MAX_BANDWIDTH_HZ = 500.0
F1_RANGE_HZ = (200.0, 1100.0)
F2_RANGE_HZ = (600.0, 3200.0)
# Mean F1, F2 (Hz) of American English vowels, men and women averaged: Hillenbrand, Getty,
# Clark & Wheeler (1995), JASA 97(5), 3099-3111, their table of vowel averages (rounded here):
# /ɑ/ hod (men 768/1333, women 936/1551), /i/ heed (342/2322, 437/2761), /u/ who'd (378/997,
# 459/1105), /ɛ/ head (580/1799, 731/2058), /o/ hoed (497/910, 555/1035).
VOWEL_FORMANTS_HZ = {
    "A": (850.0, 1440.0),
    "I": (390.0, 2540.0),
    "U": (420.0, 1050.0),
    "E": (655.0, 1930.0),
    "O": (525.0, 970.0),
}
VOWEL_SIGMA_BARK = 0.9  # spread of the soft classification (speaker differences are ~1 Bark)
VISEME_SMOOTHING = 0.5  # one-pole weight of the new posterior per frame (time constant ~45 ms)
# How far each vowel opens the mouth (VRM's presets: A wide open ... U rounded, narrow).
VOWEL_OPENNESS = {"A": 1.0, "I": 0.5, "U": 0.45, "E": 0.75, "O": 0.8}

# --- mouth openness: loudness against the speaker's running level ----------------------------
LEVEL_FLOOR_DB = -100.0
MOUTH_RANGE_DB = 20.0  # levels more than this below the reference close the mouth
MOUTH_REF_QUANTILE = 0.85  # the reference: this quantile of the speaker's speech-frame levels
MOUTH_REF_STEP_DB = 1.0  # quantile tracker step (dB per speech frame): adapts within ~1 s
MOUTH_REF_INIT_DB = -24.0  # before any speech: a typical close-microphone speech level
NOISE_FLOOR_RISE_DB_S = 1.0  # the noise floor follows quiet frames down at once, up slowly
NOISE_FLOOR_INIT_DB = -60.0
SPEECH_ABOVE_FLOOR_DB = (6.0, 16.0)  # level gate: 0 at floor + 6 dB, 1 at floor + 16 dB
VAD_GATE = (0.2, 0.6)  # speaking probability gate: 0 below 0.2, 1 above 0.6
MOUTH_SHAPE_MIN = 0.6  # the vowel-shape factor: MIN + (1 - MIN) * openness of the vowel mix
MOUTH_ATTACK = 0.8  # one-pole weights per frame: opening is fast, closing a little slower
MOUTH_RELEASE = 0.5

# --- blinks ----------------------------------------------------------------------------------
# Spontaneous blink rate: Bentivoglio et al. (1997), "Analysis of blink rate patterns in normal
# subjects", Mov Disord 12(6):1028-1034, 150 healthy adults: mean 17 /min at rest, 26 /min in
# conversation, 4.5 /min reading (individual rates vary widely around these means).
BLINK_RATE_REST_PER_MIN = 17.0
BLINK_RATE_SPEAKING_PER_MIN = 26.0
# Inter-blink intervals are right-skewed (a gamma of shape ~2-3 fits them); a refractory
# minimum keeps two blinks from merging.
BLINK_INTERVAL_GAMMA_SHAPE = 3.0
BLINK_MIN_INTERVAL_S = 0.6
# Duration of a blink: 100-400 ms (Schiffman, Sensation and Perception, 5th ed. 2001, as widely
# cited); the lid closes faster than it reopens (VanderWerf et al. 2003, J Neurophysiol
# 89:2784-2796): here one third of the blink closes, two thirds reopen.
BLINK_DURATION_S = (0.15, 0.30)
BLINK_CLOSE_FRACTION = 1.0 / 3.0
HEAD_FAST_RAD_S = 1.5  # head angular speed above which a due blink waits
BLINK_MAX_POSTPONE_S = 0.5
SPEAKING_SMOOTHING = 0.05  # one-pole weight per frame of the speaking state (~0.7 s)

# --- gaze -------------------------------------------------------------------------------------
LISTENER_DISTANCE_M = 1.2
LISTENER_SMOOTHING = 1.0 / (3.0 * FPS)  # one-pole weight per frame: a ~3 s running mean
INTERPUPILLARY_M = 0.063
# Eye-in-head bounds. The oculomotor range is about +-50 deg horizontally and less vertically
# (Guitton & Volle 1987, J Neurophysiol 58:427); with the head free, gaze shifts beyond ~20 deg
# recruit the head and the eyes rarely rest beyond ~25-30 deg (Stahl 1999, Exp Brain Res 126:41).
EYE_YAW_MAX_RAD = math.radians(30.0)
EYE_PITCH_UP_MAX_RAD = math.radians(20.0)  # looking up (negative x rotation)
EYE_PITCH_DOWN_MAX_RAD = math.radians(25.0)
# Fixations. In conversation the listener looks at the speaker ~75 % of the time, the speaker
# at the listener ~40 % (Argyle & Cook 1976, Gaze and Mutual Gaze; Kendon 1967): looking at the
# listener's face is a cluster of small saccades between eyes and mouth; aversion is larger.
P_LOOK_AT_LISTENER_SPEAKING = 0.45
P_LOOK_AT_LISTENER_LISTENING = 0.75
FACE_SACCADE_RAD = (math.radians(2.5), math.radians(2.0))  # yaw, pitch half-extents on the face
AVERSION_YAW_RAD = (math.radians(4.0), math.radians(10.0))
AVERSION_PITCH_RAD = (math.radians(-4.0), math.radians(9.0))  # mostly down and to the side
FIXATION_FACE_S = (0.5, 1.8)
FIXATION_AVERSION_S = (0.4, 1.2)
# Saccades follow the main sequence (~ 20 ms + 2-3 ms per degree, Bahill et al. 1975): under
# one 33 ms frame for the amplitudes here; a frame carries at most this much of the jump.
SACCADE_STEP_RAD_PER_FRAME = math.radians(12.0)
# Idle drift: a slow wander (sum of three sinusoids of seeded phases), fixational drift and
# tremor being far below what a 30 fps avatar can show.
DRIFT_AMPLITUDE_RAD = math.radians(0.6)
DRIFT_PERIODS_S = (3.1, 5.3, 8.9)

_TAG_BLINK = 1
_TAG_GAZE = 2
_TAG_DRIFT = 3
_HEAD_CHAIN = tuple(layout.JOINT_INDEX[n] for n in ("Pelvis", "Spine1", "Spine2", "Spine3", "Neck", "Head"))
_L_EYE = layout.JOINT_INDEX["L_Eye"]
_R_EYE = layout.JOINT_INDEX["R_Eye"]


def _bark(f_hz: np.ndarray | float) -> np.ndarray:
    """Traunmueller (1990) Bark scale."""
    f = np.asarray(f_hz, np.float64)
    return 26.81 * f / (1960.0 + f) - 0.53


_VOWEL_BARK = _bark(np.array([VOWEL_FORMANTS_HZ[v] for v in VISEME_NAMES]))  # (5, 2)
_VOWEL_OPEN = np.array([VOWEL_OPENNESS[v] for v in VISEME_NAMES])  # (5,)
_HAMMING = np.hamming(ANALYSIS_WINDOW_SAMPLES)


def _rng(seed: int, frame: int, tag: int) -> np.random.Generator:
    """A generator that depends only on (seed, frame index, what it is for)."""
    return np.random.Generator(np.random.PCG64([int(seed) & 0xFFFFFFFF, int(frame), int(tag)]))


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def frame_end_sample(n: int) -> int:
    """One past the last sample of motion frame n (``speechact.model.idle.frame_start_sample(n + 1)``)."""
    return ((int(n) + 1) * SAMPLE_RATE_HZ) // FPS


def lpc_formants_hz(window: np.ndarray) -> tuple[float, float] | None:
    """(F1, F2) in Hz of a 16 kHz window (pre-emphasis, Hamming, LPC poles), or None."""
    x = np.asarray(window, np.float64)
    x = np.append(x[0], x[1:] - PRE_EMPHASIS * x[:-1]) * _HAMMING[: x.shape[0]]
    p = LPC_ORDER
    r = np.correlate(x, x, "full")[x.shape[0] - 1 : x.shape[0] + p]  # (p + 1,) lags 0..p
    if not r[0] > 1e-10:
        return None
    r[0] *= 1.0 + 1e-4  # white-noise correction: keeps the Toeplitz system well conditioned
    toeplitz = r[np.abs(np.arange(p)[:, None] - np.arange(p)[None, :])]  # (p, p)
    try:
        a = np.linalg.solve(toeplitz, -r[1:])  # A(z) = 1 + a1 z^-1 + ... + ap z^-p
    except np.linalg.LinAlgError:
        return None
    roots = np.roots(np.concatenate([[1.0], a]))
    roots = roots[roots.imag > 0]
    f = np.angle(roots) * SAMPLE_RATE_HZ / (2.0 * np.pi)
    bw = -np.log(np.maximum(np.abs(roots), 1e-9)) * SAMPLE_RATE_HZ / np.pi
    keep = (f > FORMANT_MIN_HZ) & (bw < FORMANT_MAX_BANDWIDTH_HZ)
    f = np.sort(f[keep])
    f1 = f[(f >= F1_RANGE_HZ[0]) & (f <= F1_RANGE_HZ[1])]
    if f1.shape[0] == 0:
        return None
    f2 = f[(f > f1[0] + 150.0) & (f >= F2_RANGE_HZ[0]) & (f <= F2_RANGE_HZ[1])]
    if f2.shape[0] == 0:
        return None
    return float(f1[0]), float(f2[0])


_WINDOW_OFFSETS = np.arange(-ANALYSIS_WINDOW_SAMPLES, 0)  # a window ending just before index e
_TOEPLITZ_INDEX = np.abs(np.arange(LPC_ORDER)[:, None] - np.arange(LPC_ORDER)[None, :])  # (p, p)
_COMPANION_SUBDIAG = np.eye(LPC_ORDER, k=-1)  # (p, p): ones below the diagonal, as np.roots


def _lpc_formants_batch(windows: np.ndarray) -> list[tuple[float, float] | None]:
    """``lpc_formants_hz`` of each row of (k, n) float64 windows, with the same floats: the same
    elementwise operations, one ``np.dot`` per autocorrelation lag (the dot products that
    ``np.correlate`` takes), and the LAPACK solve and eigenvalue routines once per row inside
    one batched call. Rows that the per-window path treats specially (zero energy, a singular
    system, a root at 0) go through ``lpc_formants_hz`` itself."""
    k, n = windows.shape
    p = LPC_ORDER
    x = np.empty_like(windows)
    x[:, 0] = windows[:, 0]
    x[:, 1:] = windows[:, 1:] - PRE_EMPHASIS * windows[:, :-1]
    x *= _HAMMING[:n]
    r = np.empty((k, p + 1))
    for i in range(k):
        xi = x[i]
        r[i, 0] = np.dot(xi, xi)
        for lag in range(1, p + 1):
            r[i, lag] = np.dot(xi[lag:], xi[: n - lag])
    out: list[tuple[float, float] | None] = [None] * k
    rows = np.flatnonzero(r[:, 0] > 1e-10)  # the others: None, as lpc_formants_hz
    if rows.shape[0] == 0:
        return out
    r = r[rows]
    r[:, 0] *= 1.0 + 1e-4
    try:
        a = np.linalg.solve(r[:, _TOEPLITZ_INDEX], -r[:, 1:, None])[:, :, 0]
    except np.linalg.LinAlgError:  # a singular row: each row on its own (None for that one)
        return [lpc_formants_hz(w) for w in windows]
    if not np.all(a[:, -1] != 0.0) or not np.all(np.isfinite(a)):
        return [lpc_formants_hz(w) for w in windows]  # np.roots strips a root at 0: its path
    companion = np.broadcast_to(_COMPANION_SUBDIAG, (rows.shape[0], p, p)).copy()
    companion[:, 0, :] = -a / 1.0  # np.roots: A[0, :] = -p[1:] / p[0] with p[0] = 1
    roots = np.linalg.eigvals(companion).astype(np.complex128, copy=False)
    f = np.angle(roots) * SAMPLE_RATE_HZ / (2.0 * np.pi)
    bw = -np.log(np.maximum(np.abs(roots), 1e-9)) * SAMPLE_RATE_HZ / np.pi
    keep = (roots.imag > 0) & (f > FORMANT_MIN_HZ) & (bw < FORMANT_MAX_BANDWIDTH_HZ)
    for j, i in enumerate(rows.tolist()):
        fs = sorted(f[j][keep[j]].tolist())
        f1 = next((v for v in fs if F1_RANGE_HZ[0] <= v <= F1_RANGE_HZ[1]), None)
        if f1 is None:
            continue
        f2 = next((v for v in fs if v > f1 + 150.0 and F2_RANGE_HZ[0] <= v <= F2_RANGE_HZ[1]), None)
        if f2 is not None:
            out[i] = (f1, f2)
    return out


def vowel_posterior(f1_hz: float, f2_hz: float) -> np.ndarray:
    """(5,) soft classification of (F1, F2) among A, I, U, E, O (sums to 1)."""
    d2 = np.sum((_bark(np.array([f1_hz, f2_hz])) - _VOWEL_BARK) ** 2, axis=1)  # (5,)
    w = np.exp(-(d2 - d2.min()) / (2.0 * VOWEL_SIGMA_BARK**2))
    return w / w.sum()


def _rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rodrigues: (3,) axis-angle -> (3, 3)."""
    theta = math.sqrt(float(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))
    if theta < 1e-12:
        return np.eye(3)
    k = np.asarray(v, np.float64) / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * kx + (1.0 - math.cos(theta)) * (kx @ kx)


def _matrix_angle(r: np.ndarray) -> float:
    """Rotation angle (rad) of a rotation matrix."""
    c = (float(np.trace(r)) - 1.0) * 0.5
    return math.acos(min(1.0, max(-1.0, c)))


def eye_rotvec(yaw_rad: float, pitch_rad: float) -> np.ndarray:
    """Axis-angle of R = Ry(yaw) Rx(pitch): the eye's +z (gaze) turned left by yaw (+y axis,
    towards the body's left, +x) and down by pitch (+x axis)."""
    cy, sy, cp, sp = math.cos(yaw_rad), math.sin(yaw_rad), math.cos(pitch_rad), math.sin(pitch_rad)
    r = np.array([[cy, sy * sp, sy * cp], [0.0, cp, -sp], [-sy, cy * sp, cy * cp]])
    angle = _matrix_angle(r)
    if angle < 1e-12:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2.0 * math.sin(angle))
    return axis * angle


# Per-frame geometry on Python floats: a frame's few 3x3 rotations cost far less this way than
# as NumPy arrays of nine elements (the same formulas as _rotvec_to_matrix, _matrix_angle and
# eye_rotvec, equal to them to float64 rounding). A matrix is a tuple of its three rows.
_IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _rotvec_rows(x: float, y: float, z: float) -> tuple:
    """Rodrigues: axis-angle (x, y, z) -> the rotation matrix's rows."""
    theta = math.sqrt(x * x + y * y + z * z)
    if theta < 1e-12:
        return _IDENTITY
    kx, ky, kz = x / theta, y / theta, z / theta
    s, c = math.sin(theta), 1.0 - math.cos(theta)
    # I + s K + c K^2 with K the cross-product matrix of k and K^2 = k k^T - I
    return (
        (1.0 + c * (kx * kx - 1.0), -s * kz + c * kx * ky, s * ky + c * kx * kz),
        (s * kz + c * kx * ky, 1.0 + c * (ky * ky - 1.0), -s * kx + c * ky * kz),
        (-s * ky + c * kx * kz, s * kx + c * ky * kz, 1.0 + c * (kz * kz - 1.0)),
    )


def _matmul_rows(a: tuple, b: tuple) -> tuple:
    """a @ b for 3x3 row tuples."""
    b0, b1, b2 = b
    return tuple(
        (
            r0 * b0[0] + r1 * b1[0] + r2 * b2[0],
            r0 * b0[1] + r1 * b1[1] + r2 * b2[1],
            r0 * b0[2] + r1 * b1[2] + r2 * b2[2],
        )
        for r0, r1, r2 in a
    )


def _relative_angle(a: tuple, b: tuple) -> float:
    """Rotation angle (rad) of a^T b: trace(a^T b) = the sum of the elementwise products."""
    t = sum(x * y for ra, rb in zip(a, b, strict=True) for x, y in zip(ra, rb, strict=True))
    return math.acos(min(1.0, max(-1.0, (t - 1.0) * 0.5)))


def _eye_rotvec_floats(yaw_rad: float, pitch_rad: float) -> tuple[float, float, float]:
    """``eye_rotvec`` on floats."""
    cy, sy, cp, sp = math.cos(yaw_rad), math.sin(yaw_rad), math.cos(pitch_rad), math.sin(pitch_rad)
    # R = [[cy, sy sp, sy cp], [0, cp, -sp], [-sy, cy sp, cy cp]]
    angle = math.acos(min(1.0, max(-1.0, (cy + cp + cy * cp - 1.0) * 0.5)))
    if angle < 1e-12:
        return 0.0, 0.0, 0.0
    k = angle / (2.0 * math.sin(angle))
    return (cy * sp + sp) * k, (sy * cp + sy) * k, -sy * sp * k


_VOWEL_BARK_ROWS = tuple(tuple(float(v) for v in row) for row in _VOWEL_BARK)
_VOWEL_OPEN_LIST = tuple(float(v) for v in _VOWEL_OPEN)


def _bark_float(f: float) -> float:
    return 26.81 * f / (1960.0 + f) - 0.53


def _vowel_posterior_floats(f1_hz: float, f2_hz: float) -> list[float]:
    """``vowel_posterior`` on floats."""
    b1, b2 = _bark_float(f1_hz), _bark_float(f2_hz)
    d2 = [(b1 - v1) ** 2 + (b2 - v2) ** 2 for v1, v2 in _VOWEL_BARK_ROWS]
    lo, s2 = min(d2), 2.0 * VOWEL_SIGMA_BARK**2
    w = [math.exp(-(d - lo) / s2) for d in d2]
    total = sum(w)
    return [v / total for v in w]


class _AudioAnalysis:
    """Per completed frame: (level dB, formants or None) of the window ending at its last sample."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._buf = np.zeros(ANALYSIS_WINDOW_SAMPLES, np.float32)  # silence before the stream
        self._start = -ANALYSIS_WINDOW_SAMPLES  # stream sample index of self._buf[0]
        self._next = 0  # next frame to analyse
        self.pending: deque = deque()

    def feed(self, samples: np.ndarray) -> None:
        x = np.asarray(samples, np.float32).reshape(-1)
        self._buf = np.concatenate([self._buf, x])
        end_all = self._start + self._buf.shape[0]
        ends = []  # buffer index one past each newly complete frame's last sample
        while frame_end_sample(self._next) <= end_all:
            ends.append(frame_end_sample(self._next) - self._start)
            self._next += 1
        if ends:
            # every complete frame's window at once: (k, 512) float64, rows in frame order
            idx = np.asarray(ends)[:, None] + _WINDOW_OFFSETS
            windows = self._buf[idx].astype(np.float64)
            levels = []
            for w in windows:
                ms = float(np.dot(w, w)) / ANALYSIS_WINDOW_SAMPLES
                levels.append(max(10.0 * math.log10(ms), LEVEL_FLOOR_DB) if ms > 0 else LEVEL_FLOOR_DB)
            voiced = [i for i, level_db in enumerate(levels) if level_db > LEVEL_FLOOR_DB + 20.0]
            formants: list = [None] * len(levels)
            if voiced:
                for i, f in zip(voiced, _lpc_formants_batch(windows[voiced]), strict=True):
                    formants[i] = f
            self.pending.extend(zip(levels, formants, strict=True))
        keep_from = frame_end_sample(self._next - 1) - ANALYSIS_WINDOW_SAMPLES - self._start
        if keep_from > 0:
            self._buf = self._buf[keep_from:]
            self._start += keep_from

    def pop(self) -> tuple[float, tuple[float, float] | None]:
        """The next frame's analysis; a frame past the audio is silence."""
        if self.pending:
            return self.pending.popleft()
        self._next += 1
        return LEVEL_FLOOR_DB, None


class FaceLive:
    """The face stage (module docstring). ``feed(samples)`` with the engine's audio, in order;
    ``frame(poses, speech_prob)`` once per frame in order -> (visemes (5,), blink (2,),
    mouth_open, eye poses (6,)); ``apply(frames)`` does it for MotionFrames (returns new
    frames with the eye joints and the face fields set); ``reset(seed)`` starts a new stream.
    """

    def __init__(self, seed: int = 0) -> None:
        self._audio = _AudioAnalysis()
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Start a new stream: the audio analysis, the mouth's level reference and noise floor, blinks,
        gaze and drift reset; ``seed`` (when given) replaces the stream's seed, which fixes its blinks,
        saccades and drift."""
        if seed is not None:
            self.seed = int(seed)
        self._audio.reset()
        self._n = 0
        self._post = [1.0 / len(VISEME_NAMES)] * len(VISEME_NAMES)
        self._ref_db = MOUTH_REF_INIT_DB
        self._floor_db = NOISE_FLOOR_INIT_DB
        self._mouth = 0.0
        self._speaking = 0.0
        self._prev_head: tuple | None = None  # rows of the last frame's head rotation
        self._next_blink = self._first_interval_frames(_TAG_BLINK, BLINK_RATE_REST_PER_MIN)
        self._blink_start = -(10**9)
        self._blink_frames = 1.0
        self._fix_target = (0.0, 0.0)  # (yaw, pitch) offset from the listener (rad)
        self._next_saccade = 0
        self._eye = None  # (yaw, pitch) of the gaze direction in the head frame, last frame
        self._listener = None  # (3,) unit world direction of the listener
        drift = _rng(self.seed, 0, _TAG_DRIFT)
        self._drift_phase = drift.uniform(0.0, 2.0 * np.pi, (2, len(DRIFT_PERIODS_S))).tolist()

    def _first_interval_frames(self, tag: int, rate_per_min: float) -> int:
        """Frames to the first blink: a uniform fraction of one mean interval."""
        return int(_rng(self.seed, 0, tag + 16).uniform(0.2, 1.0) * 60.0 / rate_per_min * FPS)

    # -- audio ------------------------------------------------------------------------------------

    def feed(self, samples: np.ndarray) -> None:
        """The next 16 kHz mono samples of the stream (any block size)."""
        self._audio.feed(samples)

    # -- per frame ---------------------------------------------------------------------------------

    def frame(self, poses: np.ndarray, speech_prob: float | None):
        """The next frame: poses (165,) of the engine's output -> (visemes (5,) float32, blink (2,)
        float32, mouth_open float, eyes (6,) float32 = L_Eye, R_Eye axis-angle)."""
        n = self._n
        self._n += 1
        level_db, formants = self._audio.pop()
        gate = self._speech_gate(level_db, speech_prob)
        loud = min(max((level_db - (self._ref_db - MOUTH_RANGE_DB)) / MOUTH_RANGE_DB, 0.0), 1.0)
        if gate > 0.5:  # the speaker's reference level: a running quantile of speech frames
            above = 1.0 if level_db > self._ref_db else 0.0
            self._ref_db += MOUTH_REF_STEP_DB * (above - (1.0 - MOUTH_REF_QUANTILE))
        if formants is not None and gate > 0.0:
            post, g = _vowel_posterior_floats(*formants), VISEME_SMOOTHING * gate
            self._post = [old + g * (new - old) for old, new in zip(self._post, post, strict=True)]
        drive = gate * loud
        visemes = np.array([drive * v for v in self._post], np.float32)
        opening = sum(v * o for v, o in zip(self._post, _VOWEL_OPEN_LIST, strict=True))
        shape = MOUTH_SHAPE_MIN + (1.0 - MOUTH_SHAPE_MIN) * opening
        target = drive * shape
        k = MOUTH_ATTACK if target > self._mouth else MOUTH_RELEASE
        self._mouth = min(max(self._mouth + k * (target - self._mouth), 0.0), 1.0)
        speaking = 1.0 if (speech_prob if speech_prob is not None else gate) >= 0.5 else 0.0
        self._speaking += SPEAKING_SMOOTHING * (speaking - self._speaking)

        head = self._head_rotation(poses)
        head_speed = 0.0
        if self._prev_head is not None:
            head_speed = _relative_angle(self._prev_head, head) * FPS
        self._prev_head = head
        blink = self._blink(n, head_speed)
        eyes = self._gaze(n, head)
        return visemes, np.array([blink, blink], np.float32), float(self._mouth), eyes

    def apply(self, frames: list[MotionFrame]) -> list[MotionFrame]:
        """New frames with the face fields set and the eye joints replaced by the gaze."""
        out = []
        for f in frames:
            visemes, blink, mouth, eyes = self.frame(f.poses, f.speech_prob)
            poses = np.array(f.poses, np.float32)
            poses[3 * _L_EYE : 3 * _L_EYE + 6] = eyes
            out.append(
                replace(f, poses=poses, visemes=visemes, blink=blink, mouth_open=float(np.float32(mouth)))
            )
        return out

    def _speech_gate(self, level_db: float, speech_prob: float | None) -> float:
        if level_db < self._floor_db:
            self._floor_db = level_db
        else:
            self._floor_db += NOISE_FLOOR_RISE_DB_S / FPS
        lo, hi = SPEECH_ABOVE_FLOOR_DB
        g = min(max((level_db - self._floor_db - lo) / (hi - lo), 0.0), 1.0)
        if speech_prob is not None:
            a, b = VAD_GATE
            g *= min(max((float(speech_prob) - a) / (b - a), 0.0), 1.0)
        return g

    @staticmethod
    def _head_rotation(poses: np.ndarray) -> tuple:
        """The head's world rotation (rows) from the chain pelvis .. head of ``poses``."""
        p = np.asarray(poses).tolist()
        r = _IDENTITY
        for j in _HEAD_CHAIN:
            r = _matmul_rows(r, _rotvec_rows(p[3 * j], p[3 * j + 1], p[3 * j + 2]))
        return r

    def _blink(self, n: int, head_speed: float) -> float:
        if n >= self._next_blink:
            postponed_s = (n - self._next_blink) / FPS
            if head_speed <= HEAD_FAST_RAD_S or postponed_s >= BLINK_MAX_POSTPONE_S:
                rng = _rng(self.seed, n, _TAG_BLINK)
                duration_s = rng.uniform(*BLINK_DURATION_S)
                rate = BLINK_RATE_REST_PER_MIN + self._speaking * (
                    BLINK_RATE_SPEAKING_PER_MIN - BLINK_RATE_REST_PER_MIN
                )
                # gamma of the chosen shape, mean 60/rate s, shifted by the refractory minimum
                mean_s = 60.0 / rate
                shape = BLINK_INTERVAL_GAMMA_SHAPE
                gap_s = BLINK_MIN_INTERVAL_S + rng.gamma(shape, (mean_s - BLINK_MIN_INTERVAL_S) / shape)
                self._blink_start, self._blink_frames = n, duration_s * FPS
                self._next_blink = n + max(1, int(round(gap_s * FPS)))
        t = (n - self._blink_start + 0.5) / self._blink_frames  # 0..1 over the blink
        if not 0.0 <= t < 1.0:
            return 0.0
        c = BLINK_CLOSE_FRACTION
        return _smoothstep(t / c) if t < c else 1.0 - _smoothstep((t - c) / (1.0 - c))

    def _gaze(self, n: int, head: tuple) -> np.ndarray:
        if n >= self._next_saccade:
            rng = _rng(self.seed, n, _TAG_GAZE)
            p_look = P_LOOK_AT_LISTENER_LISTENING + self._speaking * (
                P_LOOK_AT_LISTENER_SPEAKING - P_LOOK_AT_LISTENER_LISTENING
            )
            if rng.random() < p_look:
                u = rng.uniform(-1.0, 1.0, 2)
                self._fix_target = (float(u[0]) * FACE_SACCADE_RAD[0], float(u[1]) * FACE_SACCADE_RAD[1])
                hold_s = rng.uniform(*FIXATION_FACE_S)
            else:
                yaw = rng.uniform(*AVERSION_YAW_RAD) * (1.0 if rng.random() < 0.5 else -1.0)
                self._fix_target = (float(yaw), float(rng.uniform(*AVERSION_PITCH_RAD)))
                hold_s = rng.uniform(*FIXATION_AVERSION_S)
            self._next_saccade = n + max(1, int(round(hold_s * FPS)))
        t_s = n / FPS
        angles = [2.0 * math.pi * t_s / period for period in DRIFT_PERIODS_S]
        drift_yaw, drift_pitch = (  # (yaw, pitch): a sum of three seeded-phase sinusoids
            DRIFT_AMPLITUDE_RAD
            * sum(math.sin(a + ph) for a, ph in zip(angles, phases, strict=True))
            / math.sqrt(len(DRIFT_PERIODS_S))
            for phases in self._drift_phase
        )
        # The listener is where the head faces on average (the speaker turns to them): a slow
        # running mean of the head's forward direction; fast head motion leaves it in place,
        # so the eyes counter-rotate (VOR) and stay on the listener.
        forward = (head[0][2], head[1][2], head[2][2])  # the head's +z (the face's direction)
        if self._listener is None:
            self._listener = forward
        lx, ly, lz = (v + LISTENER_SMOOTHING * (f - v) for v, f in zip(self._listener, forward, strict=True))
        size = max(math.sqrt(lx * lx + ly * ly + lz * lz), 1e-9)
        self._listener = (lx / size, ly / size, lz / size)
        # the listener direction in the head frame: head^T @ listener
        d0, d1, d2 = (sum(head[i][j] * self._listener[i] for i in range(3)) for j in range(3))
        yaw = math.atan2(d0, d2) + self._fix_target[0] + drift_yaw
        pitch = math.atan2(-d1, math.hypot(d0, d2)) + self._fix_target[1] + drift_pitch
        if self._eye is None:
            self._eye = (yaw, pitch)
        step_yaw, step_pitch = yaw - self._eye[0], pitch - self._eye[1]
        size = math.hypot(step_yaw, step_pitch)
        if size > SACCADE_STEP_RAD_PER_FRAME:
            step_yaw *= SACCADE_STEP_RAD_PER_FRAME / size
            step_pitch *= SACCADE_STEP_RAD_PER_FRAME / size
        self._eye = (self._eye[0] + step_yaw, self._eye[1] + step_pitch)
        yaw_c = min(max(self._eye[0], -EYE_YAW_MAX_RAD), EYE_YAW_MAX_RAD)
        pitch_c = min(max(self._eye[1], -EYE_PITCH_UP_MAX_RAD), EYE_PITCH_DOWN_MAX_RAD)
        verge = math.atan2(0.5 * INTERPUPILLARY_M, LISTENER_DISTANCE_M)  # each eye turns inwards
        left = _eye_rotvec_floats(max(yaw_c - verge, -EYE_YAW_MAX_RAD), pitch_c)  # the left eye is at +x
        right = _eye_rotvec_floats(min(yaw_c + verge, EYE_YAW_MAX_RAD), pitch_c)
        return np.array(left + right, np.float32)


def face_arrays(
    samples_16k: np.ndarray, poses: np.ndarray, speech_prob: np.ndarray | None, seed: int = 0
) -> dict[str, np.ndarray]:
    """The face stage over a whole clip (``generate_offline``): samples (N,), poses (T, 165),
    speech_prob (T,) or None -> dict(poses (T, 165) with the gaze in the eye joints, visemes
    (T, 5), blink (T, 2), mouth_open (T,)) float32; the same values as ``FaceLive.apply`` on
    the frames of a stream."""
    face = FaceLive(seed)
    face.feed(samples_16k)
    poses = np.array(poses, np.float32)
    t = poses.shape[0]
    visemes = np.zeros((t, len(VISEME_NAMES)), np.float32)
    blink = np.zeros((t, 2), np.float32)
    mouth = np.zeros(t, np.float32)
    for i in range(t):
        prob = None if speech_prob is None else float(speech_prob[i])
        visemes[i], blink[i], mouth[i], eyes = face.frame(poses[i], prob)
        poses[i, 3 * _L_EYE : 3 * _L_EYE + 6] = eyes
    return {"poses": poses, "visemes": visemes, "blink": blink, "mouth_open": mouth}
