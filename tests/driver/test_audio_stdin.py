"""StdinAudioSource over real pipes: irregular writes, arrival times, EOF, partial samples, bad bytes."""

from __future__ import annotations

import io
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import soundfile as sf

from speechact.driver.audio import ClippingWarning, StdinAudioSource, open_audio_source
from speechact.errors import InputError
from tests.conftest import TAKE1

# Writes the bytes of argv[1] to stdout in irregular pieces (sizes not multiples of 4), with a
# pause of argv[2] seconds after half of them, then closes.
WRITER = r"""
import sys, time
data = open(sys.argv[1], "rb").read()
pause = float(sys.argv[2])
out = sys.stdout.buffer
sizes = [1, 3, 7, 250, 4093, 2, 1000]
i = j = 0
half = len(data) // 2
paused = False
while i < len(data):
    k = sizes[j % len(sizes)]
    if not paused and i + k > half:
        k = half - i
    out.write(data[i:i + k]); out.flush()
    i += k; j += 1
    if not paused and i == half:
        time.sleep(pause); paused = True
"""


def _speech(n: int = 32000) -> np.ndarray:
    x, _ = sf.read(str(TAKE1.with_suffix(".wav")), dtype="float32")
    return x[:n]


def _write_raw(tmp_path, data: bytes):
    path = tmp_path / "pcm.f32"
    path.write_bytes(data)
    return path


def _writer(path, pause_s: float = 0.0) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(pause_s)], stdout=subprocess.PIPE)


def _finish(proc: subprocess.Popen) -> None:
    proc.stdout.close()
    assert proc.wait(timeout=10) == 0


def test_pipe_with_irregular_writes_gives_the_samples_and_arrival_times(tmp_path):
    x = _speech()
    proc = _writer(_write_raw(tmp_path, x.astype("<f4").tobytes()), pause_s=0.3)
    try:
        src = StdinAudioSource(20.0, stream=proc.stdout, idle_timeout_s=10.0)
        pairs = list(src.blocks())
    finally:
        _finish(proc)
    got = np.concatenate([b for b, _ in pairs])
    np.testing.assert_array_equal(got, x)
    assert all(b.shape == (320,) and b.dtype == np.float32 for b, _ in pairs)  # 32000 = 100 * 320
    times = np.array([t for _, t in pairs])
    assert np.all(np.diff(times) >= 0)
    # The writer paused 0.3 s after half of the bytes: blocks after it arrived >= 0.3 s later.
    assert times[-1] - times[0] >= 0.3 - 0.02
    st = src.stats()
    assert st["samples"] == 32000 and st["blocks"] == 100 and st["audio_s"] == pytest.approx(2.0)


