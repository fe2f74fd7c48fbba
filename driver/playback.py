"""Latency-compensated playback: each sample leaves the DAC at its arrival time + a fixed delay.

``Playback(device, delay_s)`` plays the 16 kHz mono float32 blocks a stream pushes
(``push(block, arrival_s)``, ``arrival_s`` being the ``time.monotonic()`` at which the block's
last sample arrived) so that sample i of a block of n leaves the output device at
``arrival_s - (n - 1 - i) / 16000 + delay_s``: the sound is heard together with the motion the
stream presents at the same fixed latency.

How: the pushed audio is laid on one timeline (device-rate samples, index 0 at the first
block's first sample's due time). Blocks follow each other contiguously, so the jitter of
arrival times does not tear the audio; a block whose own due time is more than ``RESYNC_S``
away from where the timeline would put it (the source paused, or its clock drifted) restarts
the timeline there (``resyncs``). PortAudio's callback asks for the samples of one output
buffer; the time its first sample reaches the DAC is ``time_info.outputBufferDacTime``, moved
from PortAudio's stream clock onto the monotonic clock (``speechact.driver.audio.PaClock``),
so the device's output latency is compensated. The output side follows the DAC times the same
way: it plays on contiguously and re-places itself (``resyncs``) after an output underflow
(the device's own timeline restarted), when a DAC time is more than ``RESYNC_S`` off, or when
it stays more than ``DRIFT_S`` off for ``DRIFT_CALLBACKS`` buffers. The callback fills what is
due and silence where nothing is; audio whose time has already passed when it comes (pushed
too late: the delay is smaller than the source's latency plus the device's) is dropped, so the
delay stays fixed (``late_blocks``, ``late_s``). Where the device does not take 16 kHz, soxr
resamples to its default rate.

``stats()``: ``played_s`` (audio played), ``silence_s``, ``underruns`` (PortAudio's
output-underflow flags: the device ran dry), ``late_blocks``/``late_s``, ``resyncs``,
``output_latency_ms`` (DAC time - callback time, percentiles), ``stream_latency_ms`` (the
latency PortAudio reports for the stream) and ``delay_error_ms``: per output buffer, the DAC
time PortAudio gives minus the time the timeline wanted (what the playback itself can see of
its error; a recording of the output measures the rest, see tests/driver/test_playback.py);
``placement_error_ms``: per pushed block, where the contiguous timeline put it minus its own due
time (positive: the sound later than the frames due with it; within ``RESYNC_S`` by
construction, a few ms with a live microphone: tests/driver/test_live_monitor.py).

Nothing here imports torch; sounddevice is imported at ``open()``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from speechact.driver.audio import (
    PaClock,
    _one_line,
    _Recent,
    device_rate_hz,
    host_api_name,
    import_sounddevice,
    parse_device,
    resolve_device,
)
from speechact.errors import InputError
from speechact.model.features import SAMPLE_RATE_HZ

# A pushed block more than this off the contiguous timeline restarts it (a pause or drift), and
# so does an output buffer whose DAC time is this far from where the timeline is.
RESYNC_S = 0.040
# ... or more than DRIFT_S off for DRIFT_CALLBACKS output buffers in a row (the device clock
# drifting from the monotonic one, or a step in the device timeline that was not flagged).
DRIFT_S = 0.004
DRIFT_CALLBACKS = 10
# The output buffer (frames per callback) in seconds: small, so the fill follows the timeline
# closely; the device's buffering (PortAudio's latency) comes on top.
OUTPUT_BLOCK_S = 0.010
# PortAudio's output latency (seconds): the delay compensates whatever the device buffers, so a
# larger buffer costs nothing but headroom in delay_s. Through ALSA's PulseAudio plugin "low"
# (20 ms) underran dozens of times in 3 s, "high" (40 ms) a few times on a busy machine; 100 ms
# leaves the stream's delay (about 230 ms with the bundled model) room for the block and a margin.
DEFAULT_LATENCY = 0.1
DRAIN_TIMEOUT_S = 5.0
# Queued audio beyond this is refused (a producer far ahead of real time, or a stuck device).
MAX_QUEUED_S = 30.0


class Playback:
    """Plays pushed 16 kHz mono blocks at arrival time + ``delay_s`` (see the module docstring).

    ``device``: None (the default output), an index or a (case-insensitive part of a) name,
    as ``--audio mic:NAME`` takes them. ``clock`` must be the clock the arrival times come
    from (``time.monotonic``; injectable for tests). ``rate_hz``: the device rate (None: 16 kHz
    where the device takes it, else its default rate, resampled with soxr). ``latency``:
    PortAudio's output latency setting (compensated; it must stay below ``delay_s`` minus the
    source's own latency, or blocks come late).
    """

    def __init__(
        self,
        device: int | str | None = None,
        delay_s: float = 0.25,
        *,
        clock: Callable[[], float] = time.monotonic,
        latency: str | float = DEFAULT_LATENCY,
        drain_timeout_s: float = DRAIN_TIMEOUT_S,
        rate_hz: int | None = None,
    ) -> None:
        if not (np.isfinite(delay_s) and 0.0 <= delay_s <= 10.0):
            raise InputError(f"playback delay must be between 0 and 10 s, got {delay_s!r}")
        self.device = parse_device(device)
        self.delay_s = float(delay_s)
        self.latency = latency
        self.drain_timeout_s = drain_timeout_s
        self._clock = clock
        self.label = "playback" if self.device is None else f"playback {self.device!r}"
        self.device_name: str | None = None
        self.device_index: int | None = None
        self.host_api: str | None = None
        self._want_rate = rate_hz
        self.rate_hz: int | None = None
        self._stream = None
        self._resampler = None
        self._lock = threading.Lock()
        self._chunks: deque = deque()  # (start index on the timeline, samples at rate_hz)
        self._t0: float | None = None  # monotonic due time of timeline index 0
        self._next_in: int | None = None  # timeline index right after the last pushed sample
        self._play_at: int | None = None  # timeline index of the next output buffer's first frame
        self._queued = 0
        self._last_due_s: float | None = None  # due time of the last pushed sample
        self.pushed_s = 0.0
        self.played = 0  # samples at rate_hz taken from pushed audio
        self.silence = 0
        self.underruns = 0
        self.late_blocks = 0
        self.late = 0  # samples dropped for lateness
        self.resyncs = 0
        self.callbacks = 0
        self.dac_time_used = 0
        self._out_latency = _Recent()
        self._pa_clock = PaClock()
        self._off_run = 0  # consecutive callbacks whose DAC time is off by more than DRIFT_S
        self._error = _Recent()
        self._placement = _Recent()  # per push: where the timeline put the block - its due time
        self._stream_latency_s: float | None = None
        self._closed = False

    # -- opening ------------------------------------------------------------------------------

    def open(self) -> Playback:
        """Pick the device and rate, start the output stream (silence until audio is due)."""
        if self._stream is not None:
            return self
        sd = import_sounddevice(self.label)
        self.device_index, info = resolve_device(sd, self.device, "output", self.label)
        self.device_name = str(info.get("name", self.device))
        self.host_api = host_api_name(sd, info)
        if self._want_rate is not None:
            self.rate_hz = int(self._want_rate)
        else:
            self.rate_hz = device_rate_hz(sd, self.device_index, info, "output")
        if self.rate_hz != SAMPLE_RATE_HZ:
            import soxr

            self._resampler = soxr.ResampleStream(
                SAMPLE_RATE_HZ, self.rate_hz, 1, dtype="float32", quality="HQ"
            )
        try:
            self._stream = sd.OutputStream(
                samplerate=self.rate_hz,
                blocksize=max(1, round(OUTPUT_BLOCK_S * self.rate_hz)),
                device=self.device_index,
                channels=1,
                dtype="float32",
                latency=self.latency,
                callback=self._callback,
            )
            self._stream_latency_s = float(self._stream.latency)
            self._stream.start()
        except (sd.PortAudioError, ValueError) as e:
            self._stream = None
            raise InputError(
                f"{self.label}: cannot open the output stream on {self.device_name!r} ({_one_line(e)})"
            ) from e
        return self

    def __enter__(self) -> Playback:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the producer side --------------------------------------------------------------------

    def push(self, block: np.ndarray, arrival_s: float | None) -> None:
        """Schedule ``block`` (16 kHz mono float32) so its last sample leaves the DAC at
        ``arrival_s + delay_s`` (``arrival_s`` None: now)."""
        if self._stream is None:
            raise RuntimeError("Playback.push before open() or after close()")
        if arrival_s is None:
            arrival_s = self._clock()
        x = np.asarray(block, np.float32).reshape(-1)
        if x.size == 0:
            return
        n16 = x.shape[0]
        self.pushed_s += n16 / SAMPLE_RATE_HZ
        first_due = float(arrival_s) + self.delay_s - (n16 - 1) / SAMPLE_RATE_HZ
        # soxr's streaming filter holds back output (~21 ms at 16 -> 48 kHz; its delay(), in
        # output samples) that belongs before this block: the block's first sample lands that
        # far after the timeline's end, where its due time is compared.
        held = 0
        if self._resampler is not None:
            held = round(self._resampler.delay())
            x = self._resampler.resample_chunk(np.ascontiguousarray(x))
        rate = self.rate_hz
        with self._lock:
            if self._t0 is None:
                self._t0 = first_due - held / rate
                self._next_in = 0
            want = round((first_due - self._t0) * rate)
            self._placement.add((self._next_in + held - want) / rate)
            if abs(want - (self._next_in + held)) > RESYNC_S * rate:
                self.resyncs += 1
                self._next_in = want - held
            start = self._next_in
            self._next_in = start + x.shape[0]
            self._last_due_s = self._t0 + (self._next_in - 1) / rate
            if x.shape[0] == 0:
                return
            if self._play_at is not None and start + x.shape[0] <= self._play_at:
                self.late_blocks += 1  # all of it is already past: drop it
                self.late += x.shape[0]
                return
            if self._queued + x.shape[0] > MAX_QUEUED_S * rate:
                raise RuntimeError(f"{self.label}: more than {MAX_QUEUED_S:g} s of audio queued")
            self._chunks.append((start, x))
            self._queued += x.shape[0]

    # -- the device side ----------------------------------------------------------------------

    def _callback(self, outdata, frames, time_info, status) -> None:
        now = self._clock()
        self.callbacks += 1
        underflow = bool(status.output_underflow)
        if underflow:
            self.underruns += 1  # the device ran dry: its timeline restarted, follow it
        dac = self._pa_clock.to_monotonic(time_info, "outputBufferDacTime", now)
        if dac is None:
            dac = now
        else:
            self.dac_time_used += 1
        self._out_latency.add(dac - now)
        out = outdata[:, 0]
        out.fill(0.0)
        rate = self.rate_hz
        with self._lock:
            if self._t0 is None:
                self.silence += frames
                return
            measured = round((dac - self._t0) * rate)  # where the DAC is on the timeline
            off = measured - self._play_at if self._play_at is not None else 0
            self._off_run = self._off_run + 1 if abs(off) > DRIFT_S * rate else 0
            if (
                self._play_at is None
                or underflow
                or abs(off) > RESYNC_S * rate
                or self._off_run >= DRIFT_CALLBACKS
            ):
                if self._play_at is not None:
                    self.resyncs += 1
                self._play_at = measured
                self._off_run = 0
            else:
                self._error.add(off / rate)
            lo, hi = self._play_at, self._play_at + frames
            filled = 0
            chunks = self._chunks
            while chunks:
                start, x = chunks[0]
                end = start + x.shape[0]
                if end <= lo:  # its time passed before any of it was played
                    chunks.popleft()
                    self._queued -= x.shape[0]
                    self.late_blocks += 1
                    self.late += x.shape[0]
                    continue
                if start >= hi:
                    break
                a, b = max(start, lo), min(end, hi)
                if start < lo:  # partly late: drop the past head
                    self.late_blocks += 1
                    self.late += lo - start
                out[a - lo : b - lo] = x[a - start : b - start]
                filled += b - a
                if end <= hi:
                    chunks.popleft()
                    self._queued -= x.shape[0]
                else:
                    chunks[0] = (hi, x[hi - start :])
                    self._queued -= hi - start
                    break
            self._play_at = hi
        self.played += filled
        self.silence += frames - filled

    # -- closing ------------------------------------------------------------------------------

    def close(self) -> None:
        """Wait until the last pushed sample has left the DAC (at most ``drain_timeout_s``),
        then stop and close the stream (idempotent)."""
        stream, self._stream = self._stream, None
        if stream is None:
            return
        try:
            if self._resampler is not None:
                tail = self._resampler.resample_chunk(np.zeros(0, np.float32), last=True)
                if tail.size:
                    with self._lock:
                        if self._next_in is not None:
                            self._chunks.append((self._next_in, tail))
                            self._queued += tail.shape[0]
                            self._next_in += tail.shape[0]
                            self._last_due_s = self._t0 + (self._next_in - 1) / self.rate_hz
            deadline = self._clock() + self.drain_timeout_s
            while self._last_due_s is not None and stream.active:
                now = self._clock()
                with self._lock:
                    done = not self._chunks
                if (done and now >= self._last_due_s + self._out_latency_s()) or now >= deadline:
                    break
                time.sleep(0.005)
            # Everything due is out of the device's buffer now: abort, do not wait for a drain
            # that some host APIs never finish.
            stream.abort()
        finally:
            stream.close()
            self._closed = True

    def _out_latency_s(self) -> float:
        v = self._out_latency.percentiles_ms()["max"]
        return 0.0 if v is None else v / 1e3

    def stats(self) -> dict:
        """The playback's stats: the device, its host API and rate, the delay and latencies (ms), whether
        DAC timestamps were used, the delay and placement error percentiles (ms), seconds pushed, played
        and filled with silence, underruns, late blocks, resyncs and a status line."""
        rate = self.rate_hz or SAMPLE_RATE_HZ
        err = self._error.percentiles_ms()
        abs_err = {k: None for k in ("p50", "p99", "max")}
        if self._error.values:
            a = np.abs(np.asarray(self._error.values)) * 1e3
            abs_err = {
                "p50": float(np.percentile(a, 50)),
                "p99": float(np.percentile(a, 99)),
                "max": float(a.max()),
            }
        return {
            "kind": "playback",
            "device": self.device_name,
            "device_index": self.device_index,
            "host_api": self.host_api,
            "output_rate_hz": self.rate_hz,
            "resampled": self._resampler is not None,
            "delay_ms": self.delay_s * 1e3,
            "latency_setting": self.latency,
            "stream_latency_ms": None if self._stream_latency_s is None else self._stream_latency_s * 1e3,
            "output_latency_ms": self._out_latency.percentiles_ms(),
            "dac_timestamps": self.dac_time_used > 0,
            "delay_error_ms": err,
            "delay_abs_error_ms": abs_err,
            "placement_error_ms": self._placement.percentiles_ms(),
            "pushed_s": self.pushed_s,
            "played_s": self.played / rate,
            "silence_s": self.silence / rate,
            "underruns": self.underruns,
            "late_blocks": self.late_blocks,
            "late_s": self.late / rate,
            "resyncs": self.resyncs,
            "status": f"play {self.played / rate:.1f}s"
            + (f" late {self.late_blocks}" if self.late_blocks else "")
            + (f" underruns {self.underruns}" if self.underruns else ""),
        }
