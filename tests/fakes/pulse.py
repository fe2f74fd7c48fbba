"""A private PulseAudio server with a virtual microphone and a virtual speaker, for tests.

``pulse_audio`` (a pytest fixture; import it into the test module; ``pulse_audio_module`` is
the same server shared by a module's tests) starts ``pulseaudio`` with no
user configuration, its runtime, state and home folders under the test's ``tmp_path``, only a
native-protocol socket there (no TCP, no D-Bus, no autospawn), and stops it when the test ends.
It serves:

- a **virtual speaker**: a null sink, ``speechact_speaker``, whose monitor
  (``speechact_speaker.monitor``; the ALSA/PortAudio input ``speechact_speaker_monitor``)
  records what was played into it;
- a **virtual microphone**: ``speechact_mic``, a source that hears whatever is played into the
  null sink ``speechact_mic_feed``. ``feed(wav)`` plays a file there with ``paplay``; the null
  sink consumes it on its own timer, so the microphone delivers it paced in real time, as a
  live voice would (ALSA's ``file`` plugin with a ``null`` slave would deliver it instantly).
  ``suspend_mic(True)`` stops it delivering anything until ``suspend_mic(False)``: a device
  that is slow to start, as the issue saw through ALSA -> PulseAudio (first block after 1-2 s).

PortAudio, as Debian builds it (``libportaudio2``), talks ALSA only; ALSA's ``pulse`` plugin
(``libasound2-plugins``) connects ALSA clients to a PulseAudio server. ``env`` (for a
subprocess) or ``activate()`` (for this process) points clients at the private server
(``PULSE_SERVER``) and gives ALSA a configuration (``ALSA_CONFIG_PATH``: the system's, plus one
file here) whose ``default`` PCM is that server and which adds named PCMs, ``speechact_mic``,
``speechact_speaker`` and ``speechact_speaker_monitor``: PortAudio lists them as devices of
those names.

Where the tools are missing the fixture skips the test, except under CI (the ``CI`` environment
variable set, as ``.ci/run`` does): there it fails and says which Debian package to install
(``scripts/test.sh`` installs them). Every wait here is bounded.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

DEBIAN_PACKAGES = "pulseaudio pulseaudio-utils libasound2-plugins"
MIC = "speechact_mic"
SPEAKER = "speechact_speaker"
MIC_FEED = "speechact_mic_feed"
# An input device (ALSA PCM) that records what the virtual speaker plays.
SPEAKER_MONITOR = "speechact_speaker_monitor"
# The virtual devices' own format: a common USB-microphone / onboard-codec rate, so the path
# from the device to 16 kHz is a real rate conversion somewhere (PulseAudio's or ours).
DEVICE_RATE_HZ = 48000
START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0
# A null sink's current render block (up to 2 s) ends within this (see start()).
KEEPALIVE_TIMEOUT_S = 5.0
# Where the system's ALSA configuration lives (alsa-lib's default ALSA_CONFIG_PATH).
SYSTEM_ALSA_CONF = "/usr/share/alsa/alsa.conf"
TOOLS = {"pulseaudio": "pulseaudio", "pactl": "pulseaudio-utils", "paplay": "pulseaudio-utils",
         "parec": "pulseaudio-utils"}  # fmt: skip

ALSA_CONF = f"""\
# Written by tests/fakes/pulse.py: ALSA clients (PortAudio) reach the private PulseAudio server.
pcm.!default {{ type pulse; hint {{ show on; description "private PulseAudio (default)" }} }}
ctl.!default {{ type pulse }}
pcm.{MIC} {{ type pulse; device "{MIC}"; hint {{ show on; description "virtual microphone" }} }}
pcm.{SPEAKER} {{ type pulse; device "{SPEAKER}"; hint {{ show on; description "virtual speaker" }} }}
pcm.{SPEAKER_MONITOR} {{ type pulse; device "{SPEAKER}.monitor"; hint {{ show on; description "monitor" }} }}
"""


def required() -> bool:
    """True under CI (env ``CI`` set and not 0/false): missing tools fail instead of skipping."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def _unavailable(why: str) -> None:
    msg = (
        f"virtual audio devices: {why}; install the Debian packages {DEBIAN_PACKAGES} (scripts/test.sh does)"
    )
    if required():
        pytest.fail(msg, pytrace=False)
    pytest.skip(msg)


