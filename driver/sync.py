"""Constant latency: every frame is presented at the wall time of its audio plus one fixed delay L.

A live stream hands frames on in bursts (one code window, 4 frames, every 133 ms, each burst as
late as its compute and its audio block were). Presented on arrival, the body would stutter and
lag its own voice by a varying amount. Instead the session fixes a playback delay ``L`` at start
(``playback_delay``) and stamps every frame with ``due_s`` = the ``time.monotonic()`` of its
audio start + L (``SyncSession.stamp``); then

- avatar sinks (WebSocket, VMC, the viewer) get each frame from one release thread at its
  ``due_s`` (``Releaser``): the 4 frames of a window leave 33 ms apart, not together; a frame
  that comes after its due time leaves at once and is counted (``late_frames``);
- the robot sink plays frames out from ``due_s`` itself (``speechact.driver.sinks.robot``);
- recorders write at once (they are not presentation);
- the input audio, when played (``--play``), leaves the loudspeaker L after it was heard
  (``AudioTap`` feeds ``speechact.driver.playback.Playback``), so sound, avatar and robot meet.

L = the engine's algorithmic latency (``algorithmic_latency_s``: the code window + the MFCC
lookahead + the model's lookahead windows, from the model's metadata) + one audio block + a
margin for compute and jitter (``MARGIN_MS``). ``--delay-ms MS`` sets L directly, ``off`` keeps
the old behaviour (present on arrival).

Audio time -> wall time (``AudioClock``): a block's arrival time is the moment its last sample
reached the process, never earlier than the sound and often later (scheduling, a burst from the
sound server). The clock takes the lower envelope of ``arrival - position`` over the last
``CLOCK_WINDOW_S`` of blocks, which follows a microphone whose crystal drifts against
``time.monotonic`` (about 1e-4: 0.4 s an hour, so extrapolating from the first block would not
do) and ignores late blocks; when the envelope rises (drift, dropped blocks) the offset follows
at most ``CLOCK_SLEW`` s per second of audio so that presentation never jumps.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace

import numpy as np

from speechact.frame import MotionFrame
from speechact.model.features import SAMPLE_RATE_HZ, frame_last_sample

# Margin of L above the algorithmic latency and the block: what a frame may spend between the
# arrival of its last audio block and its release. Engine compute for that block (features, VAD
# and one window step, batched per window: 10 ms p50 for the bundled model, viewer only), the
# writes to the sinks before it (recorder, robot queue: < 1 ms), the release thread's wake-up (up
# to the interpreter's 5 ms switch interval when another thread holds it) and a live source's
# delivery jitter above its fastest block (a few ms for PortAudio callbacks). On the 2-core CI
# host shared with other test runs the engine measured 20-27 ms p50 and 40-75 ms p99 from block
# to frame (benchmarks/latency_e2e.py): the frames past the margin are late (counted, presented
# at once) and --delay-ms raises L for such a machine.
MARGIN_MS = 30.0
CLOCK_WINDOW_S = 2.0  # lower envelope over this much audio: ~0.2 ms of crystal drift, many blocks
CLOCK_SLEW = 0.05  # when the envelope rises, the offset follows at most 50 ms per s of audio
RELEASE_QUEUE_FRAMES = 1024  # ~34 s of frames waiting for release: only a stalled sink fills it
DRAIN_EXTRA_S = 1.0  # at a normal end the release thread presents what is left: L + this at most
STOP_TIMEOUT_S = 2.0


def algorithmic_latency_s(meta) -> float:
    """The engine's built-in latency for a model (``runtime.ModelMeta``), in seconds: the most any
    frame's audio start precedes the arrival of the last sample its window needs (frame n of code
    window k is handed on once the MFCC frame of window k + d's last frame is complete, d the
    model's ``lookahead_windows``; the voice-activity detector never holds a window back: with
    causal features its probabilities lag instead, ``speechact.model.vad.lag_for_features``).
    About window (133 ms) + MFCC lookahead + d windows; exact over the framing's period (MFCC
    centres are rounded to whole samples)."""
    w_m, d, cfg = int(meta.w_m), int(meta.lookahead_windows), meta.features
    fps = 30
    period_windows = math.lcm(fps, w_m) // w_m  # the MFCC frame centres repeat every 30 frames
    worst = 0.0
    for k in range(period_windows):
        first = k * w_m  # the window's first frame waits longest
        last = (k + d) * w_m + w_m - 1  # the last frame of window k + d
        ready = frame_last_sample(last, cfg) + 1  # samples needed
        worst = max(worst, ready / SAMPLE_RATE_HZ - first / fps)
    return worst


def engine_latency_s(engine) -> float:
    """``algorithmic_latency_s`` of a ``MotionEngine``'s model."""
    return algorithmic_latency_s(engine.meta)


