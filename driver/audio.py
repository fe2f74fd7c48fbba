"""Audio sources: 16 kHz mono float32 blocks, each with the ``time.monotonic()`` of its arrival.

Every source has the same small protocol (``AudioSource``): ``blocks()`` yields
``(samples, arrival_s)`` with ``samples`` a fresh (block,) float32 array of ``block_ms`` of audio
(the last block of a finite stream may be shorter) and ``arrival_s`` the monotonic time at which
its last sample reached the process; ``close()`` (idempotent) and ``stats()``.

- ``FileAudioSource``: any file libsndfile decodes (wav, flac, ogg, ...). Channels are averaged;
  other rates are resampled with soxr's streaming ``ResampleStream``. The file is read in fixed
  pieces whatever ``block_ms``, so the 16 kHz samples never depend on the block size. Paced in
  real time (block i is handed out when its last sample would have arrived live) unless
  ``realtime=False``.
- ``StdinAudioSource``: raw 16 kHz mono PCM on a byte stream (stdin by default), float32
  little-endian (``f32le``, the default) or signed 16-bit little-endian (``s16le``).
- ``MicAudioSource``: the microphone via sounddevice (PortAudio), imported only when used;
  ``mic:NAME`` / ``mic:INDEX`` picks the input device (``resolve_device``).

Bad input raises ``InputError`` with one line naming the source and the problem: a file that
does not decode, an empty file or stream, a NaN/inf sample, a rate outside
``INPUT_RATE_RANGE_HZ``, a stream that stops mid-sample, no input device. Clipping (a run of
``CLIP_RUN_SAMPLES`` samples at full scale in one channel) is not an error: it is counted in
``stats()`` and warned about once per source with ``ClippingWarning``.
"""

from __future__ import annotations

import os
import queue
import select
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Protocol

import numpy as np

from speechact.errors import InputError
from speechact.model.features import SAMPLE_RATE_HZ

# Input rates accepted for resampling. soxr itself takes almost any ratio, but below 4 kHz there
# is no speech band left to hear, and above 384 kHz (the highest common ADC rate) a "rate" is
# a broken header; upsampling 1 Hz to 16 kHz would also turn each input sample into 16000.
INPUT_RATE_RANGE_HZ = (4000, 384000)
# Full scale: int16's largest positive value (32767/32768), so that files decoded from 16-bit
# PCM clip at the same level as float files (whose clipped samples sit at +-1.0).
CLIP_LEVEL = 32767 / 32768
CLIP_RUN_SAMPLES = 3
BLOCK_MS_RANGE = (1000 / SAMPLE_RATE_HZ, 10000.0)
# File pieces read per step (input frames): fixed, so resampling never depends on block_ms.
FILE_READ_FRAMES = 8192


@dataclass(frozen=True)
class StdinFormat:
    """A raw PCM sample format for stdin: numpy dtype, bytes a sample, scale to [-1, 1)."""

    name: str
    dtype: str
    sample_bytes: int
    scale: float
    text: str


STDIN_FORMATS = {
    f.name: f
    for f in (
        StdinFormat("f32le", "<f4", 4, 1.0, "float32 little-endian"),
        StdinFormat("s16le", "<i2", 2, 1.0 / 32768, "signed 16-bit little-endian"),
    )
}
DEFAULT_STDIN_FORMAT = "f32le"
# A float32 sample this far above full scale (+60 dB) is not audio: most often 16-bit PCM read
# as float32 (a negative int16 in the high half of a pair becomes ~1e36, a small one NaN).
STDIN_F32_MAX_ABS = 1000.0


class ClippingWarning(UserWarning):
    """The audio clips: a run of samples at full scale (counted in the source's stats)."""


class AudioSource(Protocol):
    """What the streaming engine reads audio from."""

    def blocks(self) -> Iterator[tuple[np.ndarray, float]]:
        """Yield (samples (n,) float32 at 16 kHz mono, arrival time from time.monotonic())."""
        ...

    def close(self) -> None:
        """Stop reading and release what the source holds (a file, a device); idempotent."""

    def stats(self) -> dict:
        """The source's counters for the run's stats (``blocks``, ``samples``, ``audio_s``, ``status``
        and the source's own)."""


