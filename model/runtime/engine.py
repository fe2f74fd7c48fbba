"""``MotionEngine``: live audio -> MotionFrames, one code window at a time, constant cost per window.

``push(samples) -> list[MotionFrame]``, ``flush()``, ``reset(seed)``. Incremental MFCC
(``speechact.model.features``), then per window of ``w_m`` MFCC frames (133 ms): translator step
(retention state in/out) -> logits -> code (argmax, or seeded sampling in NumPy) -> causal
decoder step (cache in/out) -> ``w_m`` frames of hybrid points -> G_P -> poses + trans; face
step (cache in/out) on the same MFCC frames -> jaw (written to ``poses[66:69]``) + 100
expressions. Beside the MFCC, on the same samples: the voice-activity detector
(``speechact.model.vad``: a speaking probability per frame, ``MotionFrame.speech_prob``) and
each frame's level (dBFS); both are ready before the frame's MFCC, so they add no latency (with
the causal MFCC the detector reads its windows up to 32 ms earlier: ``vad`` "Framing").
Between code windows ``push`` only keeps the samples: these analyses run once per window, on
all its samples at once, so a live stream of 20 ms blocks pays one cold-cache pass per 133 ms
instead of one per block (the same values: every analysis is chunking-invariant).
Last, the idle stage (``speechact.model.idle``): in non-speech the body settles into an idle
played from real quiet motion; in speech the gestures are the model's, sized by the voice's
loudness and by ``expressiveness``. Then the face stage (``speechact.model.face_live``):
visemes, blinks, gaze, mouth openness.

Ends of a stream: ``flush()`` completes the last, partial window as if the audio were followed
by silence (zeros: the same convention as the features' own flush) and returns only the frames
covered by the audio, floor(samples * 30 / 16000) in all, as ``generate_offline`` does.
"""

from __future__ import annotations

import time
from array import array
from collections.abc import Callable

import numpy as np

from speechact.errors import InputError
from speechact.frame import MotionFrame
from speechact.model.body import layout
from speechact.model.face_live import FaceLive
from speechact.model.features import (
    SAMPLE_RATE_HZ,
    MfccStream,
    frame_last_sample,
    lookahead_samples,
    num_frames,
)
from speechact.model.idle import LEVEL_FLOOR_DB, FrameLevelStream, check_expressiveness
from speechact.model.runtime.decoding import CodeHold, _check_decoding, rotary_cos_sin, sample_code
from speechact.model.runtime.metadata import resolve_speaker
from speechact.model.runtime.runner import Runner, _zeros_state
from speechact.model.runtime.stages import _open_shaper, _open_vad, padding_samples


class TimeSeries:
    """Append-only float64 series (compact for day-long streams)."""

    def __init__(self) -> None:
        self.values = array("d")

    def add(self, v: float) -> None:
        """Append one value (seconds, for the engine's compute times)."""
        self.values.append(v)

    def percentiles_ms(self) -> dict:
        """p50, p99 and max of the values in milliseconds (None each while empty)."""
        if not self.values:
            return {"p50": None, "p99": None, "max": None}
        a = np.frombuffer(self.values, np.float64) * 1e3
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


# Per-stage compute: features (MFCC), vad, the model's four graphs, shaping (the idle stage and
# the frame levels it reads) and face_live (visemes, blinks, gaze).
STAGES = ("features", "vad", "translator", "decoder", "gp", "face", "shaping", "face_live")
# MotionEngine(analysis=...): when the audio analyses run (its docstring).
ANALYSIS_MODES = ("window", "early")


