"""Text to speech for ``speechact say``: 16 kHz mono float32 speech, and an audio source of it.

Two voices behind one small interface (``synthesize(text) -> (n,) float32 at 16 kHz``):

- ``EspeakTts``: espeak-ng (the Debian package ``espeak-ng``), the zero-setup default. It runs
  as a subprocess (text on stdin, never on the command line; a WAV on stdout) with a timeout,
  and its 22.05 kHz output is resampled to 16 kHz with soxr.
- ``PiperTts``: a Piper voice (``VOICE.onnx`` + ``VOICE.onnx.json``) that the user has
  downloaded, run by the ``piper-tts`` package (``pip install piper-tts``; GPL-3.0, so it runs
  as a separate program like espeak-ng, never imported here), one process per line. Nothing is
  ever fetched: a missing file or package is a one-line error saying what to get.

``SpeechSource`` is an ``AudioSource`` (``speechact.driver.audio``): it speaks one text, or the
lines of a text stream (stdin: a chatbot's replies) one after another, and between them keeps
the stream going with silence, so that the body idles between lines instead of the stream
restarting. Paced in real time (block i leaves when its last sample would have been heard)
unless ``realtime=False``. Lines are synthesized on a reader thread while the stream runs.
"""

from __future__ import annotations

import io
import queue
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np

from speechact.driver.audio import block_samples
from speechact.errors import InputError
from speechact.model.features import SAMPLE_RATE_HZ

ESPEAK_EXECUTABLE = "espeak-ng"
ESPEAK_DEFAULT_VOICE = "en-us"
# espeak-ng renders ~100x faster than real time; the timeout only catches a hung process.
ESPEAK_TIMEOUT_BASE_S = 10.0
ESPEAK_TIMEOUT_PER_CHAR_S = 0.01
# Piper loads its voice (tens of MB of ONNX) for every line, then renders ~10x real time on a CPU.
PIPER_TIMEOUT_BASE_S = 60.0
PIPER_TIMEOUT_PER_CHAR_S = 0.05
MAX_LINE_CHARS = 5000  # one line of a chat reply; longer is most likely not text
LEAD_SILENCE_S = 0.5  # before the first line: the stream and the robot's ramp start at rest
TAIL_SILENCE_S = 1.0  # after the last line: the last words' motion completes, the body settles
LINE_QUEUE = 16  # synthesized lines waiting to be spoken (then the reader waits: back pressure)
POLL_S = 0.2  # how often waits look at the stop flag


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def to_16k(x: np.ndarray, rate_hz: int) -> np.ndarray:
    """Mono float32 at 16 kHz (soxr, high quality)."""
    x = np.asarray(x, np.float32)
    if x.ndim == 2:
        x = x.mean(axis=1, dtype=np.float32)
    if int(rate_hz) == SAMPLE_RATE_HZ:
        return np.ascontiguousarray(x)
    import soxr

    return np.asarray(soxr.resample(x, int(rate_hz), SAMPLE_RATE_HZ), np.float32)


