"""Idle in non-speech and gestures that follow the voice (speechact.model.idle) through the engine.

Unit checks of the pieces by hand (quaternions, envelope, loudness gain, the idle player), then
the bundled model on shipped speech: the room-noise clip of ``speechact eval --noise-test``
(non-speech settles into a live idle, never a statue; speech keeps gesturing), resumption at
speech onsets, the expressiveness scale, loudness following, the jaw, and offline = streaming.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from speechact.driver.audio import load_audio_16k
from speechact.errors import InputError
from speechact.model import evaluate, idle, metrics
from speechact.model.body import layout
from speechact.model.body.models import load_body_model
from speechact.model.runtime import DEFAULT_MODEL_DIR, MotionEngine, generate_offline, open_runner
from tests.conftest import DATA, LIBRIVOX
from tests.model.streaming import push_in_blocks

UNSEEN = DATA / "2_scott_0_3_3_s10-20.wav"
FPS = layout.MOTION_FPS
W_M = 4  # the bundled model's code window (frames)


@pytest.fixture(scope="module")
def body():
    return load_body_model()


def _joints(body, poses):
    return body.joints(poses, np.zeros((poses.shape[0], 3)), np.zeros(10))


@pytest.fixture(scope="module")
def runner():
    return open_runner(DEFAULT_MODEL_DIR)


@pytest.fixture(scope="module")
def unseen():
    return load_audio_16k(UNSEEN)


@pytest.fixture(scope="module")
def noise_clip(unseen):
    return evaluate.room_noise_clip(unseen)


@pytest.fixture(scope="module")
def noise_runs(runner, noise_clip, body):
    clip, _ = noise_clip
    out = {}
    for name, kw in (("after", {}), ("before", {"idle": False})):
        m = generate_offline(runner, clip, **kw)
        out[name] = (m, _joints(body, m["poses"]))
    return out


# --- pieces ----------------------------------------------------------------------------------


def test_quaternion_helpers_match_scipy():
    rng = np.random.default_rng(0)
    aa = rng.normal(0, 1.2, (200, 3))
    aa[:3] = [[0, 0, 0], [1e-9, 0, 0], [0, 0, np.pi - 1e-6]]
    q = idle.aa_to_quat(aa)
    ref = Rotation.from_rotvec(aa)
    np.testing.assert_allclose(np.abs((q * ref.as_quat()).sum(-1)), 1.0, atol=1e-12)
    back = Rotation.from_rotvec(idle.quat_to_aa(q))
    assert np.abs((back * ref.inv()).magnitude()).max() < 1e-9
    b = Rotation.from_rotvec(rng.normal(0, 0.5, (200, 3)))
    prod = idle.quat_mul(q, b.as_quat())
    np.testing.assert_allclose(np.abs((prod * (ref * b).as_quat()).sum(-1)), 1.0, atol=1e-12)
    # scale_around: 0 = base, 1 = target, 0.3 = scipy's slerp, 2 = twice the relative rotation
    base, target = ref[:50], b[:50]
    for w in (0.0, 0.3, 1.0):
        got = Rotation.from_quat(idle.scale_around(base.as_quat(), target.as_quat(), np.full(50, w)))
        want = Rotation.from_quat(
            [Slerp([0, 1], Rotation.concatenate([x, y]))(w).as_quat() for x, y in zip(base, target)]
        )
        assert (got * want.inv()).magnitude().max() < 1e-9, w
    got = Rotation.from_quat(idle.scale_around(base.as_quat(), target.as_quat(), np.full(50, 2.0)))
    rel = base.inv() * target
    want = base * Rotation.from_rotvec(2 * rel.as_rotvec())
    assert (got * want.inv()).magnitude().max() < 1e-9


def test_envelope_attack_within_one_code_window_and_release_into_idle():
    env = idle.ActivityEnvelope()
    assert [env.step(0.0) for _ in range(5)] == [0.0] * 5
    attack = [env.step(0.9) for _ in range(W_M)]
    assert attack[-1] == 1.0 and attack[W_M - 2] == 1.0  # full after 3 frames, inside the window
    assert 0 < attack[0] < attack[1] < 1
    assert env.step(0.4) == 1.0  # hysteresis: still speech between SPEECH_OFF and SPEECH_ON
    tail = [env.step(0.1) for _ in range(int(FPS * (idle.HOLD_S + idle.RELEASE_S)) + 1)]
    hold = int(round(idle.HOLD_S * FPS))
    assert tail[: hold - 1] == [1.0] * (hold - 1)  # pauses between words keep the gestures
    assert tail[-1] == 0.0 and np.all(np.diff(tail) <= 0)  # idle within HOLD_S + RELEASE_S (0.8 s)
    assert idle.HOLD_S + idle.RELEASE_S <= 1.0


def test_loudness_gain_follows_the_level_relative_to_the_speaker():
    g = idle.LoudnessGain()
    assert g.step(-20.0, speaking=False) == 1.0  # no speech heard yet: no opinion
    steady = [g.step(30.0, True) for _ in range(FPS * 5)]
    assert steady[-1] == pytest.approx(idle.GAIN_AT_RUNNING_LEVEL)
    loud = [g.step(36.0, True) for _ in range(FPS * 3)]  # 6 dB above the running level
    assert loud[-1] > steady[-1] * 1.25 and max(loud) <= idle.GAIN_MAX
    soft = [g.step(18.0, True) for _ in range(FPS * 3)]  # 12 dB below
    assert soft[-1] < steady[-1] * 0.75 and min(soft) >= idle.GAIN_MIN
    assert np.abs(np.diff(loud + soft)).max() < 0.05  # smoothed: no step changes


def test_frame_levels_are_exact_and_chunk_invariant():
    t = np.arange(16000) / 16000
    tone = (0.3 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)
    a, b = idle.frame_levels_db(tone), idle.frame_levels_db(tone * np.float32(10 ** (-12 / 20)))
    assert a.shape == (30,)
    np.testing.assert_allclose(a, 10 * np.log10(0.3**2 / 2), atol=0.05)  # a sine's mean square
    np.testing.assert_allclose(a - b, 12.0, atol=1e-4)
    assert idle.frame_levels_db(np.zeros(1600, np.float32)).max() == idle.LEVEL_FLOOR_DB
    x = np.random.default_rng(0).normal(0, 0.1, 20000).astype(np.float32)
    stream, got, i = idle.FrameLevelStream(), [], 0
    for n in [1, 7, 533, 534, 1000, 13] * 8:
        got.append(stream.feed(x[i : i + n]))
        i += n
    got.append(stream.feed(x[i:]))
    np.testing.assert_array_equal(np.concatenate(got), idle.frame_levels_db(x))


def test_bundled_library_is_real_quiet_motion_with_provenance():
    lib = idle.IdleLibrary.load()
    assert 10 * FPS <= sum(lib.lengths) <= 60 * FPS
    assert "BEAT2" in lib.provenance["dataset"] and lib.provenance["segments"]
    assert {s["take"] for s in lib.provenance["segments"]} <= {"2_scott_0_1_1", "2_scott_0_2_2"}
    for q in lib.quats:
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)


def test_idle_is_a_function_of_frame_and_seed_only(body):
    lib = idle.IdleLibrary.load()
    g = idle.IdleGenerator(lib, seed=3)
    n = 2 * g.cycle_frames + 50  # across two cycle boundaries
    whole_q, whole_h = g.pose(0, n)
    fresh = idle.IdleGenerator(lib, seed=3)
    parts = [fresh.pose(a, min(37, n - a)) for a in range(0, n, 37)]
    np.testing.assert_array_equal(np.concatenate([p[0] for p in parts]), whole_q)
    np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), whole_h)
    late = idle.IdleGenerator(lib, seed=3).pose(n - 10, 10)  # starting late: same frames
    np.testing.assert_array_equal(late[0], whole_q[-10:])
    other = idle.IdleGenerator(lib, seed=4).pose(0, n)[0]
    assert np.abs(other - whole_q).max() > 1e-3
    # alive and smooth: no frame still, no jump (crossfades included)
    j = _joints(body, idle.quat_to_aa(whole_q).reshape(n, -1).astype(np.float32))
    v = metrics.summed_speed(j)
    assert v.min() > metrics.FREEZE_SPEED_M_S, v.min()
    assert v.mean() < 0.5 and v.max() < 1.5, (v.mean(), v.max())


def test_bad_library_files_are_one_line_errors(tmp_path):
    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="x.npz: not a readable"):
        idle.IdleLibrary.load(bad)
    np.savez(bad, poses=np.zeros((100, 165), np.float32), fps=np.array(30))
    with pytest.raises(InputError, match="x.npz: missing key 'trans_y_m'"):
        idle.IdleLibrary.load(bad)
    np.savez(
        bad,
        poses=np.zeros((100, 165), np.float32),
        trans_y_m=np.zeros(100, np.float32),
        segment_starts=np.array([0, 10, 100]),
        fps=np.array(30),
    )
    with pytest.raises(InputError, match="x.npz: key 'segment_starts'"):
        idle.IdleLibrary.load(bad)
    with pytest.raises(InputError, match="not found"):
        idle.IdleLibrary.load(tmp_path / "missing.npz")


def test_expressiveness_is_checked(runner):
    for bad in (-0.1, 2.5, float("nan"), True):
        with pytest.raises(InputError, match="expressiveness"):
            MotionEngine(runner, expressiveness=bad)
    with pytest.raises(InputError, match="needs idle"):
        generate_offline(runner, np.zeros(16000, np.float32), idle=False, expressiveness=0.5)


# --- the bundled model on shipped speech -----------------------------------------------------


def test_room_noise_settles_into_a_live_idle_and_speech_keeps_gesturing(noise_clip, noise_runs):
    """The issue's goals: every non-speech stretch (after 1 s) <= 1/3 of speech and >= 0.015 m/s,
    never a statue; speech >= 0.7 m/s. Without the idle stage (before) pink noise and keyboard
    clicks gesture at ~0.65-0.85 of speech and digital silence freezes."""
    _, parts = noise_clip
    for name in ("after", "before"):
        _, j = noise_runs[name]
        r = evaluate.noise_test_speeds(j, parts)
        stretches = [p for p in r["parts"] if p["kind"] != "speech"]
        ok = (
            r["speech_speed_m_s"] >= 0.7
            and r["worst_stretch_to_speech_ratio"] <= 1 / 3
            and r["stillest_stretch_m_s"] >= metrics.FREEZE_SPEED_M_S
            and max(p["longest_still_s"] for p in stretches) == 0.0
        )
        assert ok == (name == "after"), (name, r)


def test_gestures_resume_within_one_code_window_of_speech_onset(noise_clip, noise_runs):
    m, j = noise_runs["after"]
    _, parts = noise_clip
    prob, w = m["speech_prob"], m["gesture_weight"]
    v = metrics.summed_speed(j)
    onsets = 0
    for a, b in metrics.runs(prob < idle.SPEECH_ON):
        if b - a < FPS * 2 or b >= prob.shape[0] - W_M:
            continue  # only onsets after a settled idle
        onsets += 1
        assert w[a + FPS : b].max() < 1e-6  # idle before (after the 0.8 s release)
        # full activity by the 3rd speech frame: w then equals the loudness gain alone
        env = idle.ActivityEnvelope()
        levels = [env.step(p) for p in prob[b - 10 : b + W_M]]
        assert levels[10 + W_M - 2] == 1.0
        assert w[b + W_M - 2] >= idle.GAIN_MIN
        idle_speed = v[b - FPS : b].mean()
        assert v[b + W_M : b + 4 * W_M].mean() > 2 * idle_speed
    assert onsets >= 4


def test_expressiveness_scales_gesture_amplitude_not_timing(runner, unseen, body):
    runs = {e: generate_offline(runner, unseen, expressiveness=e) for e in (0.0, 0.5, 1.0)}
    j = {e: _joints(body, m["poses"]) for e, m in runs.items()}
    speech = runs[1.0]["speech_prob"] >= 0.5
    amp = {
        e: np.linalg.norm(j[e][:, metrics.HEAD_ARM_INDEX] - j[0.0][:, metrics.HEAD_ARM_INDEX], axis=-1).mean(
            1
        )
        for e in (0.5, 1.0)
    }
    ratio = amp[0.5][speech].mean() / amp[1.0][speech].mean()
    assert 0.4 <= ratio <= 0.6, ratio
    assert np.corrcoef(amp[0.5], amp[1.0])[0, 1] > 0.95  # the same strokes at the same frames
    for e in (0.0, 0.5):
        np.testing.assert_array_equal(runs[e]["speech_prob"], runs[1.0]["speech_prob"])
        np.testing.assert_allclose(runs[e]["gesture_weight"], e * runs[1.0]["gesture_weight"], rtol=1e-6)
    # 0 = idle only: the body is the idle's whatever the audio (the jaw still follows the face)
    quiet = generate_offline(runner, unseen * 0.1, expressiveness=0.0)
    body_cols = np.r_[0:66, 75:165]
    np.testing.assert_allclose(quiet["poses"][:, body_cols], runs[0.0]["poses"][:, body_cols], atol=1e-6)


def test_quieter_speech_gives_smaller_motion(runner, unseen, body):
    """The same clip with its second half 12 dB down: less motion there (the raw model barely
    reacts: its speed drops ~4 %)."""
    half = unseen.shape[0] // 2
    soft = unseen.copy()
    soft[half:] *= 10 ** (-12 / 20)

    def second_half_speed(x, **kw):
        m = generate_offline(runner, x, **kw)
        v = metrics.summed_speed(_joints(body, m["poses"]))
        sp = m["speech_prob"] >= 0.5
        h = v.shape[0] // 2
        return v[h:][sp[h:]].mean()

    assert second_half_speed(soft) < 0.85 * second_half_speed(unseen)
    assert second_half_speed(soft, idle=False) > 0.85 * second_half_speed(unseen, idle=False)


def test_jaw_is_near_closed_in_non_speech(noise_clip, noise_runs):
    m, _ = noise_runs["after"]
    _, parts = noise_clip
    jaw = np.linalg.norm(m["poses"][:, layout.JAW], axis=1)
    for p in parts:
        if p["kind"] != "speech":
            a, b = int(round(p["start_s"] * FPS)) + FPS, int(round(p["end_s"] * FPS))
            # 0.04 rad: the real take's 95th percentile while speaking (tests/data, 2_scott_0_1_1)
            assert jaw[a:b].mean() < 0.04, (p["kind"], jaw[a:b].mean())


@pytest.mark.parametrize("kw", [{}, {"expressiveness": 0.5, "seed": 7}])
def test_streaming_in_any_blocks_equals_offline_with_the_idle(runner, kw):
    """LibriVox (5.3 s, not a whole number of windows) in odd blocks; speech_prob per frame."""
    x = load_audio_16k(LIBRIVOX)
    x = np.concatenate([x[:40000], np.zeros(40000, np.float32), x[40000:]])  # a 2.5 s pause inside
    ref = generate_offline(runner, x, **kw)
    assert ref["gesture_weight"].min() == 0.0 and ref["gesture_weight"].max() > 0.3
    for blocks in ([1, 7, 5000, 13], [1600]):
        engine = MotionEngine(runner, **kw)
        frames = push_in_blocks(engine, x, blocks)
        assert [f.index for f in frames] == list(range(ref["poses"].shape[0]))
        np.testing.assert_array_equal([f.speech_prob for f in frames], ref["speech_prob"])
        np.testing.assert_allclose(np.stack([f.poses for f in frames]), ref["poses"], atol=2e-5)
        np.testing.assert_allclose(np.stack([f.trans for f in frames]), ref["trans"], atol=2e-6)
        stats = engine.stats()
        assert stats["speech_frames"] == int((ref["speech_prob"] >= 0.5).sum())
        assert stats["expressiveness"] == kw.get("expressiveness", 1.0)
