"""VMC protocol sink: OSC over UDP to VTuber apps (VSeeFace, VirtualMotionCapture, VMagicMirror,
Unity/Unreal receivers). Default destination 127.0.0.1:39539 (the VMC marionette port).

What is sent, every ``1 / rate_hz`` s (default 30 Hz; a new frame is sent as soon as it arrives
unless that would exceed the rate; with no new frame the last one is repeated, which keeps
receivers from timing out):

- ``/VMC/Ext/OK 1`` (model loaded) and ``/VMC/Ext/T <stream time s>``.
- ``/VMC/Ext/Root/Pos "root" 0 0 0 0 0 0 1``: the avatar root stays on the floor at the origin.
- ``/VMC/Ext/Bone/Pos <bone> px py pz qx qy qz qw`` for each of the 55 SMPL-X joints under its
  Unity ``HumanBodyBones`` name (``UNITY_BONES``): the bone's *local* position (m) and *local*
  rotation relative to its parent. ``Hips`` carries the pelvis' world position (rest pelvis +
  ``trans``; BEAT2's floor is y = 0) and the global orientation.
- ``/VMC/Ext/Blend/Val <name> <value>``, in this order: VRM's vowel presets ``A``, ``I``,
  ``U``, ``E``, ``O`` = the frame's ``visemes`` (``speechact.model.face_live``: a causal formant
  analysis of the speech, each in [0, 1], zeros in silence); a frame without visemes (replayed
  motion) sends ``A`` = clip(jaw opening / ``JAW_OPEN_FULL_RAD``, 0, 1), the jaw opening being
  the x component of the jaw's axis-angle (positive x rotation drops the chin), and 0 for the
  others. Then ``Blink_L``, ``Blink_R`` = the frame's eyelid closure (0 open .. 1 closed; 0
  without a face stage). Then the first ``expression_blendshapes`` FLAME expression
  coefficients, unscaled, as ``FLAME_Exp00``, ... (for avatars that carry FLAME-basis
  blendshapes; other receivers ignore unknown names).
- Gaze travels in the bones: ``LeftEye``/``RightEye`` carry the SMPL-X eye joints' rotations,
  which the face stage points at the listener (VRM avatars with bone-type look-at follow them).
- ``/VMC/Ext/Blend/Apply`` after the values.

Coordinate conversion, SMPL-X -> Unity. SMPL-X is right-handed with x to the body's left,
y up, z forward; Unity is left-handed with x right, y up, z forward. Both humanoids face +z in
the rest T-pose, so the change of basis is the mirror M = diag(-1, 1, 1): positions become
(-x, y, z) and a rotation R becomes M R M, which for a quaternion (x, y, z, w) is
(x, -y, -z, w). Local rotations are those of the SMPL-X T-pose skeleton (hand mean pose folded
into the fingers), and a Unity humanoid's normalised T-pose (VRM's) also has identity local
rotations, so the mirrored local rotations apply directly. Quaternions are unit, scalar last.

Messages are packed into OSC bundles of at most ``MAX_DATAGRAM_BYTES`` so that no datagram is
IP-fragmented on a 1500-byte MTU; ``Blend/Apply`` goes last, in the same bundle as the last
``Blend/Val``. Each message's layout is built once by python-osc (``OscMessageBuilder``);
per frame only its trailing float32 arguments are replaced, which is 5x cheaper than building
~70 messages from scratch 30 times a second.
"""

from __future__ import annotations

import struct
import threading
import time

import numpy as np
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.parsing import osc_types
from pythonosc.parsing.osc_types import IMMEDIATELY
from pythonosc.udp_client import UDPClient
from scipy.spatial.transform import Rotation

from speechact.errors import InputError
from speechact.frame import VISEME_NAMES, MotionFrame
from speechact.model.body import layout
from speechact.model.body.skeleton import Skeleton, default_skeleton

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 39539
DEFAULT_RATE_HZ = 30.0
MAX_DATAGRAM_BYTES = 1200
JAW_OPEN_FULL_RAD = 0.05  # about BEAT2's largest jaw opening in speech (0.05-0.06 rad)
DEFAULT_EXPRESSION_BLENDSHAPES = 10
STOP_TIMEOUT_S = 2.0

