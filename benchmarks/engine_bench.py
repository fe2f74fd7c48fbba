"""Streaming engine cost: per stage, real-time factor, latency, minute 1 vs minute 60, baselines.

Prints one JSON line per (model size, runner) configuration. Models have random weights of the
shipped sizes (``config/model/<name>.yaml``: the cost of a step does not depend on the weights'
values), exported with ``speechact.model.export``. Audio: the real speech under tests/data,
looped to the stream length, pushed in --block-ms blocks as fast as the engine takes them.

Rows (``"runner"``):

- ``onnx``: ``MotionEngine`` over ``OnnxRunner`` (--threads intra-op threads, default 1) for
  --minutes of audio. ``stage_ms``: per code window (133 ms of audio) for features, translator
  step, decoder step, G_P and face (p50/p99/mean); ``rtf``: engine compute / audio time over the
  whole stream; ``latency_ms``: per emitted frame, from its block's arrival to the frame leaving
  the engine (as ``speechact stream --stats-json``; the algorithmic part, window + MFCC
  lookahead + block, is reported beside it); ``step_ms_by_minute``: p50 window cost per
  10-minute stretch. ``minute_1_vs_60``: a fresh engine (minute 1) and the hour-old one (minute
  60) stepped alternately, block by block, over the same minute of audio, so that a change in
  the machine's load hits both alike; ``ratio`` = minute-60 p50 / minute-1 p50.
- ``torch``: the same engine over ``TorchRunner`` (torch.set_num_threads(--threads)) for
  --baseline-s of audio.
- ``growing_window``: what an offline model does when forced to stream: at every new 133 ms
  chunk it regenerates the whole clip so far (``generate_offline``: features of the whole
  prefix, the translator over every window, decoder, G_P and face over every frame). Timed for
  one chunk at several stream lengths; ``rtf_at_length`` = cost per chunk / 133 ms.
- ``sliding_60s``: the same with only the last 60 s re-run: constant, at the 60 s cost.
- ``paced`` / ``unpaced``: the whole live pipeline (features, voice activity, model, idle
  shaping) over --paced-s of audio for each of --paced-block-ms, once pushed as fast as the
  engine takes it and once paced in real time as a microphone delivers it (block i handed over
  at t0 + (i + 1) x block, the thread sleeping in between, as in ``speechact demo``). Between
  blocks the CPU's caches go cold, so paced work costs more than the same work unpaced.
  ``stage_cpu_ms_per_window``: mean CPU time per code window of each stage (features, vad,
  translator, decoder, gp, face, shaping = the idle stage incl. the frame levels, face_live =
  visemes, blinks, gaze) and ``engine_other`` (the rest of ``push``: buffering, frames);
  ``stage_rtf`` the same over the window's audio time; ``rtf``: push compute / audio
  (wall clock, as ``speechact stream`` reports it), ``cpu_rtf``: the same in this thread's CPU
  time (not inflated by other processes on a busy machine), ``process_cpu_rtf``: the whole
  process's CPU time over the stream (with --threads > 1 onnxruntime's worker threads too).
  ``analysis``: ``window`` is the engine analysing the audio once per code window (its
  default), ``early`` also at the push before the window completes (lower latency), ``per_block``
  the baseline before issue #11's batching (every block analysed as it arrives;
  --no-paced-baseline skips it). One more paced row (``beside_loop_ms`` > 0, --beside-loop-ms)
  runs the default engine beside a 100 Hz Python thread busy that long per tick, as a robot's
  control loop would be: its wall ``rtf`` then holds the waits for the GIL (onnxruntime releases
  it in every call), its ``process_cpu_rtf`` the loop's own CPU.
  Window, lookahead and block sizes come from the model's metadata (``model.json``).
- ``cost``: issue #11's real-time-factor work, before against after in one run: ``EngineBefore``
  (the face stage's per-frame NumPy analysis and the shipped Silero graph called once per
  32 ms window, as before) and ``MotionEngine`` (now), paced and unpaced, --cost-s of speech
  per repeat, alternating for --cost-repeats repeats; medians of this thread's CPU time
  (``cpu_rtf``, per stage per window) and ``ratio`` = after / before; ``frames_identical``:
  the two give the same frames and codes, bit for bit. (The frame building is today's in both.)

``--models`` takes size names or paths to model-size YAML files (e.g. a paper-size variant with
fewer RetNet layers); each row names the translator (audio encoder, onset, layers x width x heads).

    python benchmarks/engine_bench.py [--models small paper] [--minutes 60] [--block-ms 20]
        [--threads 1] [--baseline-s 60] [--lengths-s 10 30 60 120 300]
        [--rows onnx torch regrow paced] [--paced-s 30] [--paced-block-ms 20 10]
        [--no-paced-baseline] [--beside-loop-ms 1] [--cost-s 10] [--cost-repeats 5]
        [--model-dir DIR]   (an exported model instead of random weights, e.g. the bundled one;
                             rows onnx, paced and cost only)
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import math
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import soundfile as sf
from tqdm import tqdm

from speechact.model import face_live as fl
from speechact.model.body import layout
from speechact.model.features import SAMPLE_RATE_HZ, lookahead_samples
from speechact.model.runtime import STAGES, MotionEngine, OnnxRunner, TorchRunner, generate_offline
from speechact.model.vad import SileroOnnxBackend

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"


def real_speech() -> np.ndarray:
    parts = []
    for path in sorted(DATA.glob("*.wav")):
        x, sr = sf.read(str(path), dtype="float32")
        assert sr == SAMPLE_RATE_HZ and x.ndim == 1, path
        parts.append(x)
    return np.concatenate(parts)


class LoopedAudio:
    """Blocks of the looped speech, endlessly, from any stream position."""

    def __init__(self, speech: np.ndarray, block: int) -> None:
        self.speech, self.block = speech, block
        self.position = 0

    def next(self) -> np.ndarray:
        n, x = self.block, self.speech
        i = self.position % x.shape[0]
        out = x[i : i + n]
        if out.shape[0] < n:
            out = np.concatenate([out, x[: n - out.shape[0]]])
        self.position += n
        return out


def pct(values, scale: float = 1e3) -> dict:
    a = np.asarray(values, np.float64) * scale
    if a.size == 0:
        return {"p50": None, "p99": None, "mean": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean())}


def per_window_stage_ms(engine: MotionEngine, first_window: int = 0) -> dict:
    """Stage costs per code window; features (timed per push) are spread over the windows."""
    out = {}
    windows = len(engine.window_s.values) - first_window
    for name in STAGES:
        vals = np.frombuffer(engine.stage_s[name].values, np.float64)
        if name == "features":
            out[name] = {"mean": float(vals.sum() * 1e3 / max(1, windows))}
        else:
            out[name] = pct(vals[first_window:])
    return out


def stream(engine: MotionEngine, audio: LoopedAudio, seconds: float, desc: str, progress: bool) -> dict:
    """Push ``seconds`` of audio; per-push compute (s) and latency of each emitted frame (s)."""
    blocks = int(seconds * SAMPLE_RATE_HZ) // audio.block
    push_s, latency_s, frames = np.empty(blocks), [], 0
    for i in tqdm(
        range(blocks), desc=desc, unit="block", mininterval=2, disable=not progress, file=sys.stderr
    ):
        x = audio.next()
        arrival = time.monotonic()
        t0 = time.perf_counter()
        out = engine.push(x, arrival_s=arrival)
        push_s[i] = time.perf_counter() - t0
        if out:
            done = time.monotonic()
            latency_s.extend(done - f.origin_s for f in out)
            frames += len(out)
    return {
        "push_s": push_s,
        "latency_s": np.asarray(latency_s),
        "frames": frames,
        "audio_s": blocks * audio.block / SAMPLE_RATE_HZ,
    }


def bench_onnx(model_dir: Path, speech, args, name: str) -> dict:
    runner = OnnxRunner(model_dir, threads=args.threads)
    block = round(args.block_ms * SAMPLE_RATE_HZ / 1000)
    long_engine = MotionEngine(runner)
    audio = LoopedAudio(speech, block)
    head_s = max(0.0, args.minutes * 60 - 60)
    run = stream(long_engine, audio, head_s, f"{name} onnx: {args.minutes} min", args.progress)
    # minute 1 (fresh engine) vs minute 60 (the hour-old one), alternately over the same audio
    fresh = MotionEngine(runner)
    fresh_audio = LoopedAudio(speech, block)
    w_fresh, w_old = len(fresh.window_s.values), len(long_engine.window_s.values)
    push_fresh, push_old = [], []
    for _ in range(60 * SAMPLE_RATE_HZ // block):
        x = fresh_audio.next()
        t0 = time.perf_counter()
        fresh.push(x)
        push_fresh.append(time.perf_counter() - t0)
        x = audio.next()
        t0 = time.perf_counter()
        long_engine.push(x)
        push_old.append(time.perf_counter() - t0)
    step_fresh = np.frombuffer(fresh.window_s.values, np.float64)[w_fresh:]
    step_old = np.frombuffer(long_engine.window_s.values, np.float64)[w_old:]
    push_all = np.concatenate([run["push_s"], push_old])
    audio_s = run["audio_s"] + len(push_old) * block / SAMPLE_RATE_HZ
    steps = np.frombuffer(long_engine.window_s.values, np.float64)
    per_10min = int(600 * layout.MOTION_FPS / runner.meta.w_m)
    by_minute = {
        f"{10 * i}-{10 * (i + 1)}": float(np.percentile(steps[i * per_10min : (i + 1) * per_10min], 50) * 1e3)
        for i in range(-(-steps.shape[0] // per_10min))
    }
    window_ms = 1e3 * runner.meta.w_m / layout.MOTION_FPS
    lookahead_ms = 1e3 * lookahead_samples(runner.meta.features) / SAMPLE_RATE_HZ
    model_lookahead_ms = 1e3 * runner.meta.lookahead_s  # translator.lookahead_windows
    return {
        "runner": "onnx",
        "threads": args.threads,
        "audio_s": audio_s,
        "windows": int(steps.shape[0]),
        "rtf": float(push_all.sum() / audio_s),
        "stage_ms": per_window_stage_ms(long_engine),
        "step_ms": pct(steps),
        "push_ms": pct(push_all),
        "latency_ms": pct(run["latency_s"]),
        "algorithmic_latency_ms": {
            "window": window_ms,
            "mfcc_lookahead": lookahead_ms,
            "block": args.block_ms,
            "model_lookahead": model_lookahead_ms,
            "first_frame_of_window_total": window_ms + lookahead_ms + model_lookahead_ms + args.block_ms,
        },
        # windows handed on more than one window period after their audio (as speechact stream)
        "deadline_misses": int(np.sum(push_all > runner.meta.window_s)),
        "step_ms_by_minute": by_minute,
        "minute_1_vs_60": {
            "minute_1_step_ms": pct(step_fresh),
            "minute_60_step_ms": pct(step_old),
            "ratio_p50": float(np.percentile(step_old, 50) / np.percentile(step_fresh, 50)),
            "ratio_mean": float(step_old.mean() / step_fresh.mean()),
            "minute_1_push_ms": pct(push_fresh),
            "minute_60_push_ms": pct(push_old),
        },
    }


class PerBlockAnalysis(MotionEngine):
    """Baseline: the engine before issue #11's batching, whose audio analyses (MFCC, VAD, levels,
    face audio) ran on every block, not once per code window (the same frames)."""

    def push(self, samples, arrival_s=None):
        out = super().push(samples, arrival_s)
        if self._pending_len:  # between windows: analyse this block now (it completes no window)
            self._consume(self._analyse_pending(), 0.0, None)
        return out


class PythonLoop:
    """A 100 Hz thread doing ``busy_ms`` of pure-Python work per tick (a control loop, a sink):
    it competes with the engine for the GIL, which onnxruntime releases in every call."""

    def __init__(self, busy_ms: float) -> None:
        self.busy_s = busy_ms / 1e3
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < self.busy_s:
                pass

    def __enter__(self) -> PythonLoop:
        if self.busy_s > 0:
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)


def stream_paced(engine: MotionEngine, audio: LoopedAudio, seconds: float, paced: bool) -> dict:
    """Push ``seconds`` of audio, paced in real time or not; per-push compute (wall and this
    thread's CPU time, which a busy machine's other processes do not inflate) and latency."""
    block_s = audio.block / SAMPLE_RATE_HZ
    blocks = int(seconds * SAMPLE_RATE_HZ) // audio.block
    push_s, cpu_s, latency_s, late = np.empty(blocks), np.empty(blocks), [], 0
    stepped = np.zeros(blocks, bool)
    p0 = time.process_time()  # every thread of the process: onnxruntime's workers too
    t0 = time.monotonic()
    for i in range(blocks):
        x = audio.next()
        if paced:  # block i is complete (recorded) at t0 + (i + 1) x block, as from a microphone
            wait = t0 + (i + 1) * block_s - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            else:
                late += 1
        arrival = time.monotonic()
        t1, c1 = time.perf_counter(), time.thread_time()
        out = engine.push(x, arrival_s=arrival)
        push_s[i], cpu_s[i] = time.perf_counter() - t1, time.thread_time() - c1
        if out:
            done = time.monotonic()
            latency_s.extend(done - f.origin_s for f in out)
            stepped[i] = True
    return {
        "push_s": push_s,
        "cpu_s": cpu_s,
        "process_cpu_s": time.process_time() - p0,
        "stepped": stepped,
        "latency_s": np.asarray(latency_s),
        "audio_s": blocks * block_s,
        "late_blocks": late,
    }


def bench_paced(model_dir: Path, speech, args) -> list[dict]:
    """The whole live pipeline, unpaced and paced in real time, per block size (rows)."""
    runner = OnnxRunner(model_dir, threads=args.threads)
    meta = runner.meta
    window_ms = 1e3 * meta.w_m / layout.MOTION_FPS
    rows = []
    engines = {
        "early": functools.partial(MotionEngine, analysis="early"),
        "window": functools.partial(MotionEngine, analysis="window"),
        "per_block": PerBlockAnalysis,
    }
    configs = [
        (block_ms, paced, analysis, 0.0)
        for block_ms in args.paced_block_ms
        for paced, analysis in itertools.product((False, True), engines)
        if analysis != "per_block" or args.paced_baseline
    ]
    if args.beside_loop_ms:  # the default engine, paced, beside a Python thread (GIL)
        configs.append((args.paced_block_ms[0], True, "window", args.beside_loop_ms))
    for block_ms, paced, analysis, beside_ms in configs:
        block, cls = round(block_ms * SAMPLE_RATE_HZ / 1000), engines[analysis]
        warm = cls(runner)  # first session runs are slow: warm up on a throw-away engine
        stream_paced(warm, LoopedAudio(speech, block), 2.0, paced=False)
        engine = cls(runner, timer=time.thread_time)  # stages in CPU time: robust to load
        with PythonLoop(beside_ms):
            run = stream_paced(engine, LoopedAudio(speech, block), args.paced_s, paced=paced)
        windows = len(engine.window_s.values)
        totals = {k: float(sum(v.values)) for k, v in engine.stage_s.items()}
        push_total, cpu_total = float(run["push_s"].sum()), float(run["cpu_s"].sum())
        per_window = {k: 1e3 * v / max(1, windows) for k, v in totals.items()}
        per_window["engine_other"] = 1e3 * (cpu_total - sum(totals.values())) / max(1, windows)
        rows.append(
            {
                "runner": "paced" if paced else "unpaced",
                "analysis": analysis,  # MotionEngine(analysis=...), or per block (before)
                # a 100 Hz Python thread busy this long per tick beside the engine (0: none)
                "beside_loop_ms": beside_ms,
                "threads": args.threads,
                "block_ms": 1e3 * block / SAMPLE_RATE_HZ,
                "audio_s": run["audio_s"],
                "windows": windows,
                "rtf": push_total / run["audio_s"],
                "cpu_rtf": float(run["cpu_s"].sum()) / run["audio_s"],
                "process_cpu_rtf": run["process_cpu_s"] / run["audio_s"],
                "stage_cpu_ms_per_window": per_window,
                "stage_rtf": {k: v / window_ms for k, v in per_window.items()},
                "push_ms": pct(run["push_s"]),
                # pushes that completed a window (the model ran) and the others (buffering)
                "window_push_ms": pct(run["push_s"][run["stepped"]]),
                "other_push_ms": pct(run["push_s"][~run["stepped"]]),
                "step_ms": pct(np.frombuffer(engine.window_s.values, np.float64)),
                "latency_ms": pct(run["latency_s"]),
                "late_blocks": run["late_blocks"],
                "algorithmic_latency_ms": {
                    "window": window_ms,
                    "mfcc_lookahead": 1e3 * lookahead_samples(meta.features) / SAMPLE_RATE_HZ,
                    "block": 1e3 * block / SAMPLE_RATE_HZ,
                    "model_lookahead": 1e3 * meta.lookahead_s,
                },
                # the speaking probability trails the audio by this (0 with the centred MFCC)
                "vad_lag_ms": engine.stats()["vad_lag_ms"],
            }
        )
    return rows


# --- the engine before issue #11's cost work, for the "cost" rows' baseline in the same run ----


class _AudioAnalysisBefore(fl._AudioAnalysis):
    """The face stage's audio analysis as it was: one frame at a time (np.correlate, np.roots)."""

    def feed(self, samples: np.ndarray) -> None:
        x = np.asarray(samples, np.float32).reshape(-1)
        self._buf = np.concatenate([self._buf, x])
        end_all = self._start + self._buf.shape[0]
        while fl.frame_end_sample(self._next) <= end_all:
            e = fl.frame_end_sample(self._next) - self._start
            w = self._buf[e - fl.ANALYSIS_WINDOW_SAMPLES : e].astype(np.float64)
            ms = float(np.dot(w, w)) / fl.ANALYSIS_WINDOW_SAMPLES
            level_db = max(10.0 * math.log10(ms), fl.LEVEL_FLOOR_DB) if ms > 0 else fl.LEVEL_FLOOR_DB
            formants = fl.lpc_formants_hz(w) if level_db > fl.LEVEL_FLOOR_DB + 20.0 else None
            self.pending.append((level_db, formants))
            self._next += 1
        keep_from = fl.frame_end_sample(self._next - 1) - fl.ANALYSIS_WINDOW_SAMPLES - self._start
        if keep_from > 0:
            self._buf = self._buf[keep_from:]
            self._start += keep_from


