"""``--record OUT.npz`` keeps the live face and voice activity (visemes, blinks, mouth openness,
speaking probability) beside the body, and ``--motion OUT.npz`` replays them: real speech through
``speechact.model.face_live`` on a real BEAT2 take."""

from __future__ import annotations

import dataclasses
import zipfile

import numpy as np
import pytest

from speechact.driver.audio import load_audio_16k
from speechact.driver.sinks.recorder import NpzRecorder
from speechact.driver.sources import MotionFileSource
from speechact.errors import InputError
from speechact.model.data.motion import FACE_TRACKS, load_motion_npz
from speechact.model.face_live import FaceLive
from tests.conftest import TAKE1


@pytest.fixture(scope="module")
def face_frames():
    face = FaceLive(seed=0)
    face.feed(load_audio_16k(TAKE1.with_suffix(".wav")))
    frames = face.apply([b[0] for b in MotionFileSource(TAKE1.with_suffix(".npz"), realtime=False).frames()])
    # a speaking probability as the VAD gives it (any values in [0, 1])
    rng = np.random.default_rng(0)
    return [dataclasses.replace(f, speech_prob=float(p)) for f, p in zip(frames, rng.random(len(frames)))]


def _record(path, frames, block_frames=64):
    rec = NpzRecorder(path, block_frames=block_frames)
    rec.open()
    for f in frames:
        rec.write(f)
    rec.close()
    return rec.written


def test_recording_keeps_the_face_and_replay_gives_it_back(tmp_path, face_frames):
    out = _record(tmp_path / "take.npz", face_frames)
    m = load_motion_npz(out, with_face=True)
    assert set(FACE_TRACKS) <= set(m)
    np.testing.assert_array_equal(m["visemes"], np.stack([f.visemes for f in face_frames]))
    np.testing.assert_array_equal(m["blink"], np.stack([f.blink for f in face_frames]))
    np.testing.assert_array_equal(m["mouth_open"], np.float32([f.mouth_open for f in face_frames]))
    np.testing.assert_array_equal(m["speech_prob"], np.float32([f.speech_prob for f in face_frames]))
    assert np.ptp(m["mouth_open"]) > 0.1 and m["blink"].max() > 0.5  # it spoke and blinked
    # the body loader without with_face is unchanged: the four BEAT2 arrays only
    assert set(load_motion_npz(out)) == {"poses", "trans", "expressions", "betas"}
    replay = [b[0] for b in MotionFileSource(out, realtime=False).frames()]
    assert len(replay) == len(face_frames)
    for a, b in zip(replay, face_frames):
        np.testing.assert_array_equal(a.visemes, b.visemes)
        np.testing.assert_array_equal(a.blink, b.blink)
        # float32 on disk: the values come back rounded to float32, exactly
        assert a.mouth_open == float(np.float32(b.mouth_open))
        assert a.speech_prob == float(np.float32(b.speech_prob))


def test_frames_without_a_face_record_no_face_tracks(tmp_path, face_frames):
    bare = [
        dataclasses.replace(f, visemes=None, blink=None, mouth_open=None, speech_prob=None)
        for f in face_frames
    ]
    out = _record(tmp_path / "bare.npz", bare)
    with zipfile.ZipFile(out) as z:
        assert not {f"{k}.npy" for k in FACE_TRACKS} & set(z.namelist())
    replay = next(iter(MotionFileSource(out, realtime=False).frames()))[0]
    assert replay.visemes is None and replay.blink is None and replay.mouth_open is None


def test_a_face_that_started_late_leaves_nan_rows_that_replay_as_none(tmp_path, face_frames):
    frames = [
        dataclasses.replace(f, visemes=None, mouth_open=None) if f.index < 10 else f for f in face_frames
    ]
    out = _record(tmp_path / "late.npz", frames, block_frames=7)
    m = load_motion_npz(out, with_face=True)
    assert np.isnan(m["visemes"][:10]).all() and np.isfinite(m["visemes"][10:]).all()
    replay = [b[0] for b in MotionFileSource(out, realtime=False).frames()]
    assert replay[9].visemes is None and replay[9].mouth_open is None and replay[9].blink is not None
    np.testing.assert_array_equal(replay[10].visemes, face_frames[10].visemes)


def test_a_face_track_out_of_range_or_of_the_wrong_length_is_refused(tmp_path):
    body = load_motion_npz(TAKE1.with_suffix(".npz"))
    t = body["poses"].shape[0]
    bad = tmp_path / "bad.npz"
    np.savez(bad, poses=body["poses"], trans=body["trans"], mouth_open=np.full(t, 1.5, np.float32))
    with pytest.raises(
        InputError, match=r"bad\.npz: key 'mouth_open' has 1\.5 at index \(0,\), expected values in \[0, 1\]"
    ):
        load_motion_npz(bad, with_face=True)
    np.savez(bad, poses=body["poses"], trans=body["trans"], visemes=np.zeros((t - 1, 5), np.float32))
    with pytest.raises(InputError, match=rf"key 'visemes' has shape \({t - 1}, 5\), expected \({t}, 5\)"):
        MotionFileSource(bad, realtime=False)
