"""Idle in non-speech and gestures that follow the voice: the engine's last stage (NumPy only).

The model's body motion goes through one causal, per-frame stage before it leaves the engine
(``speechact.model.runtime.MotionEngine`` and ``generate_offline`` share it, so offline =
streaming still holds):

    pose_out = idle(n) * exp(w(n) * log(idle(n)^-1 * pose_model(n)))    per joint (quaternions)
    w(n)     = activity(n) * expressiveness * loudness_gain(n)

- ``idle(n)``: :class:`IdleGenerator`, a deterministic function of the frame index and the seed
  only. It plays the real quiet segments of the idle library (BEAT2 speaker 2, see
  ``model/assets/idle/README.md``) in a seeded order with smooth crossfades, their deviation
  from each segment's mean pose scaled by ``IDLE_AMPLITUDE``: breathing, small weight shifts,
  gentle head motion. The jaw and the eyes are never touched (the face generator owns them; a
  silent mouth closes by itself).
- ``activity(n)`` in [0, 1]: :class:`ActivityEnvelope` of the voice-activity detector's
  speaking probability (``speechact.model.vad``): hysteresis between ``SPEECH_ON`` and
  ``SPEECH_OFF``, a fast attack (full gestures ``ATTACK_S`` after the first speech frame,
  within one 133 ms code window), then after speech a hold of ``HOLD_S`` and a release of
  ``RELEASE_S`` into the idle; a smoothstep makes the blend's velocity continuous.
- ``loudness_gain(n)``: :class:`LoudnessGain`, the frame's level (dBFS of its own samples,
  :class:`FrameLevelStream`, ready at the frame's end: no latency) against the speaker's running
  level (the mean over speech frames, an exponential average of ``LEVEL_TAU_S`` after warm-up):
  ``GAIN_AT_RUNNING_LEVEL * 10 ** (LOUDNESS_EXPONENT * (smoothed_dB - running_dB) / 20)``,
  the level smoothed (``GAIN_ATTACK_S``, ``GAIN_RELEASE_S``), bounded to [``GAIN_MIN``,
  ``GAIN_MAX``]. Louder or stressed speech gives larger (and, over the same time, faster)
  strokes, soft speech smaller ones.
- ``expressiveness``: the user's scale of gesture amplitude around the idle pose
  (``--expressiveness``): 0 = idle only, 0.5 = half-size gestures (robots with small
  workspaces), 1 = the default size, up to ``EXPRESSIVENESS_MAX``. It changes no timing: the
  envelope and the gain do not depend on it.

Root translation: the model predicts the root height only; the idle's height deviation
(breathing, knee bob) is added with weight ``max(0, 1 - w)``; x and z stay the model's.

Everything is elementwise per frame, with the recurrences (envelope, gain) stepped one frame at
a time, so any split of the frames into calls gives the same output bit for bit.
"""

from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.features import SAMPLE_RATE_HZ

FPS = layout.MOTION_FPS

# --- tunables (units in the names) -----------------------------------------------------------
# Speech decision with hysteresis on the VAD probability: speech starts at >= SPEECH_ON and
# lasts while >= SPEECH_OFF (Silero's own threshold and its "neg_threshold" = threshold - 0.15).
SPEECH_ON = 0.5
SPEECH_OFF = 0.35
ATTACK_S = 0.1  # idle -> full gestures after this much speech (3 frames < one 4-frame window)
HOLD_S = 0.2  # after speech, gestures hold this long (pauses between words stay gestural)
RELEASE_S = 0.6  # ... then fade into the idle over this long: settled HOLD_S + RELEASE_S = 0.8 s
# Idle: each library segment's deviation from its own mean pose is scaled by this. The takes'
# stillest stretches come from a lively monologue (0.4-0.8 m/s summed head + arm speed); a
# speaker between phrases is calmer. 1.0 plays the recorded motion as is.
IDLE_AMPLITUDE = 0.35  # -> ~0.25 m/s summed idle speed (0.16-0.43 m/s over 3 s)
# Posture: each segment's mean pose is moved this fraction of the way from the library's rest
# pose (the mean of the segment means) to where the speaker really stood; consecutive segments
# crossfade over CROSSFADE_S, so a change of segment is a slow, small weight shift.
POSTURE_SHIFT = 0.25
CROSSFADE_S = 0.8
# Loudness following. gain = GAIN_AT_RUNNING_LEVEL * (amplitude ratio to the running level) **
# LOUDNESS_EXPONENT, bounded. 0.85 at the running level: the bundled model gestures faster than
# the real takes (summed speed ~1.9-2.2 m/s in speech against 1.5-1.9), and the gain's peaks
# above 1 would add to that; with 0.85 the speech speed lands at ~1.8 m/s and the log-kinetic
# FID drops (MODEL_CARD.md). A model trained to real kinetic statistics may want 1.0.
LOUDNESS_EXPONENT = 0.5  # -12 dB -> x0.5, +6 dB -> x1.41 (before the bounds)
GAIN_AT_RUNNING_LEVEL = 0.85
GAIN_MIN = 0.4
GAIN_MAX = 1.3
GAIN_ATTACK_S = 0.3  # time constant of the gain's rise (stressed phrases, louder speech)
GAIN_RELEASE_S = 1.0  # ... and of its fall (faster changes pump the pose and add jerk)
LEVEL_TAU_S = 30.0  # the speaker's running level: mean of the speech frames, then this EMA
EXPRESSIVENESS_MAX = 2.0
DEFAULT_EXPRESSIVENESS = 1.0
# The bundled library (written by scripts/extract_idle.py).
DEFAULT_LIBRARY = Path(__file__).resolve().parent / "assets" / "idle" / "beat2_scott_quiet.npz"

