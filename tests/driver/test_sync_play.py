"""``--play`` against the virtual speaker of a private PulseAudio (tests/fakes/pulse.py): the
speech comes out of the loudspeaker L after its audio time, that is together with the frames
due at the same time (issue #12 item 2)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from speechact.driver.audio import load_audio_16k
from speechact.model.features import SAMPLE_RATE_HZ
from tests.fakes.pulse import MonitorRecorder, pulse_audio_module  # noqa: F401

REC_BLOCK_MS = 10.0
# Where the played speech is found in the recording: the playback's output buffer (10 ms), the
# recorder's block (10 ms), the audio clock's estimate of the sound's time (the file source's
# sleep overshoot, ~1 ms), and 5 ms for the scheduling of two processes on a busy host.
TOLERANCE_S = 0.010 + REC_BLOCK_MS / 1000 + 0.001 + 0.005


@pytest.fixture
def speaker(pulse_audio_module):  # noqa: F811
    pulse_audio_module.activate()
    yield pulse_audio_module
    pulse_audio_module.deactivate()


def _found_at(recorded: np.ndarray, rec_t0: float, speech: np.ndarray) -> tuple[float, float]:
    """(monotonic time at which ``speech``'s sample 0 was played, normalised correlation peak)."""
    from scipy.signal import correlate

    c = correlate(recorded, speech, mode="valid", method="fft")
    lag = int(np.argmax(np.abs(c)))
    seg = recorded[lag : lag + speech.shape[0]]
    peak = float(np.abs(c[lag]) / np.sqrt(np.sum(speech**2) * np.sum(seg**2)))
    return rec_t0 + lag / SAMPLE_RATE_HZ, peak


@pytest.mark.skipif(shutil.which("espeak-ng") is None, reason="espeak-ng is not installed")
def test_say_plays_the_speech_on_the_speaker_delayed_by_the_sessions_latency(speaker, tmp_path):
    stats, saved = tmp_path / "s.json", tmp_path / "speech.wav"
    cmd = [sys.executable, "-m", "speechact.driver.cli", "say", "Hello, I am a robot. How are you today?"]
    cmd += ["--play-device", speaker.speaker, "--stats-json", str(stats), "--save-speech", str(saved)]
    cmd += ["--quiet", "--viewer", "0"]
    mon = MonitorRecorder(speaker.speaker_monitor, REC_BLOCK_MS)
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path, env=speaker.env)
    finally:
        recorded, t_first = mon.stop()
        rec_t0 = float(np.median(t_first))  # monotonic time of sample 0: the median over blocks
    assert p.returncode == 0, p.stderr[-2000:]
    assert "playing the audio on" in p.stderr
    s = json.loads(stats.read_text())
    play = s["sync"]["playback"]
    # a loaded host may starve the device's callback (it needs the interpreter) now and then
    assert play["late_blocks"] <= 5 and play["underruns"] <= 5, play
    speech = load_audio_16k(saved)
    assert play["played_s"] == pytest.approx(speech.shape[0] / SAMPLE_RATE_HZ, abs=0.05)
    voiced = speech[int(0.4 * SAMPLE_RATE_HZ) :]  # from just before the words (0.5 s lead-in)
    played_at, peak = _found_at(recorded, rec_t0, voiced)
    assert peak > 0.9, peak
    # audio time 0.4 s was heard at offset + 0.4 and leaves the loudspeaker L later, when the
    # frame of that audio time is due at the avatars and the robot
    expected = s["sync"]["clock_offset_s"] + 0.4 + s["playback_delay_ms"] / 1e3
    assert abs(played_at - expected) < TOLERANCE_S, (played_at - expected, play)
    assert s["late_frames"] == 0 or s["late_frames"] < 0.05 * s["frames"]
