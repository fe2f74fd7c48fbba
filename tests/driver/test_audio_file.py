"""FileAudioSource on real speech: pacing, block sizes, resampling, down-mixing, bad files."""

from __future__ import annotations

import subprocess
import sys
import time
import warnings

import numpy as np
import pytest
import soundfile as sf
import soxr

from speechact.driver.audio import (
    ClippingWarning,
    FileAudioSource,
    block_samples,
    load_audio_16k,
    open_audio_source,
)
from speechact.errors import InputError
from tests.conftest import LIBRIVOX, TAKE1

WAV = TAKE1.with_suffix(".wav")


def _speech() -> np.ndarray:
    x, sr = sf.read(str(WAV), dtype="float32")
    assert sr == 16000
    return x


def _drain(src) -> tuple[np.ndarray, list[np.ndarray], list[float]]:
    try:
        pairs = list(src.blocks())
    finally:
        src.close()
    blocks = [b for b, _ in pairs]
    return np.concatenate(blocks), blocks, [t for _, t in pairs]


def _one_line_error(excinfo, *needles: str) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg
    for n in needles:
        assert n in msg, msg
    return msg


def test_fast_file_gives_the_file_samples_in_blocks():
    x = _speech()
    got, blocks, times = _drain(FileAudioSource(WAV, 20.0, realtime=False))
    np.testing.assert_array_equal(got, x)
    assert all(b.dtype == np.float32 and b.shape == (320,) for b in blocks)
    assert times == sorted(times)


def test_paced_and_fast_give_the_same_samples(tmp_path):
    part = tmp_path / "half_second.wav"
    sf.write(part, _speech()[:8000], 16000, subtype="FLOAT")
    fast, _, _ = _drain(FileAudioSource(part, 20.0, realtime=False))
    t0 = time.monotonic()
    paced, blocks, times = _drain(FileAudioSource(part, 20.0, realtime=True))
    np.testing.assert_array_equal(paced, fast)
    # Block i is handed out when its last sample would have arrived live: (i+1) * 20 ms.
    assert len(blocks) == 25
    assert times[-1] - t0 >= 0.5 - 0.005
    due = t0 + 0.02 * np.arange(1, 26)
    assert np.all(np.asarray(times) >= due - 0.005)


def test_paced_source_sleeps_on_the_injected_clock():
    now = [100.0]
    slept = []

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    src = FileAudioSource(LIBRIVOX, 100.0, realtime=True, clock=lambda: now[0], sleep=sleep)
    _, blocks, times = _drain(src)
    assert len(blocks) == 53  # 5.3 s in 100 ms blocks
    np.testing.assert_allclose(np.diff(times), 0.1, atol=1e-9)
    np.testing.assert_allclose(times[-1], 100.0 + 5.3, atol=1e-9)


@pytest.mark.parametrize("block_ms", [7.0, 20.0, 100.0, 1.0 / 16])
def test_block_size_never_changes_the_samples(block_ms):
    src = FileAudioSource(LIBRIVOX, block_ms, realtime=False)
    got, blocks, _ = _drain(src)
    ref, _ = sf.read(str(LIBRIVOX), dtype="float32")
    np.testing.assert_array_equal(got, ref)
    n = block_samples(block_ms)
    assert all(b.shape == (n,) for b in blocks[:-1]) and 0 < blocks[-1].shape[0] <= n


def test_44k1_stereo_is_downmixed_and_resampled(tmp_path):
    x = _speech()
    hi = soxr.resample(x, 16000, 44100).astype(np.float32)
    stereo = np.stack([hi, 0.5 * hi], axis=1)  # (n, 2): the mix is 0.75 * hi
    path = tmp_path / "speech_44k1_stereo.wav"
    sf.write(path, stereo, 44100, subtype="FLOAT")
    outs = {}
    for block_ms in (7.0, 20.0, 100.0):
        src = FileAudioSource(path, block_ms, realtime=False)
        outs[block_ms], _, _ = _drain(src)
        st = src.stats()
        assert st["input_rate_hz"] == 44100 and st["channels"] == 2 and st["resampled"]
        assert st["samples"] == outs[block_ms].shape[0]
    # Read in fixed pieces: the 16 kHz samples do not depend on the block size.
    np.testing.assert_array_equal(outs[7.0], outs[20.0])
    np.testing.assert_array_equal(outs[7.0], outs[100.0])
    got = outs[20.0]
    assert abs(got.shape[0] - x.shape[0]) <= 2
    # Equals a one-shot soxr resampling of the down-mix ...
    mix = stereo.mean(axis=1, dtype=np.float32)
    ref = soxr.resample(mix, 44100, 16000)
    n = min(ref.shape[0], got.shape[0])
    np.testing.assert_allclose(got[:n], ref[:n], atol=1e-6)
    # ... and the round trip 16 -> 44.1 -> 16 kHz gives back 0.75 x with a > 40 dB SNR.
    n = min(x.shape[0], got.shape[0])
    err = got[:n] - 0.75 * x[:n]
    snr_db = 10 * np.log10(np.sum((0.75 * x[:n]) ** 2) / np.sum(err**2))
    assert snr_db > 40.0
    np.testing.assert_array_equal(load_audio_16k(path), got)


