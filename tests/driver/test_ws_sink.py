"""WebSocket sink: real ``websockets`` clients against the real server on 127.0.0.1."""

from __future__ import annotations

import argparse
import asyncio
import gc
import io
import json
import re
import selectors
import socket
import subprocess
import sys
import threading
import time
from contextlib import ExitStack

import numpy as np
import pytest
from websockets.asyncio.client import connect as aconnect
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from speechact.driver.sinks import avatar
from speechact.driver.sinks.ws import BINARY_BYTES, WebSocketSink, decode_binary_frame, parse_endpoint
from speechact.driver.sources import MotionFileSource
from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.body.skeleton import default_skeleton
from speechact.model.data.motion import load_motion_npz
from tests.conftest import TAKE1

NPZ = TAKE1.with_suffix(".npz")
TIMEOUT_S = 10.0


@pytest.fixture(scope="module")
def frames():
    return [batch[0] for batch in MotionFileSource(NPZ, realtime=False).frames()]


@pytest.fixture
def sink():
    s = WebSocketSink(port=0, announce=None)
    s.open()
    yield s
    s.close()


def expected_joints(frame) -> np.ndarray:
    return default_skeleton().forward(frame.poses, frame.trans)[0]


def check_json_frame(msg: dict, frame) -> None:
    assert msg["type"] == "frame" and msg["index"] == frame.index
    assert msg["t_s"] == pytest.approx(frame.t_s, abs=1e-6)
    np.testing.assert_allclose(msg["poses"], frame.poses, atol=1e-6)
    np.testing.assert_allclose(msg["trans"], frame.trans, atol=1e-6)
    np.testing.assert_allclose(msg["expressions"], frame.expressions, atol=1e-6)
    np.testing.assert_allclose(np.reshape(msg["joints"], (55, 3)), expected_joints(frame), atol=1e-6)


