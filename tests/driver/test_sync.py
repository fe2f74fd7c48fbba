"""Constant latency (issue #12 item 2): L from the model, the audio clock, the release thread,
late frames, and ``run_stream(sync=...)``."""

from __future__ import annotations

import sys
import threading
import time
import types

import numpy as np
import pytest

import speechact.driver.sinks.ws  # noqa: F401  (imported outside capsys: see below)
from speechact.driver import sync
from speechact.driver.stream import SinkFailed, exit_status, run_stream
from speechact.frame import MotionFrame
from speechact.model import features as feat
from speechact.model.body import layout
from speechact.model.features import SAMPLE_RATE_HZ, MfccConfig

FRAME_S = 1 / layout.MOTION_FPS


def _frame(n: int, **kw) -> MotionFrame:
    return MotionFrame(
        t_s=n * FRAME_S,
        poses=np.zeros(layout.POSE_DIM, np.float32),
        trans=np.zeros(3, np.float32),
        expressions=np.zeros(layout.EXPRESSION_DIM, np.float32),
        index=n,
        **kw,
    )


def _release_tolerance_s() -> float:
    """How late a thread woken at a deadline may run on this host now: the clock's resolution,
    the interpreter's switch interval (the GIL holder may keep it that long) and the worst
    oversleep of a few short sleeps measured here (the load the other processes put on us)."""
    over = []
    for _ in range(10):
        t = time.monotonic()
        time.sleep(0.005)
        over.append(time.monotonic() - t - 0.005)
    res = time.get_clock_info("monotonic").resolution
    return res + 2 * sys.getswitchinterval() + 3 * max(over) + 0.002


# ----------------------------------------------------------------------------- L from the model
def _brute_force_latency_s(w_m: int, d: int, cfg: MfccConfig) -> float:
    """The engine's rule, sample by sample: window k's frames go out when the MFCC has completed
    every frame of window k + d."""
    worst, k = 0.0, 0
    for s in range(1, 4 * SAMPLE_RATE_HZ):  # two periods of the framing and more
        done = feat.frames_complete(s, cfg)
        while (k + d + 1) * w_m <= done:  # window k is out at s samples
            worst = max(worst, s / SAMPLE_RATE_HZ - k * w_m * FRAME_S)
            k += 1
    return worst


@pytest.mark.parametrize("framing", ["centered", "causal"])
@pytest.mark.parametrize("d", [0, 1])
def test_algorithmic_latency_is_the_engines_rule_for_either_framing_and_lookahead(framing, d):
    cfg = MfccConfig(framing=framing)
    meta = types.SimpleNamespace(w_m=4, lookahead_windows=d, features=cfg)
    got = sync.algorithmic_latency_s(meta)
    assert got == pytest.approx(_brute_force_latency_s(4, d, cfg), abs=1 / SAMPLE_RATE_HZ)
    # the window (3.5 frames to the last centre) + the lookahead: 181 ms centred, 133 ms causal
    base = (feat.frame_last_sample(3, cfg) + 1) / SAMPLE_RATE_HZ
    assert got == pytest.approx(base + d * 4 * FRAME_S, abs=1 / SAMPLE_RATE_HZ)
    assert got == pytest.approx({"centered": 0.1807, "causal": 0.1334}[framing] + d * 4 * FRAME_S, abs=2e-4)


def test_the_bundled_engine_hands_frames_on_no_later_than_its_algorithmic_latency():
    """Streamed in 1 ms blocks, no frame comes out later after its audio start than the
    computed latency (and the worst one is within a block of it)."""
    from speechact.driver.audio import load_audio_16k
    from speechact.model.runtime import MotionEngine, open_runner
    from tests.conftest import TAKE1

    engine = MotionEngine(open_runner(None))
    x = load_audio_16k(TAKE1.with_suffix(".wav"))[: 2 * SAMPLE_RATE_HZ]
    block = 16
    worst, got = 0.0, 0
    for i in range(0, x.shape[0] - block + 1, block):
        for f in engine.push(x[i : i + block]):
            worst = max(worst, (i + block) / SAMPLE_RATE_HZ - f.t_s)
            got += 1
    assert got >= 50
    alg = sync.engine_latency_s(engine)
    assert alg - 1e-9 <= worst <= alg + block / SAMPLE_RATE_HZ  # a sample arrives with its block


