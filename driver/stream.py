"""The stream loop: a frame source fans out to sinks, with stats and a clean shutdown.

Sources own their pacing (a live microphone arrives in real time by itself; a file or a
recording is paced unless ``--fast``), so the loop itself never sleeps. Every way out of the
loop -- end of stream, Ctrl-C, SIGTERM, an exception, a sink that failed -- closes every sink in
``finally``, which is where robot sinks ease to neutral and disable torque.

What the operator sees (on ``out``, stderr): the status line (redrawn in place on a terminal,
one line every ``LOG_EVERY_S`` otherwise), every sink message (``take_messages()``: a bus fault,
a lost port, reconnect attempts, the give-up, a torque-off that was not confirmed) on its own
line when it happens, and the close errors at the end. ``exit_status(stats)`` is the process's
exit status: 0 only for a normal end, 128 + the signal for SIGINT / SIGTERM, 1 when a sink
failed or did not close cleanly.
"""

from __future__ import annotations

import gc
import signal
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Protocol

import numpy as np

from speechact.frame import MotionFrame
from speechact.model.fileio import atomic_write_json


class SinkFailed(RuntimeError):
    """Raised by a sink's ``write`` when it can no longer do its job: the stream stops, says so,
    and ends with exit status 1 (every sink is still closed)."""


class Sink(Protocol):
    """Where frames go. ``write`` must return quickly (queue and drop rather than block)."""

    name: str

    def open(self) -> None:
        """Acquire what the sink needs (a port, a file, a bus), once, before the first ``write``.

        Raises ``InputError`` (one line naming the option and value) when it cannot; a sink whose
        ``open`` raised is not closed.
        """

    def write(self, frame: MotionFrame) -> None:
        """Take the next frame, in stream order, from the stream loop's thread (or, for a sink
        released by a ``SyncSession``, from its release thread at ``frame.due_s``).

        Must return quickly: queue and drop rather than block. Raises ``SinkFailed`` when the
        sink can no longer do its job (the stream then stops with exit status 1).
        """

    def close(self) -> None:
        """Release everything, once, in reverse opening order, however the stream ended (robot
        sinks ease to neutral and turn torque off here). An exception is reported as a close
        error and makes the exit status 1; the other sinks are still closed.
        """

    def stats(self) -> dict:
        """Counters as a JSON-able dict, also after ``close``; optional keys: ``status`` (this
        sink's part of the status line), ``summary`` (headline numbers lifted to the top of the
        stats JSON unless the loop has them) and ``top_level`` (lifted, taking precedence).
        """


class FrameSource(Protocol):
    """Where frames come from: yields lists of frames as they become available."""

    def frames(self) -> Iterator[list[MotionFrame]]:
        """Yield batches of frames in time order as they become available, paced by the source
        (a file in real time unless ``--fast``); a batch may be empty. Ends with the input."""

    def close(self) -> None:
        """Release the input (device, file, engine); called once after the loop, also when
        ``frames`` was not exhausted."""

    def stats(self) -> dict:
        """Counters as a JSON-able dict, with the optional ``status`` and ``summary`` keys of
        ``Sink.stats``."""


LOG_EVERY_S = 5.0  # status line period when stderr is not a terminal (a log file, a service)
NORMAL_ENDS = ("end of stream", "duration reached")
SIGNAL_EXIT = {"interrupted": 128 + signal.SIGINT, "terminated": 128 + signal.SIGTERM}


class Terminated(Exception):
    """SIGTERM arrived: unwind like Ctrl-C so every sink's ``close`` runs."""


def exit_status(stats: dict) -> int:
    """The process exit status for a finished stream (see the module docstring)."""
    if stats["reason"] in SIGNAL_EXIT:
        return SIGNAL_EXIT[stats["reason"]]
    if stats["reason"] not in NORMAL_ENDS or stats["close_errors"]:
        return 1
    return 0


class _Console:
    """The status line and sink messages on one stream (a terminal or a log)."""

    def __init__(self, out, every_s: float | None, log_every_s: float) -> None:
        self.out = out
        try:
            self.tty = bool(out.isatty())
        except (AttributeError, ValueError):
            self.tty = False
        self.every_s = every_s if (every_s is None or self.tty) else max(every_s, log_every_s)
        self._drawn = False

    def status(self, line: str) -> None:
        if self.tty:
            print("\r\033[K" + line, end="", file=self.out, flush=True)
            self._drawn = True
        else:
            print(line, file=self.out, flush=True)

    def message(self, line: str) -> None:
        if self._drawn:
            print("\r\033[K", end="", file=self.out)
            self._drawn = False
        print(line, file=self.out, flush=True)

    def end(self) -> None:
        if self._drawn:
            print(file=self.out, flush=True)
            self._drawn = False


def _messages(console: _Console, sinks) -> None:
    for sink in sinks:
        take = getattr(sink, "take_messages", None)
        for line in take() if take else ():
            console.message(line)


@contextmanager
def sigterm_raises():
    """Turn SIGTERM into an exception in the main thread while the stream runs."""

    def handler(signum, _frame):
        raise Terminated(f"signal {signum}")

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def percentiles_ms(values_s: list[float]) -> dict:
    """``{"p50", "p99", "max"}`` of ``values_s`` (seconds) in milliseconds; None each when empty."""
    if not values_s:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(values_s) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _check_releaser(releaser) -> None:
    """A released sink's failure, raised in the stream loop like a direct sink's."""
    try:
        releaser.check()
    except SinkFailed as e:
        e.sink = releaser.error_sink
        raise


