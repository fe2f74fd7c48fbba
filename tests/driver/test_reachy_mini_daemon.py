"""Reachy Mini end to end: ``speechact stream --robot reachy-mini`` against the real daemon.

The daemon is the SDK's own (``reachy-mini-daemon --mockup-sim``: the real daemon and its
kinematics, motors simulated without MuJoCo); the client is the real SDK. Both run in a Python
that has the ``reachy-mini`` package (it cannot share the main environment: it pins
onnxruntime==1.27 and websockets<16 and needs PyGObject; see the README): set
``SPEECHACT_REACHY_PYTHON`` to it (scripts/test.sh makes one), or run the tests with a Python
that has it. The stream runs this working tree's code in that Python (its ``speechact`` packages
are loaded from the tree, see ``BOOT``).

What the daemon received is read from outside, over its HTTP API while the stream runs
(``/api/state/full``: the present pose, which the mockup backend sets to each target it gets;
``/api/motors/status``).
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from speechact.retarget_robot import reachy_mini as rm
from tests.fakes import pulse

ROOT = Path(__file__).resolve().parents[2]
TAKE = ROOT / "tests" / "data" / "2_scott_0_1_1_f300-600.npz"
LO = np.array([a.min_rad for a in rm.LIMITS])
HI = np.array([a.max_rad for a in rm.LIMITS])
VMAX = np.array([a.max_velocity_rad_s for a in rm.LIMITS])
NEUTRAL = rm.neutral()
# The daemon sends anonymous telemetry by default (reachy_mini/daemon/telemetry.py): not from tests.
NO_TELEMETRY = {"REACHY_MINI_TELEMETRY": "0", "DO_NOT_TRACK": "1", "HF_HUB_DISABLE_TELEMETRY": "1"}
ENV = dict(os.environ, **NO_TELEMETRY)  # for the SDK clients
DAEMON_START_S = 60.0  # a loaded 2-core host: imports (gi, GStreamer, onnxruntime) take seconds

# Loads this tree's speechact packages (setup.py's folder map) in the other Python.
LOAD = """
import importlib.util, sys
root = sys.argv[1]
sys.path.insert(0, root)
from setup import FOLDERS
sys.path.pop(0)
for name, folder in FOLDERS.items():
    spec = importlib.util.spec_from_file_location(
        name, f"{root}/{folder}/__init__.py", submodule_search_locations=[f"{root}/{folder}"])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    if "." in name:
        parent, _, child = name.rpartition(".")
        setattr(sys.modules[parent], child, mod)
"""
# ... then runs the CLI with the remaining arguments.
BOOT = (
    LOAD
    + """
from speechact.driver.cli import main
sys.argv = ["speechact", *sys.argv[2:]]
sys.exit(main())
"""
)
# The sink through its Python API: frames for 1.5 s, none for 2 s (the watchdog), frames again.
WATCHDOG = (
    LOAD
    + """
import json, time
import numpy as np
from speechact.driver.sinks.reachy_mini import ReachyMiniSink
from speechact.frame import MotionFrame
port, take = int(sys.argv[2]), sys.argv[3]
z = np.load(take)
sink = ReachyMiniSink("127.0.0.1", port)
sink.open()
def play(first, n):
    t0 = time.monotonic()
    for i in range(first, first + n):
        sink.write(MotionFrame(i / 30, z["poses"][i], z["trans"][i], z["expressions"][i], index=i,
                               speech_prob=0.8))
        time.sleep(max(0.0, t0 + (i - first + 1) / 30 - time.monotonic()))
try:
    play(0, 45)
    print("PAUSE", flush=True)
    time.sleep(2.0)
    print("RESUME", flush=True)
    play(45, 45)
finally:
    sink.close()
print(json.dumps(sink.stats()["buses"]["reachy-mini"]), flush=True)
"""
)
# The bus alone: motors on, then close() without the torque-off a control thread would send.
CUT_SHORT = (
    LOAD
    + """
