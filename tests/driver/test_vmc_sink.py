"""VMC sink: a real python-osc UDP server on 127.0.0.1 receives what the sink sends."""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np
import pytest
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import BlockingOSCUDPServer
from scipy.spatial.transform import Rotation

from speechact.driver.sinks import avatar
from speechact.driver.sinks.vmc import UNITY_BONES, VmcSink
from speechact.driver.sources import MotionFileSource
from speechact.errors import InputError
from speechact.frame import MotionFrame
from speechact.model.body import layout
from speechact.model.body.skeleton import default_skeleton
from tests.conftest import TAKE1

TIMEOUT_S = 5.0
# VRM 0.x BlendShapePreset names of the face (the vowels, then the eyelids), in send order.
BLEND_FACE = ("A", "I", "U", "E", "O", "Blink_L", "Blink_R")

# Unity's HumanBodyBones names (UnityEngine.HumanBodyBones), written out independently of the sink.
HUMAN_BODY_BONES = set(
    """Hips LeftUpperLeg RightUpperLeg LeftLowerLeg RightLowerLeg LeftFoot RightFoot Spine Chest
    Neck Head LeftShoulder RightShoulder LeftUpperArm RightUpperArm LeftLowerArm RightLowerArm
    LeftHand RightHand LeftToes RightToes LeftEye RightEye Jaw
    LeftThumbProximal LeftThumbIntermediate LeftThumbDistal LeftIndexProximal
    LeftIndexIntermediate LeftIndexDistal LeftMiddleProximal LeftMiddleIntermediate
    LeftMiddleDistal LeftRingProximal LeftRingIntermediate LeftRingDistal LeftLittleProximal
    LeftLittleIntermediate LeftLittleDistal RightThumbProximal RightThumbIntermediate
    RightThumbDistal RightIndexProximal RightIndexIntermediate RightIndexDistal
    RightMiddleProximal RightMiddleIntermediate RightMiddleDistal RightRingProximal
    RightRingIntermediate RightRingDistal RightLittleProximal RightLittleIntermediate
    RightLittleDistal UpperChest""".split()
)


class Receiver:
    """A VMC marionette stand-in: python-osc's UDP server, recording (address, args)."""

    def __init__(self):
        self.messages: list[tuple[str, tuple]] = []
        self.lock = threading.Lock()
        d = Dispatcher()
        d.set_default_handler(self._on)
        self.server = BlockingOSCUDPServer(("127.0.0.1", 0), d)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05})
        self.thread.start()

    def _on(self, address, *args):
        with self.lock:
            self.messages.append((address, args))

    def snapshot(self) -> list[tuple[str, tuple]]:
        with self.lock:
            return list(self.messages)

    def wait_for(self, predicate, timeout_s: float = TIMEOUT_S) -> list:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msgs = self.snapshot()
            if predicate(msgs):
                return msgs
            time.sleep(0.01)
        raise AssertionError(
            f"receiver: condition not met within {timeout_s} s ({len(self.snapshot())} messages)"
        )

    def close(self):
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(TIMEOUT_S)


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


@pytest.fixture
def sink(receiver):
    s = VmcSink("127.0.0.1", receiver.port)
    s.open()
    yield s
    s.close()


def frame_with(poses: np.ndarray, t_s: float = 0.0) -> MotionFrame:
    return MotionFrame(t_s=t_s, poses=poses, trans=np.zeros(3), expressions=np.zeros(100))


def t_pose() -> np.ndarray:
    """BEAT2 parameters of the flat-hand T-pose (hands are stored relative to the mean pose)."""
    p = np.zeros(layout.POSE_DIM)
    p[layout.HANDS] = -default_skeleton().hand_mean_aa.reshape(-1)
    return p


def last_cycle(msgs, t_s: float) -> dict[str, tuple]:
    """Bone/Pos args by bone name from the last complete message cycle stamped ``t_s``."""
    start = max(i for i, (a, args) in enumerate(msgs) if a == "/VMC/Ext/T" and args[0] == pytest.approx(t_s))
    end = next(i for i in range(start, len(msgs)) if msgs[i][0] == "/VMC/Ext/Blend/Apply")
    return {args[0]: args[1:] for a, args in msgs[start:end] if a == "/VMC/Ext/Bone/Pos"}


