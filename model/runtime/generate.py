"""``generate_offline``: motion for a whole clip, equal to streaming it through ``MotionEngine``.

Features over the whole clip at once, the translator window by window (it is autoregressive:
each window's input holds the code just decoded), then the decoder, G_P and the face over all
windows in a few long calls (their parallel form). Equal to streaming the same samples through
``MotionEngine`` in any blocks.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.face_live import face_arrays
from speechact.model.features import SAMPLE_RATE_HZ, mfcc_frames, num_frames
from speechact.model.idle import LEVEL_FLOOR_DB, frame_levels_db
from speechact.model.runtime import metadata
from speechact.model.runtime.decoding import CodeHold, _check_decoding, rotary_cos_sin, sample_code
from speechact.model.runtime.metadata import METADATA_FILE, resolve_speaker
from speechact.model.runtime.runner import Runner, _zeros_state, open_runner
from speechact.model.runtime.stages import _open_shaper, _vad_lag, padding_samples

# Offline calls of the decoder / G_P / face are split into pieces of this many windows, so a
# one-hour file needs a few MB of activations, not gigabytes (the caches carry across pieces).
OFFLINE_PIECE_WINDOWS = 256

_RUNNER_CACHE: dict[tuple, Runner] = {}


def _runner_for(model: Runner | str | Path | None, threads: int = 1) -> Runner:
    """A runner object as is; a path -> a cached ``open_runner`` (one per folder and mtime)."""
    if model is not None and hasattr(model, "translator_step"):
        return model  # type: ignore[return-value]
    path = None if model is None else Path(model)
    key_path = (path or metadata.DEFAULT_MODEL_DIR).resolve()
    meta_file = key_path / METADATA_FILE
    mtime = meta_file.stat().st_mtime_ns if meta_file.is_file() else None
    key = (str(key_path), mtime, threads)
    runner = _RUNNER_CACHE.get(key)
    if runner is None:
        runner = open_runner(path, threads=threads)
        _RUNNER_CACHE.clear()  # keep one model in memory
        _RUNNER_CACHE[key] = runner
    return runner


def _check_samples(samples: np.ndarray, name: str = "audio") -> np.ndarray:
    x = np.asarray(samples)
    if x.ndim != 1:
        raise InputError(f"{name}: expected 1-D 16 kHz mono samples, got shape {x.shape}")
    if not np.issubdtype(x.dtype, np.floating):
        raise InputError(f"{name}: expected float samples in [-1, 1], got dtype {x.dtype}")
    x = x.astype(np.float32, copy=False)
    bad = ~np.isfinite(x)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{name}: NaN/inf sample at {i / SAMPLE_RATE_HZ:.3f} s (sample {i})")
    if num_frames(x.shape[0]) == 0:
        raise InputError(
            f"{name}: {x.shape[0]} samples is shorter than one motion frame "
            f"({SAMPLE_RATE_HZ // layout.MOTION_FPS + 1} samples at {SAMPLE_RATE_HZ} Hz)"
        )
    return x


def generate_offline(
    model: Runner | str | Path | None,
    samples_16k: np.ndarray,
    speaker: str | int | None = None,
    seed: int = 0,
    temperature: float = 0.0,
    top_k: int | None = None,
    progress: bool = False,
    threads: int = 1,
    *,
    vad=True,
    idle=True,
    expressiveness: float = 1.0,
    hold: CodeHold | None = None,
) -> dict[str, np.ndarray]:
    """Motion for a whole clip: dict(poses (T, 165), trans (T, 3), expressions (T, 100)) float32,
    T = floor(len * 30 / 16000), plus ``codes`` (windows,) int64 and, with the VAD on,
    ``speech_prob`` (T,) float32 and ``gesture_weight`` (T,) float32 (the idle stage's blend
    weight w: 0 = idle pose, 1 = the model's pose; None-free only when idle is on), and the face
    stage's ``visemes`` (T, 5), ``blink`` (T, 2), ``mouth_open`` (T,) (gaze in the eye joints).

    model: a runner, an exported model directory, a training run folder, or None (the bundled
    model). vad, idle, expressiveness: as ``MotionEngine``'s. Equal (to float rounding) to
    streaming the same samples through ``MotionEngine`` with the same speaker, seed,
    temperature, top_k, hold, vad, idle and expressiveness. hold: the code hold (None = the
    model's own, ``ModelMeta.hold``).
    """
    runner = _runner_for(model, threads)
    meta = runner.meta
    spk = resolve_speaker(meta, speaker)
    temperature, top_k = _check_decoding(meta, temperature, top_k)
    hold = meta.hold if hold is None else hold
    x = _check_samples(samples_16k)
    if vad is False and idle is not False:
        raise InputError("the idle needs the voice-activity detector: pass vad=True or idle=False")
    shaper = _open_shaper(idle, expressiveness, int(seed))
    probs = None
    if vad is not False:
        from speechact.model import vad as vad_mod

        backend = _default_vad_backend() if vad is True else vad
        lag = _vad_lag(meta.features, int(backend.window_samples))
        with _VAD_LOCK:  # one shared detector session: one clip at a time
            probs = vad_mod.speech_probabilities(x, backend, lag_samples=lag)
        probs = np.clip(probs, 0.0, 1.0).astype(np.float32)
    total = num_frames(x.shape[0])
    d = meta.lookahead_windows  # code n sees audio window n + d: d more windows of silence
    pad = padding_samples(x.shape[0], meta.w_m, meta.features, extra_windows=d)
    feats = mfcc_frames(np.concatenate([x, np.zeros(pad, np.float32)]) if pad else x, meta.features)
    w_m = meta.w_m
    windows = -(-total // w_m)
    audio = feats[: (windows + d) * w_m]  # the translator's input, d windows ahead
    feats = feats[: windows * w_m]  # (windows * w_m, F)
    rng = np.random.Generator(np.random.PCG64(int(seed)))
    state, dec_cache, face_cache = _zeros_state(meta)
    codes = np.empty(windows, np.int64)
    prev = meta.bos if temperature == 0 else int(rng.integers(meta.num_codes))  # as MotionEngine.reset
    run = 0  # windows in a row that chose prev (0: no code yet)
    steps = range(windows)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=windows, desc="generate", unit="window", leave=False)
    for m in range(d):  # lookahead warm-up: the audio windows no code uses
        state = runner.translator_warmup(audio[m * w_m : (m + 1) * w_m], state)
    for i in steps:
        cos, sin = rotary_cos_sin(i, meta.head_dim, meta.rotary_base)
        window = audio[(i + d) * w_m : (i + d + 1) * w_m]
        logits, state = runner.translator_step(window, spk, prev, state, cos, sin)
        code = sample_code(hold.apply(logits, prev, run), temperature, top_k, rng)
        run = run + 1 if code == prev and run else 1
        codes[i] = prev = code
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    poses, trans, expressions, weights = [], [], [], []
    if probs is not None:
        probs_padded = np.zeros(windows * w_m, np.float32)  # past the audio: non-speech
        probs_padded[:total] = probs
    if shaper is not None:
        levels_padded = np.full(windows * w_m, LEVEL_FLOOR_DB)  # past the audio: silence
        levels_padded[:total] = frame_levels_db(x)[:total]
    for a in range(0, windows, OFFLINE_PIECE_WINDOWS):
        b = min(windows, a + OFFLINE_PIECE_WINDOWS)
        points, dec_cache = runner.decode(codes[a:b], dec_cache)
        p, t = runner.points_to_smplx(points)
        jaw, e, face_cache = runner.face(feats[a * w_m : b * w_m], spk, face_cache)
        p = np.array(p, np.float32)
        p[:, layout.JAW] = jaw
        t = np.asarray(t, np.float32)
        if shaper is not None:
            # the engine's per-window call, over many windows at once: elementwise, same bits
            sl = slice(a * w_m, b * w_m)
            p, t, w = shaper.process(p, t, probs_padded[sl], levels_padded[sl])
            weights.append(w.astype(np.float32))
        poses.append(p)
        trans.append(t)
        expressions.append(np.asarray(e, np.float32))
    out = {
        "poses": np.concatenate(poses)[:total],
        "trans": np.concatenate(trans)[:total],
        "expressions": np.concatenate(expressions)[:total],
        "codes": codes,
    }
    if probs is not None:
        out["speech_prob"] = probs
    if weights:
        out["gesture_weight"] = np.concatenate(weights)[:total]
    out.update(face_arrays(x, out["poses"], probs, int(seed)))  # gaze into poses; visemes, blink, mouth
    return out


_VAD_BACKENDS: list = []
_VAD_LOCK = threading.Lock()


def _default_vad_backend():
    """One Silero session for the offline calls of this process (``speech_probabilities``
    resets its state before each clip)."""
    if not _VAD_BACKENDS:
        from speechact.model import vad

        _VAD_BACKENDS.append(vad.SileroOnnxBackend())
    return _VAD_BACKENDS[0]