import time
from speechact.driver.sinks.reachy_mini import ReachyMiniBus
bus = ReachyMiniBus("127.0.0.1", int(sys.argv[2]))
bus.open()
bus.set_torque(True)
print("ON", flush=True)
sys.stdin.readline()
bus.close()
print("CLOSED", bus.torque_off_sent, bus.torque_off_unconfirmed, flush=True)
"""
)
# The sink through its Python API with a lost daemon link retried for argv[4] s: the take played
# back and forth until a line on stdin; the controller's messages on stdout as they come.
RESTART = (
    LOAD
    + """
import json, threading, time
import numpy as np
from speechact.driver.sinks.reachy_mini import ReachyMiniBus, ReachyMiniSink
from speechact.frame import MotionFrame
port, take, budget = int(sys.argv[2]), sys.argv[3], float(sys.argv[4])
z = np.load(take)
n = len(z["poses"])
sink = ReachyMiniSink(bus=ReachyMiniBus("127.0.0.1", port, reconnect_timeout_s=budget))
sink.open()
stop = threading.Event()
threading.Thread(target=lambda: (sys.stdin.readline(), stop.set()), daemon=True).start()
print("PLAYING", flush=True)
t0, i = time.monotonic(), 0
try:
    while not stop.is_set() and i < 30 * 600:
        k = i % (2 * n - 2)
        k = k if k < n else 2 * n - 2 - k
        sink.write(MotionFrame(i / 30, z["poses"][k], z["trans"][k], z["expressions"][k], index=i,
                               speech_prob=0.5))
        i += 1
        for m in sink.take_messages():
            print("MSG", m, flush=True)
        time.sleep(max(0.0, t0 + i / 30 - time.monotonic()))
finally:
    sink.close()
for m in sink.take_messages():
    print("MSG", m, flush=True)
print(json.dumps(sink.stats()["buses"]["reachy-mini"]), flush=True)
"""
)


def _reachy_python() -> str | None:
    env = os.environ.get("SPEECHACT_REACHY_PYTHON")
    if env:
        return env
    import importlib.util

    return sys.executable if importlib.util.find_spec("reachy_mini") is not None else None


PY = _reachy_python()


@pytest.fixture(scope="module", autouse=True)
def _needs_the_sdk():
    """Skip without a Python that has reachy-mini; under CI (scripts/test.sh makes one) fail."""
    if PY is None:
        msg = "no Python with reachy-mini: set SPEECHACT_REACHY_PYTHON (scripts/test.sh makes .venv-reachy)"
        if pulse.required():
            pytest.fail(msg, pytrace=False)
        pytest.skip(msg)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(port: int, path: str, timeout: float = 2.0) -> dict:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=timeout) as r:
        return json.loads(r.read())


# The present state. (The API's target fields are not in its responses; the mockup backend applies
# every target at once, 50 times a second, so the present pose is the target the SDK sent, through
# the daemon's IK and FK.)
PRESENT = "/api/state/full?use_pose_matrix=true"


class Daemon:
    """``reachy-mini-daemon --mockup-sim`` on a free port, in its own HOME."""

    def __init__(self, tmp: Path, port: int | None = None) -> None:
        self.port = port or _free_port()
        self.log = tmp / "daemon.log"
        env = dict(os.environ, HOME=str(tmp), **NO_TELEMETRY)
        cmd = [
            PY,
            "-m",
            "reachy_mini.daemon.app.main",
            "--mockup-sim",
            "--headless",
            "--no-media",
            "--no-wake-up-on-start",  # it starts asleep: the ramp starts from the sleep pose
            "--no-goto-sleep-on-stop",
            "--dataset-update-interval",
            "0",  # no downloads
            "--fastapi-port",
            str(self.port),
            "--log-level",
            "WARNING",
        ]
        self.proc = subprocess.Popen(cmd, stdout=open(self.log, "w"), stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + DAEMON_START_S
        while True:
            try:
                _get(self.port, "/api/motors/status")
                _get(self.port, PRESENT)
                return
            except Exception:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    self.stop()
                    pytest.fail(f"daemon did not start: {self.log.read_text()[-2000:]}")
                time.sleep(0.2)

    def motors(self) -> str:
        return _get(self.port, "/api/motors/status")["mode"]

    def present(self) -> np.ndarray:
        s = _get(self.port, PRESENT)
        pose = np.reshape(s["head_pose"]["m"], (4, 4))
        return rm.axes_from_state(pose, s["body_yaw"], s["antennas_position"])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


class Observer(threading.Thread):
    """Polls the daemon's present state (= what the SDK sent, see ``PRESENT``) while a stream runs."""

    def __init__(self, port: int, period_s: float = 0.02) -> None:
        super().__init__(daemon=True)
        self.port, self.period_s = port, period_s
        self.samples: list[tuple[float, np.ndarray]] = []
        self.stop_evt = threading.Event()

    def run(self) -> None:
        while not self.stop_evt.is_set():
            t = time.monotonic()
            try:
                s = _get(self.port, PRESENT, timeout=1.0)
            except Exception:
                s = None
            if s:
                pose = np.reshape(s["head_pose"]["m"], (4, 4))
                self.samples.append((t, rm.axes_from_state(pose, s["body_yaw"], s["antennas_position"])))
            time.sleep(self.period_s)

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        self.stop_evt.set()
        self.join(5)
        t = np.array([s[0] for s in self.samples])
        q = np.array([s[1] for s in self.samples])
        return t, q