def block_samples(block_ms: float) -> int:
    """Samples in a block of ``block_ms`` at 16 kHz (rounded; at least one)."""
    lo, hi = BLOCK_MS_RANGE
    try:
        ms = float(block_ms)
    except (TypeError, ValueError):
        raise InputError(f"--block-ms must be a number of milliseconds, got {block_ms!r}") from None
    if not (np.isfinite(ms) and lo <= ms <= hi):
        raise InputError(f"--block-ms must be between {lo:g} and {hi:g} ms, got {block_ms!r}")
    return max(1, round(ms * SAMPLE_RATE_HZ / 1000))


class _Checker:
    """Rejects NaN/inf and counts clipping runs, on the raw (frames, channels) input."""

    def __init__(self, name: str, rate_hz: int, channels: int, *, hint: str = "") -> None:
        self.name, self.rate_hz = name, rate_hz
        self.hint = hint  # appended to the NaN/inf message (what the input should have been)
        self.position = 0  # input frames seen
        self.clip_runs = 0
        self.clipped_samples = 0
        self._run = np.zeros(channels, np.int64)  # length of the clipped run open at each channel

    def check(self, x: np.ndarray) -> None:
        """x: (n, channels) float32."""
        n = x.shape[0]
        if n == 0:
            return
        finite = np.isfinite(x)
        if not finite.all():
            i, c = (int(v) for v in np.argwhere(~finite)[0])
            where = self.position + i
            chan = f", channel {c}" if x.shape[1] > 1 else ""
            raise InputError(
                f"{self.name}: NaN/inf sample at {where / self.rate_hz:.3f} s (sample {where}{chan})"
                + self.hint
            )
        clipped = np.abs(x) >= CLIP_LEVEL  # (n, C)
        if clipped.any():
            self._count_runs(clipped)
        else:
            self._run[:] = 0
        self.position += n

    def _count_runs(self, clipped: np.ndarray) -> None:
        n = clipped.shape[0]
        self.clipped_samples += int(clipped.sum())
        before = self.clip_runs
        for c in range(clipped.shape[1]):
            m = clipped[:, c]
            edges = np.diff(np.concatenate([[0], m.view(np.int8), [0]]))
            starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # runs [start, stop)
            lengths = stops - starts
            carried = np.zeros_like(lengths)
            if starts.size and starts[0] == 0:
                carried[0] = self._run[c]  # this run continues one from the previous block
            total = lengths + carried
            # Count a run once: when it first reaches CLIP_RUN_SAMPLES.
            self.clip_runs += int(np.sum((total >= CLIP_RUN_SAMPLES) & (carried < CLIP_RUN_SAMPLES)))
            self._run[c] = total[-1] if stops.size and stops[-1] == n else 0
        if before == 0 and self.clip_runs > 0:
            warnings.warn(
                f"{self.name}: the audio clips (a run of >= {CLIP_RUN_SAMPLES} samples at full scale "
                f"near {self.position / self.rate_hz:.3f} s); counted in stats, not an error",
                ClippingWarning,
                stacklevel=4,
            )