def run_stream(
    source: FrameSource,
    sinks: list[Sink],
    *,
    duration_s: float | None = None,
    status_every_s: float | None = None,
    stats_json: str | Path | None = None,
    out=sys.stderr,
    log_every_s: float = LOG_EVERY_S,
    sync=None,
    freeze_gc: bool | None = None,
) -> dict:
    """Run ``source`` into ``sinks`` until the source ends or ``duration_s`` of stream time.

    Returns the stats dict (also written to ``stats_json`` if given). Sinks are opened in
    order and closed in reverse order, always.

    sync: a ``speechact.driver.sync.SyncSession`` for a constant latency: every frame gets its
    ``due_s`` before any sink sees it; the session's released sinks (which must be in ``sinks``:
    the avatars) are written by its release thread at ``due_s``, the others (recorders, robots
    with their own playout) at once. None: every sink gets every frame at once, ``due_s`` None.
    freeze_gc: collect and ``gc.freeze()`` the start-up heap (before the sinks open, frozen again
    after), so that a full collection late in a long stream does not walk it and stall every
    thread (default: with ``sync``, the live path).
    """
    opened: list[Sink] = []
    frames = 0
    write_s: list[float] = []
    t0 = time.monotonic()
    last_status = t0
    reason = "end of stream"
    failure = None
    console = _Console(out, status_every_s, log_every_s)
    releaser = sync.releaser if sync is not None else None
    released = sync.released_names if sync is not None else set()
    sync_open = False
    gc_frozen = False
    try:
        with sigterm_raises():
            # The full collection runs before the sinks open: it holds the interpreter for
            # 50-150 ms on a busy host, longer than a robot's control tick and its servos' bus
            # watchdog (100 ms). Freezing is O(1): once more after the sinks open.
            gc_frozen = freeze_gc if freeze_gc is not None else sync is not None
            if gc_frozen:
                gc.collect()
                gc.freeze()
            for sink in sinks:
                sink.open()
                opened.append(sink)
            direct = [s for s in opened if s.name not in released]
            if sync is not None:
                sync_open = True
                for line in sync.open():
                    console.message(line)
            if gc_frozen:
                gc.freeze()
            for batch in source.frames():
                for frame in batch:
                    if duration_s is not None and frame.t_s >= duration_s:
                        reason = "duration reached"
                        raise StopIteration
                    w0 = time.perf_counter()
                    if sync is not None:
                        frame = sync.stamp(frame)
                    for sink in direct:
                        try:
                            sink.write(frame)
                        except SinkFailed as e:
                            e.sink = sink.name
                            raise
                    if releaser is not None:
                        releaser.put(frame)
                    write_s.append(time.perf_counter() - w0)
                    frames += 1
                if releaser is not None:
                    _check_releaser(releaser)
                _messages(console, opened)
                now = time.monotonic()
                if console.every_s and now - last_status >= console.every_s:
                    last_status = now
                    parts = [f"t={frames / 30:6.1f}s frames={frames}"]
                    for s in (source, *opened):
                        line = s.stats().get("status")
                        if line:
                            parts.append(line)
                    if sync is not None:
                        parts.append(sync.status())
                    console.status("  ".join(parts))
    except StopIteration:
        pass
    except KeyboardInterrupt:
        reason = "interrupted"
    except Terminated:
        reason = "terminated"
    except SinkFailed as e:
        reason = "sink failed"
        failure = f"{getattr(e, 'sink', None) or 'sink'}: {e}"
    finally:
        errors = []
        if sync_open:  # before the sinks close: the release thread writes to some of them
            errors += sync.close(drain=sys.exc_info()[1] is None and reason in NORMAL_ENDS)
            if releaser is not None and releaser.error is not None and failure is None:
                e = releaser.error
                failure = f"{releaser.error_sink or 'sink'}: {e}"
                if reason in NORMAL_ENDS:
                    reason = "sink failed"
        if gc_frozen:
            gc.unfreeze()
        # A stream that did not end normally (an exception on its way out, a signal, a failed
        # sink) tells the sinks that care (the recorder keeps a .partial file, not the target).
        if sys.exc_info()[1] is not None:
            incomplete = "the stream failed"
        else:
            incomplete = None if reason in NORMAL_ENDS else reason
        for sink in reversed(opened):
            try:
                if incomplete and hasattr(sink, "mark_incomplete"):
                    sink.mark_incomplete(incomplete)
                sink.close()
            except Exception as e:  # keep closing the others: a robot must still reach neutral
                errors.append(f"{sink.name}: {e}")
        try:
            source.close()
        except Exception as e:
            errors.append(f"source: {e}")
        console.end()
        _messages(console, opened)
        if failure and failure not in errors:
            errors.insert(0, failure)
        for e in errors:
            console.message(f"error: {e}")
    stats = {
        "reason": reason,
        "frames": frames,
        "wall_s": time.monotonic() - t0,
        "sink_write_ms": percentiles_ms(write_s),
        "source": source.stats(),
        "sinks": {s.name: s.stats() for s in opened},
        "close_errors": errors,
    }
    if sync is not None:
        stats["sync"] = sync.stats()
        stats.update(sync.top_level())
    # A source or sink may publish headline numbers (audio_s, rtf, latency_ms, ...) under
    # "summary" in its stats: they go to the top level, without overriding the loop's own keys.
    for part in (stats["source"], *stats["sinks"].values()):
        for key, value in (part.get("summary") or {}).items():
            stats.setdefault(key, value)
    # A robot sink's bus numbers (bus_writes, bus_hz, clamped, limit_violations, faults, and
    # latency_ms measured to the bus write) go to the top level and take precedence.
    for part in stats["sinks"].values():
        stats.update(part.get("top_level") or {})
    if stats_json:
        atomic_write_json(stats_json, stats)
    return stats