# Joints whose rotation is blended: everything but the jaw (22) and the eyes (23, 24).
BLEND_JOINTS = np.array([j for j in range(layout.NUM_JOINTS) if j not in (22, 23, 24)])
_MAX_LIBRARY_FRAMES = 30 * 60 * 10  # 10 min: far more than any library needs


# ---------------------------------------------------------------------------------------------
# quaternions (scalar-last x, y, z, w), elementwise so that any batching gives the same bits


def aa_to_quat(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle (rad) -> (..., 4) unit quaternions."""
    aa = np.asarray(aa, np.float64)
    x, y, z = aa[..., 0], aa[..., 1], aa[..., 2]
    angle = np.sqrt(x * x + y * y + z * z)
    half = 0.5 * angle
    small = angle < 1e-6
    k = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.stack([x * k, y * k, z * k, np.cos(half)], axis=-1)


def quat_to_aa(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions -> (..., 3) axis-angle, angle in [0, pi]."""
    q = np.where(q[..., 3:4] < 0, -q, q)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    s = np.sqrt(x * x + y * y + z * z)
    small = s < 1e-9
    k = np.where(small, 2.0 / np.maximum(w, 1e-12), 2.0 * np.arctan2(s, w) / np.where(small, 1.0, s))
    return np.stack([x * k, y * k, z * k], axis=-1)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) quaternions."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """The conjugate of (..., 4) quaternions in (x, y, z, w) order (the inverse of a unit quaternion)."""
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def scale_around(base: np.ndarray, target: np.ndarray, w: np.ndarray) -> np.ndarray:
    """base * exp(w * log(base^-1 * target)) for (..., 4) quaternions and weights (...) or (..., 1):
    slerp for w in [0, 1], extrapolation along the same geodesic beyond."""
    w = np.asarray(w, np.float64)
    if w.ndim == base.ndim - 1:
        w = w[..., None]
    d = quat_to_aa(quat_mul(quat_conj(base), target))  # (..., 3) shortest rotation base -> target
    return quat_mul(base, aa_to_quat(w * d))


def smoothstep(x: np.ndarray | float) -> np.ndarray | float:
    """3 x^2 - 2 x^3 on [0, 1]: zero slope at both ends."""
    return x * x * (3.0 - 2.0 * x)


# ---------------------------------------------------------------------------------------------
# the idle library and its player


@dataclass(frozen=True)
class IdleLibrary:
    """Real quiet motion: ``segments`` of (T_k, 55, 4) joint quaternions and (T_k,) root height
    deviations (m), at 30 fps, plus each segment's mean pose (55, 4). ``provenance``: the dict
    the extraction script stored (source takes and frames)."""

    quats: tuple[np.ndarray, ...]
    mean_quats: tuple[np.ndarray, ...]
    trans_y_m: tuple[np.ndarray, ...]
    provenance: dict
    source: str

    @property
    def lengths(self) -> tuple[int, ...]:
        """Each segment's length in frames."""
        return tuple(q.shape[0] for q in self.quats)

    @classmethod
    def load(cls, path: str | Path | None = None) -> IdleLibrary:
        """Read an idle library .npz (``scripts/extract_idle.py``); ``InputError`` naming the
        file and key on anything unexpected. Never unpickles."""
        path = Path(DEFAULT_LIBRARY if path is None else path)
        if not path.is_file():
            raise InputError(f"{path}: idle library not found (written by scripts/extract_idle.py)")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise InputError(f"{path}: not a readable .npz idle library ({e})") from e
        for key in ("poses", "trans_y_m", "segment_starts", "fps"):
            if key not in arrays:
                raise InputError(
                    f"{path}: missing key {key!r} (expected poses, trans_y_m, segment_starts, fps)"
                )
        poses, ty, starts = arrays["poses"], arrays["trans_y_m"], arrays["segment_starts"]
        if int(arrays["fps"]) != FPS:
            raise InputError(f"{path}: key 'fps' is {int(arrays['fps'])}, expected {FPS}")
        if (
            poses.ndim != 2
            or poses.shape[1] != layout.POSE_DIM
            or not 0 < poses.shape[0] <= _MAX_LIBRARY_FRAMES
        ):
            raise InputError(
                f"{path}: key 'poses' must be (N, {layout.POSE_DIM}) with N >= 1, got {poses.shape}"
            )
        if not np.issubdtype(poses.dtype, np.floating) or not np.isfinite(poses).all():
            raise InputError(f"{path}: key 'poses' must hold finite floats")
        if ty.shape != (poses.shape[0],) or not np.isfinite(ty).all():
            raise InputError(
                f"{path}: key 'trans_y_m' must be ({poses.shape[0]},) finite floats, got {ty.shape}"
            )
        fade = int(round(CROSSFADE_S * FPS))
        s = np.asarray(starts)
        if (
            s.ndim != 1
            or s.shape[0] < 2
            or not np.issubdtype(s.dtype, np.integer)
            or s[0] != 0
            or s[-1] != poses.shape[0]
            or np.any(np.diff(s) < 2 * fade + 1)
        ):
            raise InputError(
                f"{path}: key 'segment_starts' must rise from 0 to {poses.shape[0]} with segments of at "
                f"least {2 * fade + 1} frames (twice the crossfade + 1), got {s.tolist()[:8]}"
            )
        try:
            provenance = json.loads(str(arrays.get("provenance", "{}")))
        except json.JSONDecodeError:
            provenance = {}
        q = aa_to_quat(poses.astype(np.float64).reshape(-1, layout.NUM_JOINTS, 3))  # (N, 55, 4)
        quats, means, heights = [], [], []
        for a, b in zip(s[:-1], s[1:]):
            seg = q[a:b].copy()
            seg[1:] *= np.where((seg[1:] * seg[:-1]).sum(-1, keepdims=True) < 0, -1.0, 1.0)
            m = _mean_quat(seg)
            quats.append(seg)
            means.append(m)
            heights.append(ty[a:b].astype(np.float64))
        return cls(tuple(quats), tuple(means), tuple(heights), provenance, str(path))


