"""Metrics against cases computed by hand, and on the real BEAT2 slices."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from speechact.errors import InputError
from speechact.model import evaluate, metrics
from speechact.model.body import layout
from speechact.model.body.models import SmplxFileBody, load_body_model
from speechact.model.data.motion import load_motion_npz, load_wav_16k
from tests.conftest import TAKE1, TAKE2

FPS = metrics.MOTION_FPS


def make_fake_smplx_npz(path: Path, n_verts: int = 120, seed: int = 0) -> Path:
    """A tiny file in the SMPL-X .npz layout (random geometry, not a body): lets the real
    body-models loader and the landmark code run in tests without the licensed model file."""
    rng = np.random.default_rng(seed)
    v = rng.normal(scale=0.05, size=(n_verts, 3)) + np.array([0.0, 1.6, 0.05])
    faces = rng.integers(0, n_verts, size=(200, 3))
    weights = np.zeros((n_verts, 55))
    weights[: n_verts // 2, layout.JOINT_INDEX["Jaw"]] = 1.0  # half the vertices move with the jaw
    weights[n_verts // 2 :, layout.JOINT_INDEX["Head"]] = 1.0
    kintree = np.stack([np.array(layout.PARENTS), np.arange(55)])
    joint2num = np.array({n: i for i, n in enumerate(layout.JOINT_NAMES)}, dtype=object)
    np.savez(
        path,
        v_template=v,
        f=faces,
        weights=weights,
        shapedirs=rng.normal(scale=1e-3, size=(n_verts, 3, 400)),
        posedirs=np.zeros((n_verts, 3, 486)),
        J_regressor=np.full((55, n_verts), 1.0 / n_verts),
        kintree_table=kintree,
        hands_meanl=np.zeros(45),
        hands_meanr=np.zeros(45),
        joint2num=joint2num,
        lmk_faces_idx=rng.integers(0, 200, 51),
        lmk_bary_coords=rng.dirichlet(np.ones(3), 51),
        dynamic_lmk_faces_idx=rng.integers(0, 200, (79, 17)),
        dynamic_lmk_bary_coords=rng.dirichlet(np.ones(3), (79, 17)),
    )
    return path


# --- kinetic features and FID_k ---------------------------------------------------------------


def test_kinetic_features_three_frames_by_hand():
    # one joint moving up: y = 0, 1, 3 m at 1 fps. Backward differences 1, 2 -> both windowed
    # velocities are (1 + 2) / 2 = 1.5 m/s, so KE_v = 2.25, KE_h = 0; one second difference
    # (2 - 1) = 1 m/s^2 -> EE = 1.
    x = np.zeros((3, 1, 3))
    x[:, 0, 1] = [0.0, 1.0, 3.0]
    np.testing.assert_allclose(metrics.kinetic_features(x, fps=1.0), [0.0, 2.25, 1.0], atol=1e-12)


def test_kinetic_features_constant_velocity_and_constant_acceleration():
    t = np.arange(40) / FPS
    x = np.zeros((40, 2, 3))
    x[:, 0] = np.outer(t, [0.3, -0.4, 1.2])  # constant velocity (m/s)
    x[:, 1, 1] = 0.5 * 2.0 * t**2  # constant acceleration 2 m/s^2 upwards
    f = metrics.kinetic_features(x).reshape(2, 3)
    np.testing.assert_allclose(f[0], [0.3**2 + 1.2**2, 0.4**2, 0.0], atol=1e-9)
    assert f[1, 2] == pytest.approx(2.0, rel=1e-9)


def test_kinetic_features_do_not_depend_on_where_the_body_stands():
    # The operator-precedence slip (x_k - x_{k-1} / dt) would make EE grow with the offset.
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(scale=0.01, size=(60, 5, 3)), axis=0)
    np.testing.assert_allclose(
        metrics.kinetic_features(x + np.array([100.0, -50.0, 7.0])), metrics.kinetic_features(x), rtol=1e-6
    )


def test_frechet_distance_of_1d_gaussians_by_hand():
    # N(0, 1) vs N(2, 4): (0 - 2)^2 + 1 + 4 - 2 sqrt(1 * 4) = 5
    assert metrics.frechet_distance(np.zeros(1), np.eye(1), np.full(1, 2.0), 4 * np.eye(1)) == pytest.approx(
        5.0, abs=1e-5
    )


def test_fid_of_a_set_against_itself_is_zero_and_grows_with_shift():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(400, 4))
    assert metrics.fid_k(a, a) < 1e-6
    # shifting every feature by d moves only the mean: FID = F d^2 (covariance unchanged)
    for d in (0.5, 1.0, 2.0):
        assert metrics.fid_k(a, a + d, normalize=False) == pytest.approx(4 * d**2, rel=1e-6, abs=1e-5)
    grows = [metrics.fid_k(a, a + d) for d in (0.0, 0.25, 0.5, 1.0, 2.0)]
    assert all(x < y for x, y in zip(grows, grows[1:]))


def test_fid_with_fewer_samples_than_features_still_self_zero():
    a = np.random.default_rng(2).normal(size=(10, 50))  # rank-deficient covariance
    assert metrics.fid_k(a, a) < 1e-3
    assert metrics.fid_k(a, a + 1.0) > 10.0


def test_fid_needs_two_samples():
    with pytest.raises(ValueError, match="at least 2"):
        metrics.fid_k(np.zeros((1, 3)), np.zeros((5, 3)))


# --- BeatAlign ---------------------------------------------------------------------------------


def test_beat_align_score_by_hand():
    beats = np.array([1.0, 2.0, 3.0])
    assert metrics.beat_align_score(beats, beats) == pytest.approx(1.0)
    prev = 1.0
    for d in (0.05, 0.1, 0.2, 0.3, 0.45):  # every onset d seconds from its beat
        s = metrics.beat_align_score(beats + d, beats)
        assert s == pytest.approx(np.exp(-(d**2) / (2 * metrics.BEAT_SIGMA_S**2)))
        assert s < prev
        prev = s
    assert metrics.beat_align_score(np.array([1.0]), np.zeros(0)) == 0.0
    assert metrics.beat_align_score(np.zeros(0), beats) is None


def _oscillating_upper_body(seconds: float = 6.0) -> np.ndarray:
    """Upper-body joints move at speed 1 + 0.5 cos(2 pi t) m/s: minima (0.5 x mean) at t = k + 0.5 s."""
    t = np.arange(int(seconds * FPS)) / FPS
    x = np.zeros((t.shape[0], layout.NUM_JOINTS, 3))
    x[:, metrics.UPPER_BODY_INDEX, 0] = (t + 0.5 * np.sin(2 * np.pi * t) / (2 * np.pi))[:, None]
    return x


def test_motion_beats_sit_at_speed_minima():
    j = _oscillating_upper_body()
    beats = metrics.beat_align(j, onsets_s=np.array([0.5]))["motion_beats_s"]
    np.testing.assert_allclose(beats, np.arange(6) + 0.5, atol=1.0 / FPS)


def test_beat_align_is_one_on_beats_and_falls_as_onsets_drift():
    j = _oscillating_upper_body()
    on_beats = np.arange(6) + 0.5
    assert metrics.beat_align(j, onsets_s=on_beats)["score"] == pytest.approx(1.0)
    scores = [metrics.beat_align(j, onsets_s=on_beats + d)["score"] for d in (0.0, 0.1, 0.2, 0.35, 0.5)]
    assert all(x > y for x, y in zip(scores, scores[1:]))
    assert scores[2] == pytest.approx(np.exp(-(0.2**2) / (2 * 0.3**2)), abs=1e-9)


def test_still_motion_has_no_beats():
    r = metrics.beat_align(np.zeros((90, 55, 3)), onsets_s=np.array([0.5, 1.0]))
    assert r["score"] == 0.0 and r["motion_beats_s"].size == 0


def test_audio_onsets_find_clicks():
    sr = metrics.AUDIO_SAMPLE_RATE_HZ
    y = np.zeros(4 * sr, dtype=np.float32)
    clicks = np.array([0.5, 1.25, 2.0, 3.1])
    for c in clicks:
        i = int(c * sr)
        y[i : i + 160] = np.hanning(160) * np.sin(2 * np.pi * 1000 * np.arange(160) / sr)
    on = metrics.audio_onsets_s(y)
    # librosa's default peak picking at hop 512 / 16 kHz has no wait, so a click can give two
    # onsets one hop apart: every click has an onset near it, and every onset is near a click
    near = 2 * metrics.ONSET_HOP_SAMPLES / sr
    assert np.abs(on[:, None] - clicks[None]).min(0).max() < near
    assert np.abs(on[:, None] - clicks[None]).min(1).max() < near
    assert metrics.audio_onsets_s(np.zeros(sr)).size == 0


# --- diversity ----------------------------------------------------------------------------------


def test_div_in_by_hand():
    # frames A A B B with |A - B| = 1 m at every joint: 4 of the 6 frame pairs differ -> 4/6
    x = np.zeros((4, 3, 3))
    x[2:, :, 2] = 1.0
    assert metrics.div_in(x) == pytest.approx(4 / 6)
    assert metrics.div_in(np.ones((10, 3, 3))) == 0.0


def test_div_out_by_hand():
    a = np.random.default_rng(3).normal(size=(20, 5, 3))
    assert metrics.div_out([a, a.copy(), a.copy()]) == 0.0
    assert metrics.div_out([a, a + np.array([3.0, 4.0, 0.0])]) == pytest.approx(5.0)
    # offsets 0, 1, 3 m along x: pair distances 1, 3, 2 -> mean 2
    assert metrics.div_out([a, a + [1.0, 0, 0], a + [3.0, 0, 0]]) == pytest.approx(2.0)


def test_div_out_samples_pairs_with_a_seed():
    rng = np.random.default_rng(4)
    clips = [rng.normal(size=(5, 2, 3)) for _ in range(40)]  # 780 pairs
    full = metrics.div_out(clips)
    s1 = metrics.div_out(clips, max_pairs=200, seed=7)
    assert s1 == metrics.div_out(clips, max_pairs=200, seed=7)
    assert s1 == pytest.approx(full, rel=0.05)
    with pytest.raises(ValueError, match="one shape"):
        metrics.div_out([clips[0], clips[1][:3]])


# --- face ---------------------------------------------------------------------------------------


def test_ld_lvd_on_parameters_by_hand():
    rng = np.random.default_rng(5)
    gt = {"poses": rng.normal(size=(30, 165)) * 0.1, "expressions": rng.normal(size=(30, 100))}
    same = metrics.face_metrics(gt, gt)
    assert same["ld"] == 0.0 and same["lvd"] == 0.0 and same["space"].startswith("params(")
    c = np.zeros(103)
    c[0], c[3] = 0.3, 0.4  # jaw x by 0.3 rad, first expression by 0.4: |c| = 0.5
    shifted = {"poses": gt["poses"].copy(), "expressions": gt["expressions"].copy()}
    shifted["poses"][:, 66] += 0.3
    shifted["expressions"][:, 0] += 0.4
    f = metrics.face_metrics(shifted, gt)
    assert f["ld"] == pytest.approx(0.5) and f["lvd"] == pytest.approx(0.0, abs=1e-12)
    ramp = {"poses": gt["poses"].copy(), "expressions": gt["expressions"].copy()}
    ramp["expressions"][:, 1] += 0.01 * np.arange(30)  # 0.01 per frame = 0.3 per s
    assert metrics.face_metrics(ramp, gt)["lvd"] == pytest.approx(0.3)


def test_smplx_face_landmarks_from_a_model_file(tmp_path):
    body = SmplxFileBody(make_fake_smplx_npz(tmp_path / "SMPLX_FAKE.npz"))
    face = metrics.SmplxFaceLandmarks(body)
    assert face.parts == ["jaw_line:17", "lips:20"] and face.num_landmarks == 37
    t = 6
    gt = {"poses": np.zeros((t, 165)), "expressions": np.zeros((t, 100)), "betas": np.zeros(300)}
    same = metrics.face_metrics(gt, gt, face)
    assert same["ld"] == 0.0 and same["lvd"] == 0.0
    assert same["space"] == "smplx_landmarks(jaw_line:17+lips:20)" and same["ld_unit"] == "mm"
    jaw = {"poses": gt["poses"].copy(), "expressions": gt["expressions"]}
    jaw["poses"][:, 66] = 0.3  # open the jaw
    assert metrics.face_metrics(jaw, gt, face)["ld"] > 0.1
    expr = {"poses": gt["poses"], "expressions": gt["expressions"].copy()}
    expr["expressions"][:, 3] = 2.0
    assert metrics.face_metrics(expr, gt, face)["ld"] > 0.01


def test_smplx_face_landmarks_reject_unusable_files(tmp_path):
    good = make_fake_smplx_npz(tmp_path / "SMPLX_FAKE.npz")
    with np.load(good, allow_pickle=True) as z:
        data = {k: z[k] for k in z.files}
    old = dict(data, shapedirs=data["shapedirs"][:, :, :20])  # the 2019 release: 10 shape + 10 expression
    np.savez(tmp_path / "old.npz", **old)
    with pytest.raises(InputError, match="SMPLX_NEUTRAL_2020"):
        metrics.SmplxFaceLandmarks(SmplxFileBody(tmp_path / "old.npz"))
    no_lmk = {k: v for k, v in data.items() if k != "lmk_faces_idx"}
    np.savez(tmp_path / "nolmk.npz", **no_lmk)
    with pytest.raises(InputError, match="lmk_faces_idx"):
        metrics.SmplxFaceLandmarks(SmplxFileBody(tmp_path / "nolmk.npz"))
    with pytest.raises(InputError, match="SmplxFileBody"):
        metrics.SmplxFaceLandmarks(load_body_model())


# --- real BEAT2 slices ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real():
    body = load_body_model()
    out = {}
    for take in (TAKE1, TAKE2):
        m = evaluate.Motion.from_dict(load_motion_npz(take.with_suffix(".npz")))
        audio = load_wav_16k(take.with_suffix(".wav"))
        out[take.name] = (evaluate.joints_of(body, m), audio)
    return out


def test_real_kinetic_fid_floor_and_other_take(real):
    (j1, _), (j2, _) = real[TAKE1.name], real[TAKE2.name]
    wins = metrics.windows(j1.shape[0], 60, 15)
    f1 = np.stack([metrics.kinetic_features(j1[w]) for w in wins])
    f2 = np.stack([metrics.kinetic_features(j2[w]) for w in wins])
    f1_moved = np.stack([metrics.kinetic_features(j1[w] + np.array([2.0, 0.0, -3.0])) for w in wins])
    assert metrics.fid_k(f1, f1) < 1e-3
    assert metrics.fid_k(f1, f1_moved) < 1e-3  # standing elsewhere is the same motion
    assert metrics.fid_k(f1, f2) > 100 * max(metrics.fid_k(f1, f1), 1e-3)


def test_real_beat_align_is_in_range_with_plausible_counts(real):
    j, audio = real[TAKE1.name]
    r = metrics.beat_align(j, audio)
    assert 0.3 < r["score"] <= 1.0
    assert 3.0 < r["onsets_s"].size / 10.0 < 12.0  # speech: a few onsets per second
    assert 5 <= r["motion_beats_s"].size <= 40
    held = np.repeat(j[:1], j.shape[0], axis=0)  # one pose held still: no beats
    assert metrics.beat_align(held, onsets_s=r["onsets_s"])["score"] == 0.0


@pytest.mark.xfail(
    strict=True,
    reason="BeatAlign as defined (librosa onsets, ~6-8 per second of speech, sigma 0.3 s) cannot tell "
    "a take's own audio on this data: on slice 2_scott_0_2_2 its own audio scores 0.707, the other "
    "take's 0.768 and the reversed 0.767; on the full 60 s takes, 10 s windows prefer their own audio "
    "in 5 of 12, and longer windows do no better (issue #7); strict, so this fails if the metric "
    "starts to tell",
)
def test_real_beat_align_prefers_own_audio_on_10s_slices(real):
    for name, (j, audio) in real.items():
        other = next(a for n, (_, a) in real.items() if n != name)
        own = metrics.beat_align(j, audio)["score"]
        assert own > metrics.beat_align(j, other)["score"], name
        assert own > metrics.beat_align(j, audio[::-1].copy())["score"], name


# --- believable motion (issue #11) -------------------------------------------------------------

HEAD_ARM = [layout.JOINT_INDEX[n] for n in metrics.HEAD_ARM_JOINTS]
FLOOR = metrics.LOG_KINETIC_FLOOR


def head_arm_motion(t: int, fill) -> np.ndarray:
    """(t, 55, 3) joints, zero except the head, elbows and wrists, which get ``fill(frames)``."""
    x = np.zeros((t, layout.NUM_JOINTS, 3))
    x[:, HEAD_ARM] = fill(np.arange(t))[:, None, :]
    return x


def test_log_kinetic_features_by_hand():
    # one joint, 1 fps, y = 0, 1, 3, 6. Inner frames 1, 2: v = (3 - 0) / 2 = 1.5, (6 - 1) / 2 = 2.5;
    # a = 3 - 2 + 0 = 1, 6 - 6 + 1 = 1. KE_h = 0, KE_v = (2.25 + 6.25) / 2 = 4.25, |a||v| = 2.
    x = np.zeros((4, 1, 3))
    x[:, 0, 1] = [0.0, 1.0, 3.0, 6.0]
    np.testing.assert_allclose(
        metrics.log_kinetic_features(x, fps=1.0), np.log([0.0 + FLOOR, 4.25 + FLOOR, 2.0 + FLOOR])
    )
    # constant horizontal velocity (0.3, 0, 0.4) m/s at 30 fps: KE_h = 0.25, KE_v = 0, no acceleration
    t = np.arange(10) / FPS
    y = np.zeros((10, 1, 3))
    y[:, 0, 0], y[:, 0, 2] = 0.3 * t, 0.4 * t
    np.testing.assert_allclose(metrics.log_kinetic_features(y), np.log([0.25 + FLOOR, FLOOR, FLOOR]))


def test_log_kinetic_windows_count_and_joints():
    x = head_arm_motion(120, lambda n: np.stack([np.sin(n / 5.0), 0 * n, 0 * n], 1))
    f = metrics.log_kinetic_window_features(x)
    assert f.shape == (5, 15)  # 2 s windows every 0.5 s in 4 s: starts 0, 15, 30, 45, 60
    assert metrics.log_kinetic_window_features(x[:59]).shape == (0, 15)
    # only the head, elbows and wrists count: moving any other joint changes nothing
    other = x.copy()
    other[:, layout.JOINT_INDEX["Pelvis"], 1] = np.arange(120) * 0.1
    np.testing.assert_array_equal(metrics.log_kinetic_window_features(other), f)
    with pytest.raises(ValueError, match="55"):
        metrics.log_kinetic_window_features(np.zeros((60, 5, 3)))


@pytest.fixture(scope="module")
def takes_head_arm():
    """Head-arm joints of the two whole shipped takes, translation removed, split as the bundled
    model's training was: the last 20 % of each take held out (model.data.beat2)."""
    body = load_body_model()
    out = {}
    for name in ("2_scott_0_1_1", "2_scott_0_2_2"):
        z = np.load(TAKE1.parent / f"{name}_body.npz")
        poses = np.zeros((z["poses"].shape[0], layout.POSE_DIM))
        poses[:, :66] = z["poses"]
        j = np.asarray(body.joints(poses, np.zeros((poses.shape[0], 3)), z["betas"]), np.float64)
        cut = int(round(j.shape[0] * 0.8))
        out[name] = (j[:cut], j[cut:])
    return out


