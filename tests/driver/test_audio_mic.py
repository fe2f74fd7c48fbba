"""MicAudioSource and `speechact stream --audio mic`: through PortAudio against the virtual
microphone of a private PulseAudio fed real speech in real time (tests/fakes/pulse.py; these run
in CI), the real microphone (marker ``audio``), and the errors without one."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from speechact.driver.audio import MicAudioSource, block_samples, load_audio_16k, open_audio_source
from speechact.errors import InputError
from speechact.model.features import SAMPLE_RATE_HZ
from tests.conftest import DATA
from tests.fakes.pulse import pulse_audio_module  # noqa: F401


def _has_input_device() -> bool:
    try:
        import sounddevice as sd
    except OSError:
        return False
    try:
        sd.query_devices(None, "input")
    except (ValueError, sd.PortAudioError):
        return False
    return True


@pytest.mark.skipif(_has_input_device(), reason="this machine has an input device")
def test_no_input_device_is_a_one_line_error():
    with pytest.raises(InputError) as e:
        MicAudioSource(20.0)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("mic: ")
    assert "PortAudio is not available" in msg or "no input device" in msg


@pytest.mark.skipif(_has_input_device(), reason="this machine has an input device")
def test_a_named_device_that_does_not_exist():
    with pytest.raises(InputError, match=r"^mic 'no such microphone': no input device"):
        MicAudioSource(20.0, device="no such microphone")


@pytest.mark.audio
def test_microphone_gives_timed_16k_blocks():
    src = MicAudioSource(20.0, queue_timeout_s=2.0)
    got = []
    try:
        for block, arrival in src.blocks():
            got.append((block, arrival))
            if len(got) == 25:  # 0.5 s
                break
    finally:
        src.close()
    blocks = [b for b, _ in got]
    assert all(b.dtype == np.float32 and b.shape == (block_samples(20.0),) for b in blocks)
    assert all(np.isfinite(b).all() for b in blocks)
    times = np.array([t for _, t in got])
    assert np.all(np.diff(times) >= 0)
    # Live audio arrives in real time: 25 blocks of 20 ms take about 0.5 s (minus buffering).
    assert times[-1] - times[0] > 0.2
    st = src.stats()
    assert st["kind"] == "mic" and st["samples"] == 25 * 320


# -- the virtual microphone of a private PulseAudio (tests/fakes/pulse.py): these run in CI ------

SPEECH = DATA / "2_scott_0_3_3_s10-20.wav"
STREAM_S = 4.0


@pytest.fixture(scope="module")
def speech_30s(tmp_path_factory) -> Path:
    """Three passes of a real BEAT2 speech slice (30 s): the feed outlasts any model start-up."""
    x = load_audio_16k(SPEECH)
    path = tmp_path_factory.mktemp("speech") / "speech30.wav"
    sf.write(path, np.concatenate([x, x, x]), SAMPLE_RATE_HZ, subtype="FLOAT")
    return path


@pytest.fixture
def mic(pulse_audio_module, speech_30s):  # noqa: F811
    """The virtual mic, hearing real speech in real time, and this process's PortAudio on it."""
    feed = pulse_audio_module.feed(speech_30s)
    pulse_audio_module.activate()
    yield pulse_audio_module
    pulse_audio_module.deactivate()
    feed.terminate()
    feed.wait(timeout=5)


def test_stream_audio_mic_end_to_end_through_portaudio(mic, tmp_path):
    rec, stats_path = tmp_path / "out.npz", tmp_path / "stats.json"
    cmd = [sys.executable, "-m", "speechact.driver.cli", "stream", "--audio", f"mic:{mic.mic}",
           "--duration", str(STREAM_S), "--record", str(rec), "--stats-json", str(stats_path),
           "--quiet"]  # fmt: skip
    t0 = time.monotonic()
    r = subprocess.run(cmd, env=mic.env, capture_output=True, text=True, timeout=120)
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stderr[-2000:]
    st = json.loads(stats_path.read_text())
    assert st["reason"] == "duration reached"
    audio = st["source"]["audio"]
    assert audio["kind"] == "mic" and audio["device"] == mic.mic and audio["host_api"] == "ALSA"
    # Paced by the device, not read ahead: the stream's audio took its own duration to arrive.
    assert audio["audio_s"] == pytest.approx(STREAM_S, abs=0.3)
    assert wall > STREAM_S
    assert audio["dropped_blocks"] == 0
    # 30 frames a second of audio (the last window may be pending at the cut).
    assert abs(st["frames"] - 30 * audio["audio_s"]) <= 6, (st["frames"], audio["audio_s"])
    # Timing: arrival from PortAudio's ADC time; the device buffering is seen and plausible.
    assert audio["adc_timestamps"] is True
    assert audio["latency_setting"] == "low"
    inp = audio["input_latency_ms"]
    assert inp["p50"] is not None and 0.0 <= inp["p50"] < 200.0, inp
    assert 0 < audio["first_block_ms"] < 1000 * 5.0
    lat = st["latency_ms"]
    assert lat["p50"] is not None and 0.0 <= lat["p50"] < 1000.0, lat
    # Real speech came through the device (not silence): the voice-activity detector heard it.
    assert st["speech_fraction"] > 0.3, st["speech_fraction"]
    # --record wrote the frames.
    with np.load(rec) as z:
        lengths = {z[k].shape[0] for k in z.files if z[k].ndim >= 2}
    assert st["frames"] in lengths, (st["frames"], lengths)


