"""The live frame source: audio blocks through a ``MotionEngine`` into ``MotionFrame`` batches.

``EngineSource(audio, engine)`` meets ``speechact.driver.stream.FrameSource``: ``frames()``
reads ``audio.blocks()``, pushes each block into the engine with its arrival time and yields
the frames it completed (often none: a window is 133 ms of audio, a block 20 ms); at the end of
the audio it yields the engine's ``flush()``.

Measured per stream (``stats()``, whose ``summary`` ``run_stream`` lifts to the top of the
stats JSON):

- ``audio_s``: audio consumed; ``frames``: frames produced.
- ``rtf``: engine compute time (features + model) / audio time.
- ``step_ms``: compute per code window (translator, decoder, G_P, face), p50/p99/max.
- ``latency_ms``: per frame, from the arrival of the last audio sample it depends on (the block
  that completed its window) to the moment the engine hands the frame on, p50/p99/max. For the
  microphone, "arrival" is the time that sample was at the ADC (PortAudio's
  ``inputBufferAdcTime``), so the device's input buffering is inside this figure (the mic's own
  ``input_latency_ms`` in ``audio`` says how much of it); for files and stdin it is the time the
  block was handed out or read. Add the audio block and the MFCC lookahead (64 ms) for the time
  since the sound was made; the robot sinks add the time to the bus write.
- ``deadline_misses``: code windows handed on more than one window period (w_m / 30 s =
  133 ms) after the audio that completed them arrived: the engine did not keep up with real
  time there (a live stream would fall behind; under --fast it means one step took that long).
- ``speech_prob``: the voice-activity detector's speaking probability of the latest frame
  (``speechact.model.vad``; the status line shows it as ``speech 0.93``), ``speech_fraction``:
  the share of frames so far at or above its threshold (0.5), when the engine runs a detector.
- ``expressiveness``: the gesture scale the engine runs with (``--expressiveness``).

Nothing here imports torch.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

from speechact.driver.commands.options import hold_from_args
from speechact.frame import MotionFrame
from speechact.model.features import SAMPLE_RATE_HZ
from speechact.model.runtime import MotionEngine, TimeSeries, open_runner
from speechact.model.vad import SPEECH_THRESHOLD


class EngineSource:
    """Audio source -> engine -> frames (see the module docstring). Closes the audio source."""

    def __init__(
        self,
        audio,
        engine: MotionEngine,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.audio = audio
        self.engine = engine
        self._clock = clock
        self._compute_s = 0.0
        self._samples = 0
        self._frames = 0
        self._misses = 0
        self._window_s = engine.meta.window_s
        self._latency = TimeSeries()
        self._closed = False
        self._speech_prob: float | None = None  # latest frame's
        self._speech_frames = 0
        self._prob_frames = 0

    def _emit(self, frames: list[MotionFrame]) -> list[MotionFrame]:
        now = self._clock()
        w_m = self.engine.meta.w_m
        for f in frames:
            if f.origin_s is not None:
                late_s = now - f.origin_s
                self._latency.add(late_s)
                if f.index % w_m == 0 and late_s > self._window_s:
                    self._misses += 1
            if f.speech_prob is not None:
                self._speech_prob = f.speech_prob
                self._prob_frames += 1
                self._speech_frames += f.speech_prob >= SPEECH_THRESHOLD
        self._frames += len(frames)
        return frames

    def frames(self) -> Iterator[list[MotionFrame]]:
        """Yield the frames completed by each audio block, then the flushed tail."""
        engine = self.engine
        arrival = self._clock()
        for block, arrival in self.audio.blocks():
            t0 = time.perf_counter()
            out = engine.push(block, arrival_s=arrival)
            self._compute_s += time.perf_counter() - t0
            self._samples += block.shape[0]
            yield self._emit(out)
        t0 = time.perf_counter()
        out = engine.flush(arrival_s=arrival)
        self._compute_s += time.perf_counter() - t0
        yield self._emit(out)

    def close(self) -> None:
        """Close the audio source (idempotent)."""
        if not self._closed:
            self._closed = True
            self.audio.close()

    def summary(self) -> dict:
        """The stream's headline numbers (see the module docstring)."""
        audio_s = self._samples / SAMPLE_RATE_HZ
        return {
            "audio_s": audio_s,
            "frames": self._frames,
            "rtf": self._compute_s / audio_s if audio_s else None,
            "step_ms": self.engine.window_s.percentiles_ms(),
            "latency_ms": self._latency.percentiles_ms(),
            "deadline_misses": self._misses,
            "speech_prob": self._speech_prob,
            "speech_fraction": self._speech_frames / self._prob_frames if self._prob_frames else None,
            "expressiveness": getattr(self.engine, "expressiveness", None),
        }

    def stats(self) -> dict:
        """``summary()`` with the audio source's and the engine's stats and the status line's
        part (audio seconds, RTF, p50 latency, speech probability)."""
        s = self.summary()
        lat = s["latency_ms"]["p50"]
        status = f"audio {s['audio_s']:.1f}s"
        if s["rtf"] is not None:
            status += f" rtf {s['rtf']:.3f}"
        if lat is not None:
            status += f" latency {lat:.0f}ms"
        if s["speech_prob"] is not None:
            status += f" speech {s['speech_prob']:.2f}"
        return {
            "kind": "engine",
            "summary": s,
            "audio": self.audio.stats(),
            "engine": self.engine.stats(),
            "status": status,
        }


def engine_source_from_args(args) -> EngineSource:
    """``speechact stream --audio ...``: open the model and the audio source (errors come here,
    before any sink opens; ``--audio mic:NAME|INDEX`` resolves the input device here, so a
    missing or ambiguous microphone fails before anything moves). Reads args.audio, fast,
    block_ms, stdin_format, model, speaker, seed, temperature, expressiveness."""
    from speechact.driver.audio import open_audio_source

    runner = open_runner(Path(args.model) if args.model else None, threads=getattr(args, "threads", 1) or 1)
    engine = MotionEngine(
        runner,
        speaker=args.speaker,
        temperature=args.temperature,
        top_k=getattr(args, "top_k", None),
        seed=args.seed,
        expressiveness=getattr(args, "expressiveness", 1.0),
        hold=hold_from_args(args, runner.meta),
    )
    audio = open_audio_source(
        args.audio, args.block_ms, realtime=not args.fast, stdin_format=getattr(args, "stdin_format", None)
    )
    return EngineSource(audio, engine)