def _mean_quat(q: np.ndarray) -> np.ndarray:
    """(T, J, 4) -> (J, 4): the normalised sign-aligned mean (fine for the small spreads here)."""
    ref = q[0]
    aligned = np.where((q * ref).sum(-1, keepdims=True) < 0, -q, q)
    m = aligned.mean(0)
    return m / np.linalg.norm(m, axis=-1, keepdims=True)


class IdleGenerator:
    """The idle pose at any frame: a function of (frame index, seed) only.

    Cycle c plays every library segment once in the order of a permutation seeded by (seed, c);
    consecutive segments overlap by ``CROSSFADE_S`` (a smoothstep slerp), so every cycle lasts
    the same ``cycle_frames`` = sum(lengths) - segments x crossfade frames, and frame n lies in
    cycle n // cycle_frames. Segment k plays as M'_k * exp(amplitude * log(M_k^-1 * q_k(t))): its
    own motion around its mean M_k, scaled by ``amplitude``, carried on the shifted mean
    M'_k = rest * exp(posture * log(rest^-1 * M_k)), ``rest`` the mean of the segment means.
    """

    def __init__(
        self,
        library: IdleLibrary,
        seed: int = 0,
        amplitude: float | None = None,
        posture: float | None = None,
    ) -> None:
        amplitude = IDLE_AMPLITUDE if amplitude is None else amplitude
        posture = POSTURE_SHIFT if posture is None else posture
        for name, value in (("amplitude", amplitude), ("posture", posture)):
            if not (math.isfinite(value) and 0.0 <= value <= 2.0):
                raise InputError(f"idle {name} must be in [0, 2], got {value!r}")
        self.library = library
        self.seed = int(seed)
        self.fade = int(round(CROSSFADE_S * FPS))
        lengths = np.array(library.lengths, np.int64)
        self._advance = lengths - self.fade  # frames from a segment's start to the next one's
        self.cycle_frames = int(self._advance.sum())
        rest = _mean_quat(np.stack(library.mean_quats))  # (55, 4)
        self._played = []  # each segment as played, once: (T_k, 55, 4)
        for q, m in zip(library.quats, library.mean_quats):
            shifted = scale_around(rest, m, np.full(m.shape[:-1], posture))  # (55, 4)
            local = quat_to_aa(quat_mul(quat_conj(np.broadcast_to(m, q.shape)), q))  # (T_k, 55, 3)
            self._played.append(quat_mul(np.broadcast_to(shifted, q.shape), aa_to_quat(amplitude * local)))
        self._cycles: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _order(self, cycle: int) -> np.ndarray:
        """The segment order of a cycle (cycle -1 exists: the stream starts by fading out of it)."""
        k = len(self._played)
        seq = np.random.SeedSequence([self.seed & 0xFFFFFFFF, (cycle + 1) & 0xFFFFFFFF])
        order = np.random.Generator(np.random.PCG64(seq)).permutation(k)
        if k > 2 and cycle >= 0:  # never the same segment twice in a row across cycles
            # (the swap touches slots 0 and 1 only, so a cycle's last segment is its permutation's)
            prev_seq = np.random.SeedSequence([self.seed & 0xFFFFFFFF, cycle & 0xFFFFFFFF])
            prev_last = np.random.Generator(np.random.PCG64(prev_seq)).permutation(k)[-1]
            if order[0] == prev_last:
                order[[0, 1]] = order[[1, 0]]
        return order

    def _cycle(self, cycle: int) -> tuple[np.ndarray, np.ndarray]:
        """All frames of one cycle, computed whole (so any call pattern gives the same bits):
        (cycle_frames, 55, 4) quaternions and (cycle_frames,) heights."""
        hit = self._cycles.get(cycle)
        if hit is not None:
            return hit
        order = self._order(cycle)
        prev = int(self._order(cycle - 1)[-1]) if cycle >= 0 else int(order[-1])
        f = self.fade
        q = np.empty((self.cycle_frames, layout.NUM_JOINTS, 4))
        h = np.empty(self.cycle_frames)
        at = 0
        u = smoothstep((np.arange(f) + 0.5) / f)  # (f,) crossfade weights
        for seg in order.tolist():
            n = self.library.lengths[seg] - f  # this slot's frames
            q[at : at + n] = self._played[seg][:n]
            h[at : at + n] = self.library.trans_y_m[seg][:n]
            # the first f frames fade in from the previous segment's last f frames
            pq, ph = self._played[prev][-f:], self.library.trans_y_m[prev][-f:]
            q[at : at + f] = scale_around(
                pq, self._played[seg][:f], np.repeat(u[:, None], layout.NUM_JOINTS, 1)
            )
            h[at : at + f] = ph + u * (self.library.trans_y_m[seg][:f] - ph)
            at += n
            prev = seg
        if len(self._cycles) >= 3:
            self._cycles.pop(next(iter(self._cycles)))
        self._cycles[cycle] = (q, h)
        return q, h

    def pose(self, start: int, count: int) -> tuple[np.ndarray, np.ndarray]:
        """Frames start .. start + count - 1: (count, 55, 4) quaternions, (count,) height (m)."""
        q = np.empty((count, layout.NUM_JOINTS, 4))
        h = np.empty(count)
        j = 0
        while j < count:
            cycle, o = divmod(start + j, self.cycle_frames)
            cq, ch = self._cycle(cycle)
            take = min(count - j, self.cycle_frames - o)
            q[j : j + take] = cq[o : o + take]
            h[j : j + take] = ch[o : o + take]
            j += take
        return q, h


