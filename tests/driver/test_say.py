"""``speechact say`` (issue #12 item 3): espeak-ng -> the bundled model -> the robot on the mock
bus, paced, in sync; lines from stdin one after another; clear errors for missing voices."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from speechact.driver import tts
from speechact.driver.cli import build_parser
from speechact.errors import InputError
from tests.fakes.no_torch import CLI_WITHOUT_TORCH

ROBOT = Path(__file__).resolve().parents[2] / "config" / "robots" / "dxl_upper_body.yaml"
MOUTH_ID = 4  # dxl_upper_body.yaml's mouth servo

needs_espeak = pytest.mark.skipif(
    not os.environ.get("CI") and tts.shutil.which("espeak-ng") is None,
    reason="espeak-ng is not installed (scripts/test.sh installs it; CI requires it)",
)


@needs_espeak
def test_espeak_speech_is_16k_float_audio_with_sound_in_it():
    x = tts.EspeakTts().synthesize("Hello, I am a robot.")
    assert x.dtype == np.float32 and x.ndim == 1
    assert 0.8 < x.shape[0] / 16000 < 4.0  # about 1.5 s at 175 words per minute
    assert np.isfinite(x).all() and 0.05 < np.abs(x).max() <= 1.0


@needs_espeak
def test_say_on_the_mock_bus_moves_the_mouth_during_the_words_not_in_the_silence(tmp_path):
    """The real pipeline (build + stream_engine, as ``speechact say`` runs it), with a probe that
    logs every goal position the mock chain receives."""
    from speechact.driver.commands import say
    from speechact.driver.commands.stream import stream_engine

    stats_path = tmp_path / "s.json"
    argv = ["say", "Hello, I am a robot.", "--robot", str(ROBOT), "--bus", "mock", "--quiet"]
    args = build_parser().parse_args([*argv, "--stats-json", str(stats_path), "--no-play"])
    source, sinks, avatars = say.build(args)
    robot = sinks[0]

    class GoalProbe:  # opens after the robot sink: the mock chain exists, frames have not come
        name = "probe"

        def open(self):
            for chain in robot.mocks.values():
                chain.goal_log = []

        def write(self, frame):
            pass

        def close(self):
            pass

        def stats(self):
            return {}

    sinks.insert(1, GoalProbe())
    assert stream_engine(args, source, sinks, avatars, block_ms=args.block_ms, play_auto=False) == 0
    s = json.loads(stats_path.read_text())
    assert s["reason"] == "end of stream" and s["limit_violations"] == 0
    assert s["playback_delay_ms"] > 130 and s["latency_ms"]["p50"] is not None
    (line,) = s["source"]["audio"]["spoken"]
    offset, delay = s["sync"]["clock_offset_s"], s["playback_delay_ms"] / 1e3
    log = [
        (t - offset, ticks)
        for chain in robot.mocks.values()
        for t, sid, ticks in chain.goal_log
        if sid == MOUTH_ID
    ]
    t = np.array([a for a, _ in log])
    ticks = np.array([b for _, b in log], np.float64)
    # Commands for audio time a reach the bus between a + the window (on arrival) and a + L (at
    # their due time, + the control tick): speech and the silence after it, by audio time.
    speech = (t >= line["start_s"] + 0.15) & (t <= line["end_s"] + delay + 0.1)
    quiet = (t >= line["end_s"] + delay + 0.4) & (t <= s["audio_s"] + 0.1)
    assert speech.sum() > 50 and quiet.sum() > 10, (speech.sum(), quiet.sum())
    speech_range = np.ptp(ticks[speech])
    quiet_range = np.ptp(ticks[quiet])
    assert speech_range >= 20 and speech_range > 4 * quiet_range, (speech_range, quiet_range)


@needs_espeak
def test_say_cli_without_torch_writes_stats_with_the_delay_and_latency_percentiles(tmp_path):
    """The issue's command line, as a user on a fresh machine runs it (torch unimportable)."""
    stats = tmp_path / "s.json"
    cmd = [sys.executable, "-c", CLI_WITHOUT_TORCH, "say", "Hello, I am a robot.", "--robot", str(ROBOT)]
    cmd += ["--bus", "mock", "--stats-json", str(stats), "--quiet", "--record", str(tmp_path / "r.npz")]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "playback delay" in p.stderr and "espeak-ng" in p.stderr
    s = json.loads(stats.read_text())
    assert s["playback_delay_ms"] > 130 and {"p50", "p99"} <= set(s["latency_ms"])
    assert s["bus_writes"] > 100 and s["limit_violations"] == 0
    assert s["frames"] == pytest.approx(30 * s["audio_s"], abs=2)
    with np.load(tmp_path / "r.npz") as z:
        assert z["poses"].shape[0] == s["frames"]