def test_playback_delay_adds_a_block_and_the_margin_and_parses_the_option():
    meta = types.SimpleNamespace(w_m=4, lookahead_windows=0, features=MfccConfig())
    engine = types.SimpleNamespace(meta=meta)  # no detector
    pd = sync.playback_delay(engine, 20.0)
    assert pd.delay_s == pytest.approx(sync.algorithmic_latency_s(meta) + 0.020 + sync.MARGIN_MS / 1e3)
    assert pd.as_dict()["playback_delay_ms"] == pytest.approx(1e3 * pd.delay_s)
    assert sync.parse_delay_ms("auto") is None and sync.parse_delay_ms("OFF") == "off"
    assert sync.parse_delay_ms("150") == 150.0
    from speechact.errors import InputError

    for bad in ("-1", "nan", "soon"):
        with pytest.raises(InputError, match="--delay-ms"):
            sync.parse_delay_ms(bad)


# ----------------------------------------------------------------------------- the audio clock
def test_audio_clock_finds_the_sound_under_late_blocks_and_follows_a_drifting_mic_for_an_hour():
    """A mic 100 ppm slow against time.monotonic, 20 ms blocks arriving 0-15 ms late (5 % of them
    up to 80 ms, bursts): after an hour the clock is off by less than the smallest delay seen
    plus a millisecond; extrapolating from the first block would be 360 ms off."""
    rng = np.random.default_rng(0)
    clock = sync.AudioClock()
    t0, drift = 500.0, 1e-4
    block_s = 0.02
    errors = []
    n_blocks = int(3600 / block_s)
    delays = rng.uniform(0.0, 0.015, n_blocks)
    bursts = rng.random(n_blocks) < 0.05
    delays[bursts] += rng.uniform(0.0, 0.065, bursts.sum())
    first_arrival = None
    for i in range(n_blocks):
        pos = (i + 1) * block_s
        true_wall = t0 + pos * (1 + drift)  # when the block's last sample was sounded
        arrival = true_wall + delays[i]
        first_arrival = arrival if first_arrival is None else first_arrival
        clock.observe(pos, arrival)
        if i % 500 == 0 or i == n_blocks - 1:
            errors.append(clock.wall_s(pos) - true_wall)
    errors = np.array(errors[5:])
    assert np.all(errors >= -1e-3) and np.all(errors < 0.015 / 4 + 1e-3), errors.max()
    naive = first_arrival + (3600 - block_s) - (t0 + 3600 * (1 + drift))
    assert abs(naive) > 0.3


def test_audio_clock_follows_a_gap_smoothly_and_a_fast_source_at_once():
    clock = sync.AudioClock()
    pos = 0.0
    for _ in range(200):  # 4 s steady
        pos += 0.02
        clock.observe(pos, 10.0 + pos)
    assert clock.offset_s == pytest.approx(10.0)
    walls = []
    for _ in range(400):  # 100 ms of audio lost: arrivals 0.1 s later from here on
        pos += 0.02
        clock.observe(pos, 10.1 + pos)
        walls.append(clock.wall_s(pos))
    steps = np.diff(walls)
    assert steps.max() <= 0.02 * (1 + sync.CLOCK_SLEW) + 1e-9  # never a jump
    assert clock.offset_s == pytest.approx(10.1)  # caught up (window + 0.1 / slew < 8 s)
    clock.observe(pos + 1.0, 10.1 + pos)  # a whole second arriving at once: follows immediately
    assert clock.offset_s == pytest.approx(9.1)