def has_cycle(t_s: float):
    def pred(msgs):
        ts = [i for i, (a, args) in enumerate(msgs) if a == "/VMC/Ext/T" and args[0] == pytest.approx(t_s)]
        return bool(ts) and any(a == "/VMC/Ext/Blend/Apply" for a, _ in msgs[ts[0] :])

    return pred


def test_t_pose_then_elbow_bent_90_degrees(sink, receiver):
    sink.write(frame_with(t_pose(), t_s=1.0))
    bones = last_cycle(receiver.wait_for(has_cycle(1.0)), 1.0)
    assert set(bones) == HUMAN_BODY_BONES and len(bones) == 55
    for name, (_px, _py, _pz, *q) in bones.items():
        np.testing.assert_allclose(q, [0, 0, 0, 1], atol=1e-6, err_msg=name)

    # Left elbow flexed 90 degrees: in SMPL-X the left forearm (+x) swings to the front (+z),
    # a rotation of -90 degrees about +y. Right elbow likewise: +90 degrees about +y.
    p = t_pose()
    p[layout.joint_slice("L_Elbow")] = [0.0, -np.pi / 2, 0.0]
    p[layout.joint_slice("R_Elbow")] = [0.0, np.pi / 2, 0.0]
    sink.write(frame_with(p, t_s=2.0))
    bones = last_cycle(receiver.wait_for(has_cycle(2.0)), 2.0)
    s = np.sqrt(0.5)
    np.testing.assert_allclose(bones["LeftLowerArm"][3:], [0, s, 0, s], atol=1e-6)
    np.testing.assert_allclose(bones["RightLowerArm"][3:], [0, -s, 0, s], atol=1e-6)
    # In Unity's frame (x right, y up, z forward) the left arm points to -x, the right to +x;
    # bent, both forearms must point forward (+z).
    np.testing.assert_allclose(
        Rotation.from_quat(bones["LeftLowerArm"][3:]).apply([-1, 0, 0]), [0, 0, 1], atol=1e-6
    )
    np.testing.assert_allclose(
        Rotation.from_quat(bones["RightLowerArm"][3:]).apply([1, 0, 0]), [0, 0, 1], atol=1e-6
    )
    for name, (*_, qx, qy, qz, qw) in bones.items():
        if name not in ("LeftLowerArm", "RightLowerArm"):
            np.testing.assert_allclose([qx, qy, qz, qw], [0, 0, 0, 1], atol=1e-6, err_msg=name)
    # Local bone positions: the left forearm hangs off the elbow toward Unity -x.
    assert bones["LeftHand"][0] < -0.2 and bones["RightHand"][0] > 0.2