class VirtualAudio:
    """A running private PulseAudio server (see the module docstring)."""

    mic = MIC
    speaker = SPEAKER
    speaker_monitor = SPEAKER_MONITOR
    rate_hz = DEVICE_RATE_HZ

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.socket = self.root / "run" / "native"
        self.log = self.root / "pulseaudio.log"
        self.alsa_conf = self.root / "asound.conf"
        self._proc: subprocess.Popen | None = None
        self._children: list[subprocess.Popen] = []
        self._keepalive: list[subprocess.Popen] = []
        self._saved_env: dict[str, str | None] | None = None
        for d in ("run", "state", "home"):
            (self.root / d).mkdir(parents=True, exist_ok=True)
        self.alsa_conf.write_text(ALSA_CONF)
        (self.root / "client.conf").write_text("autospawn = no\n")
        self.env_vars = {
            "HOME": str(self.root / "home"),
            "XDG_RUNTIME_DIR": str(self.root / "run"),
            "XDG_CONFIG_HOME": str(self.root / "home" / ".config"),
            "PULSE_RUNTIME_PATH": str(self.root / "run"),
            "PULSE_STATE_PATH": str(self.root / "state"),
            "PULSE_CLIENTCONFIG": str(self.root / "client.conf"),
            "PULSE_SERVER": f"unix:{self.socket}",
            "ALSA_CONFIG_PATH": f"{SYSTEM_ALSA_CONF}:{self.alsa_conf}",
            "DBUS_SESSION_BUS_ADDRESS": "disabled:",
        }

    @property
    def env(self) -> dict[str, str]:
        """os.environ plus the variables that point PulseAudio and ALSA clients here."""
        return {**os.environ, **self.env_vars}

    # -- the server ---------------------------------------------------------------------------

    def start(self) -> None:
        rate = f"rate={DEVICE_RATE_HZ}"
        modules = [
            f"module-native-protocol-unix socket={self.socket} auth-anonymous=1",
            f"module-null-sink sink_name={SPEAKER} {rate} channels=2 "
            "sink_properties=device.description=SpeechAct-virtual-speaker",
            f"module-null-sink sink_name={MIC_FEED} {rate} channels=1 "
            "sink_properties=device.description=SpeechAct-virtual-mic-feed",
            f"module-remap-source source_name={MIC} master={MIC_FEED}.monitor {rate} channels=1 "
            "source_properties=device.description=SpeechAct-virtual-microphone",
        ]
        cmd = ["pulseaudio", "-n", "--daemonize=no", "--use-pid-file=no", "--exit-idle-time=-1",
               "--realtime=no", "--high-priority=no", "--disallow-module-loading=no",
               "--log-target=stderr", "--log-level=notice"]  # fmt: skip
        for m in modules:
            cmd += ["-L", m]
        with open(self.log, "wb") as log:
            self._proc = _spawn(
                cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if self._proc.poll() is not None:
                rc = self._proc.returncode
                raise RuntimeError(f"pulseaudio exited with {rc} at start: {self._log_tail()}")
            if self.socket.exists() and self._pactl_ok("info"):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"pulseaudio not ready after {START_TIMEOUT_S:g} s: {self._log_tail()}")
            time.sleep(0.05)
        self.pactl("set-default-sink", SPEAKER)
        self.pactl("set-default-source", MIC)
        # A null sink with no client asking for low latency renders in blocks of up to 2 s, so
        # the first client's first audio came 1-2 s late; a real device starts at once. One
        # recorder on each device asking for 10 ms keeps them rendering in small blocks; wait
        # until both record (the long block has ended).
        outs = []
        for source in (f"{SPEAKER}.monitor", MIC):
            out = self.root / f"keepalive-{source}.raw"
            self._keepalive.append(
                _spawn(
                    [
                        "parec",
                        f"--device={source}",
                        "--latency-msec=10",
                        "--raw",
                        "--channels=1",
                        "--rate=8000",
                        "--format=u8",
                        str(out),
                    ],
                    env=self.env,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )  # fmt: skip
            )
            outs.append(out)
        deadline = time.monotonic() + KEEPALIVE_TIMEOUT_S
        while not all(o.exists() and o.stat().st_size > 0 for o in outs):
            if time.monotonic() > deadline:
                raise RuntimeError(f"the virtual devices did not start within {KEEPALIVE_TIMEOUT_S:g} s")
            time.sleep(0.02)

    def stop(self) -> None:
        """Stop every player/recorder started here, then the server (bounded waits)."""
        self.deactivate()
        for p in self._children:
            _terminate(p)
        self._children.clear()
        for p in self._keepalive:
            _terminate(p)
        self._keepalive.clear()
        if self._proc is not None:
            _terminate(self._proc)
            self._proc = None

    def _log_tail(self) -> str:
        try:
            lines = self.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return "(no log)"
        return " | ".join(lines[-5:])

    def _pactl_ok(self, *args: str) -> bool:
        try:
            r = subprocess.run(["pactl", *args], env=self.env, capture_output=True, timeout=5)
        except subprocess.TimeoutExpired:
            return False
        return r.returncode == 0

    def pactl(self, *args: str) -> str:
        """Run ``pactl ARGS`` against this server; its stdout (raises on failure)."""
        r = subprocess.run(["pactl", *args], env=self.env, capture_output=True, text=True, timeout=10)
        if r.returncode != 0:
            raise RuntimeError(f"pactl {' '.join(args)}: {r.stderr.strip()}")
        return r.stdout

    def suspend_mic(self, suspended: bool) -> None:
        """Suspend (no audio at all for its clients) or resume the virtual microphone."""
        self.pactl("suspend-source", MIC, "1" if suspended else "0")

    # -- clients ------------------------------------------------------------------------------

    def feed(self, wav: str | Path) -> subprocess.Popen:
        """Start playing ``wav`` into the virtual microphone, in real time; returns the player
        (stopped at the end of the test if still running)."""
        p = _spawn(
            ["paplay", f"--device={MIC_FEED}", "--latency-msec=20", str(wav)],
            env=self.env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )  # fmt: skip
        self._children.append(p)
        return p

    def record_speaker(self, out: str | Path, rate_hz: int = 16000) -> subprocess.Popen:
        """Start recording the virtual speaker's monitor to ``out`` (raw float32 little-endian
        mono at ``rate_hz``); ``terminate()`` it to stop (stopped at the end of the test anyway)."""
        p = _spawn(
            ["parec", f"--device={SPEAKER}.monitor", "--format=float32le", f"--rate={rate_hz}",
             "--channels=1", "--latency-msec=10", "--raw", str(out)],
            env=self.env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )  # fmt: skip
        self._children.append(p)
        return p

    def activate(self) -> None:
        """Point this process's PortAudio at the server: set the variables and re-initialise
        sounddevice (PortAudio lists devices once, at initialisation). Undone by ``stop()``."""
        if self._saved_env is None:
            self._saved_env = {k: os.environ.get(k) for k in self.env_vars}
        os.environ.update(self.env_vars)
        _reinit_portaudio()

    def deactivate(self) -> None:
        if self._saved_env is None:
            return
        for k, v in self._saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        self._saved_env = None
        _reinit_portaudio()

    def portaudio_devices(self) -> list[str]:
        """The device names PortAudio lists with this server's environment (in a subprocess, so
        this process's PortAudio is left alone)."""
        code = "import sounddevice as sd; print('\\n'.join(d['name'] for d in sd.query_devices()))"
        cmd = [sys.executable, "-c", code]
        r = subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=30)
        if r.returncode != 0:
            raise RuntimeError(f"sounddevice in a subprocess failed: {r.stderr.strip()[-500:]}")
        return r.stdout.split("\n")