def test_audio_tap_feeds_the_clock_and_pushes_every_block_to_the_player_on_its_time_line():
    blocks = [
        (np.full(320, i, np.float32), 50.0 + 0.02 * (i + 1) + (0.03 if i == 3 else 0.0)) for i in range(8)
    ]

    class Audio:
        closed = False

        def blocks(self):
            yield from blocks

        def close(self):
            self.closed = True

        def stats(self):
            return {"kind": "fake"}

    class Player:
        def __init__(self):
            self.pushed = []

        def push(self, block, arrival_s):
            self.pushed.append((float(block[0]), arrival_s))

    player = Player()
    session = sync.SyncSession(sync.PlaybackDelay(0.2), player=player)
    tap = session.tap(Audio())
    assert [a for _, a in tap.blocks()] == [a for _, a in blocks]
    assert [b for b, _ in player.pushed] == list(range(8))
    # on the clock's line: the late block 3 is pushed at its time, not at its late arrival
    assert [a for _, a in player.pushed] == pytest.approx([50.0 + 0.02 * (i + 1) for i in range(8)])
    tap.close()
    assert tap.audio.closed and tap.stats() == {"kind": "fake"}


# ----------------------------------------------------------------------------- release thread
class Recorder:
    """A sink that notes when each frame reached it."""

    def __init__(self, name="avatar", fail_at=None):
        self.name = name
        self.got: list[tuple[float, MotionFrame]] = []
        self.fail_at = fail_at
        self.opened = self.closed = False

    def open(self):
        self.opened = True

    def write(self, frame):
        if self.fail_at is not None and frame.index >= self.fail_at:
            raise SinkFailed("the avatar went away")
        self.got.append((time.monotonic(), frame))

    def close(self):
        self.closed = True

    def stats(self):
        return {"frames": len(self.got)}


def test_frames_put_in_bursts_leave_one_by_one_at_their_due_times():
    """Windows of 4 frames handed over at once leave 33 ms apart, each at its due time, never
    before it, and within the host's wake-up tolerance after it."""
    sink = Recorder()
    rel = sync.Releaser([sink])
    rel.start()
    try:
        t0 = time.monotonic() + 0.1
        for w in range(6):  # a burst every window period, as the engine hands them on
            for j in range(4):
                n = 4 * w + j
                rel.put(_frame(n, due_s=t0 + n * FRAME_S))
            time.sleep(4 * FRAME_S)
    finally:
        rel.stop(drain=True, timeout_s=2.0)
    tol = _release_tolerance_s()
    lag = np.array([t - f.due_s for t, f in sink.got])
    assert [f.index for _, f in sink.got] == list(range(24))
    assert lag.min() >= 0.0 and np.median(lag) <= tol and lag.max() <= 3 * tol, (lag, tol)
    gaps = np.diff([t for t, _ in sink.got])
    assert (gaps < FRAME_S / 2).sum() <= 2, gaps  # no bunching (a stalled host may pair two)
    s = rel.stats()
    assert s["released"] == 24 and s["late_frames"] == 0 and s["release_jitter_ms"]["p50"] <= 1e3 * tol


def test_a_frame_after_its_due_time_leaves_at_once_in_order_and_is_counted():
    sink = Recorder()
    rel = sync.Releaser([sink])
    rel.start()
    try:
        now = time.monotonic()
        rel.put(_frame(0, due_s=now + 0.15))
        rel.put(_frame(1, due_s=now - 0.05))  # late, but after frame 0 in the stream
        time.sleep(0.3)
        t_late = time.monotonic()
        rel.put(_frame(2, due_s=t_late - 0.2))
        time.sleep(0.1)
    finally:
        rel.stop(drain=True, timeout_s=2.0)
    tol = _release_tolerance_s()
    (t0, f0), (t1, f1), (t2, f2) = sink.got
    assert [f0.index, f1.index, f2.index] == [0, 1, 2]
    assert t1 >= t0 and t1 - t0 <= tol  # right after its predecessor, not held
    assert t2 - t_late <= tol
    s = rel.stats()
    assert s["late_frames"] == 2 and s["late_ms"]["max"] == pytest.approx(200, abs=1e3 * tol)


def test_stopping_drops_what_is_not_due_unless_draining():
    sink = Recorder()
    rel = sync.Releaser([sink])
    rel.start()
    now = time.monotonic()
    for n in range(5):
        rel.put(_frame(n, due_s=now + 30.0))
    t = time.monotonic()
    rel.stop(drain=False, timeout_s=5.0)
    assert time.monotonic() - t < 1.0 and sink.got == []
    assert rel.stats()["unreleased"] == 5