class FaceLiveBefore(fl.FaceLive):
    """The face stage as it was: per-frame LPC, head and gaze geometry on 3x3 NumPy arrays
    (the same values as ``FaceLive``, which the "cost" rows check)."""

    def __init__(self, seed: int = 0) -> None:
        self._audio = _AudioAnalysisBefore()
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.seed = int(seed)
        self._audio.reset()
        self._n = 0
        self._post = np.full(len(fl.VISEME_NAMES), 1.0 / len(fl.VISEME_NAMES))
        self._ref_db = fl.MOUTH_REF_INIT_DB
        self._floor_db = fl.NOISE_FLOOR_INIT_DB
        self._mouth = 0.0
        self._speaking = 0.0
        self._prev_head: np.ndarray | None = None
        self._next_blink = self._first_interval_frames(fl._TAG_BLINK, fl.BLINK_RATE_REST_PER_MIN)
        self._blink_start = -(10**9)
        self._blink_frames = 1.0
        self._fix_target = np.zeros(2)  # (yaw, pitch) offset from the listener (rad)
        self._next_saccade = 0
        self._eye = None  # (yaw, pitch) of the gaze direction in the head frame, last frame
        self._listener = None  # (3,) unit world direction of the listener
        drift = fl._rng(self.seed, 0, fl._TAG_DRIFT)
        self._drift_phase = drift.uniform(0.0, 2.0 * np.pi, (2, len(fl.DRIFT_PERIODS_S)))

    def frame(self, poses: np.ndarray, speech_prob: float | None):
        """The next frame: poses (165,) of the engine's output -> (visemes (5,) float32, blink (2,)
        float32, mouth_open float, eyes (6,) float32 = L_Eye, R_Eye axis-angle)."""
        n = self._n
        self._n += 1
        level_db, formants = self._audio.pop()
        gate = self._speech_gate(level_db, speech_prob)
        loud = min(max((level_db - (self._ref_db - fl.MOUTH_RANGE_DB)) / fl.MOUTH_RANGE_DB, 0.0), 1.0)
        if gate > 0.5:  # the speaker's reference level: a running quantile of speech frames
            above = 1.0 if level_db > self._ref_db else 0.0
            self._ref_db += fl.MOUTH_REF_STEP_DB * (above - (1.0 - fl.MOUTH_REF_QUANTILE))
        if formants is not None and gate > 0.0:
            post = fl.vowel_posterior(*formants)
            self._post = self._post + fl.VISEME_SMOOTHING * gate * (post - self._post)
        drive = gate * loud
        visemes = (drive * self._post).astype(np.float32)
        shape = fl.MOUTH_SHAPE_MIN + (1.0 - fl.MOUTH_SHAPE_MIN) * float(np.dot(self._post, fl._VOWEL_OPEN))
        target = drive * shape
        k = fl.MOUTH_ATTACK if target > self._mouth else fl.MOUTH_RELEASE
        self._mouth = min(max(self._mouth + k * (target - self._mouth), 0.0), 1.0)
        speaking = 1.0 if (speech_prob if speech_prob is not None else gate) >= 0.5 else 0.0
        self._speaking += fl.SPEAKING_SMOOTHING * (speaking - self._speaking)

        head = self._head_rotation(poses)
        head_speed = 0.0
        if self._prev_head is not None:
            head_speed = fl._matrix_angle(self._prev_head.T @ head) * fl.FPS
        self._prev_head = head
        blink = self._blink(n, head_speed)
        eyes = self._gaze(n, head)
        return visemes, np.array([blink, blink], np.float32), float(self._mouth), eyes

    @staticmethod
    def _head_rotation(poses: np.ndarray) -> np.ndarray:
        p = np.asarray(poses, np.float64)
        r = np.eye(3)
        for j in fl._HEAD_CHAIN:
            r = r @ fl._rotvec_to_matrix(p[3 * j : 3 * j + 3])
        return r

    def _gaze(self, n: int, head: np.ndarray) -> np.ndarray:
        if n >= self._next_saccade:
            rng = fl._rng(self.seed, n, fl._TAG_GAZE)
            p_look = fl.P_LOOK_AT_LISTENER_LISTENING + self._speaking * (
                fl.P_LOOK_AT_LISTENER_SPEAKING - fl.P_LOOK_AT_LISTENER_LISTENING
            )
            if rng.random() < p_look:
                self._fix_target = rng.uniform(-1.0, 1.0, 2) * np.array(fl.FACE_SACCADE_RAD)
                hold_s = rng.uniform(*fl.FIXATION_FACE_S)
            else:
                yaw = rng.uniform(*fl.AVERSION_YAW_RAD) * (1.0 if rng.random() < 0.5 else -1.0)
                self._fix_target = np.array([yaw, rng.uniform(*fl.AVERSION_PITCH_RAD)])
                hold_s = rng.uniform(*fl.FIXATION_AVERSION_S)
            self._next_saccade = n + max(1, int(round(hold_s * fl.FPS)))
        t_s = n / fl.FPS
        drift = (
            fl.DRIFT_AMPLITUDE_RAD
            * np.sum(np.sin(2.0 * np.pi * t_s / np.array(fl.DRIFT_PERIODS_S) + self._drift_phase), axis=1)
            / math.sqrt(len(fl.DRIFT_PERIODS_S))
        )  # (2,) yaw, pitch
        # The listener is where the head faces on average (the speaker turns to them): a slow
        # running mean of the head's forward direction; fast head motion leaves it in place,
        # so the eyes counter-rotate (VOR) and stay on the listener.
        forward = head[:, 2]  # the head's +z (the face's direction) in the world
        if self._listener is None:
            self._listener = forward.copy()
        self._listener += fl.LISTENER_SMOOTHING * (forward - self._listener)
        self._listener /= max(float(np.linalg.norm(self._listener)), 1e-9)
        d = head.T @ self._listener  # listener direction in the head frame
        yaw = math.atan2(d[0], d[2]) + self._fix_target[0] + drift[0]
        pitch = math.atan2(-d[1], math.hypot(d[0], d[2])) + self._fix_target[1] + drift[1]
        want = np.array([yaw, pitch])
        if self._eye is None:
            self._eye = want
        step = want - self._eye
        size = float(np.hypot(*step))
        if size > fl.SACCADE_STEP_RAD_PER_FRAME:
            step *= fl.SACCADE_STEP_RAD_PER_FRAME / size
        self._eye = self._eye + step
        yaw_c = min(max(float(self._eye[0]), -fl.EYE_YAW_MAX_RAD), fl.EYE_YAW_MAX_RAD)
        pitch_c = min(max(float(self._eye[1]), -fl.EYE_PITCH_UP_MAX_RAD), fl.EYE_PITCH_DOWN_MAX_RAD)
        verge = math.atan2(0.5 * fl.INTERPUPILLARY_M, fl.LISTENER_DISTANCE_M)  # each eye turns inwards
        left = fl.eye_rotvec(max(yaw_c - verge, -fl.EYE_YAW_MAX_RAD), pitch_c)  # the left eye is at +x
        right = fl.eye_rotvec(min(yaw_c + verge, fl.EYE_YAW_MAX_RAD), pitch_c)
        return np.concatenate([left, right]).astype(np.float32)