_FINGERS = {"Index": "Index", "Middle": "Middle", "Pinky": "Little", "Ring": "Ring", "Thumb": "Thumb"}
_PHALANX = {"1": "Proximal", "2": "Intermediate", "3": "Distal"}
_BODY = {
    "Pelvis": "Hips",
    "L_Hip": "LeftUpperLeg",
    "R_Hip": "RightUpperLeg",
    "Spine1": "Spine",
    "L_Knee": "LeftLowerLeg",
    "R_Knee": "RightLowerLeg",
    "Spine2": "Chest",
    "L_Ankle": "LeftFoot",
    "R_Ankle": "RightFoot",
    "Spine3": "UpperChest",
    "L_Foot": "LeftToes",
    "R_Foot": "RightToes",
    "Neck": "Neck",
    "L_Collar": "LeftShoulder",
    "R_Collar": "RightShoulder",
    "Head": "Head",
    "L_Shoulder": "LeftUpperArm",
    "R_Shoulder": "RightUpperArm",
    "L_Elbow": "LeftLowerArm",
    "R_Elbow": "RightLowerArm",
    "L_Wrist": "LeftHand",
    "R_Wrist": "RightHand",
    "Jaw": "Jaw",
    "L_Eye": "LeftEye",
    "R_Eye": "RightEye",
}


def _unity_name(smplx: str) -> str:
    if smplx in _BODY:
        return _BODY[smplx]
    side = "Left" if smplx.startswith("L_") else "Right"
    finger, phalanx = smplx[2:-1], smplx[-1]
    return f"{side}{_FINGERS[finger]}{_PHALANX[phalanx]}"


_ZERO_FRAME = MotionFrame(0.0, np.zeros(layout.POSE_DIM), np.zeros(3), np.zeros(layout.EXPRESSION_DIM))

# SMPL-X joint index -> Unity HumanBodyBones name; the parents agree joint for joint.
UNITY_BONES: tuple[str, ...] = tuple(_unity_name(n) for n in layout.JOINT_NAMES)

MIRROR_X = np.array([-1.0, 1.0, 1.0])
QUAT_MIRROR = np.array([1.0, -1.0, -1.0, 1.0])  # (x, y, z, w) -> (x, -y, -z, w)


def smplx_to_unity_position(p: np.ndarray) -> np.ndarray:
    """(..., 3) SMPL-X position -> Unity position: (-x, y, z)."""
    return np.asarray(p, np.float64) * MIRROR_X


def smplx_to_unity_quat(q: np.ndarray) -> np.ndarray:
    """(..., 4) SMPL-X quaternion (x, y, z, w) -> Unity quaternion (x, -y, -z, w): M R M."""
    return np.asarray(q, np.float64) * QUAT_MIRROR


def unity_local_rotations(skeleton: Skeleton, poses: np.ndarray) -> np.ndarray:
    """(165,) BEAT2 poses -> (55, 4) Unity-frame local quaternions (x, y, z, w), w >= 0."""
    q = Rotation.from_rotvec(skeleton.true_axis_angle(poses)).as_quat()  # (55, 4)
    q = smplx_to_unity_quat(q)
    q *= np.where(q[:, 3:] < 0, -1.0, 1.0)
    return q


def blendshapes(frame: MotionFrame, n_expressions: int) -> list[tuple[str, float]]:
    """The blendshape values sent for ``frame`` (see the module docstring)."""
    if frame.visemes is not None:
        vowels = np.clip(np.asarray(frame.visemes, np.float64), 0.0, 1.0).tolist()
    else:
        jaw_open_rad = float(frame.poses[layout.JAW][0])
        vowels = [float(np.clip(jaw_open_rad / JAW_OPEN_FULL_RAD, 0.0, 1.0))] + [0.0] * 4
    out = list(zip(VISEME_NAMES, vowels))
    blink = (0.0, 0.0) if frame.blink is None else np.clip(np.asarray(frame.blink, np.float64), 0.0, 1.0)
    out += [("Blink_L", float(blink[0])), ("Blink_R", float(blink[1]))]
    out += [(f"FLAME_Exp{k:02d}", float(frame.expressions[k])) for k in range(n_expressions)]
    return out


