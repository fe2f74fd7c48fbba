"""``speechact stream --audio ...`` through the engine source: the recording equals ``generate``
for any block size, stdin, stats JSON, torch-free, and one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import soundfile as sf

from speechact.driver.audio import load_audio_16k
from speechact.driver.cli import main
from speechact.driver.engine_source import EngineSource
from speechact.model.runtime import MotionEngine, OnnxRunner, generate_offline
from tests.conftest import TAKE1
from tests.fakes.no_torch import CLI_WITHOUT_TORCH
from tests.fakes.tiny_model import tiny_model

WAV = TAKE1.with_suffix(".wav")
KEYS = ("poses", "trans", "expressions")


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    return tiny_model(tmp_path_factory)


@pytest.fixture(scope="module")
def generated(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "gen.npz"
    assert main(["generate", str(WAV), "-o", str(out), "--model", str(tiny.model_dir), "--quiet"]) == 0
    with np.load(out) as z:
        return {k: z[k] for k in KEYS}


def _load(path):
    with np.load(path) as z:
        return {k: z[k] for k in KEYS}


@pytest.mark.parametrize("block_ms", [7, 20, 100])
def test_fast_stream_recording_equals_generate(tiny, generated, tmp_path, block_ms):
    rec, stats = tmp_path / "rec.npz", tmp_path / "stats.json"
    argv = [
        "stream",
        "--audio",
        str(WAV),
        "--fast",
        "--block-ms",
        str(block_ms),
        "--model",
        str(tiny.model_dir),
    ]
    rc = main([*argv, "--record", str(rec), "--stats-json", str(stats), "--quiet"])
    assert rc == 0
    got = _load(rec)
    assert got["poses"].shape == generated["poses"].shape == (300, 165)
    for k in KEYS:
        assert np.abs(got[k] - generated[k]).max() < 1e-4, k
    s = json.loads(stats.read_text())
    assert s["audio_s"] == pytest.approx(10.0) and s["frames"] == 300 and s["reason"] == "end of stream"
    assert 0 < s["rtf"] < 1
    assert set(s["step_ms"]) == {"p50", "p99", "max"} and 0 < s["step_ms"]["p50"] <= s["step_ms"]["max"]
    assert set(s["latency_ms"]) >= {"p50", "p99"} and 0 <= s["latency_ms"]["p50"] <= s["latency_ms"]["p99"]
    assert isinstance(s["deadline_misses"], int)
    assert s["source"]["engine"]["windows"] == 75 and s["source"]["audio"]["kind"] == "file"


def test_duration_stops_the_engine_stream(tiny, tmp_path):
    rec = tmp_path / "rec.npz"
    argv = ["stream", "--audio", str(WAV), "--fast", "--duration", "2", "--model", str(tiny.model_dir)]
    assert main([*argv, "--record", str(rec), "--quiet"]) == 0
    assert _load(rec)["poses"].shape == (60, 165)


def test_engine_source_latency_and_deadline_misses_follow_the_block_arrival(tiny):
    """A fake audio source and clock: the engine hands frames on 10 ms after their block arrived
    for the first half second, 500 ms (more than a window period) after that."""
    x = load_audio_16k(WAV)[:16000]
    state = {"arrival": 0.0, "delay": 0.01}

    class Blocks:
        closed = False

        def blocks(self):
            for i in range(0, x.shape[0], 1600):
                state["arrival"] = 100.0 + (i + 1600) / 16000
                state["delay"] = 0.01 if i < 8000 else 0.5
                yield x[i : i + 1600], state["arrival"]

        def close(self):
            self.closed = True

        def stats(self):
            return {"kind": "fake"}

    audio = Blocks()
    src = EngineSource(
        audio, MotionEngine(OnnxRunner(tiny.model_dir)), clock=lambda: state["arrival"] + state["delay"]
    )
    late_windows, frames = 0, []
    for batch in src.frames():
        frames += batch
        late_windows += sum(1 for f in batch if f.index % 4 == 0) if state["delay"] > 0.2 else 0
    src.close()
    s = src.summary()
    assert audio.closed and len(frames) == s["frames"] == 30 and s["audio_s"] == pytest.approx(1.0)
    assert late_windows > 0 and s["deadline_misses"] == late_windows
    assert s["latency_ms"]["p50"] in (pytest.approx(10.0), pytest.approx(500.0))
    assert s["latency_ms"]["max"] == pytest.approx(500.0)
    assert src.stats()["kind"] == "engine" and "latency" in src.stats()["status"]


def _cli(args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "speechact.driver.cli", *args], capture_output=True, timeout=120, **kw
    )


def test_stdin_raw_float32_equals_generate_and_a_cut_sample_is_a_one_line_error(tiny, generated, tmp_path):
    raw = load_audio_16k(WAV).astype("<f4").tobytes()
    rec = tmp_path / "rec.npz"
    base = ["stream", "--audio", "-", "--fast", "--model", str(tiny.model_dir), "--quiet"]
    r = _cli([*base, "--record", str(rec)], input=raw)
    assert r.returncode == 0, r.stderr.decode()[-2000:]
    got = _load(rec)
    for k in KEYS:
        assert np.abs(got[k] - generated[k]).max() < 1e-4
    # stdin that stops mid-frame (whole samples): the last window is completed with silence and
    # the recording has floor(samples * 30 / 16000) frames, the same as generate would give
    short = tmp_path / "short.npz"
    r = _cli([*base, "--record", str(short)], input=raw[: 4 * 20_100])
    assert r.returncode == 0, r.stderr.decode()[-2000:]
    got = _load(short)
    assert got["poses"].shape == (20_100 * 30 // 16000, 165)
    ref = generate_offline(tiny.model_dir, load_audio_16k(WAV)[:20_100])
    assert np.abs(got["poses"] - ref["poses"]).max() < 1e-4
    cut = tmp_path / "cut.npz"
    r = _cli([*base, "--record", str(cut)], input=raw[: 4 * 50_000 + 3])
    err = r.stderr.decode().strip().splitlines()
    assert r.returncode == 2 and len(err) == 2 and "mid-sample" in err[1], err
    # The recorder writes atomically and never puts a failed stream's frames in the target:
    # what was streamed before the error is a valid recording in cut.partial.npz, said on stderr.
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    assert not cut.exists() and "cut.partial.npz" in err[0]
    kept = _load(tmp_path / "cut.partial.npz")
    n = kept["poses"].shape[0]
    assert 0 < n <= 50_000 * 30 // 16000
    assert np.abs(kept["poses"] - generated["poses"][:n]).max() < 1e-4


def test_stream_and_generate_run_where_torch_cannot_be_imported(tiny, generated, tmp_path):
    rec, gen = tmp_path / "rec.npz", tmp_path / "gen.npz"
    model = ["--model", str(tiny.model_dir), "--quiet"]
    for args in (
        ["stream", "--audio", str(WAV), "--fast", "--record", str(rec), *model],
        ["generate", str(WAV), "-o", str(gen), *model],
    ):
        r = subprocess.run(
            [sys.executable, "-c", CLI_WITHOUT_TORCH, *args], capture_output=True, text=True, timeout=120
        )
        assert r.returncode == 0, r.stderr[-2000:]
    for path in (rec, gen):
        got = _load(path)
        assert max(np.abs(got[k] - generated[k]).max() for k in KEYS) < 1e-4


def test_bad_input_one_line_errors(tiny, tmp_path, capsys):
    rec = tmp_path / "rec.npz"

    def stream(*args):
        rc = main(["stream", *args, "--fast", "--record", str(rec), "--quiet"])
        # (a stream that failed after its first frames also says where it kept them)
        lines = capsys.readouterr().err.strip().splitlines()
        err = "\n".join(ln for ln in lines if not ln.startswith("recording incomplete"))
        assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("speechact stream: error: "), err
        return err

    assert "model directory not found" in stream("--audio", str(WAV), "--model", str(tmp_path / "none"))
    garbage = tmp_path / "garbage.wav"
    garbage.write_bytes(b"not audio" * 100)
    assert "does not decode" in stream("--audio", str(garbage), "--model", str(tiny.model_dir))
    empty = tmp_path / "empty.wav"
    sf.write(empty, np.zeros(0, np.float32), 16000)
    assert "empty" in stream("--audio", str(empty), "--model", str(tiny.model_dir))
    assert "'nobody'" in stream("--audio", str(WAV), "--model", str(tiny.model_dir), "--speaker", "nobody")
    assert not rec.exists()  # these fail before any sink opens
    nan = tmp_path / "nan.wav"
    x = load_audio_16k(WAV)[:32000].copy()
    x[20000] = np.inf
    sf.write(nan, x, 16000, subtype="FLOAT")
    assert "NaN/inf" in stream("--audio", str(nan), "--model", str(tiny.model_dir))
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