class EngineBefore(MotionEngine):
    """``MotionEngine`` with the face stage and the voice-activity calls of before: the shipped
    Silero graph once per 32 ms window (``SileroOnnxBackend(specialise=False)``)."""

    def __init__(self, runner, **kw) -> None:
        super().__init__(runner, vad=SileroOnnxBackend(specialise=False), **kw)

    def reset(self, seed=None) -> None:
        super().reset(seed)
        self._face_live = FaceLiveBefore(self.seed)


def _frames_equal(a: list, b: list) -> bool:
    """Whether two frame lists are the same bit for bit (every field a sink reads)."""
    fields = ("poses", "trans", "expressions", "visemes", "blink")
    return len(a) == len(b) and all(
        all(np.array_equal(getattr(x, k), getattr(y, k)) for k in fields)
        and x.mouth_open == y.mouth_open
        and x.speech_prob == y.speech_prob
        for x, y in zip(a, b, strict=True)
    )


def bench_cost(model_dir: Path, speech, args) -> list[dict]:
    """Issue #11's cost work, before against after, in one run: ``EngineBefore`` (the face stage
    and voice-activity calls of before) and ``MotionEngine`` (now), each fed --cost-s of real
    speech in --block-ms blocks, paced in real time and unpaced, alternating (before, after,
    after, before, ...) for --cost-repeats repeats so that the machine's load hits both alike.
    Per variant: medians over the repeats of this thread's CPU time per second of audio
    (``cpu_rtf``) and per code window of each stage; ``ratio``: after / before of those medians.
    ``frames_identical``: both give the same frames, bit for bit, for --cost-s of the audio."""
    runner = OnnxRunner(model_dir, threads=args.threads)
    meta = runner.meta
    window_ms = 1e3 * meta.w_m / layout.MOTION_FPS
    block = round(args.block_ms * SAMPLE_RATE_HZ / 1000)
    variants = {"before": EngineBefore, "after": MotionEngine}
    frames, codes = {}, {}
    for name, cls in variants.items():
        engine, audio, out = cls(runner), LoopedAudio(speech, block), []
        for _ in range(int(args.cost_s * SAMPLE_RATE_HZ) // block):
            out += engine.push(audio.next())
        frames[name], codes[name] = out + engine.flush(), list(engine.codes)
    identical = _frames_equal(frames["before"], frames["after"]) and codes["before"] == codes["after"]
    rows = []
    for paced in (True, False):
        runs: dict[str, list[dict]] = {name: [] for name in variants}
        for rep in range(args.cost_repeats):
            order = list(variants) if rep % 2 == 0 else list(reversed(variants))
            for name in order:
                cls = variants[name]
                stream_paced(cls(runner), LoopedAudio(speech, block), 1.0, paced=False)  # warm the sessions
                engine = cls(runner, timer=time.thread_time)
                run = stream_paced(engine, LoopedAudio(speech, block), args.cost_s, paced=paced)
                windows = max(1, len(engine.window_s.values))
                totals = {k: float(sum(v.values)) for k, v in engine.stage_s.items()}
                cpu_total = float(run["cpu_s"].sum())
                per_window = {k: 1e3 * v / windows for k, v in totals.items()}
                per_window["engine_other"] = 1e3 * (cpu_total - sum(totals.values())) / windows
                runs[name].append(
                    {
                        "cpu_rtf": cpu_total / run["audio_s"],
                        "rtf": float(run["push_s"].sum()) / run["audio_s"],
                        "stage_cpu_ms_per_window": per_window,
                    }
                )
        med = {}
        for name, rs in runs.items():
            med[name] = {
                "cpu_rtf": float(np.median([r["cpu_rtf"] for r in rs])),
                "rtf": float(np.median([r["rtf"] for r in rs])),
                "stage_cpu_ms_per_window": {
                    k: float(np.median([r["stage_cpu_ms_per_window"][k] for r in rs]))
                    for k in rs[0]["stage_cpu_ms_per_window"]
                },
                "cpu_rtf_per_repeat": [r["cpu_rtf"] for r in rs],
            }
        b, a = med["before"], med["after"]
        rows.append(
            {
                "runner": "cost",
                "paced": paced,
                "threads": args.threads,
                "block_ms": 1e3 * block / SAMPLE_RATE_HZ,
                "audio_s_per_repeat": args.cost_s,
                "repeats": args.cost_repeats,
                "window_ms": window_ms,
                "frames_identical": identical,
                "vad_specialised": bool(getattr(MotionEngine(runner)._vad.backend, "specialised", False)),
                "before": b,
                "after": a,
                "ratio": {
                    "cpu_rtf": a["cpu_rtf"] / b["cpu_rtf"],
                    "rtf": a["rtf"] / b["rtf"],
                    "stage_cpu_ms_per_window": {
                        k: (v / b["stage_cpu_ms_per_window"][k] if b["stage_cpu_ms_per_window"][k] else None)
                        for k, v in a["stage_cpu_ms_per_window"].items()
                    },
                },
            }
        )
    return rows


def bench_torch(run_dir: Path, speech, args, name: str) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    runner = TorchRunner(run_dir)
    block = round(args.block_ms * SAMPLE_RATE_HZ / 1000)
    warm_engine, warm = MotionEngine(runner), LoopedAudio(speech, block)
    for _ in range(50):  # torch's first calls are slow: warm up on a throw-away engine
        warm_engine.push(warm.next())
    engine = MotionEngine(runner)
    run = stream(engine, LoopedAudio(speech, block), args.baseline_s, f"{name} torch", args.progress)
    steps = np.frombuffer(engine.window_s.values, np.float64)
    return {
        "runner": "torch",
        "threads": torch.get_num_threads(),
        "audio_s": run["audio_s"],
        "windows": int(steps.shape[0]),
        "rtf": float(run["push_s"].sum() / run["audio_s"]),
        "stage_ms": per_window_stage_ms(engine),
        "step_ms": pct(steps),
        "latency_ms": pct(run["latency_s"]),
        "deadline_misses": int(np.sum(run["push_s"] > runner.meta.window_s)),
    }


def bench_regrow(model_dir: Path, speech, args) -> list[dict]:
    runner = OnnxRunner(model_dir, threads=args.threads)
    chunk_s = runner.meta.w_m / layout.MOTION_FPS
    long = np.tile(speech, -(-int(max(args.lengths_s) * SAMPLE_RATE_HZ) // speech.shape[0]))
    cost = {}
    for length in args.lengths_s:
        x = long[: int(length * SAMPLE_RATE_HZ)]
        best = np.inf
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            generate_offline(runner, x)
            best = min(best, time.perf_counter() - t0)
        cost[length] = best
    growing = {
        "runner": "growing_window",
        "threads": args.threads,
        "chunk_ms": 1e3 * chunk_s,
        "chunk_cost_ms_at_length_s": {str(k): 1e3 * v for k, v in cost.items()},
        "rtf_at_length_s": {str(k): v / chunk_s for k, v in cost.items()},
    }
    slide = cost.get(60.0, cost.get(60))
    sliding = {
        "runner": "sliding_60s",
        "threads": args.threads,
        "chunk_ms": 1e3 * chunk_s,
        "chunk_cost_ms": None if slide is None else 1e3 * slide,
        "rtf": None if slide is None else slide / chunk_s,
    }
    return [growing, sliding]


ROWS = ("onnx", "torch", "regrow", "paced", "cost")


def model_sizes(tag: str, model_dir: Path) -> dict:
    meta = json.loads((model_dir / "model.json").read_text())
    tc = meta["translator"]["config"]
    ret = tc["retention"]
    return {
        "model": tag,
        "translator": {
            "audio_encoder": tc.get("audio_encoder", "linear"),
            "onset": tc.get("onset", False),
            "lookahead_windows": tc.get("lookahead_windows", 0),
            "retention": f"{ret['layers']}x{ret['dim']}x{ret['heads']}",
        },
        "features": meta["features"],  # the MFCC framing (its lookahead is in the rows)
        "model_bytes": sum(g["bytes"] for g in meta["graphs"].values()),
        "num_codes": meta["num_codes"],
        "num_points": meta["num_points"],
        "w_m": meta["w_m"],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=["small", "paper"], help="model sizes (config/model)")
    p.add_argument(
        "--model-dir", help="an exported model directory (e.g. model/assets/default) instead of --models"
    )
    p.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS), help="which rows to run")
    p.add_argument("--minutes", type=float, default=60.0, help="length of the ONNX stream (default 60)")
    p.add_argument("--block-ms", type=float, default=20.0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--baseline-s", type=float, default=60.0, help="audio through the torch runner")
    p.add_argument("--lengths-s", type=float, nargs="+", default=[10.0, 30.0, 60.0, 120.0, 300.0])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--paced-s", type=float, default=30.0, help="audio per paced / unpaced row (default 30)")
    p.add_argument(
        "--paced-block-ms", type=float, nargs="+", default=[20.0, 10.0], help="block sizes of the paced rows"
    )
    p.add_argument(
        "--no-paced-baseline",
        dest="paced_baseline",
        action="store_false",
        help="skip the per-block analysis baseline rows",
    )
    p.add_argument(
        "--beside-loop-ms",
        type=float,
        default=1.0,
        help="one more paced row with a 100 Hz Python thread busy this long per tick (0: none)",
    )
    p.add_argument(
        "--cost-s", type=float, default=10.0, help="audio per repeat of the cost rows (default 10)"
    )
    p.add_argument(
        "--cost-repeats", type=int, default=5, help="repeats of the cost rows, alternating (default 5)"
    )
    p.add_argument("--work-dir", help="keep the random checkpoints and exports here")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    args.progress = not args.no_progress
    if "onnx" in args.rows and args.minutes < 2:
        p.error("--minutes must be >= 2 (minute 1 vs the last minute)")
    if args.model_dir and set(args.rows) - {"onnx", "paced", "cost"}:
        p.error("--model-dir runs the rows onnx, paced and cost only (torch and regrow need a training run)")
    speech = real_speech()
    machine = {"arch": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()}
    if args.model_dir:
        targets = [(Path(args.model_dir).resolve().name, None, Path(args.model_dir))]
    else:
        from speechact.model.export import export_model, write_random_checkpoints

        work = Path(args.work_dir) if args.work_dir else Path(tempfile.mkdtemp(prefix="engine-bench-"))
        targets = []
        for name in args.models:
            tag = Path(name).stem if name.endswith((".yaml", ".yml")) else name
            run_dir, model_dir = work / f"run-{tag}", work / f"model-{tag}"
            if not (model_dir / "model.json").is_file():
                write_random_checkpoints(run_dir, name, seed=0)
                export_model(run_dir, model_dir, verify=False, progress=False)
            targets.append((tag, run_dir, model_dir))
    for tag, run_dir, model_dir in targets:
        sizes = model_sizes(tag, model_dir)
        rows = []
        if "onnx" in args.rows:
            rows.append(bench_onnx(model_dir, speech, args, tag))
        if "torch" in args.rows:
            rows.append(bench_torch(run_dir, speech, args, tag))
        if "regrow" in args.rows:
            rows += bench_regrow(model_dir, speech, args)
        if "paced" in args.rows:
            rows += bench_paced(model_dir, speech, args)
        if "cost" in args.rows:
            rows += bench_cost(model_dir, speech, args)
        load = {"loadavg_1min": os.getloadavg()[0]}  # other processes sharing the CPUs skew timings
        for row in rows:
            print(json.dumps({**sizes, **row, **machine, **load}), flush=True)


if __name__ == "__main__":
    main()