class _Reblocker:
    """Mono pieces at ``rate_hz`` in; 16 kHz blocks of exactly ``block`` samples out."""

    def __init__(self, name: str, rate_hz: int, block: int) -> None:
        lo, hi = INPUT_RATE_RANGE_HZ
        if not lo <= rate_hz <= hi:
            raise InputError(
                f"{name}: sample rate {rate_hz} Hz cannot be resampled to {SAMPLE_RATE_HZ} Hz "
                f"(supported: {lo}-{hi} Hz)"
            )
        self.block = block
        self._resampler = None
        if rate_hz != SAMPLE_RATE_HZ:
            import soxr

            try:
                self._resampler = soxr.ResampleStream(
                    rate_hz, SAMPLE_RATE_HZ, 1, dtype="float32", quality="HQ"
                )
            except Exception as e:
                raise InputError(f"{name}: cannot resample from {rate_hz} Hz ({e})") from e
        self._carry = np.zeros(0, np.float32)

    def held(self) -> float:
        """16 kHz samples fed in but not yet out: soxr's streaming filter holds back 20-30 ms of
        output (its ``delay()``: the output the input so far implies minus what came out); 0
        without resampling. A block's last sample was heard that long before the latest piece's end."""
        return 0.0 if self._resampler is None else float(self._resampler.delay())

    def feed(self, mono: np.ndarray, last: bool = False) -> list[np.ndarray]:
        """Add mono samples (last=True at the end of the stream); return the complete blocks,
        plus the shorter remainder when ``last``."""
        if self._resampler is not None:
            mono = self._resampler.resample_chunk(np.ascontiguousarray(mono, np.float32), last=last)
        x = np.concatenate([self._carry, mono.astype(np.float32, copy=False)]) if self._carry.size else mono
        k = x.shape[0] // self.block
        out = [np.array(x[i * self.block : (i + 1) * self.block], np.float32) for i in range(k)]
        rest = x[k * self.block :]
        if last:
            if rest.size:
                out.append(np.array(rest, np.float32))
            self._carry = np.zeros(0, np.float32)
        else:
            self._carry = np.array(rest, np.float32)
        return out


class _Counters:
    """Shared block/sample counters for stats()."""

    def __init__(self) -> None:
        self.blocks = 0
        self.samples = 0

    def add(self, block: np.ndarray) -> None:
        self.blocks += 1
        self.samples += block.shape[0]

    def as_dict(self) -> dict:
        audio_s = self.samples / SAMPLE_RATE_HZ
        return {
            "blocks": self.blocks,
            "samples": self.samples,
            "audio_s": audio_s,
            "status": f"audio {audio_s:.1f}s",
        }


