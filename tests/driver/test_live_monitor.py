"""The live voice monitor (issue #12 item 2: "with a live microphone, --play monitors the voice
delayed by L"), end to end against a private PulseAudio (tests/fakes/pulse.py; runs in CI).

`speechact stream --audio mic:speechact_mic --play --play-device speechact_speaker --ws ...`
runs as a user runs it, while real speech is played into the virtual microphone in real time.
This process records, through PortAudio, both the microphone and the virtual speaker's monitor,
every block timed from the ADC time PortAudio gives (``MonitorRecorder``), and a WebSocket client
notes when each frame arrives. Then:

- the voice leaves the speaker L after it reached the microphone: each voiced 200 ms piece of
  the microphone recording is found by cross-correlation in the speaker recording, at its
  microphone time + ``playback_delay_ms`` (what the stats state), within MIC_TOLERANCE_S;
- the sound and the frames meet: the speaker plays audio time t, and the frame of audio time
  t reaches the avatar client, at the stream's own wall time of t (``clock_offset_s`` + t) + L;
- stopping closes the output cleanly: at the end of ``--duration`` the last audio is played out
  (drained, not cut) and the process exits 0; on SIGINT it exits 130 within a bounded time,
  with the playback's stats and nothing left playing.

Below those, the timing of a microphone or a speaker that is not at 16 kHz (soxr resamples, and
its streaming filter holds back 6-26 ms of output): a mic block is timed from when its last
sample was heard, and a playback block is placed at its due time, through the resampler.

Every wait is bounded (subprocess timeouts, joins with timeouts).
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from speechact.driver.audio import load_audio_16k
from speechact.driver.playback import OUTPUT_BLOCK_S
from speechact.model.features import SAMPLE_RATE_HZ
from tests.conftest import DATA
from tests.fakes.pulse import MonitorRecorder, pulse_audio_module  # noqa: F401

SPEECH = DATA / "2_scott_0_3_3_s10-20.wav"
STREAM_S = 4.0
BLOCK_MS = 20.0  # the stream's (default) audio block
REC_BLOCK_MS = 10.0  # the test's two recorders
REC_LATENCY_S = 0.2  # a generous input buffer: a busy machine must not make a recorder drop audio
SEGMENT_S = 0.2  # the speech is located piece by piece, so one glitch costs one piece
SEARCH_S = 0.15  # around each piece's expected place: more than any error that could pass
FRAME_S = 1 / 30

# The speaker against the stream's own timeline (its wall time of audio time t, clock_offset_s +
# t, + L): as in tests/driver/test_playback.py, one playback output buffer (the fill is placed
# by PortAudio's DAC time per buffer), one block of the speaker recorder (its timeline comes
# from its blocks' ADC times) and 5 ms for the null sink's rendering granularity and
# PulseAudio's latency reports.
SPEAKER_TOLERANCE_S = OUTPUT_BLOCK_S + REC_BLOCK_MS / 1e3 + 0.005
# The speaker against the microphone as this process recorded it: the above, plus the error of
# the stream's own estimate of when its audio was at the microphone (the lower envelope of its
# 20 ms blocks' ADC times: at most one of its blocks) and one block of the microphone recorder.
MIC_TOLERANCE_S = SPEAKER_TOLERANCE_S + BLOCK_MS / 1e3 + REC_BLOCK_MS / 1e3
# A frame at the client against the stream's final timeline: the clock's offset moves within
# the arrival jitter of the stream's blocks (one block) while it settles, the release thread
# wakes within two of the interpreter's switch intervals (another thread may hold it), and the
# WebSocket server's send and this client's receive are two more thread wake-ups.
FRAME_TOLERANCE_S = BLOCK_MS / 1e3 + 4 * sys.getswitchinterval() + 0.005
# From the last sample's due time to the process's exit: the output's own buffer (its latency,
# about 100 ms, compensated: the drain waits for it), closing the sinks and the devices, the
# stats file and the interpreter's exit, on a loaded 2-core host.
CLOSE_S = 3.0


@pytest.fixture(scope="module")
def speech_20s(tmp_path_factory) -> Path:
    """Two passes of a real BEAT2 speech slice: the feed outlasts the stream's start-up."""
    x = load_audio_16k(SPEECH)
    path = tmp_path_factory.mktemp("speech") / "speech20.wav"
    sf.write(path, np.concatenate([x, x]), SAMPLE_RATE_HZ, subtype="FLOAT")
    return path