# ---------------------------------------------------------------------------------------------
# per-frame recurrences


def _one_pole(tau_s: float) -> float:
    """Per-frame coefficient of a one-pole smoother with time constant tau_s."""
    return 1.0 - math.exp(-1.0 / (FPS * tau_s))


class ActivityEnvelope:
    """Speaking probability per frame -> activity in [0, 1] (see the module docstring)."""

    def __init__(self) -> None:
        self.attack_step = 1.0 / max(1, round(ATTACK_S * FPS))
        self.release_step = 1.0 / max(1, round(RELEASE_S * FPS))
        self.hold_frames = int(round(HOLD_S * FPS))
        self.reset()

    def reset(self) -> None:
        """Back to silence: not speaking, activity 0, no hold."""
        self.speaking = False
        self.level = 0.0  # before the smoothstep
        self.hold = 0

    def step(self, prob: float) -> float:
        """One frame: the speaking decision from ``prob`` (on at ``SPEECH_ON``, off below ``SPEECH_OFF``),
        the level rising over ``ATTACK_S`` while speaking, held ``HOLD_S`` after, then falling over
        ``RELEASE_S``; returns the smoothstepped activity in [0, 1]."""
        if prob >= SPEECH_ON:
            self.speaking = True
        elif prob < SPEECH_OFF:
            self.speaking = False
        if self.speaking:
            self.level = min(1.0, self.level + self.attack_step)
            self.hold = self.hold_frames
        elif self.hold > 0:
            self.hold -= 1
        else:
            self.level = max(0.0, self.level - self.release_step)
        return float(smoothstep(self.level))


