"""End-to-end latency: from a sound to the robot bus write that plays it, window included.

The way a user sees it: speech (the bundled demo clip repeated to --seconds, paced in real time
as a microphone delivers it) -> the engine -> the example Dynamixel upper body on the protocol-level mock bus
(the real dynamixel-sdk code over a pseudo-terminal), exactly as ``speechact stream --robot ...
--bus mock`` runs it. For every frame, the sound time is the wall time of the frame's audio
start (its audio time on the stream's audio clock, ``speechact.driver.sync.AudioClock``: the
file source hands out sample s at t0 + s / 16000, as a microphone would); a thin wrapper in
front of the robot sink puts that time into the frame's ``origin_s``, so the robot's own
latency measure (origin to the first bus write that plays the frame, ``BusController``) is
sound -> bus write. Printed: one JSON line per configuration, then a summary line:

- ``old``: ``--delay-ms off``: frames presented as they come (today's main before issue #12);
- ``new``: ``--delay-ms auto``: the constant latency L (``playback_delay_ms``), frames due at
  their audio time + L, the robot playing them out at their due times;
- ``new_block10``: the same with 10 ms audio blocks (one block less of waiting in L).

The summary adds ``full_gc_ms``: a full garbage collection in such a process after start-up,
with and without ``gc.freeze()`` (which the live path applies).

``--model DIR`` runs another exported model (e.g. one with causal MFCC framing) for the new
rows; ``--old-model DIR`` for the old row (default: the bundled model for both).

    python benchmarks/latency_e2e.py [--seconds 20] [--rows old new new_block10]
        [--model DIR] [--old-model DIR] [--delay-ms auto|MS] [--audio mic[:NAME] | --virtual-mic]

``--audio mic[:NAME]`` takes a live microphone instead of the paced file (the sound time of a
frame is then its audio on the ADC-timed clock, so the device's buffering counts);
``--virtual-mic`` starts the tests' private PulseAudio (tests/fakes/pulse.py) and feeds the
speech into its virtual microphone in real time (a 48 kHz source through ALSA -> PulseAudio), which is
how the live-mic figures in the README were measured.

Goal (issue #12 item 5): sound -> bus write p50 <= 180 ms, p99 <= 220 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

GOAL_P50_MS, GOAL_P99_MS = 180.0, 220.0


class SoundTimed:
    """Forwards frames to a robot sink with ``origin_s`` = the wall time of the frame's sound."""

    def __init__(self, sink, clock) -> None:
        self.sink, self.clock = sink, clock
        self.name = sink.name

    def write(self, frame) -> None:
        sound = self.clock.wall_s(frame.t_s)
        self.sink.write(frame if sound is None else replace(frame, origin_s=sound))

    def __getattr__(self, name):
        return getattr(self.sink, name)


def looped_speech(seconds: float, out_dir: Path) -> Path:
    """The bundled demo clip (public domain) repeated to ``seconds``, as a 16 kHz WAV."""
    import numpy as np
    import soundfile as sf

    from speechact.driver.audio import load_audio_16k
    from speechact.driver.commands.demo import bundled_speech

    x = load_audio_16k(bundled_speech())
    reps = int(np.ceil(seconds * 16000 / x.shape[0])) + 1
    path = out_dir / "speech.wav"
    sf.write(str(path), np.tile(x, reps), 16000, subtype="FLOAT")
    return path


def run_row(
    name: str,
    *,
    seconds: float,
    block_ms: float,
    delay_ms: str,
    model: str | None,
    speech: Path,
    audio_spec: str | None = None,
) -> dict:
    from speechact.driver import sync
    from speechact.driver.audio import FileAudioSource
    from speechact.driver.commands.demo import bundled_robot
    from speechact.driver.engine_source import EngineSource
    from speechact.driver.sinks.robot import make_robot_sink
    from speechact.driver.stream import run_stream
    from speechact.model.runtime import MotionEngine, open_runner

    runner = open_runner(Path(model) if model else None, threads=1)
    engine = MotionEngine(runner)
    if audio_spec is None:
        audio = FileAudioSource(speech, block_ms, realtime=True)
    else:  # a live microphone: sound times from PortAudio's ADC times (device buffering included)
        from speechact.driver.audio import open_audio_source

        audio = open_audio_source(audio_spec, block_ms)
    args = argparse.Namespace(delay_ms=delay_ms, play=False, play_device=None)
    session = sync.session_from_args(
        args, engine, block_ms=block_ms, paced=True, play_auto=False, out=sys.stderr
    )
    clock = session.clock if session is not None else sync.AudioClock()
    if session is not None:
        tapped = session.tap(audio)
    else:  # old: no constant latency, but the same clock for the sound times
        tapped = sync.SyncSession(sync.PlaybackDelay(0.0), clock).tap(audio)
    robot, cleanup = make_robot_sink(bundled_robot(), bus_spec="mock")
    try:
        with open(os.devnull, "w") as quiet:
            stats = run_stream(
                EngineSource(tapped, engine),
                [SoundTimed(robot, clock)],
                duration_s=seconds,
                sync=session,
                out=quiet,
            )
    finally:
        cleanup()
    lat = stats.get("latency_ms") or {}
    r = stats["sinks"]["robot"]
    due = [b.get("due_error_ms") for b in r.get("buses", {}).values() if b.get("due_error_ms")]
    return {
        "row": name,
        "model": model or "bundled",
        "framing": runner.meta.features.framing,
        "audio": "file (paced)" if audio_spec is None else audio_spec,
        "input_latency_ms": stats["source"].get("audio", {}).get("input_latency_ms"),
        "block_ms": block_ms,
        "delay_ms": delay_ms,
        "playback_delay_ms": stats.get("playback_delay_ms"),
        "algorithmic_ms": 1e3 * sync.engine_latency_s(engine),
        "sound_to_bus_ms": {k: lat.get(k) for k in ("p50", "p99")},
        "engine_latency_ms": stats["source"]["summary"]["latency_ms"],
        "due_error_ms": due[0] if due else None,
        "frames": stats["frames"],
        "bus_hz": stats.get("bus_hz"),
        "rtf": stats.get("rtf"),
        "deadline_misses": stats.get("deadline_misses"),
        "limit_violations": stats.get("limit_violations"),
        "reason": stats["reason"],
    }


