"""WebSocket JSON frames carry the face stage (visemes, blinks, mouth openness, gaze in the eye
joints): real speech and motion through ``speechact.model.face_live``, a real ``websockets``
client against the real server on 127.0.0.1."""

from __future__ import annotations

import json

import numpy as np
import pytest
from websockets.sync.client import connect

from speechact.driver.audio import load_audio_16k
from speechact.driver.sinks.ws import SCHEMA_VERSION, WebSocketSink
from speechact.driver.sources import MotionFileSource
from speechact.frame import VISEME_NAMES
from speechact.model.body import layout
from speechact.model.face_live import FaceLive
from tests.conftest import TAKE1

TIMEOUT_S = 10.0


@pytest.fixture(scope="module")
def face_frames():
    face = FaceLive(seed=0)
    face.feed(load_audio_16k(TAKE1.with_suffix(".wav")))
    return face.apply([b[0] for b in MotionFileSource(TAKE1.with_suffix(".npz"), realtime=False).frames()])


def test_json_frames_carry_visemes_blink_mouth_and_gaze(face_frames):
    s = WebSocketSink(port=0, announce=None, client_queue_frames=len(face_frames) + 10)
    s.open()
    try:
        with connect(s.url, open_timeout=TIMEOUT_S) as ws:
            hello = json.loads(ws.recv(timeout=TIMEOUT_S))
            assert hello["version"] == SCHEMA_VERSION == 1  # fields were added, none changed
            for f in face_frames:
                s.write(f)
            msgs = [json.loads(ws.recv(timeout=TIMEOUT_S)) for _ in face_frames]
    finally:
        s.close()
    vis, blink, mouth = [], [], []
    for msg, f in zip(msgs, face_frames):
        assert msg["index"] == f.index
        assert list(msg["visemes"]) == list(VISEME_NAMES) and list(msg["blink"]) == ["L", "R"]
        np.testing.assert_allclose([msg["visemes"][k] for k in VISEME_NAMES], f.visemes, atol=1e-6)
        np.testing.assert_allclose([msg["blink"]["L"], msg["blink"]["R"]], f.blink, atol=1e-6)
        assert msg["mouth_open"] == pytest.approx(f.mouth_open, abs=1e-6)
        np.testing.assert_allclose(msg["poses"][69:75], f.poses[69:75], atol=1e-6)  # the eye joints
        vis.append([msg["visemes"][k] for k in VISEME_NAMES])
        blink.append(msg["blink"]["L"])
        mouth.append(msg["mouth_open"])
    vis, blink, mouth = np.array(vis), np.array(blink), np.array(mouth)
    assert ((vis >= 0) & (vis <= 1)).all() and (vis.max(axis=0) > 0.2).all()
    assert blink.max() > 0.8 and np.percentile(mouth, 95) > 0.7 and mouth.min() < 0.1
    eyes = np.array(
        [m["poses"][3 * layout.JOINT_INDEX["L_Eye"] : 3 * layout.JOINT_INDEX["L_Eye"] + 3] for m in msgs]
    )
    assert np.ptp(eyes, axis=0).max() > np.radians(1.0)  # the gaze moves


def test_frames_without_a_face_stage_send_nulls():
    frame = next(iter(MotionFileSource(TAKE1.with_suffix(".npz"), realtime=False).frames()))[0]
    s = WebSocketSink(port=0, announce=None)
    s.open()
    try:
        with connect(s.url, open_timeout=TIMEOUT_S) as ws:
            ws.recv(timeout=TIMEOUT_S)
            s.write(frame)
            msg = json.loads(ws.recv(timeout=TIMEOUT_S))
    finally:
        s.close()
    assert msg["visemes"] is None and msg["blink"] is None and msg["mouth_open"] is None