def read_line_matching(stream, pattern: str, timeout_s: float) -> re.Match:
    """Read lines from a subprocess pipe until one matches, with a deadline."""
    sel = selectors.DefaultSelector()
    sel.register(stream, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    seen = []
    try:
        while time.monotonic() < deadline:
            if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
                continue
            line = stream.readline()
            if not line:
                break
            seen.append(line)
            m = re.search(pattern, line)
            if m:
                return m
    finally:
        sel.close()
    raise AssertionError(f"no line matching {pattern!r} within {timeout_s} s; got {seen!r}")


def test_stream_command_serves_hello_and_frames_matching_the_recording():
    """`speechact stream --motion ... --ws 127.0.0.1:0`: a client gets the hello and >= 30 frames."""
    motion = load_motion_npz(NPZ)
    cmd = [sys.executable, "-m", "speechact.driver.cli", "stream", "--motion", str(NPZ)]
    cmd += ["--ws", "127.0.0.1:0", "--duration", "3", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        m = read_line_matching(proc.stderr, r"ws: serving (ws://127\.0\.0\.1:\d+/)", timeout_s=60)
        got = []
        with connect(m.group(1), open_timeout=TIMEOUT_S) as ws:
            hello = json.loads(ws.recv(timeout=TIMEOUT_S))
            while True:
                try:
                    got.append(json.loads(ws.recv(timeout=TIMEOUT_S)))
                except ConnectionClosed:
                    break
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert hello["type"] == "hello" and hello["schema"] == "speechact.avatar" and hello["version"] == 1
    assert hello["fps"] == 30 and hello["format"] == "json"
    assert hello["joint_names"] == list(layout.JOINT_NAMES) and hello["parents"] == list(layout.PARENTS)
    assert len(got) >= 30
    indices = [g["index"] for g in got]
    assert indices == list(range(indices[0], indices[0] + len(got))), "frames missing or out of order"
    for g in got:
        i = g["index"]
        np.testing.assert_allclose(g["poses"], motion["poses"][i], atol=1e-6)
        np.testing.assert_allclose(g["trans"], motion["trans"][i], atol=1e-6)
        np.testing.assert_allclose(g["expressions"], motion["expressions"][i], atol=1e-6)
        fk = default_skeleton().forward(motion["poses"][i], motion["trans"][i])[0]
        np.testing.assert_allclose(np.reshape(g["joints"], (55, 3)), fk, atol=1e-6)
    assert "streamed 90 frames" in out


N_READERS = 8


@pytest.fixture
def roomy_sink():
    """A sink whose per-client queue holds 0.9 s at this test's pace: the readers share one
    Python process (and its GIL) with the server, so a stall of a few hundred ms on a 2-core CI
    host must not count as a slow reader; the stalled client still overflows it."""
    s = WebSocketSink(port=0, announce=None, client_queue_frames=90)
    s.open()
    yield s
    s.close()


def test_readers_get_every_frame_while_one_client_never_reads(roomy_sink, frames):
    """Every reader gets every frame; the stalled client drops frames; the engine is never held
    up. (Eight readers: they share this process's GIL with the server; fan-out to 20 clients in
    other processes is measured in benchmarks/ws_fanout.py.)"""
    sink = roomy_sink
    n_frames, rate_hz = 300, 100.0  # paced 3.3x faster than live
    write_s: list[float] = []
    late_s: list[float] = []

    def engine():
        # Frames leave at most rate_hz apart, like a live source: after a pause of the whole
        # process (a full garbage collection late in a long test run stopped every thread for
        # ~1 s in CI) the engine does not catch up in one burst, which overflowed every reader's
        # queue at once.
        last = None
        for f in frames[:n_frames]:
            due = time.monotonic() if last is None else last + 1.0 / rate_hz
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.monotonic()
            late_s.append(now - due)
            last = max(due, now - 1.0 / rate_hz)
            w0 = time.perf_counter()
            sink.write(f)
            write_s.append(time.perf_counter() - w0)

    async def main():
        readers = [await aconnect(sink.url, open_timeout=TIMEOUT_S) for _ in range(N_READERS)]
        raw = socket.socket()
        raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        raw.settimeout(TIMEOUT_S)
        raw.connect(("127.0.0.1", sink.port))
        stalled = await aconnect(sink.url, sock=raw, max_queue=1, open_timeout=TIMEOUT_S)
        for c in [*readers, stalled]:
            assert json.loads(await asyncio.wait_for(c.recv(), TIMEOUT_S))["type"] == "hello"
        assert sink.stats()["clients"] == N_READERS + 1

        async def read_all(c):
            out = []
            try:
                while len(out) < n_frames:
                    out.append(json.loads(await asyncio.wait_for(c.recv(), TIMEOUT_S)))
            except TimeoutError:
                pass  # reported below with the sink's per-client drop counts
            return out

        t = threading.Thread(target=engine, name="test-engine")
        gc.collect()  # the heap of a whole test run: collect now, not in the middle of the stream
        t.start()
        try:
            results = await asyncio.gather(*(read_all(c) for c in readers))
        finally:
            await asyncio.get_running_loop().run_in_executor(None, t.join, TIMEOUT_S)
        stats = sink.stats()
        for c in readers:
            await c.close()
        stalled.transport.abort()
        return results, stats

    results, stats = asyncio.run(main())
    for got in results:
        counts = [len(r) for r in results]
        assert [g["index"] for g in got] == list(range(n_frames)), (counts, stats["client_dropped"])
    for g in results[0][::40]:
        check_json_frame(g, frames[g["index"]])
    dropped = sorted(stats["client_dropped"])
    assert dropped[:-1] == [0] * N_READERS, "a reading client lost frames"
    assert dropped[-1] > 0, "the stalled client was never throttled: the test did not stall it"
    # The engine never waited for the stalled client: no write blocked and no frame left late.
    # Bounds are loose on purpose: a sink that waited on the stalled client would block until it
    # read (never) or timed out (seconds); the GIL shared with 20 clients in this process has made
    # a single write take ~0.1 s on a busy CI host. The cost itself is in benchmarks/ws_fanout.py.
    assert max(write_s) < 0.5
    assert max(late_s) < 1.0


def test_token_required_and_checked():
    s = WebSocketSink(port=0, token="s3cret", announce=None)
    s.open()
    try:
        for url in (s.url, s.url + "?token=wrong"):
            with pytest.raises(InvalidStatus) as e:
                connect(url, open_timeout=TIMEOUT_S)
            assert e.value.response.status_code == 401
        with connect(s.url + "?token=s3cret", open_timeout=TIMEOUT_S) as ws:
            assert json.loads(ws.recv(timeout=TIMEOUT_S))["type"] == "hello"
        headers = {"Authorization": "Bearer s3cret"}
        with connect(s.url, additional_headers=headers, open_timeout=TIMEOUT_S) as ws:
            assert json.loads(ws.recv(timeout=TIMEOUT_S))["type"] == "hello"
        assert s.stats()["rejected_token"] == 2
    finally:
        s.close()


def test_binary_frames_on_request(sink, frames):
    with connect(sink.url + "?format=binary", open_timeout=TIMEOUT_S) as ws:
        hello = json.loads(ws.recv(timeout=TIMEOUT_S))
        assert hello["format"] == "binary" and hello["binary"]["total_bytes"] == BINARY_BYTES
        for f in frames[:5]:
            sink.write(f)
        for f in frames[:5]:
            data = ws.recv(timeout=TIMEOUT_S)
            assert isinstance(data, bytes) and len(data) == BINARY_BYTES
            d = decode_binary_frame(data)
            assert d["index"] == f.index and d["t_s"] == f.t_s
            np.testing.assert_array_equal(d["poses"], np.asarray(f.poses, np.float32))
            np.testing.assert_array_equal(d["expressions"], np.asarray(f.expressions, np.float32))
            np.testing.assert_allclose(d["joints"], expected_joints(f), atol=1e-6)
        # Documented offsets: poses at 16, then trans, expressions, joints.
        fields = {x["name"]: (x["offset"], x["count"]) for x in hello["binary"]["fields"]}
        assert fields == {
            "poses": (16, 165),
            "trans": (676, 3),
            "expressions": (688, 100),
            "joints": (1088, 165),
        }


def test_format_switch_message(sink, frames):
    with connect(sink.url, open_timeout=TIMEOUT_S) as ws:
        ws.recv(timeout=TIMEOUT_S)
        sink.write(frames[0])
        check_json_frame(json.loads(ws.recv(timeout=TIMEOUT_S)), frames[0])
        ws.send(json.dumps({"type": "format", "format": "binary"}))
        assert json.loads(ws.recv(timeout=TIMEOUT_S)) == {"type": "format", "format": "binary"}
        sink.write(frames[1])
        assert decode_binary_frame(ws.recv(timeout=TIMEOUT_S))["index"] == 1


@pytest.mark.parametrize(
    "garbage, code, reason",
    [
        ("hello there", 1008, "not JSON"),
        (b"\x00\x01\x02", 1003, "binary messages"),
        ('{"type": "subscribe"}', 1008, "unknown request"),
        ('{"type": "format", "format": "xml"}', 1008, "expected json or binary"),
        ("x" * 5000, 1009, ""),
    ],
)
def test_garbage_closes_that_client_with_a_reason(sink, frames, garbage, code, reason):
    with connect(sink.url, open_timeout=TIMEOUT_S) as good, connect(sink.url, open_timeout=TIMEOUT_S) as bad:
        good.recv(timeout=TIMEOUT_S)
        bad.recv(timeout=TIMEOUT_S)
        bad.send(garbage)
        with pytest.raises(ConnectionClosed):
            bad.recv(timeout=TIMEOUT_S)
        assert bad.close_code == code
        assert reason in (bad.close_reason or "")
        sink.write(frames[0])  # the other client is unaffected
        check_json_frame(json.loads(good.recv(timeout=TIMEOUT_S)), frames[0])


def test_non_finite_frames_are_skipped_not_sent(sink, frames):
    from speechact.frame import MotionFrame

    with connect(sink.url, open_timeout=TIMEOUT_S) as ws:
        ws.recv(timeout=TIMEOUT_S)
        bad = np.array(frames[0].poses, np.float64)
        bad[40] = np.nan
        sink.write(MotionFrame(0.0, bad, frames[0].trans, frames[0].expressions, index=0))
        sink.write(frames[1])
        assert json.loads(ws.recv(timeout=TIMEOUT_S))["index"] == 1
    assert sink.stats()["frames_not_finite"] == 1


def test_robot_commands_ride_along(frames):
    class Robot:
        name = "arm"

        def __init__(self):
            self.cmd = None

        def last_command_rad(self):
            return self.cmd

    robot = Robot()
    s = WebSocketSink(port=0, robot_sinks=[robot], announce=None)
    s.open()
    try:
        with connect(s.url, open_timeout=TIMEOUT_S) as ws:
            assert json.loads(ws.recv(timeout=TIMEOUT_S))["robots"] == ["arm"]
            s.write(frames[0])
            assert json.loads(ws.recv(timeout=TIMEOUT_S))["robots"] == {"arm": None}
            robot.cmd = {"shoulder_pitch": 0.25, "elbow": -1.0}
            s.write(frames[1])
            assert json.loads(ws.recv(timeout=TIMEOUT_S))["robots"] == {"arm": robot.cmd}
    finally:
        s.close()


def test_binds_to_localhost_unless_told():
    assert parse_endpoint("8765", option="--ws", default_port=1) == ("127.0.0.1", 8765)
    assert parse_endpoint(":9000", option="--ws", default_port=1) == ("127.0.0.1", 9000)
    assert parse_endpoint("0.0.0.0:9000", option="--ws", default_port=1) == ("0.0.0.0", 9000)
    assert parse_endpoint("[::1]:9000", option="--ws", default_port=1) == ("::1", 9000)
    for bad in ("abc", "host:port", "127.0.0.1:70000", "[::1]9000"):
        with pytest.raises(InputError, match="--ws"):
            parse_endpoint(bad, option="--ws", default_port=1)
    p = argparse.ArgumentParser()
    avatar.add_arguments(p)
    (s,) = avatar.from_args(p.parse_args(["--ws"]))
    assert (s.host, s._port_requested) == ("127.0.0.1", 8765)
    (s,) = avatar.from_args(p.parse_args(["--ws", "0"]))
    s.announce = None
    s.open()
    try:
        assert s.bound_address[0] == "127.0.0.1"
    finally:
        s.close()
    assert avatar.from_args(p.parse_args([])) == []


def test_token_from_environment(monkeypatch):
    monkeypatch.setenv(avatar.TOKEN_ENV, "envtok")
    p = argparse.ArgumentParser()
    avatar.add_arguments(p)
    (s,) = avatar.from_args(p.parse_args(["--ws", "0"]))
    assert s.token == "envtok"


def test_port_in_use_is_an_input_error(sink):
    other = WebSocketSink(port=sink.port, announce=None)
    with pytest.raises(InputError, match=rf"--ws 127\.0\.0\.1:{sink.port}: cannot listen"):
        other.open()


def test_close_is_prompt_with_connected_clients(frames):
    s = WebSocketSink(port=0, announce=None)
    s.open()
    with ExitStack() as stack:
        clients = [stack.enter_context(connect(s.url, open_timeout=TIMEOUT_S)) for _ in range(3)]
        for c in clients:
            c.recv(timeout=TIMEOUT_S)
        for f in frames[:10]:
            s.write(f)
        t0 = time.monotonic()
        s.close()
        assert time.monotonic() - t0 < 5.0
        for c in clients:
            n = 0
            with pytest.raises(ConnectionClosed):
                while True:
                    c.recv(timeout=TIMEOUT_S)
                    n += 1
            assert n == 10  # queued frames were flushed before the close
            assert c.close_code == 1001  # going away
        s.write(frames[0])  # after close: ignored, no error


def test_fast_replay_through_run_stream(frames):
    """run_stream with --fast pacing: the sink keeps up or counts what a client lost."""
    from speechact.driver.stream import run_stream

    s = WebSocketSink(port=0, announce=None)
    got: list[int] = []
    ready = threading.Event()
    done = threading.Event()

    def client():
        s_ready = time.monotonic() + TIMEOUT_S
        while s.port is None and time.monotonic() < s_ready:
            time.sleep(0.01)
        with connect(s.url, open_timeout=TIMEOUT_S) as ws:
            ws.recv(timeout=TIMEOUT_S)
            ready.set()
            try:
                while True:
                    got.append(json.loads(ws.recv(timeout=TIMEOUT_S))["index"])
            except ConnectionClosed:
                pass
        done.set()

    class WaitForClient(MotionFileSource):
        def frames(self):
            assert ready.wait(TIMEOUT_S)
            yield from super().frames()

    t = threading.Thread(target=client, name="test-client")
    t.start()
    try:
        stats = run_stream(WaitForClient(NPZ, realtime=False), [s])
    finally:
        t.join(TIMEOUT_S)
    assert done.is_set()
    ws_stats = stats["sinks"]["ws"]
    assert stats["frames"] == 300 and ws_stats["frames_in"] == 300
    assert ws_stats["unsent_at_close"] == 0  # the last frames were flushed before closing
    assert len(got) + ws_stats["frames_dropped"] == 300
    assert got == sorted(got)


def _bad_client_lines(log: io.StringIO) -> list[str]:
    return [ln for ln in log.getvalue().splitlines() if "dropped client" in ln]


@pytest.mark.parametrize(
    "message",
    [
        "[" * 4000,  # under max_size, nested far deeper than the JSON parser's recursion limit
        '{"type": ' + "[" * 990 + "]" * 990 + "}",  # parses; a repr of it could recurse again
        '{"type": "format", "format": ' + "{" * 2000 + "}",
    ],
    ids=["deep-array", "deep-type-value", "deep-format-value"],
)
def test_deeply_nested_json_drops_that_client_in_one_line_without_traceback(frames, caplog, message):
    log = io.StringIO()
    s = WebSocketSink(port=0, announce=log)
    s.open()
    try:
        with connect(s.url, open_timeout=TIMEOUT_S) as good, connect(s.url, open_timeout=TIMEOUT_S) as bad:
            good.recv(timeout=TIMEOUT_S)
            bad.recv(timeout=TIMEOUT_S)
            bad.send(message)
            with pytest.raises(ConnectionClosed):
                bad.recv(timeout=TIMEOUT_S)
            assert bad.close_code == 1008
            s.write(frames[0])
            check_json_frame(json.loads(good.recv(timeout=TIMEOUT_S)), frames[0])
    finally:
        s.close()
    lines = _bad_client_lines(log)
    assert len(lines) == 1 and "127.0.0.1:" in lines[0] and "close code 1008" in lines[0], log.getvalue()
    assert "Traceback" not in log.getvalue()
    assert not [r for r in caplog.records if r.exc_info or r.levelno >= 40], caplog.text
    assert s.stats()["closed_bad_input"] == 1 and s.stats()["client_errors"] == 0


def test_oversized_message_is_logged_once(sink):
    log = io.StringIO()
    sink.announce = log
    with connect(sink.url, open_timeout=TIMEOUT_S) as bad:
        bad.recv(timeout=TIMEOUT_S)
        bad.send("x" * 5000)
        with pytest.raises(ConnectionClosed):
            bad.recv(timeout=TIMEOUT_S)
        assert bad.close_code == 1009
    deadline = time.monotonic() + TIMEOUT_S
    while not _bad_client_lines(log) and time.monotonic() < deadline:
        time.sleep(0.01)
    lines = _bad_client_lines(log)
    assert len(lines) == 1 and "over 4096 bytes" in lines[0], log.getvalue()


def test_log_lines_about_bad_clients_are_capped(sink):
    from speechact.driver.sinks.ws import MAX_CLIENT_LOG_LINES

    log = io.StringIO()
    sink.announce = log
    for _ in range(MAX_CLIENT_LOG_LINES + 5):
        with connect(sink.url, open_timeout=TIMEOUT_S) as bad:
            bad.recv(timeout=TIMEOUT_S)
            bad.send("nope")
            with pytest.raises(ConnectionClosed):
                bad.recv(timeout=TIMEOUT_S)
    lines = log.getvalue().splitlines()
    assert len(lines) == MAX_CLIENT_LOG_LINES + 1 and "only counted" in lines[-1]
    assert sink.stats()["closed_bad_input"] == MAX_CLIENT_LOG_LINES + 5


LOOPBACK_ORIGINS = [
    None,
    "http://localhost",
    "http://localhost:3000",
    "https://localhost:8443",
    "http://127.0.0.1:8080",
    "http://[::1]:5173",
]
FOREIGN_ORIGINS = [
    "https://evil.example",
    "http://localhost.evil.example",
    "http://127.0.0.1.evil.example:8080",
    "http://192.168.1.20:8080",
    "null",
    "file://",
]


def _hello_or_status(url: str, origin: str | None) -> int:
    """101 if the server accepted the upgrade (hello received), else the HTTP status it answered."""
    try:
        with connect(url, origin=origin, open_timeout=TIMEOUT_S) as ws:
            assert json.loads(ws.recv(timeout=TIMEOUT_S))["type"] == "hello"
            return 101
    except InvalidStatus as e:
        return e.response.status_code


def test_browser_origins_loopback_only_by_default(sink):
    log = io.StringIO()
    sink.announce = log
    for origin in LOOPBACK_ORIGINS:
        assert _hello_or_status(sink.url, origin) == 101, origin
    for origin in FOREIGN_ORIGINS:
        assert _hello_or_status(sink.url, origin) == 403, origin
    assert _hello_or_status(sink.url, "https://evil.example") == 403  # again: counted, not logged
    assert sink.stats()["rejected_origin"] == len(FOREIGN_ORIGINS) + 1
    lines = log.getvalue().splitlines()
    assert len(lines) == len(FOREIGN_ORIGINS), lines
    assert "'https://evil.example' (HTTP 403); --ws-allow-origin https://evil.example" in lines[0]


def test_allowed_origins_widen_the_check():
    s = WebSocketSink(port=0, announce=None, allowed_origins=["https://App.Example:8443/", "null"])
    s.open()
    try:
        assert _hello_or_status(s.url, "https://app.example:8443") == 101
        assert _hello_or_status(s.url, "null") == 101
        assert _hello_or_status(s.url, "http://localhost:1234") == 101  # loopback still allowed
        assert _hello_or_status(s.url, "https://app.example") == 403  # another port is another origin
        assert _hello_or_status(s.url, "https://evil.example") == 403
    finally:
        s.close()
    s = WebSocketSink(port=0, announce=None, allowed_origins=["*"])
    s.open()
    try:
        for origin in FOREIGN_ORIGINS:
            assert _hello_or_status(s.url, origin) == 101, origin
    finally:
        s.close()


def test_allow_origin_option_is_checked_and_repeatable():
    p = argparse.ArgumentParser()
    avatar.add_arguments(p)
    args = ["--ws", "0", "--viewer", "0", "--ws-allow-origin", "https://a.example"]
    ws, viewer = avatar.from_args(p.parse_args(args + ["--ws-allow-origin", "http://b.example:81"]))
    for s in (ws, viewer):
        assert s.origins[2:] == ["https://a.example", "http://b.example:81"]
    (s,) = avatar.from_args(p.parse_args(["--ws", "0", "--ws-allow-origin", "*"]))
    assert s.origins is None
    for bad in ("evil.example", "https://a.example/path", "https://", ""):
        with pytest.raises(InputError, match=r"--ws-allow-origin .*expected SCHEME://HOST\[:PORT\]"):
            avatar.from_args(p.parse_args(["--ws", "0", "--ws-allow-origin", bad]))


def test_warns_when_listening_beyond_loopback_without_a_token():
    for host, token, warned in (("0.0.0.0", None, True), ("0.0.0.0", "t", False), ("127.0.0.1", None, False)):
        log = io.StringIO()
        s = WebSocketSink(host, 0, token=token, announce=log)
        s.open()
        s.close()
        warning = [ln for ln in log.getvalue().splitlines() if "warning" in ln]
        assert bool(warning) == warned, (host, token, log.getvalue())
        if warned:
            assert "0.0.0.0" in warning[0] and "without a token" in warning[0] and "--ws-token" in warning[0]


def test_port_in_use_names_the_given_option(sink):
    other = WebSocketSink(port=sink.port, announce=None, name="viewer", option="--port")
    with pytest.raises(InputError, match=rf"^--port 127\.0\.0\.1:{sink.port}: cannot listen"):
        other.open()
