"""Evaluation reports on the real BEAT2 slices: rows, floor, baselines, plots, dataset mode."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from speechact.errors import InputError, NotBuiltError
from speechact.model import evaluate, metrics
from speechact.model.body.models import load_body_model
from speechact.model.data.motion import load_motion_npz, load_wav_16k
from tests.conftest import TAKE1, TAKE2


@pytest.fixture(scope="module")
def gt():
    return evaluate.Motion.from_dict(load_motion_npz(TAKE1.with_suffix(".npz")))


@pytest.fixture(scope="module")
def clip_report(gt):
    """Take 2's real motion scored as if generated for take 1's audio, against take 1."""
    other = evaluate.Motion.from_dict(load_motion_npz(TAKE2.with_suffix(".npz")), betas=gt.betas)
    audio = load_wav_16k(TAKE1.with_suffix(".wav"))
    return evaluate.evaluate_clip(other, audio, gt, seed=0)


def test_clip_report_has_floor_and_baselines(clip_report):
    report, _ = clip_report
    rows = report["rows"]
    assert list(rows) == list(evaluate.ROWS)
    floor = rows["ground_truth"]
    assert floor["fid_k"] < 1e-3 and floor["ld"] == 0.0 and floor["lvd"] == 0.0
    assert rows["generated"]["fid_k"] > 10.0 and rows["generated"]["ld"] > 0.0
    mean = rows["mean_pose"]
    assert mean["beat_align"] == 0.0 and mean["div_in_m"] == 0.0 and mean["div_out_m"] == 0.0
    assert mean["fid_k"] > rows["generated"]["fid_k"]
    assert rows["random_codes"]["source"].startswith("gt_segments_shuffled")
    assert 0.05 < floor["div_in_m"] < 1.0 and 0.05 < floor["div_out_m"] < 1.0
    w = report["windows"]
    assert w["fid_k"] == {"size_s": 2.0, "hop_s": 0.5, "count": 17}
    assert w["div_out"]["count"] == 5 and w["div_in"] == {"size_s": 10.0, "count": 1}
    assert report["face"]["space"].startswith("params(")
    assert report["constants"]["beat_sigma_s"] == metrics.BEAT_SIGMA_S


def test_report_is_json_and_table_names_every_row(clip_report):
    report = evaluate.to_jsonable(clip_report[0])
    text = json.dumps(report, allow_nan=False)
    assert json.loads(text)["format"] == evaluate.REPORT_FORMAT
    table = evaluate.format_table(report)
    for row in evaluate.ROWS:
        assert row in table
    assert "gt_segments_shuffled" in table and "sigma 0.3 s" in table


def test_plots_are_pngs(clip_report, tmp_path):
    paths = evaluate.write_plots(clip_report[1], tmp_path / "plots")
    assert [p.name for p in paths] == ["beats.png", "kinetic.png"]
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert not list((tmp_path / "plots").glob(".*"))  # no temporary files left


def test_shuffled_segments_are_real_continuous_and_seeded(gt):
    a = evaluate.shuffled_segments_motion(gt, seed=3)
    assert a.frames == gt.frames
    np.testing.assert_array_equal(a.poses, evaluate.shuffled_segments_motion(gt, seed=3).poses)
    assert not np.array_equal(a.poses, evaluate.shuffled_segments_motion(gt, seed=4).poses)
    assert not np.allclose(a.poses, gt.poses)
    # away from the faded joins the frames are ground-truth frames
    piece = a.poses[evaluate.SHUFFLE_BLEND_FRAMES : evaluate.SHUFFLE_SEGMENT_FRAMES]
    assert any(
        np.allclose(piece, gt.poses[s : s + piece.shape[0]]) for s in range(gt.frames - piece.shape[0])
    )
    # the joins are faded: no frame-to-frame step is much bigger than the real motion's largest
    step = lambda p: np.abs(np.diff(p, axis=0)).max()  # noqa: E731
    assert step(a.poses) < 1.5 * step(gt.poses) + 0.1


def test_mean_pose_holds_the_mean(gt):
    m = evaluate.mean_pose_motion(gt, frames=7)
    assert m.frames == 7
    np.testing.assert_allclose(m.poses, np.repeat(gt.poses.mean(0, keepdims=True), 7, axis=0))


def test_clip_without_gt_scores_only_what_it_can(gt):
    audio = load_wav_16k(TAKE1.with_suffix(".wav"))
    report, _ = evaluate.evaluate_clip(gt, audio)
    assert list(report["rows"]) == ["generated"]
    row = report["rows"]["generated"]
    assert row["fid_k"] is None and row["ld"] is None and row["beat_align"] > 0.0
    assert any("--gt" in n for n in report["notes"])


def test_clip_shorter_than_a_window_is_an_input_error(gt):
    with pytest.raises(InputError, match="windows need at least"):
        evaluate.evaluate_clip(gt.cut(slice(0, 40)), np.zeros(40 * 533, dtype=np.float32), window_s=2.0)


@pytest.fixture
def flat_data(tmp_path):
    for take in (TAKE1, TAKE2):
        for ext in (".npz", ".wav"):
            name = take.name.split("_f")[0] + ext  # 2_scott_0_1_1.npz: speaker id and name first
            shutil.copy(take.with_suffix(ext), tmp_path / name)
    return tmp_path


def test_dataset_mode_with_an_injected_generator(flat_data):
    # a flat folder holds out the last 20 % of each take: 2 s per slice -> two 1 s clips each
    def rest_pose(audio: np.ndarray, seed: int) -> dict:
        frames = int(round(audio.shape[0] * 30 / 16000))
        return {"poses": np.zeros((frames, 165)), "trans": np.zeros((frames, 3))}

    report, plot = evaluate.evaluate_dataset(flat_data, generate=rest_pose, clip_s=1.0, progress=False)
    assert report["clips"] == 4 and report["mode"] == "dataset"
    rows = report["rows"]
    assert rows["ground_truth"]["fid_k"] < 1e-3 and rows["ground_truth"]["ld"] == 0.0
    assert rows["generated"]["div_out_m"] == 0.0 and rows["generated"]["beat_align"] == 0.0
    assert rows["ground_truth"]["div_out_m"] > 0.0
    assert plot["features"]["ground_truth"].shape == (4, 165)


def test_dataset_mode_without_runtime_is_not_built(flat_data, tmp_path, monkeypatch):
    model = tmp_path / "model"
    model.mkdir()
    lookup = evaluate.generator  # the module whose RUNTIME_MODULE the runtime lookup reads
    monkeypatch.setattr(lookup, "RUNTIME_MODULE", "speechact.model.no_such_runtime")
    with pytest.raises(NotBuiltError, match="not built yet"):
        evaluate.evaluate_dataset(flat_data, model_dir=model, clip_s=1.0, progress=False)
    monkeypatch.setattr(lookup, "RUNTIME_MODULE", "speechact.model.metrics")  # a module without it
    with pytest.raises(NotBuiltError, match="generate_offline"):
        evaluate.evaluate_dataset(flat_data, model_dir=model, clip_s=1.0, progress=False)
    with pytest.raises(InputError, match="model directory not found"):
        evaluate.evaluate_dataset(flat_data, model_dir=tmp_path / "nope", clip_s=1.0, progress=False)


def test_dataset_mode_rejects_what_a_generator_should_not_return(flat_data):
    with pytest.raises(InputError, match="wrong shape"):
        evaluate.evaluate_dataset(
            flat_data, generate=lambda a, s: {"poses": np.zeros((30, 10))}, clip_s=1.0, progress=False
        )
    with pytest.raises(InputError, match="NaN"):
        evaluate.evaluate_dataset(
            flat_data, generate=lambda a, s: {"poses": np.full((30, 165), np.nan)}, clip_s=1.0, progress=False
        )


# --- believable motion (issue #11) -------------------------------------------------------------


def test_clip_report_has_the_motion_measures_in_every_row(clip_report):
    report, _ = clip_report
    rows = report["rows"]
    for k in evaluate.ROWS:
        for m in evaluate.MOTION_KEYS:
            assert m in rows[k], (k, m)
    floor, mean = rows["ground_truth"], rows["mean_pose"]
    assert floor["fid_lk"] < 1e-6 and floor["wrist_acc_ratio"] == pytest.approx(1.0)
    assert 0.85 < floor["boundary_jerk_ratio"] < 1.15
    assert floor["speech_speed_m_s"] > 0.7 and floor["longest_freeze_s"] == 0.0
    # one pose held still: no speed, frozen for the whole of the longest run of speech
    assert mean["speech_speed_m_s"] == 0.0 and mean["wrist_acc_ratio"] == 0.0
    assert mean["fid_lk"] > 100.0 and mean["longest_freeze_s"] > 1.0
    assert rows["generated"]["fid_lk"] > 10.0  # another take's motion for this audio
    assert report["speech"]["threshold"] == 0.5 and 0.8 < report["speech"]["speech_fraction"] < 1.0
    assert report["real_reference"] == "ground truth"
    table = evaluate.format_table(evaluate.to_jsonable(report))
    assert "FID_lk" in table and "freeze s" in table


def test_motion_measures_pool_clips_by_hand():
    # clip A: every head/arm joint at 0.2 m/s (summed 1.0), all speech; clip B: summed 0.1 m/s,
    # 60 frames of non-speech (the first 30 settle). Pooled: speech 1.0, idle 0.1, ratio 0.1.
    def moving(frames: int, v: float) -> np.ndarray:
        x = np.zeros((frames, 55, 3))
        x[:, metrics.HEAD_ARM_INDEX, 0] = (v * np.arange(frames) / 30.0)[:, None]
        return x

    a, b = moving(90, 0.2), moving(60, 0.02)
    r = evaluate.motion_measures([(a, np.ones(90, bool)), (b, np.zeros(60, bool))], None)
    assert r["speech_speed_m_s"] == pytest.approx(1.0) and r["idle_speed_m_s"] == pytest.approx(0.1)
    assert r["nonspeech_to_speech_speed_ratio"] == pytest.approx(0.1)
    assert r["idle_frames"] == 30 and r["speech_frames"] == 90 and r["idle_stretches"] == 1
    assert r["fid_lk"] is None and r["wrist_acc_ratio"] is None  # no real motion to compare with
    assert r["wrist_acc_m_s2"] == pytest.approx(0.0, abs=1e-9) and r["longest_freeze_s"] == 0.0
    # against a reference whose wrists accelerate at 2 m/s^2: ratio 0
    ref = evaluate.RealReference(np.random.default_rng(0).normal(size=(20, 15)), 2.0, "test")
    r = evaluate.motion_measures([(a, np.ones(90, bool))], ref)
    assert r["wrist_acc_ratio"] == pytest.approx(0.0, abs=1e-9) and r["fid_lk"] > 0.0


def test_clip_without_gt_uses_a_real_reference(gt):
    audio = load_wav_16k(TAKE1.with_suffix(".wav"))
    other = evaluate.Motion.from_dict(load_motion_npz(TAKE2.with_suffix(".npz")), betas=gt.betas)
    body_joints = evaluate.joints_of(load_body_model(), other)
    ref = evaluate.RealReference.from_joints([body_joints], "take 2")
    report, _ = evaluate.evaluate_clip(gt, audio, reference=ref)
    row = report["rows"]["generated"]
    assert row["fid_lk"] > 10.0 and row["wrist_acc_ratio"] > 1.0  # take 1 moves more than take 2
    assert report["real_reference"] == "take 2"
    bare, _ = evaluate.evaluate_clip(gt, audio)
    assert bare["rows"]["generated"]["fid_lk"] is None
    assert any("--real" in n for n in bare["notes"])


def test_speech_mask_length_follows_the_clip():
    m = evaluate.speech_mask(np.zeros(16000, np.float32), 40)  # 1 s of audio, 40 frames asked
    assert m.shape == (40,) and not m.any()


def test_room_noise_clip_layout_and_levels():
    speech = load_wav_16k(TAKE1.with_suffix(".wav"))
    clip, parts = evaluate.room_noise_clip(speech, seed=0)
    kinds = [p["kind"] for p in parts]
    assert kinds == [
        "speech",
        "digital_silence",
        "speech",
        "pink_-60dBFS",
        "speech",
        "pink_-50dBFS",
        "speech",
        "mains_hum_-50dBFS",
        "speech",
        "keyboard_clicks",
        "speech",
    ]
    assert clip.shape[0] == speech.shape[0] + 5 * 4 * 16000
    np.testing.assert_array_equal(clip, evaluate.room_noise_clip(speech, seed=0)[0])  # seeded

    def cut(kind):
        p = next(p for p in parts if p["kind"] == kind)
        return clip[int(round(p["start_s"] * 16000)) : int(round(p["end_s"] * 16000))]

    def dbfs(x):
        return 20 * np.log10(np.sqrt(np.mean(x.astype(np.float64) ** 2)))

    assert not cut("digital_silence").any()
    assert dbfs(cut("pink_-60dBFS")) == pytest.approx(-60.0, abs=0.01)
    assert dbfs(cut("pink_-50dBFS")) == pytest.approx(-50.0, abs=0.01)
    assert dbfs(cut("mains_hum_-50dBFS")) == pytest.approx(-50.0, abs=0.01)
    assert 20 * np.log10(np.abs(cut("keyboard_clicks")).max()) == pytest.approx(-20.0, abs=0.5)
    # the speech pieces are the speech, in order
    np.testing.assert_array_equal(np.concatenate([cut("speech")]), speech[: cut("speech").shape[0]])


def test_pink_noise_is_pink_and_hum_is_mains():
    x = evaluate.pink_noise(10 * 16000, -50.0, seed=2)
    f = np.fft.rfftfreq(x.shape[0], 1 / 16000)
    power = np.abs(np.fft.rfft(x)) ** 2
    band = (f > 100) & (f < 4000)
    slope = np.polyfit(np.log10(f[band]), np.log10(power[band]), 1)[0]
    assert slope == pytest.approx(-1.0, abs=0.1)  # 1/f power: -10 dB per decade
    h = evaluate.mains_hum(16000)
    spec = np.abs(np.fft.rfft(h))
    peaks = sorted(np.argsort(spec)[-5:].tolist())  # 1 Hz bins over 1 s
    assert peaks == [50, 100, 150, 200, 250]


def test_the_detector_tells_the_noise_clip_apart():
    speech = load_wav_16k(TAKE1.with_suffix(".wav"))
    clip, parts = evaluate.room_noise_clip(speech, seed=0)
    frames = int(clip.shape[0] * 30 // 16000)
    m = evaluate.speech_mask(clip, frames)
    t = (np.arange(frames) + 0.5) / 30
    words = [ln.split("\t")[:2] for ln in TAKE1.with_suffix(".words.tsv").read_text().splitlines()[1:]]
    said = spoken = 0
    at_s = 0.0  # where the current speech piece starts in the original speech
    for p in parts:
        inside = (t >= p["start_s"] + 0.2) & (t < p["end_s"] - 0.2)
        if p["kind"] != "speech":
            assert m[inside].mean() < 0.02, p
            continue
        orig = t - p["start_s"] + at_s  # the frames' times in the original speech
        in_word = np.zeros(frames, bool)
        for a, b in words:  # well inside a word: 0.1 s from its edges
            in_word |= (orig > float(a) + 0.1) & (orig < float(b) - 0.1)
        in_word &= inside
        said += int(m[in_word].sum())
        spoken += int(in_word.sum())
        at_s += p["end_s"] - p["start_s"]
    # 95 of 103 here: Silero takes ~0.25 s to come up after 4 s of noise, and "tired" trails off
    assert spoken > 100 and said / spoken > 0.9


def test_dataset_mode_has_the_motion_measures(flat_data):
    def rest_pose(audio: np.ndarray, seed: int) -> dict:
        frames = int(round(audio.shape[0] * 30 / 16000))
        return {"poses": np.zeros((frames, 165)), "trans": np.zeros((frames, 3))}

    report, _ = evaluate.evaluate_dataset(flat_data, generate=rest_pose, clip_s=1.0, progress=False)
    rows = report["rows"]
    # 1 s clips hold no 2 s window: no log-kinetic FID; the rest pose never moves
    assert rows["generated"]["fid_lk"] is None and rows["generated"]["speech_speed_m_s"] == 0.0
    assert rows["ground_truth"]["wrist_acc_ratio"] == pytest.approx(1.0)
    assert rows["generated"]["wrist_acc_ratio"] == 0.0
    assert report["real_reference"] == "ground truth" and "speech_fraction" in report["speech"]


def test_noise_test_speeds_by_construction():
    # per-joint speed s_t (x_t - x_{t-1} = s_t / 30): 0.2 m/s in speech (frames 0-29, 90-119),
    # 0.16 while settling (30-59), 0.04 after (60-89). The central velocity at t is
    # (s_t + s_{t+1}) / 2, so summed over 5 joints: the stretch's frames 60-88 give 0.2 and frame 89
    # (next to speech) 0.6 -> (29 * 0.2 + 0.6) / 30; speech: frame 29 gives 0.9, all others 1.0.
    s = np.concatenate([np.full(30, 0.2), np.full(30, 0.16), np.full(30, 0.04), np.full(30, 0.2)])
    x = np.zeros((120, 55, 3))
    x[:, metrics.HEAD_ARM_INDEX, 0] = (np.cumsum(s) / 30.0)[:, None]
    parts = [
        {"kind": "speech", "start_s": 0.0, "end_s": 1.0},
        {"kind": "pink_-50dBFS", "start_s": 1.0, "end_s": 3.0},
        {"kind": "speech", "start_s": 3.0, "end_s": 4.0},
    ]
    r = evaluate.noise_test_speeds(x, parts)
    stretch = r["parts"][1]
    idle, speech = (29 * 0.2 + 0.6) / 30, (59 * 1.0 + 0.9) / 60
    assert stretch["start_s"] == 2.0 and stretch["speed_m_s"] == pytest.approx(idle)
    assert r["speech_speed_m_s"] == pytest.approx(speech)
    assert r["worst_stretch_to_speech_ratio"] == pytest.approx(idle / speech)
    assert r["stillest_stretch_m_s"] == pytest.approx(idle)
    assert stretch["longest_still_s"] == 0.0
    x[60:, metrics.HEAD_ARM_INDEX, 0] = x[60, metrics.HEAD_ARM_INDEX, 0]  # a statue from frame 60 on
    r = evaluate.noise_test_speeds(x, parts)
    assert r["parts"][1]["longest_still_s"] == pytest.approx(29 / 30)  # frame 60 still sees 59 -> 61


def test_cli_scores_the_bundled_model_on_the_noise_clip(tmp_path):
    from speechact.driver.cli import main
    from speechact.model.runtime import default_model_dir

    out = tmp_path / "noise.json"
    rc = main(
        [
            "eval",
            "--model",
            str(default_model_dir()),
            "--audio",
            str(TAKE1.with_suffix(".wav")),
            "--noise-test",
            "--real",
            str(TAKE2.with_suffix(".npz")),
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    report = json.loads(out.read_text())
    assert report["inputs"]["noise_test"] and report["real_reference"] == str(TAKE2.with_suffix(".npz"))
    row = report["rows"]["generated"]
    for m in evaluate.MOTION_KEYS:
        assert m in row
    assert row["fid_lk"] is not None and row["speech_speed_m_s"] > 0.0
    kinds = [p["kind"] for p in report["noise_test"]["parts"]]
    assert kinds.count("speech") == 6 and "keyboard_clicks" in kinds
    assert report["duration_s"] == pytest.approx(10.0 + 20.0, abs=0.05)
    # --no-idle: the model's own motion, without the runtime's idle stage
    raw_out = tmp_path / "raw.json"
    args = ["eval", "--model", str(default_model_dir()), "--audio", str(TAKE1.with_suffix(".wav"))]
    assert main([*args, "--noise-test", "--no-idle", "--out", str(raw_out), "--quiet"]) == 0
    raw = json.loads(raw_out.read_text())
    assert report["inputs"]["idle"] and not raw["inputs"]["idle"]
    speeds = [[p["speed_m_s"] for p in r["noise_test"]["parts"]] for r in (report, raw)]
    assert speeds[0] != speeds[1]


def test_a_data_folder_as_real_reference_is_its_train_split(flat_data):
    body = load_body_model()
    ref = evaluate.load_real_reference([flat_data], body)
    assert "train split, 2 takes" in ref.source
    assert ref.features.shape == (2 * 13, 15)  # 8 s of each slice: 2 s windows every 0.5 s
    report, _ = evaluate.evaluate_dataset(
        flat_data,
        generate=lambda a, s: {"poses": np.zeros((60, 165))},
        clip_s=2.0,
        progress=False,
        reference=ref,
    )
    gt_row = report["rows"]["ground_truth"]
    assert report["real_reference"] == ref.source
    assert gt_row["fid_lk"] > 1.0 and gt_row["wrist_acc_ratio"] != pytest.approx(1.0)  # tails vs the rest
    with pytest.raises(InputError, match="not found"):
        evaluate.load_real_reference([flat_data / "missing.npz"], body)


# --- hands (issue #16) -------------------------------------------------------------------------


def test_every_row_reports_the_hands(clip_report):
    report, _ = clip_report
    rows = report["rows"]
    for k in evaluate.ROWS:
        for m in evaluate.HAND_KEYS:
            assert m in rows[k], (k, m)
    floor, mean, other = rows["ground_truth"], rows["mean_pose"], rows["generated"]
    assert floor["hand_err_mm"] == 0.0 and floor["fid_k_hands"] < 1e-6
    assert mean["hand_speed_m_s"] == pytest.approx(0.0, abs=1e-9) and mean["hand_err_mm"] > 1.0
    assert floor["hand_speed_m_s"] > 0.01  # real fingers move
    assert other["fid_k_hands"] > 0.0 and other["hand_err_mm"] > 1.0
    table = evaluate.format_table(evaluate.to_jsonable(report))
    assert "FID_k hands" in table and "hand err mm" in table


def test_hand_row_pools_clips_by_frames():
    # clip 1 (30 frames): hands still, 10 mm off; clip 2 (60 frames): exact, hands still
    g1, g2 = np.zeros((30, 55, 3)), np.zeros((60, 55, 3))
    p1 = g1.copy()
    p1[:, metrics.FINGER_INDEX, 0] = 0.01
    r = evaluate._hand_row([p1, g2], [g1, g2], None, None)
    assert r["hand_err_mm"] == pytest.approx(10.0 * 30 / 90)
    assert r["hand_speed_m_s"] == 0.0 and r["fid_k_hands"] is None


def test_dataset_mode_reports_the_hands(flat_data):
    def rest_pose(audio: np.ndarray, seed: int) -> dict:
        frames = int(round(audio.shape[0] * 30 / 16000))
        return {"poses": np.zeros((frames, 165)), "trans": np.zeros((frames, 3))}

    report, _ = evaluate.evaluate_dataset(flat_data, generate=rest_pose, clip_s=1.0, progress=False)
    rows = report["rows"]
    assert rows["ground_truth"]["hand_err_mm"] == 0.0 and rows["ground_truth"]["fid_k_hands"] < 1e-3
    assert rows["generated"]["hand_speed_m_s"] == 0.0 and rows["generated"]["hand_err_mm"] > 1.0


def test_cli_noise_test_errors_are_one_line(capsys, tmp_path):
    from speechact.driver.cli import main

    wav, npz = str(TAKE1.with_suffix(".wav")), str(TAKE1.with_suffix(".npz"))
    cases = [
        (["--model", str(tmp_path), "--audio", wav, "--noise-test", "--gt", npz], "cannot take --gt"),
        (["--pred", npz, "--audio", wav, "--noise-test"], "--noise-test needs --model"),
        (["--model", str(tmp_path / "nope"), "--audio", wav], "model directory not found"),
    ]
    for args, words in cases:
        rc = main(["eval", *args])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and words in err, (args, err)