class LoudnessGain:
    """Frame loudness (dB) and the speaking decision -> gesture gain (see the module docstring)."""

    def __init__(self) -> None:
        self.k_attack = _one_pole(GAIN_ATTACK_S)
        self.k_release = _one_pole(GAIN_RELEASE_S)
        self.min_alpha = 1.0 / (FPS * LEVEL_TAU_S)
        self.reset()

    def reset(self) -> None:
        """Forget the speaker's running level (the gain is 1 until speech is heard again)."""
        self.running_db: float | None = None  # the speaker's level (mean over speech frames)
        self.count = 0
        self.smooth_db: float | None = None

    def step(self, level_db: float, speaking: bool) -> float:
        """One frame of loudness ``level_db`` (dBFS) and the speaking decision -> the gesture gain, in
        [``GAIN_MIN``, ``GAIN_MAX``]: louder than the speaker's running level gives more, quieter less;
        1 before the first speech frame."""
        if speaking:
            if self.running_db is None:
                self.running_db = self.smooth_db = float(level_db)
            target = float(level_db)
        elif self.running_db is None:
            return 1.0
        else:
            target = self.running_db  # out of speech the gain relaxes back to 1
        k = self.k_attack if target > self.smooth_db else self.k_release
        self.smooth_db += k * (target - self.smooth_db)
        if speaking:  # the running level averages the same smoothed level: mean gain ~ 1
            self.count += 1
            self.running_db += max(1.0 / self.count, self.min_alpha) * (self.smooth_db - self.running_db)
        gain = GAIN_AT_RUNNING_LEVEL * 10.0 ** (LOUDNESS_EXPONENT * (self.smooth_db - self.running_db) / 20.0)
        return float(min(GAIN_MAX, max(GAIN_MIN, gain)))


LEVEL_FLOOR_DB = -100.0  # the level of digital silence (dBFS); keeps log10 finite


def frame_start_sample(n: int) -> int:
    """First sample of motion frame n (frame n: samples [floor(16000 n / 30), floor(16000 (n + 1) / 30)))."""
    return (int(n) * SAMPLE_RATE_HZ) // FPS


def frame_levels_db(samples: np.ndarray, first_frame: int = 0) -> np.ndarray:
    """Level (dBFS: 10 log10 of the mean square, full scale 1.0) of every whole motion frame in
    ``samples``, which start at frame ``first_frame``'s first sample: (k,) float64."""
    x = np.asarray(samples, np.float64)
    stop = first_frame
    while frame_start_sample(stop + 1) - frame_start_sample(first_frame) <= x.shape[0]:
        stop += 1
    if stop == first_frame:
        return np.zeros(0)
    base = frame_start_sample(first_frame)
    bounds = np.array([frame_start_sample(n) - base for n in range(first_frame, stop + 1)])
    sq = x[: bounds[-1]] * x[: bounds[-1]]
    mean_sq = np.add.reduceat(sq, bounds[:-1]) / np.diff(bounds)
    return np.maximum(10.0 * np.log10(np.maximum(mean_sq, 1e-30)), LEVEL_FLOOR_DB)