def _stream(port: int, tmp: Path, *extra: str) -> list[str]:
    return [
        PY,
        "-c",
        BOOT,
        str(ROOT),
        "stream",
        "--motion",
        str(TAKE),
        "--robot",
        "reachy-mini",
        "--reachy-host",
        f"127.0.0.1:{port}",
        "--quiet",
        "--stats-json",
        str(tmp / "stats.json"),
        *extra,
    ]


def _check_targets(t: np.ndarray, q: np.ndarray) -> None:
    """Every target the daemon got is inside the limits, and none moved faster than the limits
    allow over the time between two polls (plus two control periods: a poll reads a target that
    may be up to one period old, at each end)."""
    assert len(q) > 20, "the observer saw no targets"
    assert ((q >= LO - 1e-6) & (q <= HI + 1e-6)).all(), (q.min(0), q.max(0))
    dt = np.diff(t)[:, None] + 2.0 / 50.0
    step = np.abs(np.diff(q, axis=0))
    assert (step <= VMAX * dt * 1.05 + 1e-6).all(), (step / dt).max(0)


def _at_neutral(d: Daemon) -> None:
    p = d.present()
    err = np.abs(p - NEUTRAL)
    # 0.05 cm and 0.02 rad: the daemon's numerical FK of the commanded neutral
    tol = np.array([0.05, 0.05, 0.05, 0.02, 0.02, 0.02, 0.02, 0.02, 0.02])
    assert (err <= tol).all(), dict(zip(rm.AXES, p.round(4)))


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = Daemon(tmp_path_factory.mktemp("reachy"))
    yield d
    d.stop()


def test_stream_drives_the_daemon_within_limits_and_ends_at_neutral_motors_off(tmp_path):
    daemon = Daemon(tmp_path)  # a fresh one: it starts asleep
    try:
        _stream_drives_the_daemon(daemon, tmp_path)
    finally:
        daemon.stop()