def test_log_kinetic_fid_reproduces_the_issue_reference_points(takes_head_arm):
    # The issue: real takes of one speaker against each other score about 5.5-10.3, one pose held
    # still 137. Here: the held-out tail of each take against the training parts of both (the
    # bundled model's split) gives 5.6 and 9.3, the tails' mean pose 136.4. The tolerance is the
    # spread over three common difference estimators with the same floor (central, np.gradient,
    # backward: 5.2-5.6, 9.2-9.4, 129-138), which the issue does not fix.
    train = np.concatenate([metrics.log_kinetic_window_features(a) for a, _ in takes_head_arm.values()])
    tails = [b for _, b in takes_head_arm.values()]
    fids = [metrics.log_kinetic_fid(train, metrics.log_kinetic_window_features(b)) for b in tails]
    assert 5.0 < fids[0] < 6.2 and 8.6 < fids[1] < 10.3, fids
    held = np.repeat(np.concatenate(tails).mean(0, keepdims=True), tails[0].shape[0], axis=0)
    mean_pose = metrics.log_kinetic_fid(train, metrics.log_kinetic_window_features(held))
    assert 125.0 < mean_pose < 150.0, mean_pose
    assert metrics.log_kinetic_fid(train, train) < 1e-6


def test_summed_speed_by_hand():
    # every head/arm joint moves at (0.3, 0.4, 0) m/s = 0.5 m/s: summed over 5 joints, 2.5 m/s
    x = head_arm_motion(20, lambda n: np.stack([0.3 * n / FPS, 0.4 * n / FPS, 0 * n], 1))
    np.testing.assert_allclose(metrics.summed_speed(x), 2.5)


