"""The speaking probability on the live path: engine stats and status line, WebSocket JSON, and
``--expressiveness`` on the commands (the bundled model, shipped speech)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from speechact.driver.audio import FileAudioSource
from speechact.driver.cli import main
from speechact.driver.engine_source import EngineSource
from speechact.driver.sinks.ws import encode_json_frame
from speechact.frame import MotionFrame
from speechact.model.body import layout
from speechact.model.runtime import DEFAULT_MODEL_DIR, MotionEngine, open_runner
from tests.conftest import LIBRIVOX


@pytest.fixture(scope="module")
def runner():
    return open_runner(DEFAULT_MODEL_DIR)


def test_engine_source_reports_the_speaking_probability(runner):
    audio = FileAudioSource(str(LIBRIVOX), 20.0, realtime=False)
    src = EngineSource(audio, MotionEngine(runner, expressiveness=0.5))
    try:
        frames = [f for batch in src.frames() for f in batch]
    finally:
        src.close()
    probs = np.array([f.speech_prob for f in frames])
    assert probs.min() >= 0 and probs.max() <= 1 and (probs >= 0.5).mean() > 0.5  # read speech
    s = src.stats()
    assert s["summary"]["speech_prob"] == pytest.approx(frames[-1].speech_prob)
    assert s["summary"]["speech_fraction"] == pytest.approx((probs >= 0.5).mean())
    assert s["summary"]["expressiveness"] == 0.5
    assert f"speech {frames[-1].speech_prob:.2f}" in s["status"]
    assert s["engine"]["speech_frames"] == int((probs >= 0.5).sum())


def test_websocket_json_frames_carry_speech_prob():
    z = dict(
        poses=np.zeros(layout.POSE_DIM, np.float32),
        trans=np.zeros(3, np.float32),
        expressions=np.zeros(layout.EXPRESSION_DIM, np.float32),
    )
    joints = np.zeros((layout.NUM_JOINTS, 3))
    assert (
        json.loads(encode_json_frame(MotionFrame(0.0, **z, speech_prob=0.93), joints, None))["speech_prob"]
        == 0.93
    )
    assert json.loads(encode_json_frame(MotionFrame(0.0, **z), joints, None))["speech_prob"] is None


def test_generate_expressiveness_flag(tmp_path, capsys):
    outs = {}
    for x in ("0", "1"):
        out = tmp_path / f"e{x}.npz"
        assert main(["generate", str(LIBRIVOX), "-o", str(out), "--quiet", "--expressiveness", x]) == 0
        with np.load(out) as z:
            outs[x] = z["poses"]
    assert np.abs(outs["0"] - outs["1"]).max() > 0.05
    capsys.readouterr()
    rc = main(
        ["generate", str(LIBRIVOX), "-o", str(tmp_path / "bad.npz"), "--quiet", "--expressiveness", "3"]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--expressiveness" in err and "[0, 2.0]" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "bad.npz").exists()