class FileAudioSource:
    """An audio file as 16 kHz mono blocks, paced in real time unless ``realtime=False``.

    The file is opened and checked here (so a bad file fails before any sink opens); NaN/inf
    samples are found while reading. ``clock``/``sleep`` are injectable for tests.
    """

    def __init__(
        self,
        path: str | Path,
        block_ms: float = 20.0,
        *,
        realtime: bool = True,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        import soundfile as sf

        self.path = Path(path)
        self.block = block_samples(block_ms)
        self.realtime = realtime
        self._clock, self._sleep = clock, sleep
        if not self.path.is_file():
            raise InputError(f"{self.path}: audio file not found")
        try:
            self._file = sf.SoundFile(str(self.path))
        except Exception as e:
            raise InputError(f"{self.path}: audio does not decode ({_one_line(e)})") from e
        try:
            self.rate_hz, self.channels = int(self._file.samplerate), int(self._file.channels)
            if self._file.frames == 0:
                raise InputError(f"{self.path}: audio file is empty (no samples)")
            self._reblock = _Reblocker(str(self.path), self.rate_hz, self.block)
        except BaseException:
            self._file.close()
            raise
        self._check = _Checker(str(self.path), self.rate_hz, self.channels)
        self._count = _Counters()

    def blocks(self) -> Iterator[tuple[np.ndarray, float]]:
        """Yield (block, arrival_s); block i leaves at start + (its last sample + 1) / 16000 s."""
        t0 = self._clock()
        while True:
            try:
                raw = self._file.read(FILE_READ_FRAMES, dtype="float32", always_2d=True)  # (n, C)
            except Exception as e:
                done, why = self._check.position, _one_line(e)
                raise InputError(f"{self.path}: audio does not decode after {done} samples ({why})") from e
            last = raw.shape[0] < FILE_READ_FRAMES
            self._check.check(raw)
            mono = raw[:, 0] if self.channels == 1 else raw.mean(axis=1, dtype=np.float32)
            for block in self._reblock.feed(mono, last=last):
                if self.realtime:
                    due = t0 + (self._count.samples + block.shape[0]) / SAMPLE_RATE_HZ
                    delay = due - self._clock()
                    if delay > 0:
                        self._sleep(delay)
                self._count.add(block)
                yield block, self._clock()
            if last:
                return

    def close(self) -> None:
        """Close the file (idempotent)."""
        self._file.close()

    def stats(self) -> dict:
        """The source's stats: the file, its rate and channels, whether it is resampled and paced in real
        time, clipping, and the block / sample counts with a status line."""
        return {
            "kind": "file",
            "path": str(self.path),
            "input_rate_hz": self.rate_hz,
            "channels": self.channels,
            "resampled": self.rate_hz != SAMPLE_RATE_HZ,
            "realtime": self.realtime,
            "clip_runs": self._check.clip_runs,
            "clipped_samples": self._check.clipped_samples,
            **self._count.as_dict(),
        }


class StdinAudioSource:
    """Raw 16 kHz mono PCM from a byte stream (stdin by default).

    fmt: ``"f32le"`` (float32 little-endian, the default) or ``"s16le"`` (signed 16-bit
    little-endian, scaled by 1/32768). A block is handed out as soon as its last byte arrives.
    End of stream ends the source (after a shorter last block); a stream that ends inside a
    sample, or before any sample, raises ``InputError``, as do a NaN/inf sample and (f32le) a
    sample beyond ``STDIN_F32_MAX_ABS``: each message says the format expected and how to pick
    the other one. With a real file descriptor each wait is bounded by ``idle_timeout_s``
    (None: wait forever): no byte for that long raises ``InputError``. The descriptor is read
    directly (os.read), bypassing the Python-level buffer.
    """

    def __init__(
        self,
        block_ms: float = 20.0,
        stream: BinaryIO | None = None,
        *,
        idle_timeout_s: float | None = 30.0,
        name: str = "stdin",
        fmt: str = DEFAULT_STDIN_FORMAT,
    ) -> None:
        if fmt not in STDIN_FORMATS:
            raise InputError(f"--stdin-format must be one of {', '.join(STDIN_FORMATS)}, got {fmt!r}")
        self.format = STDIN_FORMATS[fmt]
        self.block = block_samples(block_ms)
        self._stream = stream if stream is not None else sys.stdin.buffer
        self.name = name
        self.idle_timeout_s = idle_timeout_s
        try:
            self._fd: int | None = self._stream.fileno()
        except (AttributeError, OSError, ValueError):
            self._fd = None  # an in-memory stream: plain reads, they cannot block
        self._check = _Checker(name, SAMPLE_RATE_HZ, 1, hint=self._hint())
        self._count = _Counters()
        self._closed = False

    def _expected(self) -> str:
        f = self.format
        return f"raw {SAMPLE_RATE_HZ // 1000} kHz mono {f.text} ({f.name}) PCM"

    def _hint(self) -> str:
        """``: expected ...; for 16-bit PCM use --stdin-format s16le`` (or the reverse)."""
        other = (
            "for 16-bit PCM use --stdin-format s16le"
            if self.format.name == "f32le"
            else ("for float32 samples use --stdin-format f32le")
        )
        return f": expected {self._expected()}; {other}"

    def _read_some(self, n: int) -> bytes:
        if self._fd is None:
            read = getattr(self._stream, "read1", self._stream.read)
            return read(n)
        while True:
            if self.idle_timeout_s is not None:
                ready, _, _ = select.select([self._fd], [], [], self.idle_timeout_s)
                if not ready:
                    raise InputError(
                        f"{self.name}: no audio bytes for {self.idle_timeout_s:g} s "
                        f"(expected {self._expected()})"
                    )
            try:
                return os.read(self._fd, n)
            except BlockingIOError:  # a non-blocking descriptor woke without data: wait again
                continue

    def blocks(self) -> Iterator[tuple[np.ndarray, float]]:
        """Yield (block, arrival_s) until end of stream."""
        width = self.format.sample_bytes
        want = width * self.block
        buf = bytearray()
        while True:
            chunk = self._read_some(want - len(buf))
            if not chunk:
                break
            buf += chunk
            if len(buf) == want:
                yield self._emit(bytes(buf))
                buf.clear()
        whole = len(buf) - len(buf) % width
        if whole:
            yield self._emit(bytes(buf[:whole]))
        if len(buf) % width:
            raise InputError(
                f"{self.name}: stream ended mid-sample: {len(buf) % width} trailing byte(s) after "
                f"{self._count.samples} samples ({self.format.name} needs {width} bytes a sample)"
                + self._hint()
            )
        if self._count.samples == 0:
            raise InputError(
                f"{self.name}: no audio: the stream ended before any sample arrived "
                f"(expected {self._expected()})"
            )

    def _emit(self, data: bytes) -> tuple[np.ndarray, float]:
        arrival = time.monotonic()
        f = self.format
        raw = np.frombuffer(data, dtype=f.dtype)  # (n,)
        block = raw.astype(np.float32) if f.scale == 1.0 else raw.astype(np.float32) * np.float32(f.scale)
        self._check.check(block[:, None])
        if f.name == "f32le":
            loud = np.abs(block) > STDIN_F32_MAX_ABS
            if loud.any():
                i = int(np.argmax(loud))
                where = self._count.samples + i
                raise InputError(
                    f"{self.name}: sample {float(block[i]):.3g} at {where / SAMPLE_RATE_HZ:.3f} s "
                    f"(sample {where}) is {STDIN_F32_MAX_ABS:g} times full scale, not audio" + self._hint()
                )
        self._count.add(block)
        return block, arrival

    def close(self) -> None:
        """Nothing to release: stdin belongs to the process (idempotent)."""
        self._closed = True

    def stats(self) -> dict:
        """The source's stats: the stream's name and sample format, clipping, and the block / sample counts
        with a status line."""
        return {
            "kind": "stdin",
            "name": self.name,
            "format": self.format.name,
            "clip_runs": self._check.clip_runs,
            "clipped_samples": self._check.clipped_samples,
            **self._count.as_dict(),
        }


def import_sounddevice(label: str):
    """sounddevice, or ``InputError`` when the PortAudio library is missing."""
    try:
        import sounddevice as sd
    except OSError as e:  # sounddevice raises OSError when the PortAudio library is missing
        raise InputError(
            f"{label}: PortAudio is not available ({_one_line(e)}); install libportaudio2"
        ) from e
    return sd


def parse_device(spec: int | str | None) -> int | str | None:
    """``--audio mic:SPEC`` / ``--play-device SPEC``: None or "" (the default device), an index
    ("3") or a name (substring)."""
    if spec is None or isinstance(spec, int):
        return spec
    spec = spec.strip()
    if not spec:
        return None
    return int(spec) if spec.isdigit() else spec


def resolve_device(sd, spec: int | str | None, kind: str, label: str) -> tuple[int, dict]:
    """(index, info) of the ``kind`` ("input"/"output") device ``spec`` names: None for the
    default, an int index, or a name: a case-insensitive substring of one device's name (an
    exact name wins over substrings). No match, an ambiguous name or a device without ``kind``
    channels is an ``InputError`` of one line that lists the candidates."""
    channels_key = f"max_{kind}_channels"
    try:
        devices = list(sd.query_devices())
    except sd.PortAudioError as e:
        raise InputError(f"{label}: PortAudio cannot list devices ({_one_line(e)})") from e
    usable = [(i, d) for i, d in enumerate(devices) if d[channels_key] > 0]

    def listing(cands) -> str:
        return "; ".join(f"{i}: {d['name']}" for i, d in cands) or "none"

    if not usable:
        raise InputError(f"{label}: no {kind} device (PortAudio finds none; see `speechact devices`)")
    if spec is None:
        try:
            info = sd.query_devices(None, kind)
        except (ValueError, sd.PortAudioError) as e:
            raise InputError(
                f"{label}: no default {kind} device ({_one_line(e)}); pick one of: {listing(usable)}"
            ) from e
        index = info.get("index")
        if index is None:
            index = next(i for i, d in enumerate(devices) if d["name"] == info["name"])
        return int(index), dict(info)
    if isinstance(spec, int):
        if 0 <= spec < len(devices) and devices[spec][channels_key] > 0:
            return spec, dict(devices[spec])
        raise InputError(f"{label}: no {kind} device with index {spec}; {kind} devices: {listing(usable)}")
    want = spec.lower()
    exact = [(i, d) for i, d in usable if d["name"].lower() == want]
    found = exact or [(i, d) for i, d in usable if want in d["name"].lower()]
    if len(found) == 1:
        i, d = found[0]
        return i, dict(d)
    if not found:
        raise InputError(f"{label}: no {kind} device matches {spec!r}; {kind} devices: {listing(usable)}")
    raise InputError(
        f"{label}: {spec!r} matches {len(found)} {kind} devices: {listing(found)}; "
        "give the index or more of the name"
    )


def host_api_name(sd, info: dict) -> str:
    """The name of the PortAudio host API of device ``info`` (a ``sounddevice`` device dict), or ``?`` when
    it cannot be asked."""
    try:
        return str(sd.query_hostapis(info["hostapi"])["name"])
    except Exception:
        return "?"


def device_rate_hz(sd, index: int, info: dict, kind: str) -> int:
    """The rate to open device ``index`` at: 16 kHz when it takes it (no resampling), else its
    default rate. ``kind``: "input" or "output"."""
    check = sd.check_input_settings if kind == "input" else sd.check_output_settings
    try:
        check(device=index, channels=1, dtype="float32", samplerate=SAMPLE_RATE_HZ)
        return SAMPLE_RATE_HZ
    except (ValueError, sd.PortAudioError):
        return int(round(float(info["default_samplerate"])))


class _Recent:
    """The last ``n`` values of a series (bounded for day-long streams) and their percentiles."""

    def __init__(self, n: int = 4096) -> None:
        from collections import deque

        self.values: deque = deque(maxlen=n)

    def add(self, v: float) -> None:
        self.values.append(v)

    def percentiles_ms(self) -> dict:
        if not self.values:
            return {"p50": None, "p99": None, "max": None}
        a = np.asarray(self.values, np.float64) * 1e3
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


# PortAudio's time_info (stream clock) is trusted when the ADC/DAC time it gives lies within this
# of the callback's own time; otherwise (a host API that gives zeros) the callback time is used.
PA_TIME_SANE_S = 2.0


class PaClock:
    """PortAudio's stream clock (``time_info``) moved onto ``time.monotonic()``.

    The offset is the smallest ``monotonic - currentTime`` over the last ``n`` callbacks: a
    Python callback that runs late (the GIL, a busy CPU) only makes that difference larger, so
    the least delayed callback gives the truest offset. PortAudio's clock may be the wall clock
    (ALSA's): a step of it is followed at once when forward, within ``n`` callbacks when back.
    """

    def __init__(self, n: int = 256) -> None:
        from collections import deque

        self._recent: deque = deque(maxlen=n)

    def to_monotonic(self, time_info, field: str, now: float) -> float | None:
        """``time_info.<field>`` (an ADC or DAC time) on the monotonic clock, or None when
        PortAudio gives no usable time (zeros, or further than PA_TIME_SANE_S from now)."""
        try:
            pa_now = float(time_info.currentTime)
            t = float(getattr(time_info, field))
        except (AttributeError, TypeError, ValueError):
            return None
        if not (np.isfinite(pa_now) and np.isfinite(t)) or t <= 0 or abs(pa_now - t) >= PA_TIME_SANE_S:
            return None
        self._recent.append(now - pa_now)
        return t + min(self._recent)


DEFAULT_MIC_LATENCY = "low"
FIRST_BLOCK_TIMEOUT_S = 5.0


class MicAudioSource:
    """The microphone through sounddevice (PortAudio), 16 kHz mono float32 blocks.

    ``device``: None (the default input), an index or a name (case-insensitive substring;
    see ``resolve_device``). Opens the device at 16 kHz when it supports that rate, else at its
    default rate with soxr resampling, with PortAudio's ``latency`` (``"low"`` by default: a
    high-latency input buffers ~85 ms before the callback where a low one buffers ~13 ms).
    ``rate_hz`` opens it at that rate instead (resampled when not 16 kHz).

    PortAudio's callback puts each piece on a bounded queue (about 2 s; a full queue drops the
    piece and counts it) with its arrival time: the time its last sample was at the ADC
    (``time_info.inputBufferAdcTime`` + the piece's length, moved from PortAudio's stream clock
    onto ``time.monotonic()`` by ``PaClock``), so that the latency the engine reports includes
    the device's buffering and any delay of the callback itself. ``input_latency_ms`` in the stats is that
    buffering (callback time - ADC time of the piece's last sample). ``blocks()`` waits
    ``first_block_timeout_s`` for the first piece (a device through ALSA's PulseAudio plugin
    may take 1-2 s to start) and ``queue_timeout_s`` between pieces, and raises ``InputError``
    when the device delivers nothing for that long.
    """

    def __init__(
        self,
        block_ms: float = 20.0,
        device: int | str | None = None,
        *,
        queue_timeout_s: float = 2.0,
        first_block_timeout_s: float = FIRST_BLOCK_TIMEOUT_S,
        latency: str | float = DEFAULT_MIC_LATENCY,
        rate_hz: int | None = None,
    ) -> None:
        self.block = block_samples(block_ms)
        self.block_ms = float(block_ms)
        self.device = parse_device(device)
        self.queue_timeout_s = queue_timeout_s
        self.first_block_timeout_s = max(first_block_timeout_s, queue_timeout_s)
        self.latency = latency
        label = "mic" if self.device is None else f"mic {self.device!r}"
        self.name = label
        sd = import_sounddevice(label)
        self._sd = sd
        self.device_index, info = resolve_device(sd, self.device, "input", label)
        self.device_name = str(info.get("name", device))
        self.host_api = host_api_name(sd, info)
        if rate_hz is not None:
            self.rate_hz = int(rate_hz)
        else:
            self.rate_hz = device_rate_hz(sd, self.device_index, info, "input")
        self._reblock = _Reblocker(label, self.rate_hz, self.block)
        self._check = _Checker(label, self.rate_hz, 1)
        self._count = _Counters()
        self._queue: queue.Queue = queue.Queue(maxsize=max(4, int(np.ceil(2000.0 / self.block_ms))))
        self.dropped_blocks = 0
        self.status_flags = 0
        self.adc_time_used = 0  # callbacks whose arrival came from PortAudio's ADC time
        self._input_latency = _Recent()
        self._pa_clock = PaClock()
        self._stream = None
        self._stream_latency_s: float | None = None
        self._started_s: float | None = None
        self.first_block_s: float | None = None  # start -> first piece, seconds

    def _callback(self, indata, frames, time_info, status) -> None:
        now = time.monotonic()
        if status:
            self.status_flags += 1
        arrival = now
        adc = self._pa_clock.to_monotonic(time_info, "inputBufferAdcTime", now)
        if adc is not None:
            # The ADC time of the piece's first sample + its length: when its last sample was heard.
            arrival = min(now, adc + frames / self.rate_hz)
            self.adc_time_used += 1
        self._input_latency.add(now - arrival)
        try:
            self._queue.put_nowait((indata[:, 0].copy(), arrival, now))
        except queue.Full:
            self.dropped_blocks += 1

    def blocks(self) -> Iterator[tuple[np.ndarray, float]]:
        """Open and start the input stream; yield (block, arrival_s) until ``close()``."""
        sd = self._sd
        try:
            self._stream = sd.InputStream(
                samplerate=self.rate_hz,
                blocksize=max(1, round(self.block_ms * self.rate_hz / 1000)),
                device=self.device_index,
                channels=1,
                dtype="float32",
                latency=self.latency,
                callback=self._callback,
            )
            self._stream_latency_s = float(self._stream.latency)
            self._started_s = time.monotonic()
            self._stream.start()
        except (sd.PortAudioError, ValueError) as e:
            raise InputError(f"{self.name}: cannot open the input stream ({_one_line(e)})") from e
        while self._stream is not None:
            wait = self.queue_timeout_s if self.first_block_s is not None else self.first_block_timeout_s
            try:
                piece, arrival, _ = self._queue.get(timeout=wait)
            except queue.Empty:
                what = "no audio" if self.first_block_s is not None else "no audio at start"
                raise InputError(f"{self.name}: {what} from {self.device_name!r} for {wait:g} s") from None
            if self.first_block_s is None:
                self.first_block_s = time.monotonic() - self._started_s
            self._check.check(piece[:, None])
            out = self._reblock.feed(piece)
            # Block j of k ends (k - 1 - j) blocks + the carried remainder + what the resampler
            # still holds back (heard, not yet out of its filter) before the piece's end.
            rest = self._reblock._carry.shape[0] + self._reblock.held()
            for j, block in enumerate(out):
                self._count.add(block)
                yield block, arrival - (rest + (len(out) - 1 - j) * self.block) / SAMPLE_RATE_HZ

    def close(self) -> None:
        """Abort and close the input stream (idempotent). Abort, not stop: PortAudio's stop waits
        for the device's next buffer, forever when the device delivers nothing (a suspended or
        unplugged microphone)."""
        stream, self._stream = self._stream, None
        if stream is not None:
            try:
                stream.abort()
            finally:
                stream.close()

    def stats(self) -> dict:
        """The source's stats: the device, its host API and rate, the latency setting and the stream's
        reported latency (ms), the measured input latency percentiles (ms), whether ADC timestamps were
        used, the first block's delay, dropped blocks, status flags, clipping, and the counts with a
        status line."""
        lat = self._input_latency.percentiles_ms()
        return {
            "kind": "mic",
            "device": self.device_name,
            "device_index": self.device_index,
            "host_api": self.host_api,
            "input_rate_hz": self.rate_hz,
            "resampled": self.rate_hz != SAMPLE_RATE_HZ,
            "latency_setting": self.latency,
            "stream_latency_ms": None if self._stream_latency_s is None else self._stream_latency_s * 1e3,
            "input_latency_ms": lat,
            "adc_timestamps": self.adc_time_used > 0,
            "first_block_ms": None if self.first_block_s is None else self.first_block_s * 1e3,
            "dropped_blocks": self.dropped_blocks,
            "status_flags": self.status_flags,
            "clip_runs": self._check.clip_runs,
            "clipped_samples": self._check.clipped_samples,
            **self._count.as_dict(),
            "status": f"audio {self._count.samples / SAMPLE_RATE_HZ:.1f}s"
            + ("" if lat["p50"] is None else f" input latency {lat['p50']:.0f}ms"),
        }


def open_audio_source(
    spec: str, block_ms: float = 20.0, *, realtime: bool = True, stdin_format: str | None = None
) -> AudioSource:
    """The source for ``--audio``: "mic" (the default input device), "mic:NAME" or "mic:INDEX"
    (an input device: a case-insensitive part of its name, or its index in `speechact devices`),
    "-" (stdin) or a file path.

    stdin_format: ``--stdin-format`` (``f32le`` when None); given with anything but "-" it is an
    error, since it would silently do nothing."""
    if spec == "-":
        return StdinAudioSource(block_ms, fmt=stdin_format or DEFAULT_STDIN_FORMAT)
    if stdin_format is not None:
        raise InputError(f"--stdin-format applies only to --audio - (stdin), not to --audio {spec}")
    if spec == "mic" or spec.startswith("mic:"):
        return MicAudioSource(block_ms, device=parse_device(spec[4:]) if spec.startswith("mic:") else None)
    return FileAudioSource(spec, block_ms, realtime=realtime)


def load_audio_16k(path: str | Path) -> np.ndarray:
    """A whole file as 16 kHz mono float32: the very samples ``FileAudioSource`` streams."""
    src = FileAudioSource(path, 1000.0, realtime=False)
    try:
        parts = [b for b, _ in src.blocks()]
    finally:
        src.close()
    return np.concatenate(parts) if parts else np.zeros(0, np.float32)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__