@dataclass(frozen=True)
class PlaybackDelay:
    """The session's fixed delay L and what it is made of (all in seconds)."""

    delay_s: float
    algorithmic_s: float | None = None  # None when L was given (--delay-ms)
    block_s: float | None = None
    margin_s: float | None = None

    def as_dict(self) -> dict:
        """The parts in milliseconds (``playback_delay_ms``, ``algorithmic_ms``, ``block_ms``,
        ``margin_ms``; None where L was given) and ``given``: True for ``--delay-ms``."""
        ms = {k: None if v is None else 1e3 * v for k, v in vars(self).items()}
        return {
            "playback_delay_ms": ms["delay_s"],
            "algorithmic_ms": ms["algorithmic_s"],
            "block_ms": ms["block_s"],
            "margin_ms": ms["margin_s"],
            "given": self.algorithmic_s is None,
        }


def playback_delay(engine, block_ms: float, *, margin_ms: float = MARGIN_MS) -> PlaybackDelay:
    """L for an engine and an audio block size: algorithmic latency + one block + the margin."""
    alg = engine_latency_s(engine)
    block_s, margin_s = float(block_ms) / 1e3, float(margin_ms) / 1e3
    return PlaybackDelay(alg + block_s + margin_s, alg, block_s, margin_s)


def parse_delay_ms(value: str | None) -> float | str | None:
    """``--delay-ms``: "auto" (None), "off", or milliseconds >= 0 (float)."""
    from speechact.errors import InputError

    if value is None or str(value).lower() == "auto":
        return None
    if str(value).lower() == "off":
        return "off"
    try:
        ms = float(value)
    except ValueError:
        raise InputError(f"--delay-ms must be auto, off or milliseconds, got {value!r}") from None
    if not (math.isfinite(ms) and 0 <= ms <= 10000):
        raise InputError(f"--delay-ms must be 0..10000 ms, got {value!r}")
    return ms


class AudioClock:
    """Stream time (s of audio since the start) -> ``time.monotonic()``; see the module docstring.

    ``observe(position_s, arrival_s)`` after each block (position = the stream time of the end of
    the block, arrival = when it reached the process); ``wall_s(t)``: the wall time of stream
    time t, or None before the first block.
    """

    def __init__(self, window_s: float = CLOCK_WINDOW_S, slew: float = CLOCK_SLEW) -> None:
        self.window_s, self.slew = float(window_s), float(slew)
        self._env: deque = deque()  # (position_s, arrival - position), values increasing
        self._offset: float | None = None
        self._position_s = 0.0
        self.blocks = 0
        self.max_excess_s = 0.0  # how late the latest-arriving block was against the envelope

    def observe(self, position_s: float, arrival_s: float) -> None:
        """Take one block: ``position_s`` the stream time of its end, ``arrival_s`` when it
        arrived (``time.monotonic()`` seconds). The offset follows the earliest arrivals of the
        last ``window_s``: down at once, up by at most ``slew`` s per s of stream time."""
        v = float(arrival_s) - float(position_s)
        env = self._env
        while env and env[-1][1] >= v:
            env.pop()
        env.append((float(position_s), v))
        while env[0][0] < position_s - self.window_s:
            env.popleft()
        target = env[0][1]
        if self._offset is None or target <= self._offset:
            self._offset = target  # earlier evidence is always right: a sample never arrives early
        else:
            step = self.slew * max(0.0, position_s - self._position_s)
            self._offset = min(target, self._offset + step)
        self._position_s = float(position_s)
        self.blocks += 1
        self.max_excess_s = max(self.max_excess_s, v - self._offset)

    @property
    def offset_s(self) -> float | None:
        """Wall time minus stream time, in seconds (None before the first block)."""
        return self._offset

    def wall_s(self, t_s: float) -> float | None:
        """The ``time.monotonic()`` time of stream time ``t_s`` (None before the first block)."""
        return None if self._offset is None else self._offset + float(t_s)