@needs_espeak
def test_say_speaks_stdin_lines_one_after_another_in_one_stream(tmp_path):
    """Two lines with a pause between them: both spoken in order, the second after the pause,
    silence (no restart) in between: one stream, one frame per 1/30 s of it."""
    stats, rec = tmp_path / "s.json", tmp_path / "r.npz"
    cmd = [sys.executable, "-m", "speechact.driver.cli", "say", "--stats-json", str(stats), "--quiet"]
    cmd += ["--record", str(rec), "--no-play"]
    log = tmp_path / "stderr.txt"
    with open(log, "w") as err_file:
        p = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err_file, text=True, cwd=tmp_path
        )
        try:
            p.stdin.write("Hello there.\n\n")
            p.stdin.flush()
            deadline = time.monotonic() + 60
            while "sync:" not in log.read_text() and p.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)  # the model is loaded, the stream starts now
            time.sleep(2.5)  # 0.5 s lead + the first line (~1 s) + a pause
            p.stdin.write("How are you?\n")
            p.stdin.close()
            p.wait(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait(10)
    err = log.read_text()
    assert p.returncode == 0, err[-2000:]
    s = json.loads(stats.read_text())
    a = s["source"]["audio"]
    assert [x["text"] for x in a["spoken"]] == ["Hello there.", "How are you?"]
    first, second = a["spoken"]
    assert second["start_s"] - first["end_s"] > 0.3  # the pause went on as silence
    assert a["audio_s"] >= second["end_s"] + tts.TAIL_SILENCE_S - 0.03
    assert s["reason"] == "end of stream"
    assert s["frames"] == pytest.approx(30 * a["audio_s"], abs=2)


def _say(args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "speechact.driver.cli", "say", *args],
        capture_output=True,
        text=True,
        timeout=60,
        **kw,
    )


def test_missing_voice_files_and_package_are_one_line_errors(tmp_path, monkeypatch):
    p = _say(["Hi.", "--voice", str(tmp_path / "nope.onnx")], cwd=tmp_path)
    assert p.returncode == 2 and "voice model not found" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    onnx = tmp_path / "v.onnx"
    onnx.write_bytes(b"x")
    p = _say(["Hi.", "--voice", str(onnx)], cwd=tmp_path)
    assert p.returncode == 2 and "v.onnx.json is missing" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    (tmp_path / "v.onnx.json").write_text("{}")
    monkeypatch.setattr(tts, "_piper_command", lambda: None)  # as if piper-tts were not installed
    with pytest.raises(InputError, match="pip install piper-tts"):
        tts.PiperTts(onnx)
    with pytest.raises(InputError, match="expected a Piper voice model"):
        tts.PiperTts(tmp_path / "v.txt")


def test_missing_espeak_says_what_to_install():
    with pytest.raises(InputError, match="apt install espeak-ng"):
        tts.EspeakTts(executable="espeak-ng-not-installed-here")


@needs_espeak
def test_bad_espeak_voice_and_empty_text_are_one_line_errors(tmp_path):
    p = _say(["Hi.", "--espeak-voice", "xx-nonexistent", "--fast", "--no-play"], cwd=tmp_path)
    assert p.returncode == 2 and "espeak-ng -v xx-nonexistent" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    p = _say(["  "], cwd=tmp_path)
    assert p.returncode == 2 and "text is empty" in p.stderr
    p = _say(["Hi.", "--fast", "--play"], cwd=tmp_path)
    assert p.returncode == 2 and "--play needs real-time pacing" in p.stderr


class _FakeTts:
    """A voice for the source's own logic: one second of a tone per line."""

    name = "tone"

    def synthesize(self, text):
        return (0.1 * np.sin(np.arange(16000) * 0.2)).astype(np.float32)


