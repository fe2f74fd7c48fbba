"""Incremental 64-d MFCC at exactly one frame per 30 fps motion frame (NumPy only).

Framing
-------
Audio is 16 kHz mono float32. The hop is ``SAMPLES_PER_FRAME`` = 16000 / 30 = 533.33 samples:
fractional, so that feature frame ``n`` belongs to motion frame ``n`` forever (an integer hop
of 533 or 535 drifts by a frame every few seconds). Frame ``n`` is anchored at the sample

    c_n = round((n + 0.5) * 16000 / 30)        (``frame_center_sample(n)``, exact integers)

that is, at the middle of motion frame ``n``'s interval [n/30, (n+1)/30) s. Where its window
lies relative to ``c_n`` is ``MfccConfig.framing``:

- ``"causal"`` (the model sizes in config/model/ use it): the window ENDS at the end of motion
  frame ``n``, covering [c_n + 267 - win_length, c_n + 267). 267 samples past the anchor is
  ``ceil((n + 1) * 16000 / 30)``, the first sample of frame ``n + 1``, for every ``n`` (at
  16 kHz / 30 fps ``ceil((n + 1) R) - round((n + 0.5) R)`` is 267 whatever n). So frame ``n``
  is complete the moment motion frame ``n`` has been heard: the lookahead is 267 samples past
  the anchor (16.7 ms), none past the frame's end.
- ``"centered"`` (the default, so that a saved config without the key reads as the framing
  every model before it was trained with): the window is centred on ``c_n`` by librosa's
  convention, [c_n + o, c_n + o + win_length) with ``o = -(n_fft // 2) + (n_fft - win_length)
  // 2`` ([c_n - 1024, c_n + 1024) with the defaults): 1024 samples (64 ms) past the anchor,
  757 past the frame's end.

Samples before 0 are zeros (the stream starts in silence). A stream that has received ``S``
samples has completed frame ``n`` once ``c_n + lookahead_samples(cfg) <= S``; the lookahead
comes from the config (``lookahead_samples``), never a constant, and a latency budget adds it.

Offline
-------
``mfcc_frames(samples)`` returns N = floor(len(samples) * 30 / 16000) frames: one per whole
motion frame covered by the audio. It is ``MfccStream.push(samples)`` followed by ``flush()``:
with the centred framing the windows of the last frames (those with c_n + lookahead > len,
about the last two) see zeros after the end of the audio, exactly as if the stream had been
followed by silence; with the causal framing every frame's window lies inside the audio, so
``flush()`` adds no frame that ``push`` had not already returned. So
any chunking of the same samples gives the same frames (to float rounding, ~1e-12 inside,
float32 out).

Settings
--------
``MfccConfig`` follows SpeechAct's released feature code (torchaudio ``MFCC``: n_fft 2048,
window = n_fft, periodic Hann, 256 HTK mel bands over 0-8000 Hz without area normalisation,
power spectrum, 10*log10, DCT-II with orthonormal scaling, first 64 coefficients, no
pre-emphasis). Two deliberate differences: the hop is 533.33 instead of 535 (locked to 30 fps),
and the log uses a fixed floor instead of torchaudio's ``top_db=80`` clamp, which is relative
to the whole file's maximum and therefore not causal. The floor, 1e-8 in power (-80 dB), lies
below the quietest 0.1 % of mel-band energies in the real speech under tests/data (about -62 dB;
speech peaks reach +35..+47 dB in these units), so it only bounds digital silence and the
zero padding at the ends.

Onset channel
-------------
With ``onset: true`` each frame gets one more value after its ``n_mfcc`` coefficients: the
half-wave-rectified spectral flux of the same log-mel frame the MFCC are computed from,

    onset_n = (1 / n_mels) * sum_m max(0, L_n[m] - L_{n-1}[m])        (dB)

where ``L_n[m] = 10 log10(max(mel power, log_floor_power))`` is band m of frame n, and
``L_{-1}[m] = 10 log10(log_floor_power)`` (-80 dB: the stream starts in silence). It rises where
energy appears (syllable and word onsets, the beats gesture follows) and is 0 in steady sound
and in decays. It is causal (frame n uses frames n-1 and n only), computed in float64 from the
log-mel frames in the stream order, so any chunking of the samples gives the same values, and
the mean over bands keeps its scale independent of ``n_mels`` (0 in silence, about 1-10 dB at
speech onsets, at most 80 + the loudest band's dB for a click after digital silence).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from speechact.errors import InputError
from speechact.model.body.layout import MOTION_FPS

SAMPLE_RATE_HZ = 16000
SAMPLES_PER_FRAME = SAMPLE_RATE_HZ / MOTION_FPS  # 533.33..., fractional on purpose
# Frame centres and counts are computed in exact integer arithmetic from these two rates.
assert isinstance(MOTION_FPS, int) and 0 < MOTION_FPS < SAMPLE_RATE_HZ

_MEL_SCALES = ("htk", "slaney")
_MEL_NORMS = (None, "slaney")
_DCT_NORMS = (None, "ortho")
_FRAMINGS = ("centered", "causal")


@dataclass(frozen=True)
class MfccConfig:
    """MFCC settings (saved with checkpoints and ONNX exports; see the module docstring).

    n_mfcc: coefficients kept (DCT rows 0..n_mfcc-1).
    n_fft: FFT size (samples); win_length <= n_fft is the Hann window's length, centred in it.
    n_mels, fmin_hz, fmax_hz, mel_scale ("htk" | "slaney"), mel_norm (None | "slaney" area norm).
    log_floor_power: fixed floor of the mel power before 10*log10 (no file-relative clamp).
    preemphasis: coefficient a of y[t] = x[t] - a x[t-1] (0 = off; x[-1] = 0).
    dct_type: 2 (the only one supported); dct_norm: "ortho" | None (unscaled DCT-II, x2 as scipy).
    onset: append the onset strength (see the module docstring) as value ``n_mfcc`` of every
    frame, so frames have ``num_features = n_mfcc + 1`` values (False: ``n_mfcc``, as before).
    framing: "causal" (frame n's window ends at the end of motion frame n: 267 samples of
    lookahead) | "centered" (the window is centred on the frame: n_fft // 2 samples of lookahead;
    the default, so that configs saved before the key existed load unchanged).
    """

    n_mfcc: int = 64
    n_fft: int = 2048
    win_length: int = 2048
    n_mels: int = 256
    fmin_hz: float = 0.0
    fmax_hz: float = 8000.0
    mel_scale: str = "htk"
    mel_norm: str | None = None
    log_floor_power: float = 1e-8
    preemphasis: float = 0.0
    dct_type: int = 2
    dct_norm: str | None = "ortho"
    onset: bool = False
    framing: str = "centered"

    def __post_init__(self) -> None:
        def bad(name: str, expected: str) -> InputError:
            return InputError(f"MfccConfig.{name} = {getattr(self, name)!r}: expected {expected}")

        for name in ("n_mfcc", "n_fft", "win_length", "n_mels", "dct_type"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
                raise bad(name, "an integer")
        if self.framing not in _FRAMINGS:
            raise bad("framing", f"one of {_FRAMINGS}")
        if self.n_fft < 16:
            raise bad("n_fft", ">= 16")
        if not 2 <= self.win_length <= self.n_fft:
            raise bad("win_length", f"between 2 and n_fft = {self.n_fft}")
        if self.window_offset_samples + self.win_length < _FRAME_END_AFTER_CENTER:
            raise bad(
                "win_length",
                f"a window reaching at least {_FRAME_END_AFTER_CENTER} samples past the frame centre "
                "(the end of its own motion frame)",
            )
        if self.n_mels < 1:
            raise bad("n_mels", ">= 1")
        if not 1 <= self.n_mfcc <= self.n_mels:
            raise bad("n_mfcc", f"between 1 and n_mels = {self.n_mels}")
        if not 0.0 <= self.fmin_hz < self.fmax_hz <= SAMPLE_RATE_HZ / 2:
            raise InputError(
                f"MfccConfig.fmin_hz, fmax_hz = {self.fmin_hz!r}, {self.fmax_hz!r}: expected "
                f"0 <= fmin_hz < fmax_hz <= {SAMPLE_RATE_HZ // 2}"
            )
        if self.mel_scale not in _MEL_SCALES:
            raise bad("mel_scale", f"one of {_MEL_SCALES}")
        if self.mel_norm not in _MEL_NORMS:
            raise bad("mel_norm", f"one of {_MEL_NORMS}")
        if not (np.isfinite(self.log_floor_power) and self.log_floor_power > 0):
            raise bad("log_floor_power", "a finite number > 0")
        if not 0.0 <= self.preemphasis < 1.0:
            raise bad("preemphasis", "0 <= a < 1 (0 = off)")
        if self.dct_type != 2:
            raise bad("dct_type", "2")
        if self.dct_norm not in _DCT_NORMS:
            raise bad("dct_norm", f"one of {_DCT_NORMS}")
        if not isinstance(self.onset, bool):
            raise bad("onset", "true or false")

    def to_dict(self) -> dict:
        """Plain JSON-able dict of every field."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "MfccConfig") -> MfccConfig:
        """Build from a dict; unknown keys raise ``InputError`` naming ``source``, the key and
        the allowed names. Missing keys take the defaults."""
        if not isinstance(d, dict):
            raise InputError(f"{source}: MFCC settings must be a mapping, got {type(d).__name__}")
        allowed = [f.name for f in fields(cls)]
        for key in d:
            if key not in allowed:
                raise InputError(f"{source}: unknown MFCC setting {key!r} (allowed: {', '.join(allowed)})")
        try:
            return cls(**d)
        except InputError as e:
            raise InputError(f"{source}: {e}") from e

    @property
    def num_features(self) -> int:
        """Values per frame: ``n_mfcc``, plus 1 with the onset channel."""
        return self.n_mfcc + int(self.onset)

    @property
    def window_offset_samples(self) -> int:
        """First window sample relative to the frame's anchor ``c_n`` (negative)."""
        if self.framing == "causal":
            return _FRAME_END_AFTER_CENTER - self.win_length
        return -(self.n_fft // 2) + (self.n_fft - self.win_length) // 2


def frame_center_sample(n):
    """Centre sample index of frame ``n`` (int or integer array): round((n + 0.5) * 16000/30)."""
    n = np.asarray(n, dtype=np.int64) if not isinstance(n, int) else n
    return ((2 * n + 1) * SAMPLE_RATE_HZ + MOTION_FPS) // (2 * MOTION_FPS)


# Samples from frame n's centre to the end of its motion frame, ceil((n+1) * 16000/30) - c_n
# (the first sample of frame n + 1): 267 for every n at 16 kHz / 30 fps (the framings repeat
# every 30 frames). Every window must reach that far, so that a frame never completes before its
# motion frame has been heard (and push never runs ahead of num_frames); the causal window ends
# exactly there.
_FRAME_ENDS_AFTER_CENTER = {
    -(-((n + 1) * SAMPLE_RATE_HZ) // MOTION_FPS) - frame_center_sample(n) for n in range(MOTION_FPS)
}
assert len(_FRAME_ENDS_AFTER_CENTER) == 1, "the causal framing assumes one frame-end offset"
_FRAME_END_AFTER_CENTER = _FRAME_ENDS_AFTER_CENTER.pop()


def lookahead_samples(cfg: MfccConfig | None = None) -> int:
    """Samples needed after a frame's anchor ``c_n``: frame n is complete once c_n + this many
    samples have arrived. From the config: 267 (16.7 ms, the end of the motion frame) with
    ``framing: causal``, n_fft // 2 = 1024 (64 ms) with the default centred framing. Add it to
    the latency budget."""
    cfg = cfg or MfccConfig()
    return cfg.window_offset_samples + cfg.win_length


def num_frames(n_samples: int) -> int:
    """Frames ``mfcc_frames`` returns for ``n_samples`` samples: floor(n_samples * 30 / 16000)."""
    return (int(n_samples) * MOTION_FPS) // SAMPLE_RATE_HZ


def frames_complete(n_samples: int, cfg: MfccConfig | None = None) -> int:
    """Frames ``MfccStream.push`` has returned after ``n_samples`` samples in total (no flush)."""
    avail = int(n_samples) - lookahead_samples(cfg)
    # c_n <= avail  <=>  ((2n+1) SR + FPS) // (2 FPS) <= avail  <=>  2n SR < 2 FPS avail + FPS - SR;
    # the count of such n >= 0 is the ceiling of the right side over 2 SR.
    num = 2 * MOTION_FPS * avail + MOTION_FPS - SAMPLE_RATE_HZ
    return 0 if num <= 0 else -(-num // (2 * SAMPLE_RATE_HZ))


def frame_last_sample(n: int, cfg: MfccConfig | None = None) -> int:
    """Index of the last sample frame ``n`` depends on (its arrival time drives latency)."""
    return frame_center_sample(n) + lookahead_samples(cfg) - 1


def _hz_to_mel(f_hz: np.ndarray, scale: str) -> np.ndarray:
    f_hz = np.asarray(f_hz, dtype=np.float64)
    if scale == "htk":
        return 2595.0 * np.log10(1.0 + f_hz / 700.0)
    # Slaney (Auditory Toolbox): linear below 1 kHz (3 bands per 200 Hz), log above.
    f_lin, min_log_hz = 200.0 / 3, 1000.0
    min_log_mel, logstep = min_log_hz / f_lin, np.log(6.4) / 27.0
    return np.where(
        f_hz >= min_log_hz,
        min_log_mel + np.log(np.maximum(f_hz, min_log_hz) / min_log_hz) / logstep,
        f_hz / f_lin,
    )


def _mel_to_hz(m: np.ndarray, scale: str) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if scale == "htk":
        return 700.0 * (10.0 ** (m / 2595.0) - 1.0)
    f_lin, min_log_hz = 200.0 / 3, 1000.0
    min_log_mel, logstep = min_log_hz / f_lin, np.log(6.4) / 27.0
    return np.where(m >= min_log_mel, min_log_hz * np.exp(logstep * (m - min_log_mel)), f_lin * m)


def mel_filterbank(cfg: MfccConfig) -> np.ndarray:
    """(n_fft // 2 + 1, n_mels) float64 triangular filters on the power spectrum's bins.

    Band edges are n_mels + 2 points equally spaced on the mel scale between fmin and fmax;
    each triangle rises from edge i to i+1 and falls to i+2, evaluated at the bin frequencies.
    mel_norm="slaney" scales each triangle by 2 / (its width in Hz) (equal area).
    """
    bins_hz = np.arange(cfg.n_fft // 2 + 1) * (SAMPLE_RATE_HZ / cfg.n_fft)  # (F,)
    m_lo, m_hi = _hz_to_mel(cfg.fmin_hz, cfg.mel_scale), _hz_to_mel(cfg.fmax_hz, cfg.mel_scale)
    edges_hz = _mel_to_hz(np.linspace(m_lo, m_hi, cfg.n_mels + 2), cfg.mel_scale)  # (M+2,)
    lo, mid, hi = edges_hz[:-2, None], edges_hz[1:-1, None], edges_hz[2:, None]  # (M,1) each
    rise = (bins_hz[None, :] - lo) / (mid - lo)  # (M, F)
    fall = (hi - bins_hz[None, :]) / (hi - mid)  # (M, F)
    fb = np.maximum(0.0, np.minimum(rise, fall))  # (M, F)
    if cfg.mel_norm == "slaney":
        fb *= 2.0 / (hi - lo)
    return np.ascontiguousarray(fb.T)  # (F, M)


def dct_matrix(cfg: MfccConfig) -> np.ndarray:
    """(n_mels, n_mfcc) float64 DCT-II basis: mfcc = log_mel @ this.

    Unscaled: X_k = 2 sum_m x_m cos(pi k (2m + 1) / (2M)) (scipy's convention);
    "ortho": times sqrt(1 / (4M)) for k = 0 and sqrt(1 / (2M)) otherwise.
    """
    m = cfg.n_mels
    k = np.arange(cfg.n_mfcc)[None, :]  # (1, K)
    i = np.arange(m)[:, None]  # (M, 1)
    basis = 2.0 * np.cos(np.pi * k * (2 * i + 1) / (2 * m))  # (M, K)
    if cfg.dct_norm == "ortho":
        scale = np.full(cfg.n_mfcc, np.sqrt(1.0 / (2 * m)))
        scale[0] = np.sqrt(1.0 / (4 * m))
        basis *= scale[None, :]
    return basis


def hann_window(length: int) -> np.ndarray:
    """Periodic Hann window (the STFT convention of librosa, scipy and torchaudio), float64."""
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(length) / length)


class MfccStream:
    """Incremental MFCC: ``push`` samples in any chunking, get the frames that became complete.

    ``push(samples) -> (k, num_features) float32``: the frames whose window's last sample has now
    arrived (k may be 0). ``flush() -> (k, n_mfcc)``: the remaining frames up to
    ``num_frames(total samples)``, their windows padded with zeros past the end; the stream is
    then finished until ``reset()``. Memory is bounded whatever the input length (long pushes
    are processed in pieces; samples no frame needs any more are dropped).
    """

    # Frames computed per batch: bounds the (batch, win_length) work array.
    BATCH_FRAMES = 32

    def __init__(self, cfg: MfccConfig | None = None) -> None:
        self.cfg = cfg = cfg or MfccConfig()
        self._start = cfg.window_offset_samples  # window start relative to the centre
        self._lookahead = lookahead_samples(cfg)
        # The filterbank is ~99 % zeros (each bin feeds at most two triangles), so it is applied
        # in sparse form: its nonzeros sorted by filter, summed per filter with reduceat. That is
        # ~100x fewer operations than a dense (F, M) product, and the sum order per filter is
        # fixed, whatever the number of frames in a batch.
        fb = mel_filterbank(cfg)  # (F, M)
        mel_idx, bin_idx = np.nonzero(fb.T)  # row-major over (M, F): sorted by filter
        if bin_idx.size == 0:
            raise InputError(
                f"MfccConfig: no mel filter covers an FFT bin ({cfg.fmin_hz}-{cfg.fmax_hz} Hz is too "
                f"narrow for n_fft = {cfg.n_fft})"
            )
        self._mel_bins = bin_idx  # (nnz,)
        self._mel_weights = fb[bin_idx, mel_idx]  # (nnz,)
        counts = np.bincount(mel_idx, minlength=cfg.n_mels)  # (M,)
        self._mel_starts = np.minimum(np.concatenate([[0], np.cumsum(counts)[:-1]]), max(0, bin_idx.size - 1))
        self._mel_empty = counts == 0  # (M,) filters narrower than a bin: always at the floor
        self._dct = dct_matrix(cfg)  # (M, K)
        self._window = hann_window(cfg.win_length)  # (W,)
        self._work = np.empty((self.BATCH_FRAMES, cfg.win_length), np.float64)
        self._piece = self.BATCH_FRAMES * SAMPLE_RATE_HZ // MOTION_FPS  # samples per internal piece
        # Holds stream samples [buf_first, buf_first + buf_len); capacity covers a piece plus
        # one window of history, so the steady state never reallocates.
        self._buf = np.zeros(self._piece + 2 * cfg.win_length + 1024, np.float64)
        self.reset()

    def reset(self) -> None:
        """Forget all audio: the next push starts a new stream at sample 0."""
        # The buffer starts at the first window's start when that is before sample 0 (zeros).
        self._buf_first = min(0, self._start + frame_center_sample(0))
        self._buf_len = max(0, -self._buf_first)
        self._buf[: self._buf_len] = 0.0
        self._received = 0
        self._next = 0
        self._last_x = 0.0  # previous input sample, for pre-emphasis
        # log-mel of the previous frame, for the onset channel (frame -1: silence at the floor)
        self._prev_logmel = np.full(self.cfg.n_mels, 10.0 * np.log10(self.cfg.log_floor_power))
        self._finished = False

    @property
    def samples_received(self) -> int:
        """Samples pushed since the last reset."""
        return self._received

    @property
    def frames_emitted(self) -> int:
        """Frames returned since the last reset (= index of the next frame)."""
        return self._next

    def push(self, samples: np.ndarray) -> np.ndarray:
        """Add 16 kHz mono samples (1-D, finite); return the newly complete frames (k, n_mfcc)."""
        if self._finished:
            raise RuntimeError("MfccStream.push after flush(): call reset() to start a new stream")
        x = np.asarray(samples)
        if x.ndim != 1:
            raise ValueError(f"MfccStream.push expects 1-D mono samples, got shape {x.shape}")
        if x.size and not np.isfinite(x).all():
            i = int(np.flatnonzero(~np.isfinite(x))[0])
            raise InputError(f"audio has a NaN/inf sample at stream sample {self._received + i}")
        out = []
        for p in range(0, x.shape[0], self._piece):
            self._append(x[p : p + self._piece])
            stop = frames_complete(self._received, self.cfg)
            out.append(self._emit(stop))
        return self._join(out)

    def flush(self) -> np.ndarray:
        """Emit the frames left up to floor(samples * 30 / 16000), zero-padding past the end."""
        if self._finished:
            raise RuntimeError("MfccStream.flush called twice: call reset() to start a new stream")
        self._finished = True
        stop = num_frames(self._received)
        if stop <= self._next:
            return self._join([])
        need = frame_center_sample(stop - 1) + self._start + self.cfg.win_length
        pad = need - (self._buf_first + self._buf_len)
        out = []
        if pad > 0:
            self._append(np.zeros(pad), count=False)
        out.append(self._emit(stop))
        return self._join(out)

    def _join(self, parts: list[np.ndarray]) -> np.ndarray:
        parts = [p for p in parts if p.shape[0]]
        if not parts:
            return np.zeros((0, self.cfg.num_features), np.float32)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def _append(self, x: np.ndarray, count: bool = True) -> None:
        n = x.shape[0]
        if n == 0:
            return
        # Drop samples before the next frame's window: no frame will read them again.
        keep_from = frame_center_sample(self._next) + self._start - self._buf_first
        if keep_from > 0:
            keep_from = min(keep_from, self._buf_len)
            self._buf[: self._buf_len - keep_from] = self._buf[keep_from : self._buf_len]
            self._buf_first += keep_from
            self._buf_len -= keep_from
        if self._buf_len + n > self._buf.shape[0]:
            grown = np.zeros(max(2 * self._buf.shape[0], self._buf_len + n), np.float64)
            grown[: self._buf_len] = self._buf[: self._buf_len]
            self._buf = grown
        dst = self._buf[self._buf_len : self._buf_len + n]
        if count and self.cfg.preemphasis:
            a = self.cfg.preemphasis
            dst[0] = float(x[0]) - a * self._last_x
            np.subtract(x[1:], a * x[:-1].astype(np.float64), out=dst[1:])
            self._last_x = float(x[-1])
        else:
            dst[:] = x
        self._buf_len += n
        if count:
            self._received += n

    def _emit(self, stop: int) -> np.ndarray:
        """Compute frames self._next .. stop-1 (their windows must be in the buffer)."""
        parts = []
        while self._next < stop:
            n1 = min(stop, self._next + self.BATCH_FRAMES)
            k = n1 - self._next
            first = frame_center_sample(np.arange(self._next, n1)) + self._start - self._buf_first  # (k,)
            frames = self._work[:k]  # (k, W)
            w = self.cfg.win_length
            for j, f in enumerate(first.tolist()):
                frames[j] = self._buf[f : f + w]
            frames *= self._window[None, :]
            spec = np.fft.rfft(frames, n=self.cfg.n_fft, axis=1)  # (k, F) complex
            power = spec.real**2 + spec.imag**2  # (k, F)
            terms = power[:, self._mel_bins] * self._mel_weights[None, :]  # (k, nnz)
            mel = np.add.reduceat(terms, self._mel_starts, axis=1)  # (k, M)
            mel[:, self._mel_empty] = 0.0
            np.maximum(mel, self.cfg.log_floor_power, out=mel)
            logmel = 10.0 * np.log10(mel)  # (k, M) dB
            coeffs = logmel @ self._dct  # (k, K)
            if self.cfg.onset:
                prev = np.concatenate([self._prev_logmel[None], logmel[:-1]])  # (k, M)
                flux = np.maximum(logmel - prev, 0.0).mean(axis=1)  # (k,) dB
                self._prev_logmel = logmel[-1].copy()
                coeffs = np.concatenate([coeffs, flux[:, None]], axis=1)  # (k, K + 1)
            parts.append(coeffs.astype(np.float32))
            self._next = n1
        return self._join(parts)


def mfcc_frames(samples: np.ndarray, cfg: MfccConfig | None = None) -> np.ndarray:
    """Offline MFCC of a whole clip: (floor(len * 30 / 16000), num_features) float32.

    Exactly ``MfccStream(cfg).push(samples)`` followed by ``flush()``; the last frames' windows
    see zeros past the end of the audio (see the module docstring).
    """
    stream = MfccStream(cfg)
    head = stream.push(samples)
    tail = stream.flush()
    return np.concatenate([head, tail]) if tail.shape[0] else head