class AudioTap:
    """An ``AudioSource`` wrapper: feeds each block's end and arrival to the session's clock and
    hands the block to its player (``Playback.push(block, arrival_s)``, arrival on the clock's
    time line, so that the sound and the frames share one mapping). Everything else is the
    wrapped source's."""

    def __init__(self, audio, session: SyncSession) -> None:
        self.audio = audio
        self.session = session
        self._samples = 0

    def blocks(self) -> Iterator[tuple[np.ndarray, float]]:
        """The wrapped source's ``(block, arrival_s)`` pairs, unchanged, each observed by the
        clock and pushed to the player (if any) before it is yielded."""
        clock = self.session.clock
        for block, arrival in self.audio.blocks():
            self._samples += block.shape[0]
            end_s = self._samples / SAMPLE_RATE_HZ
            clock.observe(end_s, arrival)
            player = self.session.player
            if player is not None:
                player.push(block, clock.wall_s(end_s))
            yield block, arrival

    def close(self) -> None:
        """Close the wrapped source."""
        self.audio.close()

    def stats(self) -> dict:
        """The wrapped source's stats."""
        return self.audio.stats()

    def __getattr__(self, name):  # device names, block size, ...: the wrapped source's
        return getattr(self.audio, name)


class Releaser:
    """One thread that writes frames to ``sinks`` at their ``due_s`` (see the module docstring).

    ``put(frame)`` never blocks or sleeps (the engine loop calls it); frames leave in order, each
    at max(due_s, the previous frame's release). A sink's exception in the thread is kept and
    re-raised by ``check()`` in the caller's thread (``run_stream`` stops with "sink failed").
    """

    def __init__(
        self,
        sinks: Sequence,
        *,
        clock: Callable[[], float] = time.monotonic,
        capacity: int = RELEASE_QUEUE_FRAMES,
    ) -> None:
        self.sinks = list(sinks)
        self._clock = clock
        self._queue: deque = deque()
        self._capacity = int(capacity)
        self._cond = threading.Condition()
        self._stopping = False
        self._drop_pending = False
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.error_sink: str | None = None
        self.frames_in = 0
        self.released = 0
        self.late_frames = 0
        self.dropped = 0  # queue overflow
        self.unreleased = 0  # still waiting when the stream was stopped
        self._jitter_s: deque = deque(maxlen=100_000)  # release - due, frames on time
        self._late_s: deque = deque(maxlen=100_000)  # put - due, late frames

    def start(self) -> None:
        """Start the release thread (non-daemon, named ``release``); ``stop`` ends it."""
        self._thread = threading.Thread(target=self._run, name="release", daemon=False)
        self._thread.start()

    def put(self, frame: MotionFrame) -> None:
        """Queue ``frame`` for release at ``frame.due_s`` (at once, counted late, when that has
        passed or is None). Never blocks; a full queue drops its oldest frame (``dropped``).
        Thread-safe."""
        now = self._clock()
        late = frame.due_s is None or now > frame.due_s
        with self._cond:
            self.frames_in += 1
            if late:
                self.late_frames += 1
                if frame.due_s is not None:
                    self._late_s.append(now - frame.due_s)
            if len(self._queue) >= self._capacity:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append((frame, late))
            self._cond.notify()

    def check(self) -> None:
        """Re-raise a sink's exception from the release thread (once)."""
        if self.error is not None:
            e, self.error = self.error, None
            raise e

    def stop(self, *, drain: bool, timeout_s: float) -> None:
        """Stop the thread: ``drain`` presents the frames still queued on schedule (a normal end;
        bounded by ``timeout_s``), else they are dropped and counted (``unreleased``)."""
        if self._thread is None:
            return
        with self._cond:
            self._stopping = True
            self._drop_pending = not drain
            self._cond.notify()
        self._thread.join(timeout_s)
        if self._thread.is_alive():  # a due time far ahead (a huge --delay-ms): stop waiting
            with self._cond:
                self._drop_pending = True
                self._cond.notify()
            self._thread.join(STOP_TIMEOUT_S)
        alive = self._thread.is_alive()
        self._thread = None
        if alive:
            raise RuntimeError(f"release thread did not stop within {timeout_s + STOP_TIMEOUT_S:g} s")

    def _run(self) -> None:
        cond, clock = self._cond, self._clock
        while True:
            with cond:
                while True:
                    if self._drop_pending:
                        self.unreleased += len(self._queue)
                        self._queue.clear()
                        return
                    if self._queue:
                        frame, late = self._queue[0]
                        wait = 0.0 if late else frame.due_s - clock()
                        if wait <= 0:
                            self._queue.popleft()
                            break
                        cond.wait(wait)
                    elif self._stopping:
                        return
                    else:
                        cond.wait(0.5)
            t = clock()
            if not late:
                self._jitter_s.append(t - frame.due_s)
            try:
                for sink in self.sinks:
                    self.error_sink = sink.name
                    sink.write(frame)
            except BaseException as e:  # handed to the stream loop; this thread ends
                with cond:
                    self.error = e
                    self.unreleased += len(self._queue)
                    self._queue.clear()
                return
            self.released += 1

    def stats(self) -> dict:
        """Counters, and p50/p99/max in milliseconds of how late frames came in (``late_ms``)
        and of release time minus due time for the others (``release_jitter_ms``). Thread-safe."""
        with self._cond:
            jitter, late = list(self._jitter_s), list(self._late_s)
        return {
            "sinks": [s.name for s in self.sinks],
            "frames_in": self.frames_in,
            "released": self.released,
            "late_frames": self.late_frames,
            "late_ms": _pct_ms(late),
            "release_jitter_ms": _pct_ms(jitter),
            "dropped": self.dropped,
            "unreleased": self.unreleased,
        }