def test_a_process_reading_its_own_stdin(tmp_path):
    x = _speech(16000 * 3 + 123)  # not a whole number of blocks: a shorter last block
    code = (
        "import numpy as np\n"
        "from speechact.driver.audio import open_audio_source\n"
        "src = open_audio_source('-', 7.0)\n"
        "blocks = [b for b, _ in src.blocks()]\n"
        "print(len(blocks), sum(b.shape[0] for b in blocks), blocks[-1].shape[0], "
        "repr(float(np.concatenate(blocks).astype(np.float64).sum())))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        input=x.astype("<f4").tobytes(),
        capture_output=True,
        timeout=60,
        check=True,
    )
    n_blocks, n_samples, last, total = out.stdout.decode().split()
    assert int(n_samples) == x.shape[0]
    assert int(n_blocks) == -(-x.shape[0] // 112) and int(last) == x.shape[0] % 112
    assert float(total) == float(x.astype(np.float64).sum())


def test_stream_that_stops_mid_sample(tmp_path):
    x = _speech(1000)
    data = x.astype("<f4").tobytes() + b"\x01\x02\x03"
    proc = _writer(_write_raw(tmp_path, data))
    got = []
    try:
        src = StdinAudioSource(20.0, stream=proc.stdout, idle_timeout_s=10.0)
        with pytest.raises(InputError) as e:
            for block, _ in src.blocks():
                got.append(block)
    finally:
        _finish(proc)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("stdin: stream ended mid-sample: 3 trailing byte(s) after 1000 samples")
    np.testing.assert_array_equal(np.concatenate(got), x)  # every whole sample came first


def test_empty_stream_is_an_error():
    r, w = os.pipe()
    os.close(w)
    with os.fdopen(r, "rb") as stream, pytest.raises(InputError, match="stdin: no audio: the stream ended"):
        list(StdinAudioSource(20.0, stream=stream).blocks())


def test_silent_pipe_times_out_instead_of_hanging():
    r, w = os.pipe()
    try:
        with os.fdopen(r, "rb") as stream:
            src = StdinAudioSource(20.0, stream=stream, idle_timeout_s=0.2)
            t0 = time.monotonic()
            with pytest.raises(InputError, match=r"stdin: no audio bytes for 0.2 s"):
                list(src.blocks())
            assert 0.15 <= time.monotonic() - t0 < 5.0
    finally:
        os.close(w)


def test_nan_bytes_name_the_time():
    x = _speech(16000)
    x[8000] = np.nan
    src = StdinAudioSource(20.0, stream=io.BytesIO(x.astype("<f4").tobytes()))
    with pytest.raises(InputError, match=r"stdin: NaN/inf sample at 0.500 s \(sample 8000\)"):
        list(src.blocks())


def test_in_memory_stream_and_clipping():
    x = _speech(8000).copy()
    x[100:110] = 1.0
    src = StdinAudioSource(20.0, stream=io.BytesIO(x.astype("<f4").tobytes()), name="tts")
    with pytest.warns(ClippingWarning, match="tts: the audio clips"):
        got = np.concatenate([b for b, _ in src.blocks()])
    np.testing.assert_array_equal(got, x)
    assert src.stats()["clip_runs"] == 1 and src.stats()["kind"] == "stdin"
    src.close()


def test_open_audio_source_dash_is_stdin():
    src = open_audio_source("-", 20.0)
    assert isinstance(src, StdinAudioSource)
    src.close()


# -- --stdin-format: 16-bit PCM, and a clear word when the bytes are not what the format says ----


def _int16_speech(n: int = 16000) -> np.ndarray:
    return np.round(np.clip(_speech(n), -1.0, 32767 / 32768) * 32768).astype("<i2")


def test_s16le_over_a_pipe_is_scaled_to_full_scale(tmp_path):
    q = _int16_speech(16000)
    proc = _writer(_write_raw(tmp_path, q.tobytes()))
    try:
        src = StdinAudioSource(20.0, stream=proc.stdout, idle_timeout_s=10.0, fmt="s16le")
        blocks = [b for b, _ in src.blocks()]
    finally:
        _finish(proc)
    assert all(b.dtype == np.float32 for b in blocks) and {len(b) for b in blocks[:-1]} == {320}
    np.testing.assert_array_equal(np.concatenate(blocks), q.astype(np.float32) / 32768)
    assert src.stats()["format"] == "s16le" and src.stats()["samples"] == 16000


def test_int16_read_as_float32_says_what_was_expected_and_how_to_fix_it():
    src = StdinAudioSource(20.0, stream=io.BytesIO(_int16_speech(16000).tobytes()))
    with pytest.raises(InputError) as e:
        list(src.blocks())
    msg = str(e.value)
    assert msg.startswith("stdin: ") and "\n" not in msg
    hint = ": expected raw 16 kHz mono float32 little-endian (f32le) PCM; for 16-bit PCM use "
    assert msg.endswith(hint + "--stdin-format s16le"), msg


def test_nan_and_far_beyond_full_scale_carry_the_hint():
    x = _speech(1600)
    x[800] = np.inf
    with pytest.raises(InputError, match=r"NaN/inf sample at 0.050 s \(sample 800\): expected raw 16 kHz"):
        list(StdinAudioSource(20.0, stream=io.BytesIO(x.astype("<f4").tobytes())).blocks())
    x[800] = 3.0e5
    with pytest.raises(InputError, match=r"sample 3e\+05 at 0.050 s \(sample 800\) is 1000 times full scale"):
        list(StdinAudioSource(20.0, stream=io.BytesIO(x.astype("<f4").tobytes())).blocks())
    x[800] = 8.0  # loud float audio (18 dB over full scale) is still audio
    got = [b for b, _ in StdinAudioSource(20.0, stream=io.BytesIO(x.astype("<f4").tobytes())).blocks()]
    np.testing.assert_array_equal(np.concatenate(got), x)


def test_s16le_odd_byte_and_bad_format_names():
    data = _int16_speech(100).tobytes() + b"\x01"
    with pytest.raises(
        InputError, match=r"1 trailing byte\(s\) after 100 samples \(s16le needs 2 bytes a sample\)"
    ):
        list(StdinAudioSource(20.0, stream=io.BytesIO(data), fmt="s16le").blocks())
    with pytest.raises(InputError, match=r"--stdin-format must be one of f32le, s16le, got 'u8'"):
        StdinAudioSource(20.0, fmt="u8")
    with pytest.raises(InputError, match=r"--stdin-format applies only to --audio -"):
        open_audio_source(str(TAKE1.with_suffix(".wav")), 20.0, stdin_format="s16le")
    assert open_audio_source("-", 20.0, stdin_format="s16le").format.name == "s16le"


def test_stream_cli_stdin_format_s16le_equals_the_same_samples_as_f32le(tmp_path):
    q = _int16_speech(16000)
    cli = [sys.executable, "-m", "speechact.driver.cli", "stream", "--audio", "-", "--fast", "--quiet"]
    runs = {}
    for name, fmt, data in (
        ("s16", ["--stdin-format", "s16le"], q.tobytes()),
        ("f32", [], (q.astype(np.float32) / 32768).astype("<f4").tobytes()),
        ("wrong", [], q.tobytes()),
    ):
        rec = tmp_path / f"{name}.npz"
        runs[name] = subprocess.run(
            [*cli, *fmt, "--record", str(rec)], input=data, capture_output=True, timeout=120
        )
    for name in ("s16", "f32"):
        assert runs[name].returncode == 0, runs[name].stderr.decode()[-2000:]
    with np.load(tmp_path / "s16.npz") as a, np.load(tmp_path / "f32.npz") as b:
        assert a["poses"].shape == (30, 165)
        np.testing.assert_array_equal(a["poses"], b["poses"])
    wrong = runs["wrong"]
    assert wrong.returncode == 2 and b"for 16-bit PCM use --stdin-format s16le" in wrong.stderr, wrong.stderr
