"""The avatar stream's wire protocol: message schema and encoding, no I/O (no websockets import).

Schema ``speechact.avatar``, version 1, as served by ``speechact.driver.sinks.ws.WebSocketSink``
at ``ws://HOST:PORT/`` (or ``/ws``); a client in any language needs only what is written here.

- Query parameters: ``token=...`` when the server was started with a token (or send the header
  ``Authorization: Bearer ...``); a missing or wrong token is refused with HTTP 401 before the
  upgrade. ``format=json`` (default) or ``format=binary`` chooses the frame encoding.
- First message (text): the hello, ``{"type": "hello", "schema": "speechact.avatar",
  "version": 1, "fps": 30, "format": ..., "joint_names": [55], "parents": [55],
  "rest_joints_m": [165], "expression_dim": 100, "robots": [sink names], "robot_links":
  {sink: chain}, "binary": {layout}}``. ``rest_joints_m`` is the flat-hand T-pose (x, y, z per
  joint, SMPL-X axes: x left, y up, z forward, metres). ``robot_links`` describes, for each
  robot sink with a description, the links to draw and the revolute joint of each (parent link,
  origin ``xyz`` in the parent's frame, ``axis``, and the servo ``joint`` whose command ``c``
  turns it by ``gain * (c - offset_rad)``); see ``speechact.driver.sinks.viewer_scene``.
- Then one message per frame. JSON (text): ``{"type": "frame", "index", "t_s", "poses" [165
  axis-angle rad, BEAT2 layout], "trans" [3 m], "expressions" [100 FLAME], "joints" [165:
  x, y, z m per joint], "speech_prob": 0..1 | null, "visemes": {"A", "I", "U", "E", "O": 0..1}
  | null, "blink": {"L", "R": 0..1} | null, "mouth_open": 0..1 | null, "robots": {sink: {joint:
  rad} | null}}`` with values rounded to 6 decimals (``robots`` only when a robot sink is
  attached; ``speech_prob``: the voice-activity detector's speaking probability for the frame's
  audio, null when no detector ran, e.g. replayed motion; ``visemes``: VRM's vowel mouth
  presets, ``blink``: eyelid closure, 1 = closed, ``mouth_open``: mouth openness normalised to
  the speaker, all from the face stage ``speechact.model.face_live``, null without one; the
  gaze is in ``poses``, the L_Eye and R_Eye joints). Binary: ``BINARY_HEADER`` =
  ``<4sId`` (magic ``b"SAF1"``, uint32 frame index, float64 ``t_s``; 16 bytes), then float32
  little-endian ``poses[165] trans[3] expressions[100] joints[165]`` (1748 bytes in all); the
  hello's ``binary`` entry lists each field's byte offset and count. Binary frames carry no
  robot commands, no ``speech_prob`` and no visemes, blink or mouth_open (the layout stays
  fixed; ask for JSON for those).
- Client -> server: only ``{"type": "format", "format": "json" | "binary"}`` (answered with
  ``{"type": "format", "format": ...}``; frames after it use the new encoding). Anything else
  closes the connection: a binary message with 1003, bad JSON (including nesting too deep to
  parse) or an unknown request with 1008, an oversized one (> 4 KiB) with 1009, each with a
  reason, and one log line naming the client (never a traceback).
- A frame with NaN/inf values is not sent (counted as ``frames_not_finite``).
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence

import numpy as np

from speechact.frame import VISEME_NAMES, MotionFrame
from speechact.model.body import layout

SCHEMA = "speechact.avatar"
SCHEMA_VERSION = 1
FORMATS = ("json", "binary")
JSON_DECIMALS = 6
BINARY_MAGIC = b"SAF1"
BINARY_HEADER = struct.Struct("<4sId")  # magic, frame index (uint32), t_s (float64)
BINARY_FIELDS: tuple[tuple[str, int], ...] = (
    ("poses", layout.POSE_DIM),
    ("trans", 3),
    ("expressions", layout.EXPRESSION_DIM),
    ("joints", layout.NUM_JOINTS * 3),
)
BINARY_FLOATS = sum(n for _, n in BINARY_FIELDS)
BINARY_BYTES = BINARY_HEADER.size + 4 * BINARY_FLOATS  # 1748
MAX_CLIENT_MESSAGE_BYTES = 4096


def parse_client_message(message) -> str:
    """The format a client message asks for; ``BadClientMessage`` (close code, reason) for anything else.

    Defensive: the message comes from the network. Nesting too deep for the JSON parser is bad
    JSON like any other, and nothing of the client's data is formatted beyond a short prefix.
    """
    if isinstance(message, bytes):
        raise BadClientMessage(1003, "binary messages are not accepted; send JSON text")
    try:
        req = json.loads(message)
    except (ValueError, RecursionError):
        raise BadClientMessage(
            1008, 'not JSON; expected {"type": "format", "format": "json"|"binary"}'
        ) from None
    if not isinstance(req, dict) or req.get("type") != "format":
        kind = req.get("type") if isinstance(req, dict) else req
        raise BadClientMessage(
            1008, f"unknown request {short_value(kind)}; the only request is type 'format'"
        )
    fmt = req.get("format")
    if fmt not in FORMATS:
        raise BadClientMessage(1008, f"format {short_value(fmt)}: expected json or binary")
    return fmt


def short_value(value) -> str:
    """A short, safe description of a client's JSON value (no repr of nested containers)."""
    if isinstance(value, str):
        return repr(value[:40])
    if value is None or isinstance(value, (bool, int, float)):
        return repr(value)[:40]
    return f"of type {type(value).__name__}"


