"""Playback against the virtual speaker of a private PulseAudio (tests/fakes/pulse.py).

Real speech is pushed in 20 ms blocks paced in real time, with arrival times on the monotonic
clock; the virtual speaker's monitor is recorded through PortAudio (its blocks timed from the
ADC time PortAudio gives, as ``MicAudioSource`` does), and cross-correlation finds where each
200 ms piece of the speech landed on the monotonic clock. It must land at arrival + delay_s.

Tolerance, derived: the playback fills 10 ms output buffers (OUTPUT_BLOCK_S) at positions
taken from PortAudio's DAC time, so one buffer of error is possible; the recorder's timeline
comes from its 10 ms blocks' ADC times (the median of the 11 around each sample), so another
block; and 5 ms for the null sink's rendering granularity and PulseAudio's latency reports.
25 ms in all, below the device's output latency (about 100 ms at Playback's default setting),
so a playback that ignored the output latency fails. On a busy machine the device may run dry
(an underrun the playback counts): then most pieces, not all, must be on time.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from speechact.driver.audio import load_audio_16k
from speechact.driver.playback import OUTPUT_BLOCK_S, Playback
from speechact.errors import InputError
from speechact.model.features import SAMPLE_RATE_HZ
from tests.conftest import DATA
from tests.fakes.pulse import MonitorRecorder, pulse_audio_module  # noqa: F401

SPEECH = DATA / "2_scott_0_3_3_s10-20.wav"
REC_BLOCK_MS = 10.0
TOLERANCE_S = OUTPUT_BLOCK_S + REC_BLOCK_MS / 1000 + 0.005
PUSH_BLOCK = 320  # 20 ms
SEGMENT_S = 0.2  # the speech is located piece by piece, so one glitch costs one piece
SEARCH_S = 0.15  # around each piece's due time: more than any error that could pass


@pytest.fixture
def speaker(pulse_audio_module):  # noqa: F811
    pulse_audio_module.activate()
    yield pulse_audio_module
    pulse_audio_module.deactivate()


def _play(speech: np.ndarray, pb: Playback) -> float:
    """Push ``speech`` in 20 ms blocks paced in real time; the arrival time of sample 0."""
    t0 = time.monotonic() + 0.05
    for i in range(speech.shape[0] // PUSH_BLOCK):
        due = t0 + (i + 1) * PUSH_BLOCK / SAMPLE_RATE_HZ  # the arrival of the block's last sample
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        pb.push(speech[i * PUSH_BLOCK : (i + 1) * PUSH_BLOCK], due)
    return t0 + 1 / SAMPLE_RATE_HZ  # block 0's last sample arrives at t0 + 320/16000


def _segment_errors(recorded, t_first, speech, due0) -> list[tuple[float, float]]:
    """(error s, normalised correlation peak) of each voiced SEGMENT_S piece of ``speech``: when
    it was found in the recording (searched within SEARCH_S of its due time; the time of a
    recorded sample from its own and neighbouring blocks' ADC times) minus when it was due
    (due0: when sample 0 should have been played)."""
    from scipy.signal import correlate

    rec_block = recorded.shape[0] // t_first.shape[0]

    def time_of(index: int) -> float:
        b = min(index // rec_block, t_first.shape[0] - 1)
        return float(np.median(t_first[max(0, b - 5) : b + 6])) + index / SAMPLE_RATE_HZ

    seg_n, search = round(SEGMENT_S * SAMPLE_RATE_HZ), round(SEARCH_S * SAMPLE_RATE_HZ)
    pieces = [(i, speech[i : i + seg_n]) for i in range(0, speech.shape[0] - seg_n + 1, seg_n)]
    rms = np.array([np.sqrt(np.mean(p**2)) for _, p in pieces])
    t0 = float(np.median(t_first))
    out = []
    for (i, piece), r in zip(pieces, rms):
        if r < 0.3 * np.median(rms):
            continue  # a pause: nothing to find
        expect = round((due0 - t0) * SAMPLE_RATE_HZ) + i  # about its due position in the recording
        lo = max(0, expect - search)
        window = recorded[lo : expect + seg_n + search]
        if window.shape[0] < seg_n:
            out.append((float("inf"), 0.0))
            continue
        c = correlate(window, piece, mode="valid", method="fft")
        k = int(np.argmax(np.abs(c)))
        seg = window[k : k + seg_n]
        peak = float(np.abs(c[k]) / np.sqrt(np.sum(piece**2) * np.sum(seg**2) + 1e-20))
        out.append((time_of(lo + k) - (due0 + i / SAMPLE_RATE_HZ), peak))
    return out


@pytest.mark.parametrize("rate_hz", [None, 48000], ids=["16k", "48k-resampled"])
def test_speech_leaves_the_speaker_at_arrival_plus_delay(speaker, rate_hz):
    speech = load_audio_16k(SPEECH)[: 2 * SAMPLE_RATE_HZ]  # 2 s of real speech
    delay_s = 0.3
    # a generous input buffer: a busy machine must not make the recorder drop audio
    rec = MonitorRecorder(speaker.speaker_monitor, REC_BLOCK_MS, latency=0.2)
    pb = Playback(speaker.speaker, delay_s=delay_s, rate_hz=rate_hz)
    try:
        pb.open()
        time.sleep(0.2)  # both streams running
        sample0_arrival = _play(speech, pb)
    finally:
        pb.close()
        time.sleep(0.1)
        recorded, t_first = rec.stop()
        assert rec.src.stats()["dropped_blocks"] == 0
        assert rec.src.stats()["adc_timestamps"]
    st = pb.stats()
    segs = _segment_errors(recorded, t_first, speech, sample0_arrival + delay_s)
    good = [e for e, peak in segs if peak > 0.9 and abs(e) < TOLERANCE_S]
    errors_ms = [round(e * 1e3, 1) for e, _ in segs]
    peaks = [round(p, 2) for _, p in segs]
    print(f"segment errors {errors_ms} ms (tolerance {TOLERANCE_S * 1e3:.0f}), peaks {peaks}, {st}")
    assert len(segs) >= 6  # voiced pieces of the 2 s
    # Every piece on time, unless the playback counted a glitch (a busy machine starving the
    # device: an underrun, a late block, a re-placement); then still most of them.
    glitches = st["underruns"] + st["late_blocks"] + st["resyncs"]
    assert len(good) >= (len(segs) if glitches == 0 else 0.6 * len(segs)), (segs, st)
    assert abs(np.median([e for e, _ in segs])) < TOLERANCE_S, (segs, st)
    assert st["device"] == speaker.speaker and st["dac_timestamps"]
    assert st["resampled"] == (rate_hz is not None)
    assert st["late_s"] < 0.2  # blocks come 300 ms ahead of their time: late only if starved
    assert st["played_s"] + st["late_s"] == pytest.approx(2.0, abs=0.03)
    lat = st["output_latency_ms"]
    assert lat["p50"] is not None and 0 < lat["p50"] < delay_s * 1e3


def test_blocks_pushed_after_their_time_are_dropped_and_counted(speaker):
    speech = load_audio_16k(SPEECH)[: SAMPLE_RATE_HZ // 2]
    # No delay at all: every block arrives when it should already be leaving the DAC, and the
    # device buffers tens of ms: all of it is late.
    with Playback(speaker.speaker, delay_s=0.0) as pb:
        time.sleep(0.1)
        _play(speech, pb)
    st = pb.stats()
    assert st["late_blocks"] > 0
    assert st["late_s"] + st["played_s"] == pytest.approx(0.5, abs=0.03)
    assert st["late_s"] > 0.3


def test_output_device_selection_errors(speaker):
    with pytest.raises(InputError, match=r"^playback 'no such speaker': no output device matches"):
        Playback("no such speaker").open()
    with pytest.raises(InputError, match=r"^playback 'speechact_': 'speechact_' matches \d+ output devices"):
        Playback("speechact_").open()
    with pytest.raises(InputError, match=r"^playback 999: no output device with index 999"):
        Playback(999).open()
    with pytest.raises(InputError, match="playback delay must be between 0 and 10 s"):
        Playback(None, delay_s=-1)


def test_push_before_open_is_an_error():
    with pytest.raises(RuntimeError, match="before open"):
        Playback(None).push(np.zeros(320, np.float32), time.monotonic())