def _pct_ms(values_s) -> dict:
    if not values_s:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(values_s, np.float64) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


class SyncSession:
    """A stream's constant latency: L, the audio clock, the release thread for ``released`` sinks
    and the optional player of the input audio. ``run_stream(..., sync=session)`` drives it."""

    def __init__(
        self,
        delay: PlaybackDelay,
        clock: AudioClock | None = None,
        *,
        released: Sequence = (),
        player=None,
        player_optional: bool = False,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.delay = delay
        self.delay_s = float(delay.delay_s)
        self.clock = clock or AudioClock()
        self.player = player
        self.player_optional = player_optional  # a player that does not open is dropped, not fatal
        self.releaser = Releaser(released, clock=monotonic) if released else None
        self._monotonic = monotonic
        self.released_names = {s.name for s in released}
        self.unstamped = 0  # frames before the clock saw a block (none with an audio tap)
        self.last_due_s: float | None = None
        self._player_error: str | None = None

    def tap(self, audio) -> AudioTap:
        """Wrap the audio source the engine reads (call before the stream starts)."""
        return AudioTap(audio, self)

    def open(self) -> list[str]:
        """Open the player and start the release thread; returns messages for the operator."""
        messages = []
        if self.player is not None:
            try:
                self.player.open()
            except Exception as e:
                if not self.player_optional:
                    raise
                messages.append(f"playback off: {' '.join(str(e).split()) or type(e).__name__}")
                self.player = None
        if self.releaser is not None:
            self.releaser.start()
        return messages

    def stamp(self, frame: MotionFrame) -> MotionFrame:
        """``frame`` with ``due_s`` = the wall time of its ``t_s`` + L; unchanged (and counted
        in ``unstamped``) before the audio clock has seen a block."""
        wall = self.clock.wall_s(frame.t_s)
        if wall is None:
            self.unstamped += 1
            return frame
        self.last_due_s = wall + self.delay_s
        return replace(frame, due_s=self.last_due_s)

    def close(self, *, drain: bool) -> list[str]:
        """Stop the release thread (draining at a normal end) and the player; returns errors."""
        errors = []
        if self.releaser is not None:
            left = 0.0 if self.last_due_s is None else max(0.0, self.last_due_s - self._monotonic())
            try:
                self.releaser.stop(drain=drain, timeout_s=left + DRAIN_EXTRA_S)
            except Exception as e:
                errors.append(f"release: {e}")
        if self.player is not None:
            try:
                self.player.close()
            except Exception as e:
                errors.append(f"playback: {e}")
        return errors

    def stats(self) -> dict:
        """L and its parts, the clock's offset and worst block excess, the release thread's
        and the player's stats (a player's stats error is reported, never raised)."""
        out = {**self.delay.as_dict(), "unstamped": self.unstamped}
        out["clock_offset_s"] = self.clock.offset_s
        out["max_block_excess_ms"] = 1e3 * self.clock.max_excess_s
        if self.releaser is not None:
            out["release"] = self.releaser.stats()
        if self.player is not None:
            try:
                out["playback"] = self.player.stats()
            except Exception as e:  # stats never end a stream
                out["playback"] = {"error": str(e)}
        return out

    def status(self) -> str:
        """The status line's part: L in milliseconds and the late frames so far."""
        line = f"L {1e3 * self.delay_s:.0f}ms"
        if self.releaser is not None:
            line += f" late {self.releaser.late_frames}"
        return line

    def top_level(self) -> dict:
        """The headline keys for the top of the stats JSON."""
        top = {"playback_delay_ms": 1e3 * self.delay_s}
        if self.releaser is not None:
            r = self.releaser.stats()
            top["late_frames"] = r["late_frames"]
            top["release_jitter_ms"] = r["release_jitter_ms"]
        return top


def output_device_available(device=None) -> bool:
    """Whether sounddevice finds an output device (``device``: None = the default), quietly:
    PortAudio's ALSA back end prints its probing errors on stderr, which would clutter the demo."""
    import os

    try:
        fd = sys.stderr.fileno()
    except (AttributeError, ValueError, OSError):
        fd = None
    saved = None
    if fd is not None:
        try:
            sys.stderr.flush()
            saved = os.dup(fd)
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, fd)
            os.close(null)
        except OSError:
            saved = None
    try:
        import sounddevice as sd

        info = sd.query_devices(device, "output")
        return int(info.get("max_output_channels", 0)) > 0
    except Exception:  # no PortAudio, no device, a bad name: no playback by default
        return False
    finally:
        if saved is not None:
            os.dup2(saved, fd)
            os.close(saved)