def test_real_take_valid_bones_unit_quaternions_blendshapes(sink, receiver):
    frames = [b[0] for b in MotionFileSource(TAKE1.with_suffix(".npz"), realtime=False).frames()]
    for f in frames[:60]:
        sink.write(f)
        time.sleep(1 / 120)
    last_t = frames[59].t_s
    msgs = receiver.wait_for(has_cycle(last_t))
    addresses = {a for a, _ in msgs}
    assert {
        "/VMC/Ext/Root/Pos",
        "/VMC/Ext/Bone/Pos",
        "/VMC/Ext/Blend/Val",
        "/VMC/Ext/Blend/Apply",
    } <= addresses
    bone_msgs = [args for a, args in msgs if a == "/VMC/Ext/Bone/Pos"]
    assert {b[0] for b in bone_msgs} == HUMAN_BODY_BONES
    q = np.array([b[4:8] for b in bone_msgs])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    assert all(len(b) == 8 and isinstance(b[0], str) for b in bone_msgs)
    root = [args for a, args in msgs if a == "/VMC/Ext/Root/Pos"][-1]
    assert root[0] == "root" and len(root) == 8

    # The last cycle's rotations are the frame's, converted (x, y, z, w) -> (x, -y, -z, w).
    bones = last_cycle(msgs, last_t)
    aa = default_skeleton().true_axis_angle(frames[59].poses)
    expect = Rotation.from_rotvec(aa).as_quat() * [1, -1, -1, 1]
    for name, smplx in [("Hips", "Pelvis"), ("LeftLowerArm", "L_Elbow"), ("RightHand", "R_Wrist"),
                        ("Head", "Head"), ("LeftIndexProximal", "L_Index1"), ("Jaw", "Jaw")]:  # fmt: skip
        got, want = np.array(bones[name][3:]), expect[layout.JOINT_INDEX[smplx]]
        assert min(np.abs(got - want).max(), np.abs(got + want).max()) < 1e-6, name  # q and -q agree

    # Blendshapes of a frame without a face stage (replayed motion): A from the jaw in [0, 1],
    # the other vowels and the blinks 0, the FLAME coefficients, then Apply, within each cycle.
    start = max(
        i for i, (a, args) in enumerate(msgs) if a == "/VMC/Ext/T" and args[0] == pytest.approx(last_t)
    )
    cycle = msgs[start:]
    vals = [args for a, args in cycle if a == "/VMC/Ext/Blend/Val"]
    names = [v[0] for v in vals]
    assert names[:7] == list(BLEND_FACE) and names[7:17] == [f"FLAME_Exp{k:02d}" for k in range(10)]
    a_value = vals[0][1]
    jaw_open = frames[59].poses[layout.JAW][0]
    assert 0.0 <= a_value <= 1.0 and a_value == pytest.approx(min(jaw_open / 0.05, 1.0), abs=1e-6)
    assert [v[1] for v in vals[1:7]] == [0.0] * 6
    assert vals[7][1] == pytest.approx(frames[59].expressions[0], abs=1e-6)
    i_apply = next(i for i, (a, _) in enumerate(cycle) if a == "/VMC/Ext/Blend/Apply")
    assert max(i for i, (a, _) in enumerate(cycle) if a == "/VMC/Ext/Blend/Val") < i_apply


def _cycles(msgs) -> dict[float, list[tuple[str, tuple]]]:
    """Complete message cycles by their /VMC/Ext/T stamp (the last one of each stamp)."""
    out, cur = {}, None
    for a, args in msgs:
        if a == "/VMC/Ext/T":
            cur = [(a, args)]
        elif cur is not None:
            cur.append((a, args))
            if a == "/VMC/Ext/Blend/Apply":
                out[round(cur[0][1][0], 4)] = cur
                cur = None
    return out