# ----------------------------------------------------------------------------- run_stream
class BurstSource:
    """Frames 4 at a time every window period, each window's audio 'arriving' as it would live
    (the clock is fed like the audio tap would)."""

    def __init__(self, session, windows=8, stop_after=None):
        self.session, self.windows, self.stop_after = session, windows, stop_after
        self.closed = False

    def frames(self):
        t0 = time.monotonic()
        for w in range(self.windows):
            end_s = (w + 1) * 4 * FRAME_S
            time.sleep(max(0.0, t0 + end_s - time.monotonic()))
            self.session.clock.observe(end_s, time.monotonic())
            if self.stop_after is not None and w == self.stop_after:
                raise KeyboardInterrupt
            yield [_frame(4 * w + j, origin_s=time.monotonic()) for j in range(4)]

    def close(self):
        self.closed = True

    def stats(self):
        return {"kind": "burst"}


def test_run_stream_stamps_due_before_any_sink_releases_avatars_and_writes_recorders_at_once(tmp_path):
    avatar, recorder = Recorder("avatar"), Recorder("recorder")
    session = sync.SyncSession(sync.PlaybackDelay(0.2), released=[avatar])  # window 133 ms + 67
    src = BurstSource(session)
    stats = run_stream(
        src, [recorder, avatar], sync=session, stats_json=tmp_path / "s.json", out=open("/dev/null", "w")
    )
    assert exit_status(stats) == 0 and src.closed and avatar.closed and recorder.closed
    assert len(recorder.got) == len(avatar.got) == 32  # drained at the normal end
    for (t, f), (_, g) in zip(recorder.got, avatar.got):
        assert f.due_s is not None and f.due_s == g.due_s
        assert f.due_s == pytest.approx(session.clock.offset_s + f.t_s + 0.2, abs=0.02)
        assert t < f.due_s  # the recorder did not wait
    tol = _release_tolerance_s()
    lag = np.array([t - f.due_s for t, f in avatar.got])
    assert lag.min() >= 0.0 and np.median(lag) <= tol
    assert stats["playback_delay_ms"] == pytest.approx(200.0)
    assert stats["late_frames"] == 0 and stats["release_jitter_ms"]["p50"] is not None
    assert stats["sync"]["release"]["released"] == 32


def test_run_stream_with_sync_ends_on_a_released_sink_failure_and_on_ctrl_c():
    avatar = Recorder("avatar", fail_at=5)
    session = sync.SyncSession(sync.PlaybackDelay(0.05), released=[avatar])
    stats = run_stream(BurstSource(session), [avatar], sync=session, out=open("/dev/null", "w"))
    assert stats["reason"] == "sink failed" and exit_status(stats) == 1
    assert any("avatar" in e and "went away" in e for e in stats["close_errors"])

    avatar = Recorder("avatar")
    session = sync.SyncSession(sync.PlaybackDelay(5.0), released=[avatar])
    t = time.monotonic()
    stats = run_stream(BurstSource(session, stop_after=3), [avatar], sync=session, out=open("/dev/null", "w"))
    assert stats["reason"] == "interrupted" and time.monotonic() - t < 3.0
    assert avatar.got == [] and stats["sync"]["release"]["unreleased"] == 12
    assert not [t for t in threading.enumerate() if t.name == "release"]


def test_without_sync_nothing_changes():
    sink = Recorder("avatar")
    session = sync.SyncSession(sync.PlaybackDelay(0.1))  # only its clock, for the source
    stats = run_stream(BurstSource(session, windows=2), [sink], out=open("/dev/null", "w"))
    assert [f.due_s for _, f in sink.got] == [None] * 8
    assert "playback_delay_ms" not in stats and "sync" not in stats


# ----------------------------------------------------------------------------- the command line
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from tests.fakes.tiny_model import tiny_model

    return tiny_model(tmp_path_factory)