def test_speech_activity_speeds_by_hand():
    speed = np.concatenate([np.full(30, 1.0), np.full(30, 0.9), np.full(30, 0.1), np.full(30, 2.0)])
    speech = np.concatenate([np.ones(30), np.zeros(60), np.ones(30)]).astype(bool)
    r = metrics.speech_activity_speeds(speed, speech)
    # speech: 30 frames at 1.0, 30 at 2.0 -> 1.5; non-speech: 60 frames, the first 30 settle -> 0.1
    assert r["speech_speed_m_s"] == pytest.approx(1.5)
    assert r["idle_speed_m_s"] == pytest.approx(0.1)
    assert r["nonspeech_to_speech_speed_ratio"] == pytest.approx(0.1 / 1.5)
    assert r["idle_stretches"] == 1 and r["idle_frames"] == 30 and r["speech_frames"] == 60
    # a pause no longer than the settling time is not scored at all
    short = speech.copy()
    short[30:60] = True
    r = metrics.speech_activity_speeds(speed, short)
    assert (
        r["idle_stretches"] == 0
        and r["idle_speed_m_s"] is None
        and r["nonspeech_to_speech_speed_ratio"] is None
    )
    # two stretches: the liveliest and the stillest are reported
    s2 = np.concatenate([np.zeros(45), np.ones(10), np.zeros(45)]).astype(bool)
    v2 = np.concatenate([np.full(55, 0.2), np.full(45, 0.05)])
    r = metrics.speech_activity_speeds(v2, s2)
    assert r["idle_speed_max_stretch_m_s"] == pytest.approx(0.2)
    assert r["idle_speed_min_stretch_m_s"] == pytest.approx(0.05)
    assert r["idle_speed_m_s"] == pytest.approx((15 * 0.2 + 15 * 0.05) / 30)