class EspeakTts:
    """espeak-ng in a subprocess (see the module docstring). voice: an espeak-ng voice name
    (``espeak-ng --voices``); words_per_minute: speaking rate (espeak-ng's default 175)."""

    def __init__(
        self,
        voice: str = ESPEAK_DEFAULT_VOICE,
        *,
        words_per_minute: int | None = None,
        executable: str = ESPEAK_EXECUTABLE,
    ) -> None:
        exe = shutil.which(executable)
        if exe is None:
            raise InputError(
                f"{executable} not found: install it (Debian/Ubuntu: apt install espeak-ng), "
                "or pass --voice VOICE.onnx (a Piper voice)"
            )
        if words_per_minute is not None and not 80 <= int(words_per_minute) <= 450:
            raise InputError(f"--words-per-minute must be 80..450, got {words_per_minute}")
        self.executable = exe
        self.voice = str(voice)
        self.words_per_minute = words_per_minute
        self.name = f"espeak-ng ({self.voice})"

    def synthesize(self, text: str) -> np.ndarray:
        """Speech for ``text`` (16 kHz mono float32); InputError when espeak-ng fails."""
        import soundfile as sf

        cmd = [self.executable, "--stdout", "-b", "1", "--stdin", "-v", self.voice]
        if self.words_per_minute is not None:
            cmd += ["-s", str(int(self.words_per_minute))]
        timeout = ESPEAK_TIMEOUT_BASE_S + ESPEAK_TIMEOUT_PER_CHAR_S * len(text)
        try:
            p = subprocess.run(cmd, input=text.encode("utf-8"), capture_output=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise InputError(
                f"espeak-ng: no speech after {timeout:g} s for a {len(text)}-character line"
            ) from None
        except OSError as e:
            raise InputError(f"espeak-ng: cannot run {self.executable} ({e})") from None
        err = _one_line(p.stderr.decode("utf-8", "replace"))
        if p.returncode != 0 or not p.stdout:
            raise InputError(f"espeak-ng -v {self.voice}: {err or f'exit status {p.returncode}'}")
        try:
            x, rate = sf.read(io.BytesIO(p.stdout), dtype="float32", always_2d=True)
        except Exception as e:
            raise InputError(f"espeak-ng: its output is not a WAV ({_one_line(str(e))})") from None
        return to_16k(x, rate)


def _piper_command() -> list[str] | None:
    """How to run Piper: its ``piper`` program on PATH (e.g. ``pipx install piper-tts``), else
    ``python -m piper`` where the piper-tts package is installed beside us; None if neither."""
    import importlib.util
    import sys

    exe = shutil.which("piper")
    if exe is not None:
        return [exe]
    try:
        found = importlib.util.find_spec("piper") is not None
    except (ImportError, ValueError):
        found = False
    return [sys.executable, "-m", "piper"] if found else None


class PiperTts:
    """A Piper voice the user downloaded: ``model`` = VOICE.onnx, its config VOICE.onnx.json
    beside it (or ``config``). Piper (the ``piper-tts`` package, GPL-3.0) runs as a separate
    program, like espeak-ng: one process per line, text on stdin, a WAV file out."""

    def __init__(self, model: str | Path, config: str | Path | None = None) -> None:
        model = Path(model)
        config = Path(config) if config is not None else model.with_name(model.name + ".json")
        if model.suffix != ".onnx":
            raise InputError(f"--voice {model}: expected a Piper voice model, VOICE.onnx")
        if not model.is_file():
            raise InputError(
                f"--voice {model}: voice model not found (download VOICE.onnx and VOICE.onnx.json)"
            )
        if not config.is_file():
            raise InputError(
                f"--voice {model}: its config {config.name} is missing (Piper voices come as a pair)"
            )
        cmd = _piper_command()
        if cmd is None:
            raise InputError(
                f"--voice {model}: Piper voices need the piper-tts package (pip install piper-tts)"
            )
        self.command = [*cmd, "--model", str(model.resolve()), "--config", str(config.resolve())]
        self.model = model
        self.name = f"piper ({model.name})"

    def synthesize(self, text: str) -> np.ndarray:
        """Speech for ``text`` (16 kHz mono float32); InputError when Piper fails."""
        import tempfile

        import soundfile as sf

        line = " ".join(text.split())  # one line: Piper speaks stdin line by line
        timeout = PIPER_TIMEOUT_BASE_S + PIPER_TIMEOUT_PER_CHAR_S * len(line)
        with tempfile.TemporaryDirectory(prefix="speechact-piper-") as d:
            out = Path(d) / "line.wav"
            try:
                p = subprocess.run(
                    [*self.command, "--output-file", str(out)],
                    input=(line + "\n").encode("utf-8"),
                    capture_output=True,
                    timeout=timeout,
                )
            except subprocess.TimeoutExpired:
                raise InputError(f"{self.name}: no speech after {timeout:g} s") from None
            except OSError as e:
                raise InputError(f"{self.name}: cannot run {self.command[0]} ({e})") from None
            if p.returncode != 0 or not out.is_file():
                lines = p.stderr.decode("utf-8", "replace").strip().splitlines()
                why = _one_line(lines[-1]) if lines else f"exit status {p.returncode}"
                raise InputError(f"--voice {self.model}: Piper failed ({why})")
            try:
                x, rate = sf.read(str(out), dtype="float32", always_2d=True)
            except Exception as e:
                raise InputError(f"{self.name}: its output is not a WAV ({_one_line(str(e))})") from None
        return to_16k(x, rate)


def open_tts(voice: str | None = None, *, espeak_voice: str = ESPEAK_DEFAULT_VOICE, words_per_minute=None):
    """``--voice PATH`` (a Piper voice) or espeak-ng."""
    if voice:
        return PiperTts(voice)
    return EspeakTts(espeak_voice, words_per_minute=words_per_minute)


class SpeechSource:
    """Spoken lines as an ``AudioSource`` (see the module docstring).

    tts: anything with ``synthesize(text) -> 16 kHz float32`` and a ``name``.
    text: one text to speak (synthesized here, so that errors come before any sink opens);
    lines: or an iterable of lines (a text stream, read on a thread: blank lines are skipped),
    spoken as they come, with silence between them; the stream ends when the iterable does.
    """

    def __init__(
        self,
        tts,
        *,
        text: str | None = None,
        lines: Iterable[str] | None = None,
        block_ms: float = 20.0,
        realtime: bool = True,
        lead_s: float = LEAD_SILENCE_S,
        tail_s: float = TAIL_SILENCE_S,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if (text is None) == (lines is None):
            raise ValueError("SpeechSource: give text or lines")
        self.tts = tts
        self.block = block_samples(block_ms)
        self.realtime = realtime
        self.lead = int(round(lead_s * SAMPLE_RATE_HZ))
        self.tail = int(round(tail_s * SAMPLE_RATE_HZ))
        self._clock, self._sleep = clock, sleep
        self._queue: queue.Queue = queue.Queue(maxsize=LINE_QUEUE)
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._lines_in = lines
        self.samples = 0
        self.speech_samples = 0
        self.lines_spoken = 0
        self.lines: list[dict] = []  # the latest spoken lines: text, start_s, end_s (stream time)
        self.synth_s: list[float] = []
        if text is not None:
            text = text.strip()
            if not text:
                raise InputError("say: the text is empty")
            self._queue.put(("line", text, self._synthesize(text)))
            self._queue.put(("end", None, None))

    def _synthesize(self, text: str) -> np.ndarray:
        if len(text) > MAX_LINE_CHARS:
            raise InputError(f"say: a line of {len(text)} characters (at most {MAX_LINE_CHARS})")
        t = time.perf_counter()
        x = self.tts.synthesize(text)
        self.synth_s.append(time.perf_counter() - t)
        if x.size and not np.isfinite(x).all():
            raise InputError(f"{self.tts.name}: the speech has NaN/inf samples")
        return x

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def _read(self) -> None:
        try:
            for raw in self._lines_in:
                if self._stop.is_set():
                    return
                line = raw.strip()
                if line and not self._put(("line", line, self._synthesize(line))):
                    return
        except BaseException as e:  # handed to the stream, raised there
            self._put(("error", e, None))
            return
        self._put(("end", None, None))

    def _next(self, wait: bool):
        try:
            return self._queue.get(timeout=POLL_S) if wait else self._queue.get_nowait()
        except queue.Empty:
            return None

    def blocks(self) -> Iterator[tuple[np.ndarray, float]]:
        """Yield (block, arrival_s) of speech and silence until the last line and the tail."""
        if self._lines_in is not None and self._reader is None:
            self._reader = threading.Thread(target=self._read, name="say-reader", daemon=True)
            self._reader.start()  # daemon: a read of stdin cannot be interrupted
        B = self.block
        buf = np.zeros(self.lead, np.float32)  # what is to be played, from the stream's position
        ended = False
        t0 = self._clock()
        while True:
            while buf.shape[0] < B and not ended:  # need more audio for this block
                item = self._next(wait=not self.realtime)
                if item is None:
                    if not self.realtime:
                        continue  # offline: wait for the next line (the reader ends it)
                    buf = np.concatenate([buf, np.zeros(B - buf.shape[0], np.float32)])  # silence
                    break
                kind, value, audio = item
                if kind == "error":
                    raise value
                if kind == "end":
                    ended = True
                    buf = np.concatenate([buf, np.zeros(self.tail, np.float32)])
                    break
                start = self.samples + buf.shape[0]
                self.lines.append(
                    {
                        "text": value[:80],
                        "start_s": start / SAMPLE_RATE_HZ,
                        "end_s": (start + audio.shape[0]) / SAMPLE_RATE_HZ,
                    }
                )
                del self.lines[:-100]
                self.lines_spoken += 1
                self.speech_samples += audio.shape[0]
                buf = np.concatenate([buf, audio])
            if buf.shape[0] == 0:
                return
            block, buf = buf[:B].copy(), buf[B:]
            if self.realtime:
                delay = t0 + (self.samples + block.shape[0]) / SAMPLE_RATE_HZ - self._clock()
                if delay > 0:
                    self._sleep(delay)
            self.samples += block.shape[0]
            yield block, self._clock()

    def close(self) -> None:
        """Stop reading lines (idempotent; a reader blocked on stdin is a daemon thread)."""
        self._stop.set()

    def stats(self) -> dict:
        """Lines spoken, seconds of speech and of audio handed out (silence included), the
        synthesis time per line in milliseconds (p50, max) and the last lines with their times."""
        synth = np.asarray(self.synth_s) * 1e3
        return {
            "kind": "tts",
            "voice": self.tts.name,
            "lines": self.lines_spoken,
            "speech_s": self.speech_samples / SAMPLE_RATE_HZ,
            "audio_s": self.samples / SAMPLE_RATE_HZ,
            "synth_ms": {
                "p50": float(np.percentile(synth, 50)) if synth.size else None,
                "max": float(synth.max()) if synth.size else None,
            },
            "spoken": list(self.lines),
        }
