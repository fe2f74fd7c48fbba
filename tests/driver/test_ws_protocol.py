"""The avatar protocol module is pure: it imports without websockets, and its encodings round-trip."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from speechact.driver.sinks import avatar_protocol as proto
from speechact.frame import MotionFrame
from speechact.model.body import layout

# In a fresh interpreter: the module and everything it imports leave websockets unloaded.
NO_WEBSOCKETS = (
    "import sys, speechact.driver.sinks.avatar_protocol; "
    "assert not [m for m in sys.modules if m.split('.')[0] == 'websockets']"
)


def test_protocol_imports_without_websockets():
    subprocess.run([sys.executable, "-c", NO_WEBSOCKETS], check=True, timeout=120)


def _frame(rng) -> tuple[MotionFrame, np.ndarray]:
    frame = MotionFrame(
        t_s=1.5,
        poses=rng.normal(size=layout.POSE_DIM).astype(np.float32),
        trans=rng.normal(size=3).astype(np.float32),
        expressions=rng.normal(size=layout.EXPRESSION_DIM).astype(np.float32),
        index=45,
    )
    return frame, rng.normal(size=(layout.NUM_JOINTS, 3)).astype(np.float32)


def test_binary_frame_round_trips_and_matches_the_announced_layout():
    frame, joints = _frame(np.random.default_rng(0))
    data = proto.encode_binary_frame(frame, joints)
    assert len(data) == proto.BINARY_BYTES == proto.binary_layout()["total_bytes"]
    back = proto.decode_binary_frame(data)
    assert (back["index"], back["t_s"]) == (45, 1.5)
    np.testing.assert_array_equal(back["poses"], frame.poses)
    np.testing.assert_array_equal(back["joints"], joints)


def test_json_frame_and_hello_follow_the_schema():
    frame, joints = _frame(np.random.default_rng(1))
    msg = json.loads(proto.encode_json_frame(frame, joints, {"arm": {"j1": 0.1234567}}))
    assert msg["type"] == "frame" and len(msg["joints"]) == 3 * layout.NUM_JOINTS
    assert msg["robots"] == {"arm": {"j1": 0.123457}} and msg["speech_prob"] is None
    hello = proto.hello_message("binary", np.zeros((layout.NUM_JOINTS, 3)), ["arm"], {})
    assert (hello["schema"], hello["version"], hello["format"]) == (
        proto.SCHEMA,
        proto.SCHEMA_VERSION,
        "binary",
    )
    assert list(hello)[-1] == "format" and hello["binary"] == proto.binary_layout()


def test_client_messages_other_than_a_format_request_are_refused_with_a_close_code():
    assert proto.parse_client_message('{"type": "format", "format": "binary"}') == "binary"
    for message, code in ((b"\x00", 1003), ("not json", 1008), ('{"type": "x"}', 1008), ("[" * 100000, 1008)):
        try:
            proto.parse_client_message(message)
        except proto.BadClientMessage as e:
            assert e.code == code and len(e.reason) <= 120
        else:
            raise AssertionError(f"{message[:20]!r} was accepted")