def test_stream_with_a_microphone_that_is_not_there(pulse_audio_module):  # noqa: F811
    cmd = [sys.executable, "-m", "speechact.driver.cli", "stream", "--audio", "mic:ReSpeaker", "--quiet"]
    r = subprocess.run(cmd, env=pulse_audio_module.env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(lines) == 1, r.stderr
    assert "mic 'ReSpeaker': no input device matches 'ReSpeaker'; input devices: 0: speechact_mic" in lines[0]


def test_mic_source_blocks_are_timed_from_the_adc(mic):
    src = MicAudioSource(20.0, device="speechact_MIC")  # a name, any case
    got = []
    try:
        for block, arrival in src.blocks():
            got.append((block, arrival, time.monotonic()))
            if len(got) == 50:  # 1 s
                break
    finally:
        src.close()
    st = src.stats()
    assert st["device"] == mic.mic and st["adc_timestamps"] and st["dropped_blocks"] == 0
    blocks = np.array([b for b, _, _ in got])
    arrivals = np.array([a for _, a, _ in got])
    handed = np.array([h for _, _, h in got])
    assert blocks.shape == (50, block_samples(20.0)) and blocks.dtype == np.float32
    assert np.sqrt(np.mean(blocks**2)) > 1e-3  # speech, not silence
    assert np.all(arrivals <= handed)  # never in the future
    assert np.all(np.diff(arrivals) > 0)
    # In real time: 49 block periods between the first and the last (give or take the jitter of
    # PortAudio's ADC times, at most a device buffer here).
    assert arrivals[-1] - arrivals[0] == pytest.approx(49 * 0.020, abs=0.1)
    assert st["input_latency_ms"]["p50"] < 200.0


def test_a_slow_first_block_is_waited_for_longer_than_a_gap(mic):
    # Between blocks the wait is short (0.5 s here); the first block may take longer (1-2 s
    # through ALSA -> PulseAudio on a desktop): it is waited for up to first_block_timeout_s.
    mic.suspend_mic(True)
    resume = threading.Timer(1.0, mic.suspend_mic, args=(False,))
    src = MicAudioSource(20.0, device=mic.mic, queue_timeout_s=0.5)
    try:
        resume.start()
        blocks = src.blocks()
        first = next(blocks)
        second = next(blocks)  # and then it streams
    finally:
        src.close()
        resume.join(timeout=5)
        mic.suspend_mic(False)
    assert first[0].shape == second[0].shape == (block_samples(20.0),)
    assert src.stats()["first_block_ms"] >= 1000.0
    # With the first wait as short as the others, the same start fails, in one line.
    mic.suspend_mic(True)
    src = MicAudioSource(20.0, device=mic.mic, queue_timeout_s=0.5, first_block_timeout_s=0.5)
    try:
        with pytest.raises(InputError, match=r"^mic 'speechact_mic': no audio at start from .* for 0.5 s$"):
            next(iter(src.blocks()))
    finally:
        src.close()
        mic.suspend_mic(False)


def test_mic_by_index_and_selection_errors(mic):
    import sounddevice as sd

    names = [d["name"] for d in sd.query_devices()]
    index = names.index(mic.mic)
    src = MicAudioSource(20.0, device=str(index))
    assert src.device_name == mic.mic and src.device_index == index
    src.close()
    with pytest.raises(InputError) as e:
        open_audio_source("mic:speechact")  # speechact_mic, speechact_speaker, ..._monitor
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("mic 'speechact': 'speechact' matches 3 input devices")
    assert "speechact_mic" in msg and "speechact_speaker_monitor" in msg
    with pytest.raises(
        InputError, match=r"^mic 'usb array': no input device matches 'usb array'; input devices: "
    ):
        open_audio_source("mic:usb array")
    with pytest.raises(InputError, match=r"^mic 99: no input device with index 99; input devices: 0: "):
        open_audio_source("mic:99")


def test_devices_command_lists_the_virtual_devices(pulse_audio_module):  # noqa: F811
    cli = [sys.executable, "-m", "speechact.driver.cli", "devices"]
    r = subprocess.run(
        [*cli, "--json"], env=pulse_audio_module.env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    found = json.loads(r.stdout)
    inputs = {d["name"]: d for d in found["input"]}
    outputs = {d["name"]: d for d in found["output"]}
    assert {"speechact_mic", "speechact_speaker_monitor"} <= set(inputs)
    assert "speechact_speaker" in outputs
    assert inputs["speechact_mic"]["host_api"] == "ALSA"
    assert sum(d["default"] for d in found["input"]) == 1 and sum(d["default"] for d in found["output"]) == 1
    r = subprocess.run(cli, env=pulse_audio_module.env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "input devices:" in r.stdout and "speechact_mic" in r.stdout


def _has_any_device() -> bool:
    try:
        import sounddevice as sd
    except OSError:
        return False
    return len(sd.query_devices()) > 0


@pytest.mark.skipif(_has_any_device(), reason="this machine has audio devices")
def test_devices_command_without_any_device():
    cli = [sys.executable, "-m", "speechact.driver.cli", "devices"]
    r = subprocess.run(cli, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert "PortAudio finds no audio devices" in r.stderr
