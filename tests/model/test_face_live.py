"""The face stage (speechact.model.face_live): visemes from vowels, blinks at the literature's
rates and durations, bounded gaze, streaming = offline, and a robot mouth that uses its range in
speech and closes in silence -- on real speech (BEAT2, LibriVox) and espeak-ng vowels."""

from __future__ import annotations

import math
import shutil
import subprocess

import numpy as np
import pytest
import soundfile as sf

from speechact.driver.audio import load_audio_16k
from speechact.frame import VISEME_NAMES
from speechact.model import face_live
from speechact.model.body import layout
from speechact.model.face_live import FaceLive, face_arrays
from speechact.model.runtime import DEFAULT_MODEL_DIR, MotionEngine, generate_offline, open_runner
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.retarget_robot.retarget import Retargeter
from tests.conftest import DATA, LIBRIVOX, TAKE1, TAKE2
from tests.model.streaming import push_in_blocks

FPS = layout.MOTION_FPS
SPEECH_CLIPS = (
    TAKE1.with_suffix(".wav"),
    TAKE2.with_suffix(".wav"),
    DATA / "2_scott_0_3_3_s10-20.wav",
    LIBRIVOX,
)
L_EYE = layout.joint_slice("L_Eye")
R_EYE = layout.joint_slice("R_Eye")


@pytest.fixture(scope="module")
def runner():
    return open_runner(DEFAULT_MODEL_DIR)


def _zeros_poses(frames: int) -> np.ndarray:
    return np.zeros((frames, layout.POSE_DIM), np.float32)