class _Template:
    """An OSC message built once by python-osc with placeholder floats at its end.

    Per frame only the trailing big-endian float32 arguments change, so they are patched in
    (OSC arguments follow the address and type tags in order, each float is 4 bytes).
    """

    def __init__(self, address: str, *static_args, n_floats: int = 0):
        b = OscMessageBuilder(address=address)
        for a in (*static_args, *([0.0] * n_floats)):
            b.add_arg(a)
        dgram = b.build().dgram
        self.n_floats = n_floats
        self.head = dgram[: len(dgram) - 4 * n_floats]
        self.pack = struct.Struct(f">{n_floats}f").pack

    def fill(self, *floats: float) -> bytes:
        return self.head + self.pack(*floats)


_BUNDLE_HEAD = b"#bundle\x00" + osc_types.write_date(IMMEDIATELY)


def bundle_datagrams(messages: list[bytes]) -> list[bytes]:
    """Pack OSC message datagrams into bundles of at most MAX_DATAGRAM_BYTES, in order."""
    out: list[bytes] = []
    parts: list[bytes] = []
    size = len(_BUNDLE_HEAD)
    for m in messages:
        need = 4 + len(m)
        if parts and size + need > MAX_DATAGRAM_BYTES:
            out.append(b"".join(parts))
            parts, size = [], len(_BUNDLE_HEAD)
        if not parts:
            parts.append(_BUNDLE_HEAD)
        parts += [osc_types.write_int(len(m)), m]
        size += need
    if parts:
        out.append(b"".join(parts))
    return out


class _Datagram:
    """What ``UDPClient.send`` needs: an object with ``.dgram``."""

    __slots__ = ("dgram",)

    def __init__(self, dgram: bytes):
        self.dgram = dgram