class FrameLevelStream:
    """:func:`frame_levels_db` incrementally: ``feed(samples)`` returns the levels of the frames
    completed by them (any chunking gives the same values: each frame is computed once, from
    its own samples, when its last sample arrives). A frame is complete at its own end, long
    before its MFCC frame (which needs n_fft / 2 samples past its centre)."""

    def __init__(self) -> None:
        self._buf = np.zeros(0, np.float32)
        self._next = 0  # next frame to emit

    def reset(self) -> None:
        """Start a new stream at frame 0 with no buffered samples."""
        self._buf = np.zeros(0, np.float32)
        self._next = 0

    def feed(self, samples: np.ndarray) -> np.ndarray:
        """The next samples (float32 at 16 kHz, in order, any length) -> (k,) dBFS levels of the k frames
        they complete (possibly none)."""
        buf = np.concatenate([self._buf, np.asarray(samples, np.float32)])
        levels = frame_levels_db(buf, self._next)
        used = frame_start_sample(self._next + levels.shape[0]) - frame_start_sample(self._next)
        self._buf = buf[used:]
        self._next += levels.shape[0]
        return levels


def check_expressiveness(value: float, where: str = "--expressiveness") -> float:
    """A valid expressiveness (finite, 0 .. EXPRESSIVENESS_MAX) or ``InputError``."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InputError(f"{where} must be a number in [0, {EXPRESSIVENESS_MAX}], got {value!r}")
    if not 0.0 <= value <= EXPRESSIVENESS_MAX:
        raise InputError(
            f"{where} must be in [0, {EXPRESSIVENESS_MAX}] (0 = idle only, 0.5 = half-size gestures, "
            f"1 = the model's), got {value}"
        )
    return float(value)


# ---------------------------------------------------------------------------------------------
# the stage


class MotionShaper:
    """Model motion + speaking probability + loudness -> shaped motion (the module docstring).

    ``process(poses, trans, speech_prob, level_db)`` takes the next k frames in order (any k) and
    returns (poses (k, 165) float32, trans (k, 3) float32, weight (k,) the blend weight w);
    ``reset(seed)`` starts a new stream. ``library=None`` loads the bundled one.
    """

    def __init__(
        self,
        library: IdleLibrary | None = None,
        *,
        expressiveness: float = DEFAULT_EXPRESSIVENESS,
        seed: int = 0,
    ) -> None:
        self.library = IdleLibrary.load() if library is None else library
        self.expressiveness = check_expressiveness(expressiveness, "expressiveness")
        self.envelope = ActivityEnvelope()
        self.gain = LoudnessGain()
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Start a new stream at frame 0: a new idle generator (with ``seed`` when given, else the current
        one) and the envelope and gain reset."""
        if seed is not None:
            self.seed = int(seed)
        self.idle = IdleGenerator(self.library, self.seed)
        self.envelope.reset()
        self.gain.reset()
        self.frame = 0

    def weights(self, speech_prob: np.ndarray, level_db: np.ndarray) -> np.ndarray:
        """Advance the envelope and the gain over k frames: (k,) blend weights."""
        w = np.empty(len(speech_prob))
        for j, (p, lv) in enumerate(zip(speech_prob.tolist(), level_db.tolist())):
            a = self.envelope.step(p)
            g = self.gain.step(lv, self.envelope.speaking)
            w[j] = a * g * self.expressiveness
        return w

    def process(
        self, poses: np.ndarray, trans: np.ndarray, speech_prob: np.ndarray, level_db: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The next k frames, in order: ``poses`` (k, 165) axis-angle, ``trans`` (k, 3) m, ``speech_prob``
        (k,) and ``level_db`` (k,) dBFS -> (poses (k, 165) float32, trans (k, 3) float32, weight (k,)):
        the blended joints (``BLEND_JOINTS``) go from the idle motion toward (or beyond) the model's by
        the weight, and the idle's root height is added to trans y scaled by max(0, 1 - weight)."""
        k = poses.shape[0]
        w = self.weights(np.asarray(speech_prob, np.float64), np.asarray(level_db, np.float64))
        idle_q, idle_h = self.idle.pose(self.frame, k)  # (k, 55, 4), (k,)
        self.frame += k
        model_q = aa_to_quat(np.asarray(poses, np.float64).reshape(k, layout.NUM_JOINTS, 3))
        out_q = scale_around(
            idle_q[:, BLEND_JOINTS], model_q[:, BLEND_JOINTS], np.repeat(w[:, None], len(BLEND_JOINTS), 1)
        )
        out = np.array(poses, np.float32).reshape(k, layout.NUM_JOINTS, 3)
        out[:, BLEND_JOINTS] = quat_to_aa(out_q)
        t = np.array(trans, np.float32)
        t[:, 1] += (np.maximum(0.0, 1.0 - w) * idle_h).astype(np.float32)
        return out.reshape(k, layout.POSE_DIM), t, w
