"""BEAT2 loader on the committed real slices, and its errors on bad files."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import soundfile as sf

from speechact.errors import InputError
from speechact.model.body.models import load_body_model
from speechact.model.body.points import make_point_set
from speechact.model.data.beat2 import Beat2Windows, scan_beat2
from speechact.model.data.motion import load_motion_npz
from tests.conftest import TAKE1, TAKE2


def beat2_layout(root, split=True):
    (root / "smplxflame_30").mkdir(parents=True)
    (root / "wave16k").mkdir()
    for src in (TAKE1, TAKE2):
        shutil.copy(src.with_suffix(".npz"), root / "smplxflame_30" / (src.name + ".npz"))
        shutil.copy(src.with_suffix(".wav"), root / "wave16k" / (src.name + ".wav"))
    if split:
        (root / "train_test_split.csv").write_text(f"id,type\n{TAKE1.name},train\n{TAKE2.name},test\n")
    return root


def test_public_layout_with_split_file(tmp_path):
    takes = scan_beat2(beat2_layout(tmp_path))
    assert [(t.name, t.split, t.speaker_id, t.speaker) for t in takes] == [
        (TAKE1.name, "train", 2, "scott"),
        (TAKE2.name, "test", 2, "scott"),
    ]
    d = takes[0].load()
    assert d["poses"].shape == (300, 165) and d["audio"].shape == (160000,)


def test_flat_folder_holds_out_the_tail(tmp_path):
    for src in (TAKE1, TAKE2):
        shutil.copy(src.with_suffix(".npz"), tmp_path)
        shutil.copy(src.with_suffix(".wav"), tmp_path)
    takes = scan_beat2(tmp_path, holdout_frac=0.2)
    train = [t for t in takes if t.split == "train"]
    test = [t for t in takes if t.split == "test"]
    assert [(t.frame_start, t.frame_stop) for t in train] == [(0, 240), (0, 240)]
    assert [(t.frame_start, t.frame_stop) for t in test] == [(240, 300), (240, 300)]
    d = test[0].load()
    full = load_motion_npz(TAKE1.with_suffix(".npz"))
    np.testing.assert_array_equal(d["poses"], full["poses"][240:300])
    assert d["audio"].shape == (32000,)


def test_windows_align_motion_audio_features_and_points(tmp_path):
    takes = [t for t in scan_beat2(beat2_layout(tmp_path)) if t.split == "train"]
    body = load_body_model()
    ps = make_point_set(body, 32)
    calls = []

    def feats(audio):
        calls.append(audio.shape[0])
        return np.stack(
            [audio[int(i * 1600 / 3) : int(i * 1600 / 3) + 10].mean() * np.ones(4) for i in range(300)]
        )

    w = Beat2Windows(
        takes, 64, 32, point_set=ps, body=body, mirror=True, cache_dir=tmp_path / "cache", feature_fn=feats
    )
    assert len(w) == 2 * 8  # (300 - 64) // 32 + 1 = 8 windows, twice with mirroring
    it = w[3]
    assert it["poses"].shape == (64, 165) and it["points"].shape == (64, 32 + 52, 3)
    assert it["mfcc"].shape == (64, 4) and it["audio"].shape == (round(64 * 16000 / 30),)
    s = it["start_frame"]
    full_audio, _ = sf.read(TAKE1.with_suffix(".wav"), dtype="float32")
    np.testing.assert_array_equal(it["audio"], full_audio[round(s * 16000 / 30) :][: it["audio"].shape[0]])
    assert w[8]["mirrored"] and not w[0]["mirrored"]
    assert len(list((tmp_path / "cache").glob("points-*.npy"))) == 2
    assert len(list((tmp_path / "cache").glob("audio-*.npy"))) == 1
    assert isinstance(w.clips[0]["points"], np.memmap)
    # cached points are reused and identical
    w2 = Beat2Windows(takes, 64, 32, point_set=ps, body=body, mirror=True, cache_dir=tmp_path / "cache")
    np.testing.assert_array_equal(w2[3]["points"], it["points"])


def _write(tmp_path, name="2_scott_0_1_1", **override):
    z = dict(np.load(TAKE1.with_suffix(".npz")))
    z.update(override)
    z = {k: v for k, v in z.items() if v is not None}
    np.savez(tmp_path / f"{name}.npz", **z)
    shutil.copy(TAKE1.with_suffix(".wav"), tmp_path / f"{name}.wav")
    return tmp_path / f"{name}.npz"


@pytest.mark.parametrize(
    "override, message",
    [
        ({"poses": None}, "missing key 'poses'"),
        ({"poses": np.zeros((300, 160), np.float32)}, r"'poses' has shape \(300, 160\), expected \(T, 165\)"),
        ({"trans": np.zeros((299, 3), np.float32)}, r"'trans' has shape \(299, 3\), expected \(300, 3\)"),
        ({"expressions": np.zeros((300, 50), np.float32)}, "'expressions' has shape"),
        ({"poses": np.full((300, 165), np.nan, np.float32)}, "'poses' has NaN/inf"),
        ({"mocap_frame_rate": np.array(60)}, "mocap_frame_rate is 60, expected 30"),
    ],
)
def test_loader_rejects_bad_motion_files(tmp_path, override, message):
    path = _write(tmp_path, **override)
    takes = scan_beat2(tmp_path) if "poses" in override and override["poses"] is not None else None
    with pytest.raises(InputError, match=message) as e:
        if takes is None:
            load_motion_npz(path)
        else:
            takes[0].load()
    assert str(path) in str(e.value)


def test_loader_rejects_misaligned_audio(tmp_path):
    path = _write(tmp_path)
    wav = path.with_suffix(".wav")
    x, _ = sf.read(wav, dtype="float32")
    sf.write(wav, x[:-2000], 16000, subtype="FLOAT")  # 125 ms short: more than a frame
    with pytest.raises(InputError, match="audio shorter by more than a frame") as e:
        scan_beat2(tmp_path)[0].load()
    assert str(wav) in str(e.value)
    sf.write(wav, np.concatenate([x, np.zeros(48000, np.float32)]), 16000, subtype="FLOAT")  # 3 s long
    with pytest.raises(InputError, match="disagree by more than"):
        scan_beat2(tmp_path)[0].load()


def test_loader_rejects_bad_audio_and_names(tmp_path):
    path = _write(tmp_path)
    path.with_suffix(".wav").write_bytes(b"not a wav")
    with pytest.raises(InputError, match="audio does not decode"):
        scan_beat2(tmp_path)[0].load()
    _write(tmp_path, name="scott_take")
    with pytest.raises(InputError, match="must start with <speaker-id>_<speaker-name>_"):
        scan_beat2(tmp_path)
    with pytest.raises(InputError, match="data folder not found"):
        scan_beat2(tmp_path / "nope")


def test_split_file_with_unknown_type(tmp_path):
    root = beat2_layout(tmp_path, split=False)
    (root / "train_test_split.csv").write_text(f"id,type\n{TAKE1.name},holdout\n")
    with pytest.raises(InputError, match="type 'holdout' is not one of"):
        scan_beat2(root)