def full_gc_ms() -> dict:
    """What a full garbage collection costs in a live process after start-up (the bundled
    engine and the robot on the mock bus loaded and open), before and after ``gc.freeze()``
    (``run_stream`` freezes the start-up heap on the live path): every thread waits that long."""
    import gc

    from speechact.driver.commands.demo import bundled_robot
    from speechact.driver.sinks.robot import make_robot_sink
    from speechact.model.runtime import MotionEngine, open_runner

    engine = MotionEngine(open_runner(None))  # noqa: F841 (kept alive: its objects are the heap)
    robot, cleanup = make_robot_sink(bundled_robot(), bus_spec="mock")
    robot.open()
    try:

        def timed() -> list[float]:
            out = []
            for _ in range(5):
                t = time.perf_counter()
                gc.collect()
                out.append(1e3 * (time.perf_counter() - t))
            return out

        tracked = len(gc.get_objects())
        before = timed()
        gc.freeze()
        after = timed()
        gc.unfreeze()
    finally:
        cleanup()
    return {"tracked_objects": tracked, "unfrozen_ms": before, "frozen_ms": after}


ROWS = {
    "old": {"block_ms": 20.0, "delay_ms": "off", "new": False},
    "new": {"block_ms": 20.0, "delay_ms": "auto", "new": True},
    "new_block10": {"block_ms": 10.0, "delay_ms": "auto", "new": True},
}


def _rows(a, speech: Path, virtual) -> list[dict]:
    out = []
    for name in a.rows:
        cfg = ROWS[name]
        feed = None
        if virtual is not None:  # the speech from its start for every row, fed before the mic opens
            feed = virtual.feed(speech)
            time.sleep(0.3)
        t = time.monotonic()
        try:
            row = run_row(
                name,
                seconds=a.seconds,
                block_ms=cfg["block_ms"],
                delay_ms=a.delay_ms if cfg["new"] else cfg["delay_ms"],
                model=a.model if cfg["new"] else a.old_model,
                speech=speech,
                audio_spec=a.audio,
            )
        finally:
            if feed is not None:
                feed.terminate()
                feed.wait(timeout=5)
        row["wall_s"] = time.monotonic() - t
        print(json.dumps(row), flush=True)
        out.append(row)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="stream length per row (default 20 s)")
    ap.add_argument("--rows", nargs="+", choices=sorted(ROWS), default=["old", "new", "new_block10"])
    ap.add_argument("--model", help="exported model for the new rows (default: bundled)")
    ap.add_argument("--old-model", help="exported model for the old row (default: bundled)")
    ap.add_argument("--delay-ms", default="auto", help="L for the new rows: auto (default) or MS")
    ap.add_argument(
        "--audio",
        metavar="mic[:NAME|INDEX]",
        help="a live microphone instead of the paced file (speak into it; the sound times come "
        "from PortAudio's ADC times, so the device's buffering counts)",
    )
    ap.add_argument(
        "--virtual-mic",
        action="store_true",
        help="start a private PulseAudio (tests/fakes/pulse.py: pulseaudio, pulseaudio-utils, "
        "libasound2-plugins) whose virtual microphone hears the speech in real time, and use it "
        "as --audio",
    )
    a = ap.parse_args()
    import tempfile

    tmp = tempfile.TemporaryDirectory(prefix="latency-e2e-")
    speech = looped_speech(a.seconds, Path(tmp.name))
    virtual = None
    if a.virtual_mic:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
        from tests.fakes.pulse import VirtualAudio

        virtual = VirtualAudio(Path(tmp.name) / "pulse")
        virtual.start()
        virtual.activate()
        a.audio = f"mic:{virtual.mic}"
    try:
        out = _rows(a, speech, virtual)
    finally:
        if virtual is not None:
            virtual.stop()
    summary = {
        "goal": {"p50_ms": GOAL_P50_MS, "p99_ms": GOAL_P99_MS},
        "sound_to_bus_ms": {r["row"]: r["sound_to_bus_ms"] for r in out},
        "met": {
            r["row"]: (r["sound_to_bus_ms"]["p50"] or 1e9) <= GOAL_P50_MS
            and (r["sound_to_bus_ms"]["p99"] or 1e9) <= GOAL_P99_MS
            for r in out
        },
        "full_gc_ms": full_gc_ms(),
        "host_load_1min": os.getloadavg()[0],
    }
    print(json.dumps(summary), flush=True)
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