# ----------------------------------------------------------------------------- command line
def add_arguments(p, *, play_default: str) -> None:
    """``--delay-ms``, ``--play/--no-play``, ``--play-device`` (stream, demo, say).
    play_default: the help text's description of the default."""
    import argparse

    g = p.add_argument_group(
        "sync",
        "Constant latency: each frame is presented (avatars, robot) at its audio time + L, the "
        "input audio played L late, so that sound and motion meet. Only when paced in real time.",
    )
    g.add_argument(
        "--delay-ms",
        metavar="auto|off|MS",
        default="auto",
        help="the playback delay L: auto = the model's latency + one audio block + a "
        f"{MARGIN_MS:g} ms margin (default); off = present frames as they come (no --play)",
    )
    g.add_argument(
        "--play",
        action=argparse.BooleanOptionalAction,
        default=None,
        help=f"play the input audio delayed by L on the output device ({play_default}); with "
        "--audio mic: monitor your voice in sync with the avatar",
    )
    g.add_argument(
        "--play-device", metavar="NAME|INDEX", help="output device for --play (default: the system's)"
    )


def _device(spec: str | None):
    if spec is None:
        return None
    s = str(spec).strip()
    return int(s) if s.isdigit() else s


def session_from_args(
    args,
    engine,
    *,
    block_ms: float,
    paced: bool,
    released: Sequence = (),
    play_auto: bool,
    out=None,
) -> SyncSession | None:
    """The stream's ``SyncSession`` from the options, or None (not paced, ``--delay-ms off``).

    engine: the ``MotionEngine`` (L's algorithmic part). play_auto: with neither --play nor
    --no-play, play when an output device exists (demo, say); else only with --play or
    --play-device. Prints L and the playback choice on ``out``."""
    from speechact.errors import InputError

    out = out if out is not None else sys.stderr
    delay = parse_delay_ms(getattr(args, "delay_ms", None))
    play = getattr(args, "play", None)
    device = _device(getattr(args, "play_device", None))
    if not paced:
        if isinstance(delay, float):
            raise InputError("--delay-ms needs real-time pacing: drop --fast")
        if play:
            raise InputError("--play needs real-time pacing: drop --fast")
        return None
    if delay == "off":
        if play:
            raise InputError("--play needs a playback delay: drop --delay-ms off")
        return None
    if delay is None:
        pd = playback_delay(engine, block_ms)
    else:
        pd = PlaybackDelay(delay / 1e3)
        floor_s = engine_latency_s(engine) + block_ms / 1e3
        if pd.delay_s < floor_s:
            print(
                f"warning: --delay-ms {delay:g} is below the pipeline's own latency "
                f"({1e3 * floor_s:.0f} ms: window, features lookahead and block): frames will be late",
                file=out,
            )
    explicit = play is True or (play is None and device is not None)
    if play is None and not explicit and play_auto:
        want = output_device_available(device)
    else:
        want = explicit
    player = None
    if want:
        try:
            from speechact.driver.playback import Playback
        except ImportError as e:
            if explicit:
                raise InputError(f"--play: audio playback is not available ({e})") from None
        else:
            player = Playback(device, delay_s=pd.delay_s)
    how = " (--delay-ms)"
    if pd.algorithmic_s is not None:
        how = (
            f" (window + features {1e3 * pd.algorithmic_s:.0f} ms, block {1e3 * pd.block_s:.0f} ms, "
            f"margin {1e3 * pd.margin_s:.0f} ms)"
        )
    where = ""
    if player is not None:
        where = f"; playing the audio on {'the default output' if device is None else device}"
    print(f"sync:   playback delay {1e3 * pd.delay_s:.0f} ms{how}{where}", file=out)
    return SyncSession(pd, released=released, player=player, player_optional=not explicit)