class MotionEngine:
    """Live audio -> MotionFrames, one code window at a time, constant cost per window.

    runner: an ``OnnxRunner`` / ``TorchRunner`` (anything with the ``Runner`` interface).
    speaker: a speaker name of the model (or its dataset id); None = the first speaker.
    temperature: 0 = argmax decoding; > 0 samples from softmax(logits / temperature), over the
    ``top_k`` largest logits when given; ``seed`` seeds the sampler (PCG64).
    clock: the monotonic clock used for ``origin_s`` when ``push`` gets no ``arrival_s``.
    analysis: when the audio analyses (MFCC, VAD, levels, the face's audio) run. "window" (the
    default): once per code window, at the push that completes it (the least CPU: one warm pass
    per 133 ms, but that push runs the window's analyses before the model);
    "early": also at the push before that one, so that the push completing the window analyses
    only its own block before the model runs (its frames leave sooner, for one more pass per
    window). The frames are the same either way. README, "Performance", has the numbers.
    timer: the clock of the per-stage compute times (``stage_s``, ``window_s``, ``stats()``);
    ``time.perf_counter`` (wall) by default, ``time.thread_time`` to leave out the time other
    processes take from this thread on a busy machine (benchmarks/engine_bench.py).

    vad: True = Silero VAD (``speechact.model.vad``) on the same samples, or a ``VadBackend``;
    each frame then carries ``speech_prob``. False: no detector (``speech_prob`` None, no idle).
    idle: True = the bundled idle library (``speechact.model.idle``), an ``IdleLibrary`` or a
    library path: in non-speech the body settles into the idle, and gesture size follows the
    voice's loudness; False = the model's raw motion. expressiveness: gesture amplitude around
    the idle pose, 0 (idle only) .. 2 (default 1; 0.5 = half-size gestures), timing unchanged.

    ``push(samples, arrival_s=None)``: 16 kHz mono samples (any block size); returns the frames
    that became complete, each with ``origin_s`` = the arrival time of the block that completed
    its window (the last audio it depends on). ``flush()`` ends the stream (see the module
    docstring); ``reset(seed=None)`` starts a new one (new seed, or the constructor's).
    ``stats()``: windows, frames, speech frames, compute time per stage.
    """

    def __init__(
        self,
        runner: Runner,
        speaker: str | int | None = None,
        temperature: float = 0.0,
        top_k: int | None = None,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
        *,
        timer: Callable[[], float] = time.perf_counter,
        vad=True,
        idle=True,
        expressiveness: float = 1.0,
        analysis: str = "window",
        hold: CodeHold | None = None,
    ) -> None:
        if analysis not in ANALYSIS_MODES:
            raise InputError(f"analysis must be one of {ANALYSIS_MODES}, got {analysis!r}")
        self.analysis = analysis
        self.runner = runner
        self.meta = meta = runner.meta
        self.speaker = resolve_speaker(meta, speaker)
        self.speaker_name = meta.speakers[self.speaker][1]
        self.temperature, self.top_k = _check_decoding(meta, temperature, top_k)
        self.hold = meta.hold if hold is None else hold
        self.seed = int(seed)
        self._clock = clock
        self._timer = timer
        self._mfcc = MfccStream(meta.features)
        w_m, f = meta.w_m, meta.features.num_features  # num_features: + the onset channel (T1a)
        self._window = np.zeros((w_m, f), np.float32)  # MFCC frames of the window being filled
        self._poses = np.zeros((w_m, layout.POSE_DIM), np.float32)
        self._vad = None
        if vad is not False:
            self._vad = _open_vad(None if vad is True else vad, meta.features)
        elif idle is not False:
            raise InputError("the idle needs the voice-activity detector: pass vad=True or idle=False")
        self.expressiveness = check_expressiveness(expressiveness, "expressiveness (--expressiveness)")
        self._shaper = _open_shaper(idle, expressiveness, self.seed)
        self._level_stream = FrameLevelStream()  # per-frame dBFS for the loudness gain
        # Samples not yet analysed (less than a window's worth plus a block): the features, the
        # VAD, the levels and the face's audio analysis run once per code window, not per block
        self._pending = np.zeros(4 * round(meta.window_s * SAMPLE_RATE_HZ) + 4096, np.float32)
        self.stage_s = {name: TimeSeries() for name in STAGES}
        self.window_s = TimeSeries()  # model compute per window (all stages but features)
        self.reset(self.seed)

    @property
    def lookahead_samples(self) -> int:
        """Audio after a frame's centre that its features need (latency budget: + window + block)."""
        return lookahead_samples(self.meta.features)

    def reset(self, seed: int | None = None) -> None:
        """Forget the stream: zero state and caches, MFCC from sample 0, sampler reseeded."""
        if seed is not None:
            self.seed = int(seed)
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self._state, self._dec_cache, self._face_cache = _zeros_state(self.meta)
        self._mfcc.reset()
        self._received = 0  # samples pushed
        self._pending_len = 0  # of them, not yet analysed (at the end of the stream so far)
        self._shaping_feed_s = self._face_feed_s = 0.0  # audio analysis time, per-window stages
        self._filled = 0  # MFCC frames in self._window
        self._window_due = self._next_window_due()
        self._windows = 0  # windows decoded
        self._ahead: list[np.ndarray] = []  # lookahead: feature windows not yet decoded (T1a)
        # sampling starts from a seeded random code (as the authors sample), argmax from BOS
        self._prev = self.meta.bos if self.temperature == 0 else int(self._rng.integers(self.meta.num_codes))
        self._run = 0  # windows in a row that chose self._prev (0: no code yet)
        self._frames_out = 0
        self._finished = False
        self.codes = array("q")  # the decoded code of every window (compact for day-long streams)
        self._probs = array("f")  # speaking probabilities of frames not yet emitted
        self._levels = array("d")  # frame levels (dBFS) of frames not yet emitted
        self._level_stream.reset()
        self._speech_frames = 0
        if self._vad is not None:
            self._vad.reset()
        if self._shaper is not None:
            self._shaper.reset(self.seed)
        self._face_live = FaceLive(self.seed)

    @property
    def frames_emitted(self) -> int:
        """Frames returned so far in this stream (since the last ``reset``)."""
        return self._frames_out

    def push(self, samples: np.ndarray, arrival_s: float | None = None) -> list[MotionFrame]:
        """Feed 16 kHz mono float32 samples; return the frames completed by them (maybe none).

        The samples are kept (copied); the analyses (MFCC, VAD, levels, the face's audio) run
        when they complete a code window, on all the samples kept so far at once: the same
        samples in the same order as block by block, so the same values (each analysis is
        chunking-invariant), in one pass with warm caches instead of one cold pass per block.
        Between windows a push is a copy and a comparison. A NaN/inf sample is reported
        (``InputError`` naming the stream sample) by the push that completes its window.
        """
        if self._finished:
            raise RuntimeError("MotionEngine.push after flush(): call reset() to start a new stream")
        origin = self._clock() if arrival_s is None else float(arrival_s)
        x = samples if isinstance(samples, np.ndarray) else np.asarray(samples, np.float32)
        if x.ndim != 1:
            raise ValueError(f"MfccStream.push expects 1-D mono samples, got shape {x.shape}")
        k = x.shape[0]
        n = self._pending_len + k
        if n > self._pending.shape[0]:
            grown = np.zeros(max(2 * self._pending.shape[0], n), np.float32)
            grown[: self._pending_len] = self._pending[: self._pending_len]
            self._pending = grown
        self._pending[self._pending_len : n] = x  # a float32 copy: the caller may reuse its buffer
        self._pending_len = n
        self._received += k
        # The VAD's frames are never fewer than the MFCC's (its lag), so the window is complete
        # when its last MFCC frame is: until then nothing else is computed.
        if self._received < self._window_due:
            if self.analysis == "early" and self._received + k >= self._window_due:
                # the next block of this size completes the window: analyse what is here now,
                # so that that push has only its own samples to analyse before the model
                self._consume(self._analyse_pending(), origin, limit=None)  # fills, never steps
            return []
        out = self._consume(self._analyse_pending(), origin, limit=None)
        self._window_due = self._next_window_due()
        return out

    def _next_window_due(self) -> int:
        """Samples in all after which the window being filled has its last MFCC frame
        (``features.frames_complete`` reaches it: frame n is complete at c_n + lookahead)."""
        last = self._mfcc.frames_emitted + self.meta.w_m - self._filled - 1
        return frame_last_sample(last, self.meta.features) + 1

    def _analyse_pending(self, end: bool = False) -> np.ndarray:
        """Run the audio analyses on the kept samples; the MFCC frames that became complete.
        end: the stream ends here (the VAD's flush)."""
        times = self.stage_s
        x = self._pending[: self._pending_len]
        self._pending_len = 0
        t0 = self._timer()
        feats = self._mfcc.push(x)  # (k, F)
        t1 = self._timer()
        times["features"].add(t1 - t0)
        if self._vad is not None:
            self._probs.extend(self._vad.feed(x))  # never fewer frames than the MFCC (the lag)
            if end:
                self._probs.extend(self._vad.flush())  # frames up to num_frames(samples)
            t2 = self._timer()
            times["vad"].add(t2 - t1)
            t1 = t2
        if self._shaper is not None:
            self._levels.extend(self._level_stream.feed(x))  # complete at each frame's end
            t2 = self._timer()
            self._shaping_feed_s += t2 - t1
            t1 = t2
        self._face_live.feed(x)
        self._face_feed_s += self._timer() - t1
        return feats

    def flush(self, arrival_s: float | None = None) -> list[MotionFrame]:
        """End of stream: complete the last window with silence; return the remaining frames, up to
        floor(samples * 30 / 16000) frames in all. The engine then needs ``reset()``."""
        if self._finished:
            raise RuntimeError("MotionEngine.flush called twice: call reset() to start a new stream")
        origin = self._clock() if arrival_s is None else float(arrival_s)
        total = num_frames(self._received)
        feats = [self._analyse_pending(end=True)]
        t0 = self._timer()
        n, d = self._received, self.meta.lookahead_windows  # + d windows of silence
        pad = padding_samples(n, self.meta.w_m, self.meta.features, extra_windows=d)
        if pad:
            feats.append(self._mfcc.push(np.zeros(pad, np.float32)))
        feats.append(self._mfcc.flush())
        self.stage_s["features"].add(self._timer() - t0)
        self._finished = True
        return self._consume(np.concatenate(feats), origin, limit=total)

    def _consume(self, feats: np.ndarray, origin: float, limit: int | None) -> list[MotionFrame]:
        out: list[MotionFrame] = []
        w_m = self.meta.w_m
        i = 0
        while i < feats.shape[0]:
            take = min(w_m - self._filled, feats.shape[0] - i)
            self._window[self._filled : self._filled + take] = feats[i : i + take]
            self._filled += take
            i += take
            if self._filled == w_m:
                out.extend(self._step(origin, limit))
                self._filled = 0
        return out

    def _step(self, origin: float, limit: int | None) -> list[MotionFrame]:
        """One code window: translator -> code -> decoder -> G_P; face; frames."""
        meta, r, times = self.meta, self.runner, self.stage_s
        t0 = self._timer()
        audio = self._window
        if meta.lookahead_windows:  # lookahead d (T1a, issue 16.5): code n sees audio window n + d
            self._ahead.append(self._window.copy())
            if len(self._ahead) <= meta.lookahead_windows:  # audio windows 0..d-1: no code yet
                self._state = r.translator_warmup(self._window, self._state)
                return []
            self._window, audio = self._ahead.pop(0), self._ahead[-1]  # window n for the face
        cos, sin = rotary_cos_sin(self._windows, meta.head_dim, meta.rotary_base)
        logits, self._state = r.translator_step(audio, self.speaker, self._prev, self._state, cos, sin)
        held = self.hold.apply(logits, self._prev, self._run)
        code = sample_code(held, self.temperature, self.top_k, self._rng)
        self._run = self._run + 1 if code == self._prev and self._run else 1
        t1 = self._timer()
        points, self._dec_cache = r.decode(np.array([code], np.int64), self._dec_cache)
        t2 = self._timer()
        poses, trans = r.points_to_smplx(points)
        t3 = self._timer()
        jaw, expressions, self._face_cache = r.face(self._window, self.speaker, self._face_cache)
        t4 = self._timer()
        times["translator"].add(t1 - t0)
        times["decoder"].add(t2 - t1)
        times["gp"].add(t3 - t2)
        times["face"].add(t4 - t3)
        self.window_s.add(t4 - t0)
        self._prev = code
        self._windows += 1
        self.codes.append(code)
        self._poses[:] = poses
        self._poses[:, layout.JAW] = jaw
        probs = None
        if self._vad is not None:
            probs = _window_probs(self._probs, meta.w_m)
            del self._probs[: min(meta.w_m, len(self._probs))]
        out_poses, out_trans = self._poses, np.asarray(trans, np.float32)
        if self._shaper is not None:
            t5 = self._timer()
            levels = np.full(meta.w_m, LEVEL_FLOOR_DB)  # past the audio: silence
            k = min(meta.w_m, len(self._levels))
            levels[:k] = self._levels[:k]
            del self._levels[:k]
            out_poses, out_trans, _ = self._shaper.process(self._poses, out_trans, probs, levels)
            times["shaping"].add(self._timer() - t5 + self._shaping_feed_s)
            self._shaping_feed_s = 0.0
        # Each frame is built once, with its face fields: what FaceLive.apply does to a frame
        # list (the face step on the frame's poses, the gaze into the eye joints), in place.
        frames, face, timer, face_s = [], self._face_live, self._timer, self._face_feed_s
        for j in range(meta.w_m):
            n = self._frames_out
            if limit is not None and n >= limit:
                break
            prob = None if probs is None else float(probs[j])
            if prob is not None and prob >= _SPEECH_THRESHOLD:
                self._speech_frames += 1
            poses = np.array(out_poses[j], np.float32)
            t6 = timer()
            visemes, blink, mouth, eyes = face.frame(poses, prob)
            face_s += timer() - t6
            poses[_EYES] = eyes
            frames.append(
                MotionFrame(
                    t_s=n / layout.MOTION_FPS,
                    poses=poses,
                    trans=np.array(out_trans[j], np.float32),
                    expressions=np.array(expressions[j], np.float32),
                    index=n,
                    origin_s=origin,
                    speech_prob=prob,
                    visemes=visemes,
                    blink=blink,
                    mouth_open=float(np.float32(mouth)),
                )
            )
            self._frames_out += 1
        times["face_live"].add(face_s)
        self._face_feed_s = 0.0
        return frames

    def stats(self) -> dict:
        """Windows and frames so far, and per-stage compute times (ms percentiles, totals in s)."""
        return {
            "windows": self._windows,
            "frames": self._frames_out,
            "samples": self._received,
            "speaker": self.speaker_name,
            "temperature": self.temperature,
            "hold_bias": self.hold.bias,
            "hold_repeats": self.hold.repeats,
            "seed": self.seed,
            "lookahead_ms": 1e3 * self.meta.lookahead_s,  # latency the model's lookahead adds
            "vad": self._vad is not None,
            # how far the speaking probability trails the audio (the VAD's lag: causal MFCC)
            "vad_lag_ms": None if self._vad is None else 1e3 * self._vad.lag_samples / SAMPLE_RATE_HZ,
            "idle": self._shaper is not None,
            "expressiveness": self.expressiveness,
            "speech_frames": self._speech_frames,
            "window_ms": self.window_s.percentiles_ms(),
            "stage_ms": {k: v.percentiles_ms() for k, v in self.stage_s.items()},
            "stage_total_s": {k: float(sum(v.values)) for k, v in self.stage_s.items()},
        }


_SPEECH_THRESHOLD = 0.5  # speechact.model.vad.SPEECH_THRESHOLD (stats: speech frames)
# the eye joints' axis-angles in a pose vector (L_Eye then R_Eye), which the face stage's gaze sets
_EYES = slice(3 * layout.JOINT_INDEX["L_Eye"], 3 * layout.JOINT_INDEX["L_Eye"] + 6)


def _window_probs(buf, w_m: int) -> np.ndarray:
    """The first w_m probabilities of ``buf``, clipped to [0, 1]; zeros (non-speech) for frames
    past the end of the audio (the padding of the last window, never emitted)."""
    out = np.zeros(w_m, np.float32)
    k = min(w_m, len(buf))
    out[:k] = np.frombuffer(buf, np.float32, count=k) if k else out[:0]
    return np.clip(out, 0.0, 1.0)
