"""Room noise: the non-speech a real microphone hears (issue #11), and the test clip that
alternates it with speech (``room_noise_clip``).
"""

from __future__ import annotations

import numpy as np

from speechact.errors import InputError
from speechact.model import metrics

# The room-noise test clip (:func:`room_noise_clip`): levels are RMS in dB relative to 1.0 (a
# full-scale square wave; a full-scale sine is -3 dBFS); speech pieces keep their own level.
NOISE_STRETCH_S = 4.0  # each non-speech stretch: 1 s of settling + 3 s scored
PINK_LOW_HZ = 20.0  # pink noise is 1/f from here up to 8 kHz (flat below, no DC)
MAINS_HZ = 50.0
MAINS_HARMONICS = 5  # 50, 100, ..., 250 Hz with amplitudes 1/k
HUM_DBFS = -50.0
CLICK_PEAK_DBFS = -20.0  # each keystroke peaks here: clearly audible against the -50 dBFS noise
CLICK_RATE_HZ = 6.0  # mean keystrokes per second (exponential gaps, at least 60 ms apart)
CLICK_DECAY_MS = 4.0  # burst envelope exp(-t / decay), 20 ms long, 3 kHz resonance
NOISE_STRETCHES = (
    ("digital_silence", None),
    ("pink_-60dBFS", -60.0),
    ("pink_-50dBFS", -50.0),
    ("mains_hum_-50dBFS", None),
    ("keyboard_clicks", None),
)


def _scale_to_dbfs(x: np.ndarray, level_dbfs: float) -> np.ndarray:
    rms = float(np.sqrt(np.mean(x.astype(np.float64) ** 2)))
    return (x * (10.0 ** (level_dbfs / 20.0) / rms)).astype(np.float32) if rms > 0 else x.astype(np.float32)


def pink_noise(n_samples: int, level_dbfs: float, seed: int = 0) -> np.ndarray:
    """Pink (1/f power) noise, ``n_samples`` at 16 kHz, RMS ``level_dbfs``: seeded white noise
    shaped in the frequency domain by 1/sqrt(f) above ``PINK_LOW_HZ`` (flat below, DC removed)."""
    rng = np.random.default_rng(seed)
    spec = np.fft.rfft(rng.standard_normal(n_samples))
    f = np.fft.rfftfreq(n_samples, 1.0 / metrics.AUDIO_SAMPLE_RATE_HZ)
    spec *= 1.0 / np.sqrt(np.maximum(f, PINK_LOW_HZ))
    spec[0] = 0.0
    return _scale_to_dbfs(np.fft.irfft(spec, n=n_samples), level_dbfs)


def mains_hum(n_samples: int, level_dbfs: float = HUM_DBFS, mains_hz: float = MAINS_HZ) -> np.ndarray:
    """Mains hum: ``mains_hz`` and its first ``MAINS_HARMONICS`` multiples, amplitude 1/k, RMS
    ``level_dbfs``."""
    t = np.arange(n_samples) / metrics.AUDIO_SAMPLE_RATE_HZ
    x = sum(np.sin(2 * np.pi * k * mains_hz * t) / k for k in range(1, MAINS_HARMONICS + 1))
    return _scale_to_dbfs(np.asarray(x), level_dbfs)


def keyboard_clicks(n_samples: int, seed: int = 0) -> np.ndarray:
    """Keystroke-like transients in silence: 20 ms bursts (white noise plus a 3 kHz ring under an
    exp(-t / ``CLICK_DECAY_MS``) envelope) peaking at ``CLICK_PEAK_DBFS``, at exponential gaps
    of mean 1 / ``CLICK_RATE_HZ`` (at least 60 ms), seeded."""
    sr = metrics.AUDIO_SAMPLE_RATE_HZ
    rng = np.random.default_rng(seed)
    out = np.zeros(n_samples, np.float64)
    n_burst = int(0.020 * sr)
    t = np.arange(n_burst) / sr
    env = np.exp(-t / (CLICK_DECAY_MS / 1000.0))
    peak = 10.0 ** (CLICK_PEAK_DBFS / 20.0)
    pos = int(rng.exponential(sr / CLICK_RATE_HZ))
    while pos < n_samples:
        burst = env * (
            rng.standard_normal(n_burst) + 2.0 * np.sin(2 * np.pi * 3000.0 * t + rng.uniform(0, 6.28))
        )
        burst *= peak / np.abs(burst).max()
        m = min(n_burst, n_samples - pos)
        out[pos : pos + m] += burst[:m]
        pos += max(int(0.060 * sr), int(rng.exponential(sr / CLICK_RATE_HZ)))
    return out.astype(np.float32)


def noise_stretch(name: str, n_samples: int, seed: int = 0) -> np.ndarray:
    """One of ``NOISE_STRETCHES`` by name, ``n_samples`` long."""
    levels = dict(NOISE_STRETCHES)
    if name not in levels:
        raise InputError(f"noise stretch {name!r}: expected one of {sorted(levels)}")
    if name == "digital_silence":
        return np.zeros(n_samples, np.float32)
    if name.startswith("pink_"):
        return pink_noise(n_samples, levels[name], seed)
    if name.startswith("mains_hum"):
        return mains_hum(n_samples)
    return keyboard_clicks(n_samples, seed)


def room_noise_clip(
    speech: np.ndarray, stretch_s: float = NOISE_STRETCH_S, seed: int = 0
) -> tuple[np.ndarray, list[dict]]:
    """The issue's test clip: ``speech`` (16 kHz) cut into ``len(NOISE_STRETCHES) + 1`` equal
    pieces with a non-speech stretch of ``stretch_s`` between each two (digital silence, pink
    noise at -60 and -50 dBFS, mains hum, keyboard clicks, in that order).

    Returns (audio, parts): parts are dicts ``{"kind": "speech" | a stretch name, "start_s",
    "end_s"}`` on the clip's clock.
    """
    x = np.asarray(speech, dtype=np.float32).reshape(-1)
    sr = metrics.AUDIO_SAMPLE_RATE_HZ
    n_pieces = len(NOISE_STRETCHES) + 1
    if x.shape[0] < n_pieces * sr // 2:
        raise InputError(
            f"the noise test needs at least {n_pieces * 0.5:.1f} s of speech, got {x.shape[0] / sr:.2f} s"
        )
    bounds = np.linspace(0, x.shape[0], n_pieces + 1).round().astype(int)
    n_stretch = int(round(stretch_s * sr))
    pieces, parts, at = [], [], 0
    for i in range(n_pieces):
        seg = x[bounds[i] : bounds[i + 1]]
        pieces.append(seg)
        parts.append({"kind": "speech", "start_s": at / sr, "end_s": (at + seg.shape[0]) / sr})
        at += seg.shape[0]
        if i < len(NOISE_STRETCHES):
            name = NOISE_STRETCHES[i][0]
            pieces.append(noise_stretch(name, n_stretch, seed + i))
            parts.append({"kind": name, "start_s": at / sr, "end_s": (at + n_stretch) / sr})
            at += n_stretch
    return np.concatenate(pieces), parts