def _named(names: Sequence[str], values) -> dict | None:
    """``{name: value}`` rounded to ``JSON_DECIMALS``, or None."""
    if values is None:
        return None
    return {n: round(float(v), JSON_DECIMALS) for n, v in zip(names, values)}


def encode_json_frame(frame: MotionFrame, joints: np.ndarray, robots: dict | None) -> str:
    """One frame as the JSON text message (values rounded to ``JSON_DECIMALS``)."""
    msg = {
        "type": "frame",
        "index": int(frame.index),
        "t_s": round(float(frame.t_s), JSON_DECIMALS),
        "poses": np.round(np.asarray(frame.poses, np.float64), JSON_DECIMALS).tolist(),
        "trans": np.round(np.asarray(frame.trans, np.float64), JSON_DECIMALS).tolist(),
        "expressions": np.round(np.asarray(frame.expressions, np.float64), JSON_DECIMALS).tolist(),
        "joints": np.round(np.asarray(joints, np.float64).reshape(-1), JSON_DECIMALS).tolist(),
        "speech_prob": None if frame.speech_prob is None else round(float(frame.speech_prob), JSON_DECIMALS),
        "visemes": _named(VISEME_NAMES, frame.visemes),
        "blink": _named(("L", "R"), frame.blink),
        "mouth_open": None if frame.mouth_open is None else round(float(frame.mouth_open), JSON_DECIMALS),
    }
    if robots is not None:
        msg["robots"] = {
            name: None if angles is None else {j: round(float(v), JSON_DECIMALS) for j, v in angles.items()}
            for name, angles in robots.items()
        }
    return json.dumps(msg, separators=(",", ":"))


def encode_binary_frame(frame: MotionFrame, joints: np.ndarray) -> bytes:
    """One frame in the binary layout (see the module docstring)."""
    head = BINARY_HEADER.pack(BINARY_MAGIC, int(frame.index) & 0xFFFFFFFF, float(frame.t_s))
    body = np.concatenate(
        [
            np.asarray(frame.poses, "<f4"),
            np.asarray(frame.trans, "<f4"),
            np.asarray(frame.expressions, "<f4"),
            np.asarray(joints, "<f4").reshape(-1),
        ]
    )
    return head + body.tobytes()


def decode_binary_frame(data: bytes) -> dict:
    """Inverse of ``encode_binary_frame`` (for clients written in Python, and for tests)."""
    if len(data) != BINARY_BYTES:
        raise ValueError(f"binary frame must be {BINARY_BYTES} bytes, got {len(data)}")
    magic, index, t_s = BINARY_HEADER.unpack_from(data, 0)
    if magic != BINARY_MAGIC:
        raise ValueError(f"binary frame magic must be {BINARY_MAGIC!r}, got {magic!r}")
    values = np.frombuffer(data, "<f4", offset=BINARY_HEADER.size)
    out: dict = {"index": index, "t_s": t_s}
    at = 0
    for name, n in BINARY_FIELDS:
        out[name] = values[at : at + n]
        at += n
    out["joints"] = out["joints"].reshape(layout.NUM_JOINTS, 3)
    return out


def binary_layout() -> dict:
    """The binary layout as announced in the hello."""
    fields, offset = [], BINARY_HEADER.size
    for name, n in BINARY_FIELDS:
        fields.append({"name": name, "offset": offset, "count": n, "dtype": "<f4"})
        offset += 4 * n
    return {
        "magic": BINARY_MAGIC.decode(),
        "header": "<4sId: magic, uint32 index, float64 t_s",
        "header_bytes": BINARY_HEADER.size,
        "fields": fields,
        "total_bytes": offset,
    }


def hello_message(fmt: str, rest_joints_m: np.ndarray, robots: Sequence[str], robot_links: dict) -> dict:
    """The hello (first message) without its encoding: ``rest_joints_m`` (55, 3) m of the body's
    rest pose, the robot sink names and their link models (``viewer_scene.robot_models``)."""
    return {
        "type": "hello",
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "fps": layout.MOTION_FPS,
        "joint_names": list(layout.JOINT_NAMES),
        "parents": list(layout.PARENTS),
        "rest_joints_m": np.round(np.asarray(rest_joints_m).reshape(-1), JSON_DECIMALS).tolist(),  # (165,)
        "expression_dim": layout.EXPRESSION_DIM,
        "robots": list(robots),
        "robot_links": robot_links,
        "binary": binary_layout(),
        "format": fmt,
    }


def format_reply(fmt: str) -> str:
    """The server's answer to a client's format request."""
    return json.dumps({"type": "format", "format": fmt})


class BadClientMessage(Exception):
    """A client message the protocol does not accept: close the connection with ``code``."""

    def __init__(self, code: int, reason: str):
        super().__init__(reason)
        self.code, self.reason = code, reason[:120]  # close reasons must fit in 123 bytes