class VmcSink:
    """Sends the latest frame as VMC (OSC/UDP) from its own thread; ``write`` only stores it.

    host, port: receiver (default 127.0.0.1:39539). rate_hz: send rate (default 30).
    skeleton: rest skeleton for bone positions (default: the bundled body model).
    expression_blendshapes: how many FLAME coefficients to send as ``FLAME_ExpNN`` (0: none).
    """

    name = "vmc"

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        skeleton: Skeleton | None = None,
        expression_blendshapes: int = DEFAULT_EXPRESSION_BLENDSHAPES,
        clock=time.monotonic,
    ):
        if not (np.isfinite(rate_hz) and 0 < rate_hz <= 240):
            raise InputError(f"--vmc-fps {rate_hz}: expected a rate in (0, 240] Hz")
        if not 0 <= expression_blendshapes <= layout.EXPRESSION_DIM:
            raise ValueError(f"expression_blendshapes must be 0..{layout.EXPRESSION_DIM}")
        self.host, self.port = host, int(port)
        self.rate_hz = float(rate_hz)
        self.skeleton = skeleton
        self.expression_blendshapes = expression_blendshapes
        self._clock = clock
        self._client: UDPClient | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._new = threading.Event()
        self._lock = threading.Lock()
        self._latest: MotionFrame | None = None
        self._latest_seq = 0
        self._rest_local_unity: np.ndarray | None = None
        self.frames_in = 0
        self.frames_sent = 0  # distinct frames sent
        self.repeats = 0  # sends of an already-sent frame (keep-alive)
        self.datagrams_sent = 0
        self._t_bones: list[_Template] | None = None
        self.send_errors = 0
        self.last_error: str | None = None

    def open(self) -> None:
        """Resolve the receiver, open the UDP socket and start the sender thread (non-daemon,
        ``vmc-sender``). Raises ``InputError`` when the address cannot be resolved or opened."""
        if self.skeleton is None:
            self.skeleton = default_skeleton()
        self._rest_local_unity = smplx_to_unity_position(self.skeleton.offsets_m)
        self._build_templates()
        try:
            self._client = UDPClient(self.host, self.port)
        except (OSError, UnicodeError) as e:
            raise InputError(f"--vmc {self.host}:{self.port}: cannot resolve or open ({e})") from e
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="vmc-sender", daemon=False)
        self._thread.start()

    def write(self, frame: MotionFrame) -> None:
        """Keep ``frame`` as the latest for the sender thread; never blocks on the network. The
        thread sends the latest frame at ``rate_hz``, again when no newer one came (keep-alive)."""
        with self._lock:
            self._latest = frame
            self._latest_seq += 1
        self.frames_in += 1
        self._new.set()

    def close(self) -> None:
        """Stop the sender thread and close the socket; idempotent. Raises ``RuntimeError`` when
        the thread does not stop within STOP_TIMEOUT_S."""
        if self._thread is not None:
            self._stop.set()
            self._new.set()
            self._thread.join(STOP_TIMEOUT_S)
            alive = self._thread.is_alive()
            self._thread = None
            if alive:
                raise RuntimeError(f"vmc: sender thread did not stop within {STOP_TIMEOUT_S} s")
        if self._client is not None:
            self._client.close()
            self._client = None

    def stats(self) -> dict:
        """Frames in, distinct frames sent, keep-alive repeats, datagrams, send errors (a full
        socket buffer or an OS error; the frame is skipped, never retried) and the last error."""
        return {
            "target": f"{self.host}:{self.port}",
            "rate_hz": self.rate_hz,
            "frames_in": self.frames_in,
            "frames_sent": self.frames_sent,
            "repeats": self.repeats,
            "datagrams": self.datagrams_sent,
            "send_errors": self.send_errors,
            "last_error": self.last_error,
            "status": f"vmc {self.frames_sent} sent"
            + (f" {self.send_errors} err" if self.send_errors else ""),
        }

    def _build_templates(self) -> None:
        self._t_ok = _Template("/VMC/Ext/OK", 1).fill()
        self._t_time = _Template("/VMC/Ext/T", n_floats=1)
        self._t_root = _Template("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0).fill()
        self._t_bones = [_Template("/VMC/Ext/Bone/Pos", bone, n_floats=7) for bone in UNITY_BONES]
        names = [n for n, _ in blendshapes(_ZERO_FRAME, self.expression_blendshapes)]
        self._t_blend = [_Template("/VMC/Ext/Blend/Val", n, n_floats=1) for n in names]
        self._t_apply = _Template("/VMC/Ext/Blend/Apply").fill()

    def messages(self, frame: MotionFrame) -> list[bytes]:
        """The OSC message datagrams for one frame, in send order."""
        if self.skeleton is None:
            self.skeleton = default_skeleton()
        if self._t_bones is None:
            self._rest_local_unity = smplx_to_unity_position(self.skeleton.offsets_m)
            self._build_templates()
        q = unity_local_rotations(self.skeleton, frame.poses)  # (55, 4)
        pos = self._rest_local_unity.copy()  # (55, 3) local positions
        pos[0] = smplx_to_unity_position(self.skeleton.rest_joints_m[0] + np.asarray(frame.trans, np.float64))
        pq = np.concatenate([pos, q], axis=1).tolist()  # (55, 7) px py pz qx qy qz qw
        msgs = [self._t_ok, self._t_time.fill(float(frame.t_s)), self._t_root]
        msgs += [t.fill(*v) for t, v in zip(self._t_bones, pq)]
        msgs += [
            t.fill(v) for t, (_, v) in zip(self._t_blend, blendshapes(frame, self.expression_blendshapes))
        ]
        msgs.append(self._t_apply)
        return msgs

    def datagrams(self, frame: MotionFrame) -> list[bytes]:
        """The UDP datagrams (OSC bundles) sent for one frame."""
        return bundle_datagrams(self.messages(frame))

    def _send(self, frame: MotionFrame) -> None:
        for dgram in self.datagrams(frame):
            try:
                self._client.send(_Datagram(dgram))
                self.datagrams_sent += 1
            except (TimeoutError, BlockingIOError):
                self.send_errors += 1  # the socket buffer is full: skip, the next frame follows
                self.last_error = "send buffer full"
            except OSError as e:
                self.send_errors += 1
                self.last_error = f"{type(e).__name__}: {e}"

    def _run(self) -> None:
        period_s = 1.0 / self.rate_hz
        last_send = -np.inf
        sent_seq = 0
        while not self._stop.is_set():
            self._new.wait(timeout=period_s)
            self._new.clear()
            if self._stop.is_set():
                break
            wait_s = last_send + period_s - self._clock()
            if wait_s > 0 and self._stop.wait(wait_s):
                break
            with self._lock:
                frame, seq = self._latest, self._latest_seq
            if frame is None:
                continue
            last_send = self._clock()
            self._send(frame)
            if seq != sent_seq:
                self.frames_sent += 1
                sent_seq = seq
            else:
                self.repeats += 1