def _yaw_pitch(rotvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gaze yaw (toward +x, the body's left) and pitch (down) of eye rotations (..., 3)."""
    from scipy.spatial.transform import Rotation

    g = Rotation.from_rotvec(np.reshape(rotvec, (-1, 3))).apply([0.0, 0.0, 1.0])
    return np.arctan2(g[:, 0], g[:, 2]), np.arcsin(np.clip(-g[:, 1], -1, 1))


def _onsets(closure: np.ndarray) -> np.ndarray:
    """Frames where a blink starts (closure leaves 0)."""
    c = closure > 0
    return np.flatnonzero(c & ~np.concatenate([[False], c[:-1]]))


def _runs(closure: np.ndarray) -> list[int]:
    """Lengths (frames) of the blinks (runs of closure > 0)."""
    c = np.concatenate([[0], (closure > 0).astype(int), [0]])
    d = np.diff(c)
    return (np.flatnonzero(d == -1) - np.flatnonzero(d == 1)).tolist()


# -- visemes ---------------------------------------------------------------------------------


def _espeak_vowel(tmp_path, phoneme: str) -> np.ndarray:
    """A sustained vowel from espeak-ng (phoneme input), resampled to 16 kHz."""
    from scipy.signal import resample_poly

    wav = tmp_path / f"vowel_{phoneme.replace(':', '')}.wav"
    subprocess.run(
        ["espeak-ng", "-v", "en-us", "-s", "80", "-w", str(wav), f"[[{phoneme * 3}]]"],
        check=True,
        timeout=30,
        capture_output=True,
    )
    x, rate = sf.read(wav, dtype="float32")
    g = math.gcd(16000, rate)
    return resample_poly(x, 16000 // g, rate // g).astype(np.float32)


@pytest.mark.skipif(shutil.which("espeak-ng") is None, reason="espeak-ng not installed (CI installs it)")
@pytest.mark.parametrize(
    ("phoneme", "viseme"), [("A:", "A"), ("i:", "I"), ("u:", "U"), ("E", "E"), ("o:", "O")]
)
def test_sustained_vowels_give_their_viseme(tmp_path, phoneme, viseme):
    x = _espeak_vowel(tmp_path, phoneme)
    frames = x.shape[0] * FPS // 16000
    out = face_arrays(x, _zeros_poses(frames), None)
    v = out["visemes"]
    voiced = v.sum(axis=1) > 0.3
    assert voiced.sum() >= 15, f"{phoneme}: only {voiced.sum()} of {frames} frames voiced"  # 0.5 s
    mean = v[voiced].mean(axis=0)
    k = VISEME_NAMES.index(viseme)
    assert np.argmax(mean) == k and mean[k] > 0.45, dict(zip(VISEME_NAMES, mean.round(2)))
    assert ((v >= 0) & (v <= 1)).all()


def test_visemes_vary_in_real_speech_and_are_zero_in_silence():
    x = load_audio_16k(TAKE1.with_suffix(".wav"))
    frames = x.shape[0] * FPS // 16000
    v = face_arrays(x, _zeros_poses(frames), None)["visemes"]
    lead = np.argmax(v[v.sum(axis=1) > 0.3], axis=1)
    share = np.bincount(lead, minlength=5) / lead.shape[0]
    assert (share > 0.02).sum() >= 4, dict(zip(VISEME_NAMES, share.round(3)))  # not only A
    # In words the mouth shapes change from frame to frame: the leading viseme changes often.
    assert np.mean(lead[1:] != lead[:-1]) > 0.05
    silent = face_arrays(np.zeros(16000 * 2, np.float32), _zeros_poses(60), None)["visemes"]
    assert not silent.any()


# -- blinks ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("speech_prob", "rate"),
    [
        (0.0, 17.0),  # Bentivoglio et al. 1997: mean 17 /min at rest
        (1.0, 26.0),  # and 26 /min in conversation
    ],
)
def test_blink_rate_and_duration_over_a_long_clip(speech_prob, rate):
    assert rate == (
        face_live.BLINK_RATE_SPEAKING_PER_MIN if speech_prob else face_live.BLINK_RATE_REST_PER_MIN
    )
    minutes = 8
    frames = minutes * 60 * FPS
    face = FaceLive(seed=3)
    face.feed(np.zeros(frames * 16000 // FPS + 1000, np.float32))  # the rate needs no audio
    closure = np.array([face.frame(np.zeros(layout.POSE_DIM), speech_prob)[1][0] for _ in range(frames)])
    blinks = _onsets(closure).shape[0] / minutes
    # A renewal process with a mean interval of 60/rate s and a coefficient of variation < 0.6:
    # over 8 minutes (~140-210 blinks) the count's spread is ~ +-5 %; 20 % is a safe bound that
    # still separates rest (17) from conversation (26).
    assert abs(blinks - rate) < 0.2 * rate, f"{blinks:.1f} blinks/min, the literature's mean is {rate}"
    durations_s = np.array(_runs(closure)) / FPS
    # 100-400 ms (module constants' sources), sampled at 30 fps: within one frame of the range.
    assert durations_s.min() >= 0.1 - 1 / FPS and durations_s.max() <= 0.4, durations_s
    assert closure.max() > 0.9 and closure.min() == 0.0
    intervals_s = np.diff(_onsets(closure)) / FPS
    assert intervals_s.min() >= face_live.BLINK_MIN_INTERVAL_S - 1 / FPS


def test_blinks_wait_while_the_head_turns_fast():
    """Head turns of 0.4 s at 3 rad/s every 1.6 s: no blink may start during them (the wait is at
    most BLINK_MAX_POSTPONE_S = 0.5 s, longer than a turn), but blinks still happen."""
    frames = 4 * 60 * FPS
    period, fast = int(1.6 * FPS), int(0.4 * FPS)
    yaw = np.zeros(frames)
    for n in range(1, frames):
        moving = n % period < fast
        yaw[n] = yaw[n - 1] + (0.1 if (n // period) % 2 == 0 else -0.1) * moving  # 3 rad/s
    poses = _zeros_poses(frames)
    poses[:, layout.joint_slice("Neck")] = np.stack([0 * yaw, yaw, 0 * yaw], axis=1)
    speed = np.concatenate([[0.0], np.abs(np.diff(yaw)) * FPS])
    face = FaceLive(seed=1)
    face.feed(np.zeros(frames * 16000 // FPS + 1000, np.float32))
    closure = np.array([face.frame(poses[n], 0.0)[1][0] for n in range(frames)])
    starts = _onsets(closure)
    assert starts.shape[0] > 20
    assert not (speed[starts] > face_live.HEAD_FAST_RAD_S).any(), starts[speed[starts] > 1.5]
    # Without the turns some of those blinks would have started inside them.
    still = FaceLive(seed=1)
    still.feed(np.zeros(frames * 16000 // FPS + 1000, np.float32))
    ref = np.array([still.frame(np.zeros(layout.POSE_DIM), 0.0)[1][0] for _ in range(frames)])
    assert (speed[_onsets(ref)] > face_live.HEAD_FAST_RAD_S).any()


# -- gaze ------------------------------------------------------------------------------------


def test_gaze_is_bounded_saccades_toward_the_listener_and_drifts():
    rng = np.random.default_rng(0)
    frames = 3 * 60 * FPS
    # A head that wanders widely (up to ~0.9 rad from the listener), plus the real take's motion.
    poses = _zeros_poses(frames)
    t = np.arange(frames) / FPS
    poses[:, layout.joint_slice("Neck")] = np.stack(
        [0.5 * np.sin(t / 3.0), 0.8 * np.sin(t / 5.0 + 1.0), 0.2 * np.sin(t / 7.0)], axis=1
    )
    poses[:, layout.joint_slice("Head")] = 0.1 * rng.standard_normal((frames, 3)).cumsum(0).clip(-3, 3)
    face = FaceLive(seed=2)
    face.feed(np.zeros(frames * 16000 // FPS + 1000, np.float32))
    eyes = np.array([face.frame(poses[n], 0.0)[3] for n in range(frames)])
    for eye in (eyes[:, :3], eyes[:, 3:]):
        yaw, pitch = _yaw_pitch(eye)
        eps = 1e-5  # float32 storage of the rotation vectors
        assert np.abs(yaw).max() <= face_live.EYE_YAW_MAX_RAD + eps
        assert -face_live.EYE_PITCH_UP_MAX_RAD - eps <= pitch.min()
        assert pitch.max() <= face_live.EYE_PITCH_DOWN_MAX_RAD + eps

    # A still head, listening: mostly on the listener's face (within 4 deg), saccades between
    # fixations (jumps > 1 deg) every ~0.5-2 s, and a drift between them.
    frames = 2 * 60 * FPS
    face = FaceLive(seed=2)
    face.feed(np.zeros(frames * 16000 // FPS + 1000, np.float32))
    eyes = np.array([face.frame(np.zeros(layout.POSE_DIM), 0.0)[3] for _ in range(frames)])
    yaw, pitch = _yaw_pitch(eyes[:, :3])
    verge = math.atan2(0.5 * face_live.INTERPUPILLARY_M, face_live.LISTENER_DISTANCE_M)
    off = np.hypot(yaw + verge, pitch)  # the left eye turns inwards (-yaw) by the vergence
    assert np.mean(off < math.radians(4.0)) > 0.5
    step = np.hypot(np.diff(yaw), np.diff(pitch))
    saccades_per_s = np.sum(step > math.radians(1.0)) / (frames / FPS)
    assert 0.4 < saccades_per_s < 3.0, saccades_per_s
    assert 0 < np.median(step) < math.radians(0.2)  # drift: small, never frozen
    yaw_r, _ = _yaw_pitch(eyes[:, 3:])
    np.testing.assert_allclose(yaw_r - yaw, 2 * verge, atol=1e-5)  # both eyes converge on the listener


def test_the_eyes_hold_the_listener_while_the_head_turns():
    """Vestibulo-ocular reflex: a quick head turn of 10 deg is met by the eyes turning back."""
    frames = 90
    poses = _zeros_poses(frames)
    poses[45:, layout.joint_slice("Neck")] = [0.0, math.radians(10.0), 0.0]
    face = FaceLive(seed=0)
    face.feed(np.zeros(frames * 16000 // FPS + 1000, np.float32))
    eyes = np.array([face.frame(poses[n], 0.0)[3] for n in range(frames)])
    yaw, _ = _yaw_pitch(eyes[:, :3])
    change = yaw[46] - yaw[44]
    # the eyes turn back by the head's turn (less the listener estimate's slow following and
    # any saccade or drift in those two frames)
    assert -math.radians(12.0) < change < -math.radians(7.0), math.degrees(change)


# -- the engine: streaming = offline, the same for the same audio --------------------------


def test_engine_streaming_equals_offline_and_is_deterministic(runner):
    x = load_audio_16k(LIBRIVOX)
    ref = generate_offline(runner, x, seed=4)
    for blocks in ([1, 7, 5000, 13], [1600]):
        engine = MotionEngine(runner, seed=4)
        frames = push_in_blocks(engine, x, blocks)
        assert len(frames) == ref["visemes"].shape[0]
        # visemes, blinks and mouth come from the same audio samples and the same speaking
        # probabilities (equal in any blocks): the same bits
        np.testing.assert_array_equal(np.stack([f.visemes for f in frames]), ref["visemes"])
        np.testing.assert_array_equal(np.stack([f.blink for f in frames]), ref["blink"])
        np.testing.assert_array_equal(np.array([f.mouth_open for f in frames], np.float32), ref["mouth_open"])
        # the gaze follows the head, whose pose differs by float32 rounding between the chunked
        # and the whole-clip network calls: each of the 6 local rotations of the head's chain
        # moves the head by at most its own error (rotations are isometries), and the eye angles
        # are 1-Lipschitz in the head direction up to 1/cos(pitch) <= 1.2 in the bounds
        poses = np.stack([f.poses for f in frames])
        head_err = float(np.abs(poses[:, :48] - ref["poses"][:, :48]).max())
        tol = 6 * 1.2 * math.sqrt(3) * head_err + 4 * np.finfo(np.float32).eps
        eyes = np.concatenate([poses[:, L_EYE], poses[:, R_EYE]], axis=1)
        ref_eyes = np.concatenate([ref["poses"][:, L_EYE], ref["poses"][:, R_EYE]], axis=1)
        assert np.abs(eyes - ref_eyes).max() <= tol
    again = generate_offline(runner, x, seed=4)
    for key in ("visemes", "blink", "mouth_open", "poses"):
        np.testing.assert_array_equal(again[key], ref[key])
    other = generate_offline(runner, x, seed=5)
    assert not np.array_equal(other["blink"], ref["blink"])  # another seed, other blinks


# -- the robot mouth -------------------------------------------------------------------------


def _room_tone(x: np.ndarray, seconds: float) -> np.ndarray:
    """The recording's own quietest 100 ms, tiled: real background noise, no speech."""
    hop = 1600
    energy = [float(np.mean(x[i : i + hop] ** 2)) for i in range(0, x.shape[0] - hop, hop)]
    i = int(np.argmin(energy)) * hop
    return np.tile(x[i : i + hop], int(seconds * 16000 / hop))


@pytest.mark.parametrize("clip", SPEECH_CLIPS, ids=lambda p: p.stem[:24])
def test_robot_mouth_uses_its_range_in_speech_and_closes_in_silence(runner, clip):
    x = load_audio_16k(clip)
    quiet = _room_tone(x, 2.0)
    audio = np.concatenate([x, quiet, x[: 16000 * 3]])
    out = generate_offline(runner, audio)
    robot = load_robot(example_robot_path("dxl_upper_body"))
    mouth = robot.joint_names.index("mouth")
    joint = robot.joints[mouth]
    rt = Retargeter(robot)
    q = np.array([rt(p, mouth_open=float(m))[mouth] for p, m in zip(out["poses"], out["mouth_open"])])
    q = np.clip(q, joint.min_rad, joint.max_rad)  # what the safety filter's position limits keep
    used = (q - joint.min_rad) / (joint.max_rad - joint.min_rad)
    n_speech = x.shape[0] * FPS // 16000
    speech = out["speech_prob"][:n_speech] >= 0.5
    assert speech.mean() > 0.6
    assert np.percentile(used[:n_speech][speech], 95) >= 0.70
    # it talks: it closes between syllables too, not only at the end
    assert np.percentile(used[:n_speech][speech], 10) < 0.35
    # silence: from 0.3 s into the room tone (the closing) to its end, closed
    a, b = n_speech + int(0.3 * FPS), n_speech + int(2.0 * FPS)
    assert np.percentile(used[a:b], 95) <= 0.05 and used[a:b].max() <= 0.15, used[a:b].round(2)
    # digital silence too
    z = generate_offline(runner, np.zeros(16000 * 2, np.float32))
    assert z["mouth_open"].max() == 0.0


def test_the_mouth_follows_the_words(runner):
    """BEAT2's word alignment: the mouth is open in words, nearly shut in pauses > 0.3 s."""
    x = load_audio_16k(TAKE1.with_suffix(".wav"))
    out = generate_offline(runner, x)
    words = np.loadtxt(TAKE1.with_suffix(".words.tsv"), delimiter="\t", usecols=(0, 1), skiprows=1)
    t = (np.arange(out["mouth_open"].shape[0]) + 0.5) / FPS
    in_word = np.zeros(t.shape[0], bool)
    for start, end in words:
        in_word |= (t >= start) & (t < end)
    m = out["mouth_open"]
    assert np.percentile(m[in_word], 95) >= 0.7
    assert m[in_word].mean() > 2 * m[~in_word].mean()


def test_robot_mouth_without_a_face_stage_follows_the_jaw():
    from speechact.driver.sinks.robot import frame_targets
    from speechact.frame import MotionFrame

    robot = load_robot(example_robot_path("dxl_upper_body"))
    mouth = robot.joint_names.index("mouth")
    rt = Retargeter(robot)
    p = np.zeros(layout.POSE_DIM)
    p[layout.JAW] = [0.1, 0.0, 0.0]
    scale = robot.joints[mouth].scale
    assert rt(p)[mouth] == pytest.approx(scale * 0.1)
    assert rt(p, mouth_open=0.5)[mouth] == pytest.approx(scale * 0.5 * 0.3)
    # the robot sink's per-frame targets take the frame's mouth openness when it has one
    frame = MotionFrame(0.0, p, np.zeros(3), np.zeros(layout.EXPRESSION_DIM))
    assert frame_targets(rt, frame)[mouth] == pytest.approx(scale * 0.1)
    frame = MotionFrame(0.0, p, np.zeros(3), np.zeros(layout.EXPRESSION_DIM), mouth_open=0.0)
    assert frame_targets(rt, frame)[mouth] == 0.0