def _spawn(cmd: list[str], **kw) -> subprocess.Popen:
    """Popen with no stdin, dying with this process (see _die_with_parent)."""
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent, **kw)


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the test process dies (even by SIGKILL), so a
    killed pytest leaves no server or player behind (Linux's PR_SET_PDEATHSIG)."""
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _reinit_portaudio() -> None:
    sd = sys.modules.get("sounddevice")
    if sd is None:
        return
    sd._terminate()
    sd._initialize()


def _terminate(p: subprocess.Popen) -> None:
    if p.poll() is not None:
        return
    try:
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(timeout=STOP_TIMEOUT_S)
    for stream in (p.stdout, p.stderr):
        if stream is not None:
            stream.close()


def check_tools() -> None:
    """Skip (or, under CI, fail) when the programs or ALSA's pulse plugin are missing."""
    tools = [t for t in TOOLS if shutil.which(t) is None]
    if tools:
        packages = sorted({TOOLS[t] for t in tools})
        _unavailable(f"{', '.join(tools)} not found (Debian: {', '.join(packages)})")
    try:
        import sounddevice  # noqa: F401
    except OSError as e:
        _unavailable(f"PortAudio is not available ({e}); install libportaudio2")


def _serve(root: Path):
    check_tools()
    va = VirtualAudio(root)
    try:
        va.start()
        names = va.portaudio_devices()
        if MIC not in names or SPEAKER not in names:
            _unavailable(
                f"PortAudio does not list {MIC}/{SPEAKER} (lists {names}): ALSA's pulse plugin "
                "(libasound2-plugins) is missing or cannot reach the server"
            )
        yield va
    finally:
        va.stop()


@pytest.fixture
def pulse_audio(tmp_path):
    """A private PulseAudio server with a virtual mic and speaker (``VirtualAudio``), per test."""
    yield from _serve(tmp_path / "pulse")


@pytest.fixture(scope="module")
def pulse_audio_module(tmp_path_factory):
    """The same, shared by the tests of one module (start-up costs about 2 s)."""
    yield from _serve(tmp_path_factory.mktemp("pulse"))


class MonitorRecorder:
    """The virtual speaker's monitor recorded through PortAudio on a daemon thread, each block
    with its ADC time (the time its last sample was played). ``latency``: the input's PortAudio
    latency (a generous one keeps a busy machine from making the recorder drop audio)."""

    def __init__(self, device: str, block_ms: float = 10.0, latency: float | str | None = None) -> None:
        import threading

        from speechact.driver.audio import DEFAULT_MIC_LATENCY, MicAudioSource

        self.src = MicAudioSource(
            block_ms, device=device, latency=DEFAULT_MIC_LATENCY if latency is None else latency
        )
        self.got: list = []
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for block, arrival in self.src.blocks():
                self.got.append((block, arrival))
                if self._stop.is_set():
                    break
        except BaseException as e:  # reported by stop()
            self.error = e

    def stop(self):
        """(samples, t_first): t_first[k] is the monotonic time of sample 0 that block k's own
        ADC time implies (constant while the recording is contiguous; after audio lost in an
        input overflow, the blocks that follow say so)."""
        import numpy as np

        from speechact.model.features import SAMPLE_RATE_HZ

        self._stop.set()
        self._thread.join(timeout=5)
        self.src.close()
        assert not self._thread.is_alive()
        assert self.error is None, self.error
        x = np.concatenate([b for b, _ in self.got])
        n = self.got[0][0].shape[0]
        ends = np.array([a for _, a in self.got])  # time of each block's last sample
        k = np.arange(ends.shape[0])
        return x, ends - ((k + 1) * n - 1) / SAMPLE_RATE_HZ