@pytest.fixture
def devices(pulse_audio_module):  # noqa: F811
    """The private server, this process's PortAudio on it."""
    pulse_audio_module.activate()
    yield pulse_audio_module
    pulse_audio_module.deactivate()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FrameClient:
    """A WebSocket avatar client on a thread: (t_s, monotonic arrival) of every binary frame."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.got: list[tuple[float, float]] = []
        self.connected = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from websockets.sync.client import connect

        from speechact.driver.sinks.avatar_protocol import BINARY_HEADER

        deadline = time.monotonic() + 60
        while not self._stop.is_set() and time.monotonic() < deadline:
            try:
                ws = connect(f"ws://127.0.0.1:{self.port}/?format=binary", open_timeout=1)
            except OSError:
                time.sleep(0.05)
                continue
            self.connected.set()
            with ws:
                while not self._stop.is_set():
                    try:
                        msg = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    except Exception:
                        return
                    now = time.monotonic()
                    if isinstance(msg, bytes):
                        _, _, t_s = BINARY_HEADER.unpack_from(msg)
                        self.got.append((t_s, now))
            return

    def stop(self) -> np.ndarray:
        self._stop.set()
        self._thread.join(timeout=5)
        assert not self._thread.is_alive()
        return np.array(self.got, np.float64).reshape(-1, 2)


def _time_of(t_first: np.ndarray, rec_block: int):
    """index in a recording -> monotonic time, from its own and neighbouring blocks' ADC times."""

    def time_of(index: int) -> float:
        b = min(index // rec_block, t_first.shape[0] - 1)
        return float(np.median(t_first[max(0, b - 5) : b + 6])) + index / SAMPLE_RATE_HZ

    return time_of


def _index_of(t_first: np.ndarray, t: float) -> int:
    return round((t - float(np.median(t_first))) * SAMPLE_RATE_HZ)


def _find(piece: np.ndarray, recorded: np.ndarray, t_first: np.ndarray, expect_t: float):
    """(monotonic time at which ``piece`` starts in ``recorded``, searched within SEARCH_S of
    ``expect_t``; normalised correlation peak), or (inf, 0) if that part was not recorded."""
    from scipy.signal import correlate

    n, search = piece.shape[0], round(SEARCH_S * SAMPLE_RATE_HZ)
    expect = _index_of(t_first, expect_t)
    lo = max(0, expect - search)
    window = recorded[lo : expect + n + search]
    if window.shape[0] < n + search:
        return float("inf"), 0.0
    c = correlate(window, piece, mode="valid", method="fft")
    k = int(np.argmax(np.abs(c)))
    seg = window[k : k + n]
    peak = float(np.abs(c[k]) / np.sqrt(np.sum(piece**2) * np.sum(seg**2) + 1e-20))
    rec_block = recorded.shape[0] // t_first.shape[0]
    return _time_of(t_first, rec_block)(lo + k), peak


def _voiced_pieces(recorded, t_first, t_lo, t_hi):
    """[(monotonic start time, samples)] of the SEGMENT_S pieces of a recording between two
    times that carry speech (not a pause)."""
    n = round(SEGMENT_S * SAMPLE_RATE_HZ)
    rec_block = recorded.shape[0] // t_first.shape[0]
    time_of = _time_of(t_first, rec_block)
    start = max(0, _index_of(t_first, t_lo))
    stop = min(recorded.shape[0], _index_of(t_first, t_hi))
    pieces = [(i, recorded[i : i + n]) for i in range(start, stop - n + 1, n)]
    if not pieces:
        return []
    rms = np.array([np.sqrt(np.mean(p**2)) for _, p in pieces])
    floor = 0.3 * np.median(rms)
    return [(time_of(i), p) for (i, p), r in zip(pieces, rms) if r >= floor and r > 1e-4]


def _all_played(play: dict) -> None:
    """Every pushed sample was played (none dropped as late), the tail included."""
    assert play["late_s"] < 0.1, play
    assert play["played_s"] + play["late_s"] == pytest.approx(play["pushed_s"], abs=0.02), play


def _stream_cmd(dev, tmp_path: Path, port: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "speechact.driver.cli", "stream", "--audio", f"mic:{dev.mic}",
            "--play", "--play-device", dev.speaker, "--ws", f"127.0.0.1:{port}",
            "--stats-json", str(tmp_path / "stats.json"), "--quiet", *extra]  # fmt: skip


def test_live_mic_monitor_plays_the_voice_delayed_by_l_with_the_frames(devices, speech_20s, tmp_path):
    port = _free_port()
    mic_rec = MonitorRecorder(devices.mic, REC_BLOCK_MS, latency=REC_LATENCY_S)
    spk_rec = MonitorRecorder(devices.speaker_monitor, REC_BLOCK_MS, latency=REC_LATENCY_S)
    feed = devices.feed(speech_20s)
    client = FrameClient(port)
    cmd = _stream_cmd(devices, tmp_path, port, "--duration", str(STREAM_S))
    try:
        p = subprocess.run(cmd, env=devices.env, capture_output=True, text=True, timeout=120)
        exited = time.monotonic()
        time.sleep(0.2)  # the speaker's last buffer into its monitor
    finally:
        frames = client.stop()
        mic, mic_t = mic_rec.stop()
        spk, spk_t = spk_rec.stop()
        feed.terminate()
        feed.wait(timeout=5)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "playing the audio on speechact_speaker" in p.stderr, p.stderr
    s = json.loads((tmp_path / "stats.json").read_text())
    assert s["reason"] == "duration reached" and not s["close_errors"], s
    L = s["playback_delay_ms"] / 1e3
    offset = s["sync"]["clock_offset_s"]
    play = s["sync"]["playback"]
    audio = s["source"]["audio"]
    assert audio["kind"] == "mic" and audio["adc_timestamps"] and audio["dropped_blocks"] == 0
    assert play["device"] == devices.speaker and play["dac_timestamps"], play
    for rec in (mic_rec, spk_rec):
        assert rec.src.stats()["dropped_blocks"] == 0 and rec.src.stats()["adc_timestamps"]

    # 1. The voice at the microphone comes out of the speaker L later.
    pieces = _voiced_pieces(mic, mic_t, offset + 0.3, offset + audio["audio_s"] - 0.1)
    assert len(pieces) >= 10, len(pieces)  # ~3.6 s of speech in 200 ms pieces, pauses left out
    found = [_find(x, spk, spk_t, t + L) for t, x in pieces]
    sound_err = np.array([f - (t + L) for (t, _), (f, _) in zip(pieces, found)])
    peaks = np.array([pk for _, pk in found])
    good = (peaks > 0.9) & (np.abs(sound_err) < MIC_TOLERANCE_S)
    report = {
        "sound_err_ms": np.round(sound_err * 1e3, 1).tolist(),
        "peaks": np.round(peaks, 2).tolist(),
        "L_ms": 1e3 * L,
        "playback": {k: v for k, v in play.items() if k != "status"},
    }
    print(json.dumps(report))
    # Every piece there and on time, unless the playback or a recorder glitched on a busy host
    # (an underrun, a late block, a re-placement, a recorder's input overflow): then most.
    glitches = play["underruns"] + play["late_blocks"] + play["resyncs"]
    glitches += sum(r.src.stats()["status_flags"] for r in (mic_rec, spk_rec))
    need = 0.9 if glitches == 0 else 0.6
    assert good.mean() >= need, report
    assert abs(np.median(sound_err[peaks > 0.9])) < MIC_TOLERANCE_S, report
    _all_played(play)
    # The whole stream's audio was played, its tail too (drained at the end, not cut): the last
    # voiced piece before the end is in the speaker recording.
    assert good[-3:].any(), report
    assert play["pushed_s"] == pytest.approx(audio["audio_s"], abs=0.03)

    # 2. Each frame reaches the avatar client at its audio time + L on the stream's clock, one
    # by one (33 ms apart, not a window of 4 at once), together with its sound.
    assert frames.shape[0] >= 0.9 * s["frames"], (frames.shape, s["frames"])
    frame_err = frames[:, 1] - (offset + frames[:, 0] + L)
    late = s["late_frames"]
    on_time = np.abs(frame_err) < FRAME_TOLERANCE_S
    fr = {"p50": float(np.median(frame_err)) * 1e3, "max_abs": float(np.abs(frame_err).max()) * 1e3}
    print(json.dumps({"frame_err_ms": fr, "late_frames": late, "release": s["sync"]["release"]}))
    assert on_time.sum() >= min(0.95 * frames.shape[0], frames.shape[0] - late - 2), (fr, late)
    gaps = np.diff(frames[:, 1])
    assert np.mean(gaps < 0.25 * FRAME_S) < 0.25, np.round(gaps * 1e3).tolist()
    # sound vs frames: the same audio time, heard and shown within the two measurements' errors
    print(f"sound p50 {1e3 * np.median(sound_err[peaks > 0.9]):.1f} ms, frames p50 {fr['p50']:.1f} ms")
    assert abs(np.median(sound_err[peaks > 0.9]) - np.median(frame_err)) < MIC_TOLERANCE_S

    # 3. The end of --duration: the last audio was played out (the process waited for it: it
    # left the speaker L after the end), then everything closed at once.
    end = offset + audio["audio_s"]
    assert end + L <= exited < end + L + CLOSE_S, (exited - end, L)


def test_ctrl_c_stops_the_live_monitor_promptly_and_closes_the_output(devices, speech_20s, tmp_path):
    port = _free_port()
    spk_rec = MonitorRecorder(devices.speaker_monitor, REC_BLOCK_MS, latency=REC_LATENCY_S)
    feed = devices.feed(speech_20s)
    client = FrameClient(port)
    p = subprocess.Popen(
        _stream_cmd(devices, tmp_path, port), env=devices.env,
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60  # start-up on a loaded host
        while len(client.got) < 30 and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)  # one second of frames: the voice is being monitored
        assert p.poll() is None and len(client.got) >= 30, p.poll()
        p.send_signal(signal.SIGINT)
        sent = time.monotonic()
        out, err = p.communicate(timeout=30)
        exited = time.monotonic()
        time.sleep(0.3)  # the recorder hears whatever the speaker still plays
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate(timeout=10)
        frames = client.stop()
        spk, spk_t = spk_rec.stop()
        feed.terminate()
        feed.wait(timeout=5)
    assert p.returncode == 128 + signal.SIGINT, err[-2000:]
    assert "Traceback" not in err, err[-2000:]
    s = json.loads((tmp_path / "stats.json").read_text())
    assert s["reason"] == "interrupted" and not s["close_errors"], s
    L = s["playback_delay_ms"] / 1e3
    play = s["sync"]["playback"]
    # What was heard before Ctrl-C is still played (L of it was on its way), then the output
    # closes: the process is gone within L + the device's buffer + CLOSE_S.
    print(f"SIGINT -> exit {exited - sent:.2f} s")
    assert exited - sent < L + CLOSE_S, exited - sent
    _all_played(play)
    assert play["pushed_s"] > 0.9
    # Nothing plays after the process is gone (the output was not left running or looping).
    after = spk[max(0, _index_of(spk_t, exited + 0.05)) :]
    before = spk[: _index_of(spk_t, exited - L)]
    assert after.shape[0] > 0.1 * SAMPLE_RATE_HZ
    assert np.sqrt(np.mean(before**2)) > 1e-3  # the voice was on the speaker...
    assert np.max(np.abs(after)) < 1e-4, np.max(np.abs(after))  # ... and stopped with the stream
    # The frames stopped too: none arrived after the interrupt's drain.
    assert frames.shape[0] > 0 and frames[:, 1].max() < exited


# -- a microphone at another rate than 16 kHz: its blocks keep the sound's time --------------------


class _Collect:
    """A ``MicAudioSource`` read on a daemon thread for ``seconds``: (samples, block end times)."""

    def __init__(self, src, seconds: float) -> None:
        self.src, self.n = src, round(seconds * 1000 / src.block_ms)
        self.got: list = []
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for block, arrival in self.src.blocks():
                self.got.append((block, arrival))
                if len(self.got) >= self.n:
                    break
        except BaseException as e:
            self.error = e

    def result(self, timeout_s: float):
        self._thread.join(timeout_s)
        self.src.close()
        assert not self._thread.is_alive() and self.error is None, self.error
        x = np.concatenate([b for b, _ in self.got])
        n = self.got[0][0].shape[0]
        ends = np.array([a for _, a in self.got])
        return x, ends - (np.arange(1, ends.shape[0] + 1) * n - 1) / SAMPLE_RATE_HZ


def test_a_resampled_microphone_times_its_blocks_like_a_16k_one(devices, speech_20s):
    """The same microphone opened at 16 kHz and at 48 kHz (resampled by soxr, whose streaming
    filter holds back 20-30 ms of output): the same sound gets the same time from both. The
    held-back samples were heard before the block that finally brings them out, so a block's
    end time is the arrival of the device's piece minus what the resampler still holds."""
    from speechact.driver.audio import MicAudioSource

    feed = devices.feed(speech_20s)
    try:
        time.sleep(0.3)
        runs = [
            _Collect(MicAudioSource(REC_BLOCK_MS, devices.mic, latency=REC_LATENCY_S, rate_hz=r), 2.5)
            for r in (SAMPLE_RATE_HZ, 48000)
        ]
        (a, a_t), (b, b_t) = (r.result(timeout_s=15) for r in runs)
    finally:
        feed.terminate()
        feed.wait(timeout=5)
    assert runs[1].src.stats()["resampled"] and not runs[0].src.stats()["resampled"]
    t0 = float(np.median(a_t))  # the time of a's sample 0
    pieces = _voiced_pieces(a, a_t, t0 + 0.5, t0 + a.shape[0] / SAMPLE_RATE_HZ - 0.3)
    assert len(pieces) >= 5
    found = [_find(x, b, b_t, t) for t, x in pieces]
    errs = np.array([f - t for (t, _), (f, pk) in zip(pieces, found) if pk > 0.9])
    print("48k - 16k ms", np.round(errs * 1e3, 1).tolist())
    assert errs.shape[0] >= 0.8 * len(pieces)
    # Two recordings of one source through PortAudio, each timed from its ADC times: one block
    # of each and 5 ms for PulseAudio's latency reports (the resampler's hold-back, 20-30 ms,
    # would be outside).
    assert abs(np.median(errs)) < 0.007, np.round(errs * 1e3, 1).tolist()


class _PaStream:
    """PortAudio's input stream at the callback level (what sounddevice hands ``MicAudioSource``):
    ``start()`` delivers ``pieces`` pieces of ``frames`` samples with exact ADC times on a clock
    of its own (the monotonic clock - 1000 s), as fast as the callback takes them."""

    def __init__(self, *, samplerate, blocksize, callback, pieces, t0_pa, **_) -> None:
        self.rate, self.frames, self.callback = samplerate, blocksize, callback
        self.pieces, self.t0_pa = pieces, t0_pa
        self.latency = 0.01
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import types

        rng = np.random.default_rng(0)
        for p in range(self.pieces):
            x = rng.standard_normal((self.frames, 1)).astype(np.float32) * 0.1
            ti = types.SimpleNamespace(
                currentTime=time.monotonic() - 1000.0,
                inputBufferAdcTime=self.t0_pa + p * self.frames / self.rate,
            )
            self.callback(x, self.frames, ti, 0)

    def start(self) -> None:
        self._thread.start()

    def abort(self) -> None:
        self._thread.join(timeout=5)

    def close(self) -> None:
        pass


@pytest.mark.parametrize("rate_hz", [16000, 48000, 44100])
def test_mic_block_times_count_what_the_resampler_holds_back(devices, rate_hz):
    """Each 16 kHz block's time is when its last sample was at the ADC, exactly, whatever the
    device's rate: soxr's streaming filter holds back 6-21 ms of output (varying with its
    internal blocking), which the block times once left out (blocks stamped that much late)."""
    import types

    import sounddevice as sd

    from speechact.driver.audio import MicAudioSource

    src = MicAudioSource(20.0, devices.mic, rate_hz=rate_hz)
    # sample 0 was heard 1.8 s ago (PortAudio's times are trusted within PA_TIME_SANE_S of now)
    t0_pa = time.monotonic() - 1000.0 - 1.8
    pieces = 150  # 1.5 s in 10 ms pieces
    src._sd = types.SimpleNamespace(
        PortAudioError=sd.PortAudioError,
        InputStream=lambda **kw: _PaStream(**kw, pieces=pieces, t0_pa=t0_pa),
    )
    got = []
    try:
        for _block, end in src.blocks():
            got.append(end)
            if len(got) == 60:  # 1.2 s: the resampler's hold-back is in every one
                break
    finally:
        src.close()
    ends = np.array(got)
    # The end of block j (20 ms each): sample 0's time + (j + 1) * 20 ms, on the monotonic clock
    # (PaClock's offset is exact to the few microseconds between the fake's clock reading and
    # the callback's).
    want = t0_pa + 1000.0 + np.arange(1, ends.shape[0] + 1) * 0.020
    err_ms = (ends - want) * 1e3
    assert np.abs(err_ms).max() < 0.5, np.round(err_ms, 2).tolist()


@pytest.mark.parametrize("rate_hz", [None, 48000], ids=["16k", "48k-resampled"])
def test_playback_places_each_block_at_its_due_time_through_the_resampler(devices, rate_hz):
    """A block's place on the playback's timeline is its due time, also through soxr (whose
    streaming filter holds back ~21 ms of output at 16 -> 48 kHz, output that belongs before the
    block): so a resampled playback keeps the same room (RESYNC_S) around a jittery source as a
    16 kHz one, and a source that jumps 25 ms ahead is followed contiguously, not re-placed."""
    from speechact.driver.playback import RESYNC_S, Playback

    pb = Playback(devices.speaker, delay_s=0.3, rate_hz=rate_hz, drain_timeout_s=0.5)
    x = (0.1 * np.sin(np.arange(320) * 0.3)).astype(np.float32)
    with pb:
        t0 = time.monotonic()
        for i in range(50):  # 1 s of 20 ms blocks, due contiguously...
            pb.push(x, t0 + (i + 1) * 0.020)
        for i in range(50, 60):  # ... then 25 ms later than contiguous (a source's pause)
            pb.push(x, t0 + (i + 1) * 0.020 + 0.025)
    st = pb.stats()
    assert st["resampled"] == (rate_hz is not None)
    placement = st["placement_error_ms"]
    assert abs(placement["p50"]) < 0.1, placement  # on its due time, to the sample
    assert 0.025 * 1e3 < RESYNC_S * 1e3 and placement["max"] < 0.1, placement
    assert st["resyncs"] == 0, st