def test_int16_file_reads_as_float(tmp_path):
    path = tmp_path / "speech_pcm16.wav"
    x = _speech()[:16000]
    sf.write(path, x, 16000, subtype="PCM_16")
    got, _, _ = _drain(FileAudioSource(path, 20.0, realtime=False))
    np.testing.assert_allclose(got, x, atol=1.0 / 32768)


def test_missing_undecodable_and_empty_files(tmp_path):
    with pytest.raises(InputError) as e:
        FileAudioSource(tmp_path / "nope.wav")
    _one_line_error(e, "nope.wav", "not found")
    garbage = tmp_path / "garbage.wav"
    garbage.write_bytes(b"RIFF\x00\x00\x00\x00WAVEjunk" + bytes(range(256)) * 4)
    with pytest.raises(InputError) as e:
        FileAudioSource(garbage)
    _one_line_error(e, "garbage.wav", "does not decode")
    zero_bytes = tmp_path / "zero_bytes.wav"
    zero_bytes.write_bytes(b"")
    with pytest.raises(InputError) as e:
        FileAudioSource(zero_bytes)
    _one_line_error(e, "zero_bytes.wav", "does not decode")
    empty = tmp_path / "no_samples.wav"
    sf.write(empty, np.zeros(0, np.float32), 16000)
    with pytest.raises(InputError) as e:
        FileAudioSource(empty)
    _one_line_error(e, "no_samples.wav", "empty")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_or_inf_sample_names_file_and_time(tmp_path, bad):
    x = _speech()[:32000].copy()
    x[24000] = bad  # 1.5 s
    path = tmp_path / "bad_sample.wav"
    sf.write(path, x, 16000, subtype="FLOAT")
    src = FileAudioSource(path, 20.0, realtime=False)
    got = []
    with pytest.raises(InputError) as e:
        for block, _ in src.blocks():
            got.append(block)
    src.close()
    _one_line_error(e, "bad_sample.wav", "NaN/inf", "1.500 s", "sample 24000")
    assert sum(b.shape[0] for b in got) < 24000  # nothing after the bad sample was handed out


@pytest.mark.parametrize("rate", [1000, 768000])
def test_a_rate_the_resampler_cannot_take(tmp_path, rate):
    path = tmp_path / f"rate_{rate}.wav"
    sf.write(path, np.zeros(4000, np.float32), rate, subtype="FLOAT")
    with pytest.raises(InputError) as e:
        FileAudioSource(path)
    _one_line_error(e, path.name, f"{rate} Hz", "cannot be resampled", "4000-384000")


def test_clipping_is_a_counted_warning_not_an_error(tmp_path):
    x = _speech()[:16000].copy()
    x[1000:1010] = 1.0  # a run of 10 at +full scale
    x[5000:5003] = -1.0  # a run of exactly 3
    x[8000] = 1.0  # one sample: not a run
    x[9000:9002] = -1.0  # two: not a run
    path = tmp_path / "clipped.wav"
    sf.write(path, x, 16000, subtype="PCM_16")  # +1.0 is stored as 32767/32768
    src = FileAudioSource(path, 1.0, realtime=False)
    with pytest.warns(ClippingWarning, match="clipped.wav: the audio clips") as rec:
        got, _, _ = _drain(src)
    assert len([w for w in rec if issubclass(w.category, ClippingWarning)]) == 1
    st = src.stats()
    assert st["clip_runs"] == 2
    assert st["clipped_samples"] == 10 + 3 + 1 + 2
    assert got.shape == (16000,)


def test_clipping_run_across_channels_and_reads(tmp_path):
    n = 3 * 8192
    x = np.zeros((n, 2), np.float32)
    x[8190:8194, 1] = 1.0  # a run of 4 in channel 1 across the 8192-frame read boundary
    x[100, 0] = x[101, 1] = x[102, 0] = 1.0  # alternating channels: no run in any channel
    path = tmp_path / "stereo_clip.wav"
    sf.write(path, x, 16000, subtype="FLOAT")
    src = FileAudioSource(path, 20.0, realtime=False)
    with pytest.warns(ClippingWarning):
        _drain(src)
    assert src.stats()["clip_runs"] == 1


def test_clean_speech_does_not_warn():
    src = FileAudioSource(WAV, 20.0, realtime=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ClippingWarning)
        _drain(src)
    assert src.stats()["clip_runs"] == 0


@pytest.mark.parametrize("block_ms", [0.0, -20.0, float("nan"), 20000.0, "abc"])
def test_bad_block_size(block_ms):
    with pytest.raises(InputError, match="--block-ms"):
        FileAudioSource(WAV, block_ms)


def test_open_audio_source_picks_the_file_source():
    src = open_audio_source(str(WAV), 20.0, realtime=False)
    assert isinstance(src, FileAudioSource) and not src.realtime
    src.close()
    src.close()  # idempotent


def test_audio_sources_need_neither_torch_nor_librosa():
    code = (
        "import sys\n"
        "from speechact.driver.audio import load_audio_16k\n"
        f"load_audio_16k({str(LIBRIVOX)!r})\n"
        "bad = [m for m in ('torch', 'librosa', 'sounddevice') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
