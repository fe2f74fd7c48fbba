"""Causal MFCC framing (``MfccConfig.framing = "causal"``, issue #12 item 5): frame n's window ends
at the end of motion frame n; streaming equals offline for any chunking; configs saved before the
key existed keep the centred framing."""

from __future__ import annotations

import json

import numpy as np
import pytest
import soundfile as sf
from hypothesis import given, settings
from hypothesis import strategies as st

from speechact.errors import InputError
from speechact.model.features import (
    SAMPLE_RATE_HZ,
    MfccConfig,
    MfccStream,
    frame_center_sample,
    frame_last_sample,
    frames_complete,
    lookahead_samples,
    mfcc_frames,
    num_frames,
)
from tests.conftest import LIBRIVOX, TAKE1

CAUSAL = MfccConfig(framing="causal")
FPS = 30


def _speech(path) -> np.ndarray:
    x, sr = sf.read(str(path), dtype="float32")
    assert sr == SAMPLE_RATE_HZ and x.ndim == 1
    return x


SPEECH = _speech(TAKE1.with_suffix(".wav"))


def _frame_end(n: int) -> int:
    """First sample of motion frame n + 1: ceil((n + 1) * 16000 / 30)."""
    return -(-((n + 1) * SAMPLE_RATE_HZ) // FPS)


def _chunked(x: np.ndarray, sizes: list[int], cfg: MfccConfig) -> np.ndarray:
    stream = MfccStream(cfg)
    out, i, j = [], 0, 0
    while i < x.shape[0]:
        k = sizes[j % len(sizes)]
        out.append(stream.push(x[i : i + k]))
        i, j = i + k, j + 1
        assert stream.frames_emitted == frames_complete(stream.samples_received, cfg)
    out.append(stream.flush())
    return np.concatenate(out)


def test_causal_lookahead_is_the_end_of_the_motion_frame():
    assert lookahead_samples(CAUSAL) == 267  # 16.7 ms past the frame's anchor
    assert 1e3 * lookahead_samples(CAUSAL) / SAMPLE_RATE_HZ == pytest.approx(16.7, abs=0.05)
    assert lookahead_samples(MfccConfig()) == 1024  # centred (the default): n_fft / 2 = 64 ms
    for cfg in (CAUSAL, MfccConfig(framing="causal", n_fft=1024, win_length=600)):
        for n in list(range(100)) + [107999, 10**6 + 7]:
            # the window's last sample is the motion frame's last sample, for every n
            assert frame_last_sample(n, cfg) == _frame_end(n) - 1
            assert frame_last_sample(n, cfg) - frame_center_sample(n) + 1 == lookahead_samples(cfg)
        for n in range(60):
            last = frame_last_sample(n, cfg)
            assert frames_complete(last, cfg) == n and frames_complete(last + 1, cfg) == n + 1
    # a stream that has heard exactly k whole motion frames has k causal frames
    for k in range(1, 40):
        assert frames_complete(_frame_end(k - 1), CAUSAL) == k == num_frames(_frame_end(k - 1))


def test_causal_window_covers_exactly_the_samples_before_the_frame_end():
    x = SPEECH[:32000].copy()
    base = mfcc_frames(x, CAUSAL)
    n, end = 20, _frame_end(20)
    changed = x.copy()
    changed[end:] = 0.5  # all of motion frame n + 1 onwards
    np.testing.assert_array_equal(mfcc_frames(changed, CAUSAL)[: n + 1], base[: n + 1])
    changed = x.copy()
    changed[end - 50] += 0.25  # near the window's end (the periodic Hann's ends weigh almost 0)
    assert not np.allclose(mfcc_frames(changed, CAUSAL)[n], base[n])
    changed = x.copy()
    changed[: end - CAUSAL.win_length + 1] = 0.0  # up to its first sample (Hann weight exactly 0)
    np.testing.assert_array_equal(mfcc_frames(changed, CAUSAL)[n:], base[n:])
    changed = x.copy()
    changed[end - CAUSAL.win_length + 50] += 0.25  # near the window's start does count
    assert not np.allclose(mfcc_frames(changed, CAUSAL)[n], base[n])


def test_causal_is_the_centred_window_shifted_by_a_whole_number_of_samples():
    # Frame n causal = the centred frame computed on the audio delayed by 1024 - 267 samples:
    # the same window, 757 samples earlier.
    x = SPEECH[:48000]
    shift = lookahead_samples(MfccConfig()) - lookahead_samples(CAUSAL)
    delayed = np.concatenate([np.zeros(shift, np.float32), x])
    causal, centred = mfcc_frames(x, CAUSAL), mfcc_frames(delayed)
    np.testing.assert_allclose(causal, centred[: causal.shape[0]], rtol=1e-5, atol=1e-3)


@settings(max_examples=30, deadline=None)
@given(
    start=st.integers(0, SPEECH.shape[0] - 40000),
    length=st.integers(0, 40000),
    sizes=st.lists(st.integers(1, 4000), min_size=1, max_size=12),
)
def test_causal_any_chunking_gives_the_offline_features(start, length, sizes):
    x = SPEECH[start : start + length]
    offline = mfcc_frames(x, CAUSAL)
    assert offline.shape == (num_frames(length), 64)
    np.testing.assert_allclose(_chunked(x, sizes, CAUSAL), offline, rtol=1e-5, atol=1e-5)


@settings(max_examples=10, deadline=None)
@given(sizes=st.lists(st.integers(1, 3000), min_size=1, max_size=8))
def test_causal_chunk_invariance_for_other_settings_and_the_onset(sizes):
    x = SPEECH[5000:25000]
    for cfg in (
        MfccConfig(framing="causal", n_fft=1024, win_length=600, n_mels=80, n_mfcc=40, preemphasis=0.97),
        MfccConfig(framing="causal", onset=True),
    ):
        np.testing.assert_allclose(_chunked(x, sizes, cfg), mfcc_frames(x, cfg), rtol=1e-5, atol=1e-5)


def test_causal_onset_leaves_the_coefficients_alone():
    x = SPEECH[: 2 * SAMPLE_RATE_HZ]
    with_onset = mfcc_frames(x, MfccConfig(framing="causal", onset=True))
    np.testing.assert_array_equal(with_onset[:, :64], mfcc_frames(x, CAUSAL))
    assert with_onset[:, 64].min() >= 0.0 and with_onset[:, 64].max() > 1.0


def test_causal_agrees_with_librosa_framed_at_the_frame_end():
    librosa = pytest.importorskip("librosa")
    cfg = MfccConfig(framing="causal", n_fft=1024, win_length=800, n_mels=80, n_mfcc=40)
    x = _speech(LIBRIVOX)[:24000].astype(np.float64)
    n = num_frames(x.shape[0])
    pad = 2 * cfg.n_fft
    xp = np.concatenate([np.zeros(pad), x, np.zeros(pad)])
    cols = []
    for i in range(n):
        # librosa centres win_length inside n_fft: the frame starts that much before the window
        first = _frame_end(i) - cfg.win_length - (cfg.n_fft - cfg.win_length) // 2 + pad
        spec = librosa.stft(
            xp[first : first + cfg.n_fft],
            n_fft=cfg.n_fft,
            hop_length=cfg.n_fft,
            win_length=cfg.win_length,
            window="hann",
            center=False,
        )
        cols.append(spec[:, 0])
    mel = librosa.feature.melspectrogram(
        S=np.abs(np.stack(cols, axis=1)) ** 2,
        sr=16000,
        n_fft=cfg.n_fft,
        n_mels=cfg.n_mels,
        htk=True,
        norm=None,
    )
    db = librosa.power_to_db(mel, ref=1.0, amin=cfg.log_floor_power, top_db=None)
    ref = librosa.feature.mfcc(S=db, n_mfcc=cfg.n_mfcc, dct_type=2, norm="ortho").T
    ours = mfcc_frames(x.astype(np.float32), cfg)
    assert ours.shape == ref.shape
    assert (np.abs(ours - ref) / np.maximum(1.0, np.abs(ref))).max() < 1e-4  # float32 input


# model.json "features" of a model exported before the framing key existed
OLD_SAVED = {
    "dct_norm": "ortho",
    "dct_type": 2,
    "fmax_hz": 8000.0,
    "fmin_hz": 0.0,
    "log_floor_power": 1e-08,
    "mel_norm": None,
    "mel_scale": "htk",
    "n_fft": 2048,
    "n_mels": 256,
    "n_mfcc": 64,
    "onset": False,
    "preemphasis": 0.0,
    "win_length": 2048,
}


def test_a_config_saved_without_the_key_keeps_the_centred_framing():
    old = MfccConfig.from_dict(json.loads(json.dumps(OLD_SAVED)), source="model.json")
    assert old.framing == "centered" and old == MfccConfig()
    assert lookahead_samples(old) == 1024 and old.window_offset_samples == -1024
    x = SPEECH[:20000]
    np.testing.assert_array_equal(mfcc_frames(x, old), mfcc_frames(x))
    assert not np.allclose(mfcc_frames(x, CAUSAL), mfcc_frames(x))
    # round trip of the new key, and a bad value named
    assert MfccConfig.from_dict(json.loads(json.dumps(CAUSAL.to_dict()))) == CAUSAL
    with pytest.raises(InputError, match=r"model.json: MfccConfig.framing = 'forward': expected one of"):
        MfccConfig.from_dict({"framing": "forward"}, source="model.json")


def test_the_recipes_reproduce_the_shipped_framing_and_causal_is_one_key_away(tmp_path):
    import json as _json
    from importlib import resources

    from speechact.model.train_config import load_recipe

    shipped = _json.loads(
        resources.files("speechact.model").joinpath("assets/default/model.json").read_text()
    )
    shipped_framing = MfccConfig.from_dict(shipped["features"]).framing
    # bundled: the recipe of model/assets/default must rebuild what ships; paper: SpeechAct's centred MFCC
    for name in ("bundled", "small", "paper"):
        assert load_recipe(name).model.features.framing == shipped_framing == "centered", name
    size = tmp_path / "small_causal.yaml"
    size.write_text(
        resources.files("speechact.config")
        .joinpath("model/small.yaml")
        .read_text()
        .replace("features: {}", "features: {framing: causal}")
    )
    recipe = tmp_path / "r.yaml"
    recipe.write_text(f"model: {size}\n")
    assert load_recipe(recipe).model.features.framing == "causal"