def test_visemes_blinks_and_eye_bones_decoded_from_the_osc_stream(receiver):
    """Real speech and real motion through the face stage, sent as VMC, decoded by python-osc's
    server: the vowel presets, the blinks and the eye bones carry the frames' values."""
    from speechact.driver.audio import load_audio_16k
    from speechact.model.face_live import FaceLive

    face = FaceLive(seed=0)
    face.feed(load_audio_16k(TAKE1.with_suffix(".wav")))
    frames = face.apply([b[0] for b in MotionFileSource(TAKE1.with_suffix(".npz"), realtime=False).frames()])
    sink = VmcSink("127.0.0.1", receiver.port, rate_hz=240.0, expression_blendshapes=0)
    sink.open()
    try:
        for f in frames:
            sink.write(f)
            time.sleep(1 / 120)
        receiver.wait_for(has_cycle(frames[-1].t_s))
    finally:
        sink.close()
    cycles = _cycles(receiver.snapshot())
    by_t = {round(f.t_s, 4): f for f in frames}
    got = [(by_t[t], c) for t, c in cycles.items() if t in by_t]
    assert len(got) >= 0.5 * len(frames), f"{len(got)} of {len(frames)} frames arrived"
    vis, blink = [], []
    for f, cycle in got:
        vals = [args for a, args in cycle if a == "/VMC/Ext/Blend/Val"]
        assert [v[0] for v in vals] == list(BLEND_FACE)
        values = np.array([v[1] for v in vals])
        np.testing.assert_allclose(values[:5], f.visemes, atol=1e-6)  # float32 on the wire
        np.testing.assert_allclose(values[5:], f.blink, atol=1e-6)
        vis.append(values[:5])
        blink.append(values[5])
        bones = {args[0]: args[1:] for a, args in cycle if a == "/VMC/Ext/Bone/Pos"}
        aa = default_skeleton().true_axis_angle(f.poses)
        for bone, joint in (("LeftEye", "L_Eye"), ("RightEye", "R_Eye")):
            want = Rotation.from_rotvec(aa[layout.JOINT_INDEX[joint]]).as_quat() * [1, -1, -1, 1]
            q = np.array(bones[bone][3:])
            assert min(np.abs(q - want).max(), np.abs(q + want).max()) < 1e-6, bone
    vis, blink = np.array(vis), np.array(blink)
    # Speech: every vowel preset is used, several of them lead somewhere; the eyes close.
    assert (vis.max(axis=0) > 0.2).all(), vis.max(axis=0)
    assert len(set(np.argmax(vis[vis.sum(1) > 0.3], axis=1).tolist())) >= 3
    assert blink.max() > 0.8
    eye_deg = np.degrees([np.linalg.norm(f.poses[layout.joint_slice("L_Eye")]) for f, _ in got])
    assert eye_deg.max() > 1.0  # the gaze moves (saccades, drift): not the model's fixed eyes


def test_keeps_sending_the_last_frame_at_the_rate(receiver):
    s = VmcSink("127.0.0.1", receiver.port, rate_hz=20.0)
    s.open()
    try:
        s.write(frame_with(t_pose(), t_s=0.5))
        receiver.wait_for(lambda m: sum(a == "/VMC/Ext/Blend/Apply" for a, _ in m) >= 4)
    finally:
        s.close()
    st = s.stats()
    assert st["frames_sent"] == 1 and st["repeats"] >= 3 and st["send_errors"] == 0
    assert st["datagrams"] > 0


def test_datagrams_are_valid_osc_bundles_that_fit_a_1500_byte_mtu(sink):
    from pythonosc.osc_bundle import OscBundle

    f = frame_with(t_pose(), t_s=0.25)
    grams = sink.datagrams(f)
    assert len(grams) > 1 and all(len(g) <= 1200 for g in grams)
    msgs = [m for g in grams for m in OscBundle(g)]  # python-osc's own parser
    assert [m.address for m in msgs[:3]] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos"]
    assert msgs[1].params == [0.25] and msgs[-1].address == "/VMC/Ext/Blend/Apply"
    bones = [m.params for m in msgs if m.address == "/VMC/Ext/Bone/Pos"]
    assert [b[0] for b in bones] == list(UNITY_BONES)
    skel = default_skeleton()
    np.testing.assert_allclose([b[1:4] for b in bones[1:]], skel.offsets_m[1:] * [-1, 1, 1], atol=1e-6)
    np.testing.assert_allclose(bones[0][1:4], skel.rest_joints_m[0] * [-1, 1, 1], atol=1e-6)  # trans = 0


def test_cli_options_and_bad_values():
    p = argparse.ArgumentParser()
    avatar.add_arguments(p)
    (s,) = avatar.from_args(p.parse_args(["--vmc"]))
    assert (s.host, s.port, s.rate_hz) == ("127.0.0.1", 39539, 30.0)
    (s,) = avatar.from_args(p.parse_args(["--vmc", "192.168.1.20:39540", "--vmc-fps", "60"]))
    assert (s.host, s.port, s.rate_hz) == ("192.168.1.20", 39540, 60.0)
    with pytest.raises(InputError, match="--vmc-fps"):
        avatar.from_args(p.parse_args(["--vmc", "--vmc-fps", "0"]))
    with pytest.raises(InputError, match="--vmc"):
        avatar.from_args(p.parse_args(["--vmc", "nohost:notaport"]))