def _stream_drives_the_daemon(daemon: Daemon, tmp_path: Path) -> None:
    start = daemon.present()
    assert start[rm.PITCH] > 0.3  # asleep: head bowed, antennas folded
    obs = Observer(daemon.port)
    obs.start()
    r = subprocess.run(
        _stream(daemon.port, tmp_path, "--duration", "4"), capture_output=True, text=True, timeout=90, env=ENV
    )
    t, q = obs.finish()
    assert r.returncode == 0, r.stderr[-3000:]
    _check_targets(t, q)
    # the real take moved the head (not only the ramp): pitch and yaw varied while tracking
    assert np.ptp(q[:, rm.PITCH]) > 0.3 and np.ptp(q[:, rm.YAW]) > 0.05
    # the first targets continue from the sleeping pose (start-up ramp), no jump
    assert np.abs(q[0] - start).max() < 0.2
    _at_neutral(daemon)
    assert daemon.motors() == "disabled"
    stats = json.loads((tmp_path / "stats.json").read_text())
    s = stats["sinks"]["robot"]
    assert stats["limit_violations"] == 0 and stats["torque_off"] is True
    assert s["velocity_violations"] == 0 and s["acceleration_violations"] == 0
    assert stats["bus_writes"] > 100 and stats["bus_hz"] > 30
    b = s["buses"]["reachy-mini"]
    assert b["phase"] == "done" and not b["shutdown_timed_out"]
    assert stats["close_errors"] == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_eases_to_neutral_and_turns_the_motors_off(daemon, tmp_path, sig):
    start = daemon.present()
    p = subprocess.Popen(
        _stream(daemon.port, tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV
    )
    obs = Observer(daemon.port)
    obs.start()
    try:
        # wait until the stream drives the head (it moved away from where it was), then interrupt
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and p.poll() is None:
            if np.abs(daemon.present() - start).max() > 0.1 and daemon.motors() == "enabled":
                break
            time.sleep(0.05)
        assert p.poll() is None, p.communicate()[1][-3000:]
        p.send_signal(sig)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    t, q = obs.finish()
    assert p.returncode == 128 + sig, err[-3000:]
    _check_targets(t, q)
    _at_neutral(daemon)
    assert daemon.motors() == "disabled"


def test_daemon_gone_mid_stream_stops_the_stream_with_a_message(tmp_path):
    d = Daemon(tmp_path)
    try:
        p = subprocess.Popen(
            _stream(d.port, tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV
        )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and p.poll() is None:
            try:
                if d.motors() == "enabled" and np.abs(d.present() - NEUTRAL).max() < 3.0:
                    break
            except Exception:
                pass
            time.sleep(0.2)
        time.sleep(1.0)
        d.proc.kill()  # the daemon dies: nothing can be eased any more
        d.proc.wait(10)
        _, err = p.communicate(timeout=60)  # never hangs
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        d.stop()
    assert p.returncode == 1, err[-3000:]
    assert "reachy-mini" in err and ("lost" in err.lower() or "connect" in err.lower()), err[-3000:]
    # the message is the daemon's, not the servo buses' (Bus Watchdog / motor timeout) ...
    assert "motors off could NOT be sent (the link to the daemon is lost)" in err, err[-3000:]
    assert "Watchdog" not in err and "motor timeout" not in err, err[-3000:]
    # ... and the guard was fired (the daemon may be elsewhere and alive): it says it got no answer
    assert "speechact guard: the stream could not turn the robot off itself" in err, err[-3000:]
    assert "the daemon does not answer" in err, err[-3000:]


def test_watchdog_eases_to_neutral_with_motors_on_when_frames_stop(daemon):
    cmd = [PY, "-c", WATCHDOG, str(ROOT), str(daemon.port), str(TAKE)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        assert p.stdout.readline().strip() == "PAUSE", p.stderr.read()[-3000:]
        moving = daemon.present()
        # watchdog (300 ms) + the ease at 0.3 of the limits from wherever the take had the head
        time.sleep(1.6)
        paused = daemon.present()
        paused_motors = daemon.motors()
        assert p.stdout.readline().strip() == "RESUME"
        time.sleep(0.8)
        resumed = daemon.present()
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, err[-3000:]
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["watchdog_trips"] >= 1 and stats["limit_violations"] == 0
    assert stats["velocity_violations"] == 0 and stats["acceleration_violations"] == 0
    # the antennas were out (speech_prob 0.8) before the pause, at neutral during it, out again after
    assert moving[rm.L_ANT] > NEUTRAL[rm.L_ANT] + 0.2
    np.testing.assert_allclose(paused, NEUTRAL, atol=0.05)
    assert paused_motors == "enabled"  # the watchdog holds neutral; it does not let go
    assert resumed[rm.L_ANT] > NEUTRAL[rm.L_ANT] + 0.1
    _at_neutral(daemon)
    assert daemon.motors() == "disabled"


def test_close_turns_the_motors_off_when_open_was_cut_short(daemon):
    cmd = [PY, "-c", CUT_SHORT, str(ROOT), str(daemon.port)]
    p = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV
    )
    try:
        assert p.stdout.readline().strip() == "ON", p.stderr.read()[-3000:]
        on = daemon.motors()
        out, err = p.communicate("\n", timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, err[-3000:]
    assert on == "enabled"
    assert out.strip() == "CLOSED True ()"
    assert daemon.motors() == "disabled"


def _read_to_eof(f, timeout_s: float) -> str:
    """Everything until end of file (the guard, which shares the stream's stderr, exited), or
    what came within ``timeout_s``."""
    out, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([f], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            break
        chunk = os.read(f.fileno(), 65536)
        if not chunk:
            break
        out.append(chunk)
    return b"".join(out).decode(errors="replace")


def _kill_mid_stream(daemon: Daemon, tmp_path: Path, *extra: str) -> tuple[subprocess.Popen, float]:
    """Start a stream, wait until it drives the head with the motors on, SIGKILL it; returns the
    killed process (its stderr still open: the guard shares it) and when it was killed."""
    start = daemon.present()
    p = subprocess.Popen(
        _stream(daemon.port, tmp_path, *extra),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and p.poll() is None:
        if np.abs(daemon.present() - start).max() > 0.1 and daemon.motors() == "enabled":
            break
        time.sleep(0.05)
    assert p.poll() is None and daemon.motors() == "enabled", p.communicate()[1][-3000:]
    time.sleep(0.5)  # mid-take: the head is away from neutral
    p.kill()  # SIGKILL: no finally, no signal handler, nothing of the stream's own shutdown runs
    killed = time.monotonic()
    p.wait(10)
    return p, killed


def test_sigkill_mid_stream_the_guard_eases_to_neutral_and_turns_the_motors_off(daemon, tmp_path):
    """The bus guard (a second process) sees the stream die, and over the daemon's HTTP API eases
    the head to the init pose and turns the motors off, within a bound read from outside."""
    from speechact.driver.bus import guard
    from speechact.driver.sinks import reachy_mini as sink

    # the guard's own bounds (an ease of at most GUARD_EASE_MAX_S: the take stays inside
    # MAP_RANGE, whose longest ease at the limits' speeds is shorter), + 5 s for a loaded host
    bound_s = sink.GUARD_EASE_MAX_S + 1.0 + guard.ROUNDS * (guard.HTTP_TIMEOUT_S + guard.CONFIRM_S) + 5.0
    obs = Observer(daemon.port)
    obs.start()
    p = None
    try:
        p, killed = _kill_mid_stream(daemon, tmp_path)
        moved = daemon.present()
        off_at = None
        while time.monotonic() < killed + bound_s:
            if daemon.motors() == "disabled":
                off_at = time.monotonic()
                break
            time.sleep(0.05)
        err = _read_to_eof(p.stderr, bound_s)  # end of file once the guard has exited too
    finally:
        if p is not None:
            p.stderr.close()
    t, q = obs.finish()
    assert off_at is not None, f"motors still {daemon.motors()} {bound_s:.1f} s after the kill: {err[-2000:]}"
    assert np.abs(moved - NEUTRAL).max() > 0.05  # it was away from neutral when killed ...
    _at_neutral(daemon)  # ... and the guard brought it back before letting go
    _check_targets(t, q)  # the guard's ease too: inside the limits, no jump
    url = f"reachy-mini daemon at http://127.0.0.1:{daemon.port}"
    assert f"speechact guard: the stream process died; {url}: eased to the init pose in" in err, err[-2000:]
    assert "motors off, confirmed by the daemon" in err, err[-2000:]


def test_sigkill_with_no_guard_leaves_the_motors_on(daemon, tmp_path):
    """What the guard is for: with ``--no-guard`` a killed stream leaves the motors on."""
    p = None
    try:
        p, _ = _kill_mid_stream(daemon, tmp_path, "--no-guard")
        time.sleep(3.0)
        mode = daemon.motors()
        err = _read_to_eof(p.stderr, 10.0)
    finally:
        if p is not None:
            p.stderr.close()
        req = urllib.request.Request(
            f"http://127.0.0.1:{daemon.port}/api/motors/set_mode/disabled", method="POST"
        )
        urllib.request.urlopen(req, timeout=5).close()  # leave the shared daemon with motors off
    assert mode == "enabled"
    assert "speechact guard" not in err


def _moving(d: Daemon, start: np.ndarray, timeout_s: float) -> bool:
    """Wait until the daemon's head moved away from ``start`` with the motors on."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if d.motors() == "enabled" and np.abs(d.present() - start).max() > 0.1:
                return True
        except Exception:
            pass
        time.sleep(0.05)
    return False


def test_a_daemon_that_restarts_is_reconnected_and_driven_on_from_its_present_pose(tmp_path):
    """The daemon dies mid-stream and a new one comes up on the same port: the sink reconnects,
    continues from the new daemon's present pose within the limits, and ends at neutral, motors off."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = Daemon(tmp_path / "a")
    second = None
    cmd = [PY, "-c", RESTART, str(ROOT), str(first.port), str(TAKE), str(DAEMON_START_S)]
    p = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV
    )
    obs = None
    try:
        assert p.stdout.readline().strip() == "PLAYING", p.stderr.read()[-3000:]
        assert _moving(first, first.present(), 60)
        first.proc.kill()  # the daemon dies; the stream goes on retrying
        first.proc.wait(10)
        second = Daemon(tmp_path / "b", port=first.port)  # it starts asleep, motors as it likes
        restarted = second.present()
        obs = Observer(second.port)
        obs.start()
        assert _moving(second, restarted, DAEMON_START_S), "the stream did not drive the new daemon"
        time.sleep(1.0)
        out, err = p.communicate("\n", timeout=60)
        t, q = obs.finish()
        _at_neutral(second)
        assert second.motors() == "disabled"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        if obs is not None:
            obs.stop_evt.set()
        first.stop()
        if second is not None:
            second.stop()
    assert p.returncode == 0, err[-3000:]
    _check_targets(t, q)
    assert np.abs(q[0] - restarted).max() < 0.2  # continued from the new daemon's pose: no jump
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["recoveries"].get("reconnect") == 1 and stats["faults"].get("disconnect", 0) >= 1
    assert stats["limit_violations"] == 0 and stats["velocity_violations"] == 0
    # none at the tick after the resync either (the controller books the resynced axes' first
    # step from rest as their velocity, not 0)
    assert stats["acceleration_violations"] == 0 and stats["resyncs"] == len(rm.AXES)
    assert stats["torque_off"] is True
    assert "reconnected; continuing from the present pose" in out, out[-3000:]


class Forwarder(threading.Thread):
    """A TCP port that refuses (accepts and closes) until ``to(port)``, then forwards every
    connection there: what the stream reaches after its daemon died, under the test's control."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.srv = socket.socket()
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", port))
        self.srv.listen(16)
        self.srv.settimeout(0.2)
        self.target: int | None = None
        self.stop_evt = threading.Event()

    def to(self, port: int) -> None:
        self.target = port

    def run(self) -> None:
        while not self.stop_evt.is_set():
            try:
                c, _ = self.srv.accept()
            except OSError:
                continue
            if self.target is None:
                c.close()
                continue
            try:
                u = socket.create_connection(("127.0.0.1", self.target), timeout=2)
            except OSError:
                c.close()
                continue
            for a, b in ((c, u), (u, c)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(a: socket.socket, b: socket.socket) -> None:
        a.settimeout(None)
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        finally:
            for s in (a, b):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self) -> None:
        self.stop_evt.set()
        self.join(2)
        self.srv.close()


def _post_goto(port: int, move: dict) -> None:
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}/api/move/goto",
        data=json.dumps(move).encode(),
        method="POST",
        headers={"Content-Type": "application/json"},
    )
    urllib.request.urlopen(req, timeout=5).close()


GOTO = {"head_pose": {"x": 0, "y": 0, "z": 0, "roll": 0.2, "pitch": -0.25, "yaw": 0.5},
        "antennas": [-1.0, 1.0], "body_yaw": 0.0, "duration": 3.0}  # fmt: skip


def test_a_move_of_the_daemons_own_mid_stream_is_followed_and_resumed_from_without_a_jump(daemon):
    """Someone plays a move on the daemon (its dashboard, another app) while we stream: the
    daemon ignores our targets meanwhile; our command follows the head, and when the move ends
    our targets continue from where it left the head (read from outside: no jump)."""
    cmd = [PY, "-c", RESTART, str(ROOT), str(daemon.port), str(TAKE), "5"]
    p = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV
    )
    obs = None
    try:
        assert p.stdout.readline().strip() == "PLAYING", p.stderr.read()[-3000:]
        assert _moving(daemon, daemon.present(), 60)
        obs = Observer(daemon.port)
        obs.start()
        time.sleep(0.5)
        _post_goto(daemon.port, GOTO)
        time.sleep(0.5)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and _get(daemon.port, "/api/move/running"):
            time.sleep(0.05)
        time.sleep(1.5)
        out, err = p.communicate("\n", timeout=60)
        t, q = obs.finish()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        if obs is not None:
            obs.stop_evt.set()
    assert p.returncode == 0, err[-3000:]
    _check_targets(t, q)  # ours, the daemon's move, ours again from where it ended
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["limit_violations"] == 0 and stats["velocity_violations"] == 0
    assert stats["resyncs"] >= len(rm.AXES)
    assert "the daemon plays a move of its own" in out and "its move ended" in out, out[-3000:]
    _at_neutral(daemon)
    assert daemon.motors() == "disabled"


def test_a_reconnect_waits_for_the_daemons_own_move_and_resumes_where_it_left_the_head(tmp_path):
    """The new daemon is playing a move of its own when the stream reaches it (a restarted
    daemon's wake-up): targets would be ignored until it ends, so the sink resumes only then,
    from where the move left the head (no jump from the pose it had when the link came back)."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = Daemon(tmp_path / "a")
    second = fwd = obs = None
    cmd = [PY, "-c", RESTART, str(ROOT), str(first.port), str(TAKE), str(DAEMON_START_S)]
    p = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV
    )
    try:
        assert p.stdout.readline().strip() == "PLAYING", p.stderr.read()[-3000:]
        assert _moving(first, first.present(), 60)
        first.proc.kill()
        first.proc.wait(10)
        fwd = Forwarder(first.port)  # the stream's attempts fail here until the move has begun
        fwd.start()
        second = Daemon(tmp_path / "b")
        _post_goto(second.port, GOTO)
        obs = Observer(second.port)
        obs.start()
        fwd.to(second.port)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and _get(second.port, "/api/move/running"):
            time.sleep(0.05)
        moved_to = second.present()  # where the daemon's move left the head
        assert _moving(second, moved_to, DAEMON_START_S), "the stream did not drive the new daemon"
        time.sleep(1.0)
        out, err = p.communicate("\n", timeout=60)
        t, q = obs.finish()
        _at_neutral(second)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        if obs is not None:
            obs.stop_evt.set()
        if fwd is not None:
            fwd.close()
        first.stop()
        if second is not None:
            second.stop()
    assert p.returncode == 0, err[-3000:]
    _check_targets(t, q)  # the daemon's move, then ours from where it ended: no jump anywhere
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["recoveries"].get("reconnect") == 1 and stats["limit_violations"] == 0
    assert stats["velocity_violations"] == 0
