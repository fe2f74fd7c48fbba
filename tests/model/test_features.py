"""Incremental MFCC: chunk invariance, framing, causality, and agreement with librosa."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import soundfile as sf
from hypothesis import given, settings
from hypothesis import strategies as st

from speechact.errors import InputError
from speechact.model.features import (
    SAMPLES_PER_FRAME,
    MfccConfig,
    MfccStream,
    frame_center_sample,
    frame_last_sample,
    frames_complete,
    lookahead_samples,
    mfcc_frames,
    num_frames,
)
from tests.conftest import LIBRIVOX, TAKE1, TAKE2

WAVS = [TAKE1.with_suffix(".wav"), TAKE2.with_suffix(".wav"), LIBRIVOX]


def _speech(path=WAVS[0]) -> np.ndarray:
    x, sr = sf.read(str(path), dtype="float32")
    assert sr == 16000 and x.ndim == 1
    return x


SPEECH = _speech()


def _chunked(x: np.ndarray, sizes: list[int], cfg: MfccConfig | None = None) -> np.ndarray:
    stream = MfccStream(cfg)
    out, i, j = [], 0, 0
    while i < x.shape[0]:
        k = sizes[j % len(sizes)]
        got = stream.push(x[i : i + k])
        assert got.dtype == np.float32 and got.shape[1] == stream.cfg.num_features
        i, j = i + k, j + 1
        out.append(got)
        assert stream.samples_received == min(i, x.shape[0])
        assert stream.frames_emitted == frames_complete(stream.samples_received, stream.cfg)
    out.append(stream.flush())
    return np.concatenate(out)


@settings(max_examples=40, deadline=None)
@given(
    start=st.integers(0, SPEECH.shape[0] - 40000),
    length=st.integers(0, 40000),
    sizes=st.lists(st.integers(1, 4000), min_size=1, max_size=12),
)
def test_any_chunking_gives_the_offline_features(start, length, sizes):
    x = SPEECH[start : start + length]
    offline = mfcc_frames(x)
    assert offline.shape == (num_frames(length), 64)
    np.testing.assert_allclose(_chunked(x, sizes), offline, rtol=1e-5, atol=1e-5)


@settings(max_examples=15, deadline=None)
@given(sizes=st.lists(st.integers(1, 3000), min_size=1, max_size=8))
def test_chunk_invariance_holds_for_other_settings(sizes):
    cfg = MfccConfig(n_fft=1024, win_length=600, n_mels=80, n_mfcc=40, preemphasis=0.97, mel_scale="slaney")
    x = SPEECH[5000:25000]
    np.testing.assert_allclose(_chunked(x, sizes, cfg), mfcc_frames(x, cfg), rtol=1e-5, atol=1e-5)


def test_one_push_of_a_long_clip_equals_tiny_pushes():
    x = np.tile(SPEECH, 2)  # 20 s: more than one internal piece
    np.testing.assert_allclose(_chunked(x, [7, 160, 1]), mfcc_frames(x), rtol=1e-5, atol=1e-5)


def test_framing_is_locked_to_30_fps():
    assert SAMPLES_PER_FRAME == pytest.approx(533.3333333)
    # Centre of frame n = round((n + 0.5) * 16000 / 30), exactly, also after an hour.
    for n in (0, 1, 2, 3, 107999, 10**7):
        assert frame_center_sample(n) == int(np.floor((2 * n + 1) * 8000 / 30 + 0.5))
    assert [frame_center_sample(n) for n in range(4)] == [267, 800, 1333, 1867]
    np.testing.assert_array_equal(frame_center_sample(np.arange(4)), [267, 800, 1333, 1867])
    assert lookahead_samples() == 1024
    assert frame_last_sample(0) == 267 + 1023
    # floor(len * 30 / 16000) frames: 533 samples are not a whole motion frame, 534 are.
    for n_samples, frames in ((0, 0), (533, 0), (534, 1), (1066, 1), (1067, 2), (16000, 30), (160000, 300)):
        assert num_frames(n_samples) == frames
        assert mfcc_frames(np.zeros(n_samples, np.float32)).shape == (frames, 64)
    # A frame completes when its window's last sample arrives, never earlier.
    for n in range(50):
        last = frame_last_sample(n)
        assert frames_complete(last) == n and frames_complete(last + 1) == n + 1
    # An hour of audio is exactly 108000 frames.
    assert num_frames(3600 * 16000) == 108000


def test_digital_silence_gives_the_log_floor():
    # Every mel band at the floor 1e-8 (-80 dB); the orthonormal DCT of a constant c over 256
    # bands is c * sqrt(256) in coefficient 0 and zero elsewhere.
    feats = mfcc_frames(np.zeros(16000, np.float32))
    np.testing.assert_allclose(feats[:, 0], -80.0 * 16.0, rtol=1e-6)
    np.testing.assert_allclose(feats[:, 1:], 0.0, atol=1e-4)


def test_features_are_causal_and_local():
    x = SPEECH[:32000].copy()
    base = mfcc_frames(x)
    n = 20
    changed = x.copy()
    changed[frame_last_sample(n) + 1 :] = 0.5  # everything after frame n's last sample
    np.testing.assert_array_equal(mfcc_frames(changed)[: n + 1], base[: n + 1])
    changed = x.copy()
    changed[frame_last_sample(n)] += 0.25  # frame n's very last sample does matter
    assert not np.allclose(mfcc_frames(changed)[n], base[n])
    # A window starts 1024 samples before its centre: earlier samples do not reach frame n.
    changed = x.copy()
    changed[: frame_center_sample(n) - 1024] = 0.0
    np.testing.assert_array_equal(mfcc_frames(changed)[n:], base[n:])


def test_the_last_frames_see_zeros_past_the_end():
    x = SPEECH[:50000]
    n = num_frames(x.shape[0])
    padded = mfcc_frames(np.concatenate([x, np.zeros(4096, np.float32)]))
    np.testing.assert_array_equal(mfcc_frames(x), padded[:n])


def _librosa_reference(x: np.ndarray, cfg: MfccConfig) -> np.ndarray:
    """The same features from librosa's STFT, mel basis, power_to_db and mfcc, framed by hand."""
    librosa = pytest.importorskip("librosa")
    if cfg.preemphasis:
        x = librosa.effects.preemphasis(x.astype(np.float64), coef=cfg.preemphasis, zi=[0.0])
    n = num_frames(x.shape[0])
    pad = cfg.n_fft
    xp = np.concatenate([np.zeros(pad), x.astype(np.float64), np.zeros(2 * pad)])
    cols = []
    for i in range(n):
        c = round((i + 0.5) * 16000 / 30) + pad  # centre, in the padded signal
        seg = xp[c - cfg.n_fft // 2 : c - cfg.n_fft // 2 + cfg.n_fft]
        spec = librosa.stft(
            seg, n_fft=cfg.n_fft, hop_length=cfg.n_fft, win_length=cfg.win_length, window="hann", center=False
        )
        cols.append(spec[:, 0])
    power = np.abs(np.stack(cols, axis=1)) ** 2  # (F, N)
    mel = librosa.feature.melspectrogram(
        S=power,
        sr=16000,
        n_fft=cfg.n_fft,
        n_mels=cfg.n_mels,
        fmin=cfg.fmin_hz,
        fmax=cfg.fmax_hz,
        htk=cfg.mel_scale == "htk",
        norm=cfg.mel_norm,
        dtype=np.float64,
    )
    db = librosa.power_to_db(mel, ref=1.0, amin=cfg.log_floor_power, top_db=None)
    return librosa.feature.mfcc(S=db, n_mfcc=cfg.n_mfcc, dct_type=2, norm=cfg.dct_norm).T  # (N, K)


@pytest.mark.parametrize("path", WAVS, ids=lambda p: p.stem)
def test_agrees_with_librosa_on_real_speech(path):
    x = _speech(path)
    ours = mfcc_frames(x)
    ref = _librosa_reference(x, MfccConfig())
    assert ours.shape == ref.shape == (num_frames(x.shape[0]), 64)
    # float32 output of values up to ~1300 in c0: compare relative to max(1, |ref|).
    err = np.abs(ours - ref) / np.maximum(1.0, np.abs(ref))
    assert err.max() < 1e-5


def test_agrees_with_librosa_for_other_settings():
    cfg = MfccConfig(
        n_fft=1024,
        win_length=800,
        n_mels=80,
        n_mfcc=40,
        fmin_hz=20.0,
        fmax_hz=7600.0,
        mel_scale="slaney",
        mel_norm="slaney",
        log_floor_power=1e-10,
        preemphasis=0.97,
        dct_norm=None,
    )
    x = _speech(LIBRIVOX)[:40000]
    ours, ref = mfcc_frames(x, cfg), _librosa_reference(x, cfg)
    assert ours.shape == ref.shape == (num_frames(40000), 40)
    assert (np.abs(ours - ref) / np.maximum(1.0, np.abs(ref))).max() < 1e-5


def test_not_the_whole_file_normalised_librosa_mfcc():
    # librosa's mfcc(y=...) clamps to the file's maximum (top_db=80); ours must not depend on
    # audio far away: the first second's features are the same alone or inside the 10 s file.
    x = SPEECH
    alone = mfcc_frames(x[:16000])
    inside = mfcc_frames(x)[: alone.shape[0] - 2]  # the last two frames of `alone` see zeros
    np.testing.assert_array_equal(alone[:-2], inside)


def test_config_round_trip_and_validation():
    cfg = MfccConfig()
    d = json.loads(json.dumps(cfg.to_dict()))
    assert MfccConfig.from_dict(d) == cfg
    assert d["n_mfcc"] == 64 and d["n_fft"] == 2048 and d["mel_scale"] == "htk"
    with pytest.raises(InputError, match=r"meta.json: unknown MFCC setting 'hop' \(allowed: n_mfcc, n_fft"):
        MfccConfig.from_dict({"hop": 535}, source="meta.json")
    with pytest.raises(InputError, match="meta.json: MfccConfig.n_mels"):
        MfccConfig.from_dict({"n_mels": 0}, source="meta.json")
    for bad in (
        {"win_length": 4096},
        {"n_fft": 512, "win_length": 300},  # does not reach the end of its motion frame
        {"n_mfcc": 300},
        {"fmax_hz": 9000.0},
        {"fmin_hz": 500.0, "fmax_hz": 400.0},
        {"mel_scale": "bark"},
        {"log_floor_power": 0.0},
        {"preemphasis": 1.0},
        {"dct_type": 3},
        {"dct_norm": "forward"},
        {"n_fft": 2048.0},
    ):
        with pytest.raises(InputError):
            MfccConfig(**bad)
    with pytest.raises(AttributeError):
        cfg.n_mfcc = 13  # frozen
    with pytest.raises(InputError, match="no mel filter covers an FFT bin"):
        MfccStream(MfccConfig(fmin_hz=0.0, fmax_hz=1.0))


def test_stream_lifecycle_and_bad_input():
    stream = MfccStream()
    first = stream.push(SPEECH[:8000])
    first = np.concatenate([first, stream.flush()])
    with pytest.raises(RuntimeError, match="reset"):
        stream.push(SPEECH[:10])
    with pytest.raises(RuntimeError, match="reset"):
        stream.flush()
    stream.reset()
    assert stream.samples_received == 0 and stream.frames_emitted == 0
    again = np.concatenate([stream.push(SPEECH[:8000]), stream.flush()])
    np.testing.assert_array_equal(first, again)
    stream.reset()
    bad = SPEECH[:1000].copy()
    bad[700] = np.nan
    stream.push(SPEECH[:100])
    with pytest.raises(InputError, match="NaN/inf sample at stream sample 800"):
        stream.push(bad)
    with pytest.raises(ValueError, match="1-D"):
        MfccStream().push(np.zeros((10, 2), np.float32))
    assert MfccStream().push(np.zeros(0, np.float32)).shape == (0, 64)
    assert mfcc_frames(np.zeros(0, np.float32)).shape == (0, 64)


def test_features_need_neither_torch_nor_librosa():
    code = (
        "import sys, numpy as np\n"
        "from speechact.model.features import mfcc_frames\n"
        "mfcc_frames(np.zeros(4000, np.float32))\n"
        "bad = [m for m in ('torch', 'librosa') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


ONSET = MfccConfig(onset=True)


def test_onset_channel_is_chunk_invariant_and_leaves_the_mfcc_alone():
    """onset: a 65th value per frame, the same for any chunking; the 64 coefficients are unchanged."""
    x = SPEECH[: 3 * 16000]
    plain, with_onset = mfcc_frames(x), mfcc_frames(x, ONSET)
    assert with_onset.shape == (plain.shape[0], 65) and ONSET.num_features == 65
    np.testing.assert_array_equal(with_onset[:, :64], plain)
    for sizes in ([1, 533, 7], [4000], [160, 320]):
        np.testing.assert_array_equal(_chunked(x, sizes, ONSET), with_onset)


def test_onset_is_the_rectified_log_mel_flux():
    """Hand-computed from the formula: silence -> 0; a tone switched on -> one large positive value
    at its first frames, then ~0 while it holds, and 0 (not negative) when it stops."""
    rate = 16000
    t = np.arange(rate) / rate
    x = np.zeros(2 * rate, np.float32)
    x[rate // 2 : rate // 2 + rate] = 0.3 * np.sin(2 * np.pi * 440.0 * t)  # 0.5 s .. 1.5 s
    onset = mfcc_frames(x, ONSET)[:, -1]
    assert onset.min() >= 0.0
    assert np.all(onset[:10] == 0.0)  # digital silence: every band at the floor, no flux
    start = int(0.5 * 30)
    peak = int(np.argmax(onset))
    assert abs(peak - start) <= 3 and onset[peak] > 10.0  # dB averaged over the 256 bands
    assert np.all(onset[start + 5 : start + 25] < 0.05 * onset[peak])  # steady tone: no flux
    assert np.all(onset[int(1.5 * 30) + 3 :] < 1e-3)  # after the stop: decays are rectified away
    # the formula, on the log-mel frames recovered exactly: with n_mfcc = n_mels the orthonormal
    # DCT is invertible (its inverse is its transpose)
    from speechact.model.features import dct_matrix

    full = MfccConfig(n_mfcc=256, onset=True)
    feats = mfcc_frames(x, full).astype(np.float64)
    basis = dct_matrix(full)
    np.testing.assert_allclose(basis @ basis.T, np.eye(256), atol=1e-12)
    logmel = feats[:, :256] @ basis.T  # (T, 256) dB
    prev = np.vstack([np.full((1, 256), 10 * np.log10(full.log_floor_power)), logmel[:-1]])
    want = np.maximum(logmel - prev, 0.0).mean(axis=1)
    np.testing.assert_allclose(feats[:, 256], want, atol=2e-3)  # float32 coefficients
    np.testing.assert_allclose(feats[:, 256], onset, atol=1e-6)  # independent of n_mfcc


def test_onset_config_round_trip():
    assert MfccConfig.from_dict(ONSET.to_dict()) == ONSET
    assert MfccConfig.from_dict({}).onset is False  # metadata written before the onset channel
    with pytest.raises(InputError, match=r"MfccConfig.onset = 'yes': expected true or false"):
        MfccConfig(onset="yes")