def test_longest_freeze_counts_only_speech():
    speed = np.full(200, 1.0)
    speed[10:55] = 0.001  # 45 frames still while speaking
    speed[100:190] = 0.0  # 90 still frames, but in non-speech
    speech = np.ones(200, bool)
    speech[100:190] = False
    assert metrics.longest_freeze_s(speed, speech) == pytest.approx(45 / FPS)
    assert metrics.longest_freeze_s(np.ones(200), speech) == 0.0
    assert metrics.longest_freeze_s(np.full(200, 0.014), speech) == pytest.approx(100 / FPS)  # < 0.015


def test_wrist_acceleration_by_hand():
    # wrists accelerate upwards at 2 m/s^2 (y = t^2), everything else still
    x = np.zeros((30, layout.NUM_JOINTS, 3))
    t = np.arange(30) / FPS
    for w in ("L_Wrist", "R_Wrist"):
        x[:, layout.JOINT_INDEX[w], 1] = t**2
    assert metrics.wrist_acceleration_m_s2(x) == pytest.approx(2.0)


def test_boundary_jerk_ratio_by_hand():
    # constant acceleration 1 m/s^2 upwards plus a step of h at every code-window start (frame 4k):
    # the second difference of the steps is +h at frame 4k-1, -h at 4k, 0 inside; so at the
    # boundary |a| = sqrt(1 + (h fps^2)^2), inside 1.
    h = 0.001

    def fill(n):
        return np.stack([h * (n // 4), 0.5 * (n / FPS) ** 2, 0 * n], 1)

    r = metrics.boundary_jerk_ratio(head_arm_motion(80, fill))
    assert r["inside_acc_m_s2"] == pytest.approx(1.0)
    assert r["boundary_acc_m_s2"] == pytest.approx(np.hypot(1.0, h * FPS**2))
    assert r["ratio"] == pytest.approx(np.hypot(1.0, h * FPS**2))
    smooth = metrics.boundary_jerk_ratio(
        head_arm_motion(80, lambda n: np.stack([0 * n, 0.5 * (n / FPS) ** 2, 0 * n], 1))
    )
    assert smooth["ratio"] == pytest.approx(1.0)


def test_real_motion_has_no_code_window_boundaries(real):
    for j, _ in real.values():
        assert 0.85 < metrics.boundary_jerk_ratio(j)["ratio"] < 1.15


# --- hands (issue #16) -------------------------------------------------------------------------


def _hands_on_moving_wrists(frames: int = 30) -> np.ndarray:
    """Both wrists travel at 1 m/s along x; every finger joint sits 0.1 m above its wrist."""
    x = np.zeros((frames, layout.NUM_JOINTS, 3))
    travel = np.arange(frames) / FPS  # 1 m/s
    for wrist in ("L_Wrist", "R_Wrist"):
        x[:, layout.JOINT_INDEX[wrist], 0] = travel
    x[:, metrics.FINGER_INDEX, 0] = travel[:, None]
    x[:, metrics.FINGER_INDEX, 1] = 0.1
    return x


def test_wrist_relative_fingers_ignore_the_arm():
    x = _hands_on_moving_wrists()
    rel = metrics.wrist_relative_fingers(x)
    assert rel.shape == (30, 30, 3)
    np.testing.assert_allclose(rel, np.broadcast_to([0.0, 0.1, 0.0], rel.shape), atol=1e-12)
    assert metrics.hand_speed_m_s(x) == pytest.approx(0.0, abs=1e-9)  # the arm travels, the hand does not
    assert metrics.FINGER_WRIST_INDEX[0] == layout.JOINT_INDEX["L_Wrist"]
    assert metrics.FINGER_WRIST_INDEX[-1] == layout.JOINT_INDEX["R_Wrist"]


def test_hand_speed_and_position_error_by_hand():
    x = _hands_on_moving_wrists()
    y = x.copy()
    # one finger joint of 30 curls away from its wrist at 0.3 m/s: mean hand speed 0.3 / 30
    y[:, layout.JOINT_INDEX["R_Index3"], 2] += 0.3 * np.arange(30) / FPS
    assert metrics.hand_speed_m_s(y) == pytest.approx(0.3 / 30)
    # position error: that joint is 0.3 t off at frame t (t = 0 .. 29 / 30 s), the others exact
    expected = (0.3 * np.arange(30) / FPS).mean() / 30
    assert metrics.hand_position_error_m(y, x) == pytest.approx(expected)
    assert metrics.hand_position_error_m(x, x) == 0.0
    with pytest.raises(ValueError, match="same frames"):
        metrics.hand_position_error_m(x, x[:10])


def test_hands_only_fid_sees_finger_motion_and_not_the_arm():
    rng = np.random.default_rng(0)
    base = _hands_on_moving_wrists(90)
    real = []
    for _ in range(12):
        clip = base.copy()
        clip[:, metrics.FINGER_INDEX] += 0.01 * rng.normal(size=(90, 30, 3))
        real.append(metrics.hand_kinetic_features(clip))
    real = np.stack(real)
    assert real.shape == (12, 90)
    assert metrics.fid_k(real, real) == pytest.approx(0.0, abs=1e-6)
    # the same hands on an arm that is still: the same features (wrist-relative)
    still_arm = []
    for _ in range(12):
        clip = np.zeros_like(base)
        clip[:, metrics.FINGER_INDEX, 1] = 0.1
        clip[:, metrics.FINGER_INDEX] += 0.01 * rng.normal(size=(90, 30, 3))
        still_arm.append(metrics.hand_kinetic_features(clip))
    frozen = np.stack([metrics.hand_kinetic_features(base)] * 12)  # hands that never move
    assert metrics.fid_k(real, np.stack(still_arm)) < 0.1 * metrics.fid_k(real, frozen)