def test_speech_source_paces_lines_with_silence_between_and_a_lead_and_tail():
    """A fake clock whose sleep also waits 1 ms of real time per block (so the reader thread
    keeps up); the second line comes 0.3 s of real time after the first."""
    now = [0.0]

    def sleep(s):
        now[0] += s
        time.sleep(0.001)

    def lines():
        yield "one"
        yield ""
        time.sleep(0.3)  # ~0.08 s of real time for "one" (1 s): then seconds of silence
        yield "two"

    src = tts.SpeechSource(_FakeTts(), lines=lines(), block_ms=20, clock=lambda: now[0], sleep=sleep)
    blocks = list(src.blocks())
    x = np.concatenate([b for b, _ in blocks])
    arrivals = np.array([a for _, a in blocks])
    ends = np.cumsum([b.shape[0] for b, _ in blocks]) / 16000
    assert np.allclose(arrivals, ends)  # paced: each block leaves when its last sample is heard
    assert src.lines_spoken == 2 and [ln["text"] for ln in src.lines] == ["one", "two"]
    one, two = src.lines
    assert one["start_s"] >= tts.LEAD_SILENCE_S and two["start_s"] - one["end_s"] > 0.3
    i0, i1, i2 = (int(round(v * 16000)) for v in (one["start_s"], one["end_s"], two["start_s"]))
    assert np.all(x[:i0] == 0) and np.abs(x[i0:i1]).max() > 0.05 and np.all(x[i1:i2] == 0)
    tail = int(tts.TAIL_SILENCE_S * 16000)
    assert x.shape[0] == int(round(two["end_s"] * 16000)) + tail and np.all(x[-tail:] == 0)
    src.close()


def _tone_voice(d: Path) -> Path:
    """A Piper voice made here (no download): the real Piper program runs it like any voice.
    Text phonemes (one per character); the 'network' turns each phoneme id into 256 samples of a
    tone whose pitch follows the id, at 22.05 kHz."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    ramp = helper.make_tensor("ramp", TensorProto.FLOAT, [256], (np.arange(256) * 0.004).tolist())
    nodes = [
        helper.make_node("Cast", ["input"], ["ids"], to=TensorProto.FLOAT),
        helper.make_node("Unsqueeze", ["ids", "axis2"], ["ids3"]),  # (1, N, 1)
        helper.make_node("Add", ["ids3", "ten"], ["f"]),
        helper.make_node("Mul", ["f", "ramp"], ["phase"]),  # (1, N, 256)
        helper.make_node("Sin", ["phase"], ["wave"]),
        helper.make_node("Mul", ["wave", "gain"], ["scaled"]),
        helper.make_node("Reshape", ["scaled", "shape"], ["output"]),  # (1, 1, N * 256)
    ]
    inits = [
        ramp,
        helper.make_tensor("axis2", TensorProto.INT64, [1], [2]),
        helper.make_tensor("ten", TensorProto.FLOAT, [], [10.0]),
        helper.make_tensor("gain", TensorProto.FLOAT, [], [0.3]),
        helper.make_tensor("shape", TensorProto.INT64, [3], [1, 1, -1]),
    ]
    graph = helper.make_graph(
        nodes,
        "tone_voice",
        [
            helper.make_tensor_value_info("input", TensorProto.INT64, [1, "n"]),
            helper.make_tensor_value_info("input_lengths", TensorProto.INT64, [1]),
            helper.make_tensor_value_info("scales", TensorProto.FLOAT, [3]),
        ],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 1, "t"])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    path = d / "tone.onnx"
    onnx.save(model, str(path))
    chars = "_^$ !'(),-.:;?abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"
    config = {
        "audio": {"sample_rate": 22050},
        "espeak": {"voice": "en-us"},
        "phoneme_type": "text",
        "num_symbols": len(chars),
        "num_speakers": 1,
        "phoneme_id_map": {c: [i] for i, c in enumerate(chars)},
        "inference": {"noise_scale": 0.667, "length_scale": 1.0, "noise_w": 0.8},
    }
    (d / "tone.onnx.json").write_text(json.dumps(config))
    return path


@pytest.mark.skipif(
    not os.environ.get("CI") and tts._piper_command() is None,
    reason="piper-tts is not installed (the dev extra installs it; CI requires it)",
)
def test_a_piper_voice_runs_through_the_piper_program_and_drives_the_stream(tmp_path):
    voice = _tone_voice(tmp_path)
    x = tts.PiperTts(voice).synthesize("Hello robot.")
    # 12 characters + Piper's BOS/EOS/pads, 256 samples each at 22.05 kHz, resampled to 16 kHz
    assert x.dtype == np.float32 and 12 * 256 * 16000 / 22050 <= x.shape[0] <= 40 * 256 * 16000 / 22050
    assert np.abs(x).max() > 0.1
    stats = tmp_path / "s.json"
    p = _say(
        ["Hello robot.", "--voice", str(voice), "--fast", "--no-play", "--stats-json", str(stats)],
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads(stats.read_text())
    assert s["source"]["audio"]["voice"] == "piper (tone.onnx)" and s["frames"] > 30