def test_stream_states_its_delay_presents_the_viewer_at_due_and_fast_is_unchanged(tiny, tmp_path, capsys):
    # WebSocketSink's default ``announce`` stream is sys.stderr as it was when driver/sinks/ws.py
    # was first imported: imported inside this capsys test it would keep capsys's stream, closed
    # after the test, and a later sink would fail to print (hence the import at the top).
    import json

    from speechact.driver.cli import main
    from speechact.model.runtime import MotionEngine, OnnxRunner
    from tests.conftest import TAKE1

    wav = str(TAKE1.with_suffix(".wav"))
    base = ["stream", "--audio", wav, "--model", str(tiny.model_dir), "--quiet"]
    assert main([*base, "--duration", "1.5", "--viewer", "0", "--stats-json", str(tmp_path / "a.json")]) == 0
    s = json.loads((tmp_path / "a.json").read_text())
    alg = sync.engine_latency_s(MotionEngine(OnnxRunner(tiny.model_dir)))
    assert s["playback_delay_ms"] == pytest.approx(1e3 * alg + 20.0 + sync.MARGIN_MS)
    assert s["sync"]["algorithmic_ms"] == pytest.approx(1e3 * alg)
    rel = s["sync"]["release"]
    assert rel["sinks"] == ["viewer"] and rel["released"] == s["frames"] == 45  # drained at the end
    assert s["late_frames"] == rel["late_frames"] and s["release_jitter_ms"]["p50"] is not None
    assert f"playback delay {s['playback_delay_ms']:.0f} ms" in capsys.readouterr().err

    assert (
        main([*base, "--duration", "0.5", "--delay-ms", "300", "--stats-json", str(tmp_path / "b.json")]) == 0
    )
    assert json.loads((tmp_path / "b.json").read_text())["playback_delay_ms"] == pytest.approx(300.0)

    assert (
        main([*base, "--fast", "--record", str(tmp_path / "r.npz"), "--stats-json", str(tmp_path / "c.json")])
        == 0
    )
    c = json.loads((tmp_path / "c.json").read_text())
    assert "playback_delay_ms" not in c and "sync" not in c
    assert main([*base, "--fast", "--delay-ms", "200"]) == 2
    assert "--delay-ms needs real-time pacing" in capsys.readouterr().err
    assert main([*base, "--delay-ms", "off", "--play"]) == 2
    assert "--play needs a playback delay" in capsys.readouterr().err


def _ws_arrivals(port: int, stop: threading.Event, out: list) -> None:
    """A WebSocket client (binary frames): the arrival time of every frame it receives."""
    from websockets.sync.client import connect

    deadline = time.monotonic() + 30
    while not stop.is_set() and time.monotonic() < deadline:
        try:
            ws = connect(f"ws://127.0.0.1:{port}/?format=binary", open_timeout=1)
        except OSError:
            time.sleep(0.05)
            continue
        with ws:
            while not stop.is_set():
                try:
                    msg = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                except Exception:
                    return
                if isinstance(msg, bytes):
                    out.append(time.monotonic())
        return


@pytest.mark.parametrize("delay", ["auto", "off"])
def test_a_websocket_client_gets_frames_one_by_one_not_a_window_at_once(tiny, tmp_path, delay):
    """What an avatar app sees: with the constant latency the frames come 33 ms apart; presented
    on arrival (--delay-ms off) they come 4 at a time, one window per 133 ms."""
    import socket

    from speechact.driver.cli import main
    from tests.conftest import TAKE1

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    got: list[float] = []
    stop = threading.Event()
    client = threading.Thread(target=_ws_arrivals, args=(port, stop, got), daemon=True)
    client.start()
    argv = ["stream", "--audio", str(TAKE1.with_suffix(".wav")), "--model", str(tiny.model_dir)]
    argv += ["--duration", "3", "--quiet", "--ws", f"127.0.0.1:{port}", "--delay-ms", delay]
    try:
        assert main(argv) == 0
    finally:
        stop.set()
        client.join(5)
    gaps = np.diff(got)
    assert gaps.shape[0] >= 40, gaps.shape
    bunched = float(np.mean(gaps < 0.25 * FRAME_S))  # under 8 ms apart: the same burst
    if delay == "auto":
        assert bunched < 0.25, (bunched, np.round(gaps * 1e3))
    else:
        assert bunched > 0.5, (bunched, np.round(gaps * 1e3))  # the test can tell the two apart
