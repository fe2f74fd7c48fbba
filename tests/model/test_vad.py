"""Voice activity per motion frame: framing by hand, chunk invariance, the real detector on real
speech and room noise, and the MotionFrame field."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from speechact.errors import InputError
from speechact.frame import MotionFrame
from speechact.model import evaluate, features, vad
from speechact.model.body import layout
from speechact.model.data.motion import load_wav_16k
from tests.conftest import DATA, TAKE1
from tests.fakes.no_torch import BLOCK_TORCH

SR = vad.SAMPLE_RATE_HZ


class CountingBackend:
    """Gives window k the probability (k mod 10) / 10: lets a test check the framing by hand."""

    window_samples = 512

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.k = 0
        self.seen: list[np.ndarray] = []

    def process(self, window: np.ndarray) -> float:
        self.seen.append(np.array(window))
        p = (self.k % 10) / 10.0
        self.k += 1
        return p


@pytest.fixture(scope="module")
def backend():
    return vad.SileroOnnxBackend()


@pytest.fixture(scope="module")
def speech():
    return load_wav_16k(TAKE1.with_suffix(".wav"))


def test_frame_window_weights_by_hand():
    # frame 0 is samples [0, 533.33): window 0 [0, 512) covers 512 of them, window 1 the other 21.33
    first, w = vad.frame_window_weights(0, 512)
    assert first == 0
    np.testing.assert_allclose(w, [512 / (16000 / 30), (16000 / 30 - 512) / (16000 / 30)])
    # frame 1 is [533.33, 1066.67): window 1 [512, 1024) gives 490.67, window 2 [1024, 1536) 42.67
    first, w = vad.frame_window_weights(1, 512)
    assert first == 1
    np.testing.assert_allclose(w * 16000 / 30, [1024 - 1600 / 3, 3200 / 3 - 1024])
    for n in range(200):
        _, w = vad.frame_window_weights(n, 512)
        assert w.sum() == pytest.approx(1.0) and (w > 0).all() and 2 <= w.size <= 3


def test_frames_are_the_overlap_weighted_window_probabilities():
    x = np.zeros(SR, np.float32)  # 1 s: 31 whole windows, 30 frames
    b = CountingBackend()
    probs = vad.speech_probabilities(x, b)
    assert probs.shape == (30,)
    # frame 0: 0.96 * 0.0 + 0.04 * 0.1; frame 1: 0.92 * 0.1 + 0.08 * 0.2
    assert probs[0] == pytest.approx(0.04 * 0.1, abs=1e-6)
    assert probs[1] == pytest.approx(
        (1024 - 1600 / 3) / (1600 / 3) * 0.1 + (3200 / 3 - 1024) / (1600 / 3) * 0.2
    )
    assert len(b.seen) == vad.windows_needed(30, 512) == 32  # frame 29 ends at 16000: window 31 (padded)


def test_vad_is_never_later_than_the_mfcc():
    # a frame's speaking probability is ready no later than its MFCC frame: no added latency
    for n_samples in range(0, 200_000, 97):
        assert vad.frames_complete(n_samples) >= features.frames_complete(n_samples)
        assert vad.frames_complete(n_samples) <= features.num_frames(n_samples)


def test_flush_pads_with_silence_and_returns_every_frame():
    b = CountingBackend()
    s = vad.VadStream(b)
    x = np.full(10_000, 0.25, np.float32)  # 18 frames; 19 windows scored, the last one padded
    got = np.concatenate([s.feed(x), s.flush()])
    assert got.shape == (features.num_frames(10_000),) == (18,)
    assert len(b.seen) == 19
    np.testing.assert_array_equal(b.seen[-1][: 10_000 - 18 * 512], 0.25)
    np.testing.assert_array_equal(b.seen[-1][10_000 - 18 * 512 :], 0.0)
    with pytest.raises(RuntimeError, match="reset"):
        s.feed(x)
    s.reset()
    assert s.frames_emitted == 0 and s.feed(x).shape[0] == vad.frames_complete(10_000)


@settings(max_examples=20, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=24_000), max_size=12))
def test_any_chunking_gives_the_offline_probabilities(backend, speech, cuts):
    x = speech[16_000:40_000]  # 1.5 s of real speech
    offline = vad.speech_probabilities(x, backend)
    s = vad.VadStream(backend)
    bounds = [0, *sorted(cuts), x.shape[0]]
    parts = [s.feed(x[a:b]) for a, b in zip(bounds, bounds[1:])]
    parts.append(s.flush())
    np.testing.assert_array_equal(np.concatenate(parts), offline)


def test_reset_forgets_the_detector_state(backend, speech):
    s = vad.VadStream(backend)
    a = s.feed(speech[:20_000])
    s.reset()
    np.testing.assert_array_equal(s.feed(speech[:20_000]), a)


def test_the_default_detector_is_the_measured_model(backend):
    # README and model card numbers were measured with these weights; another file must be chosen
    assert backend.model_sha256 == vad.SILERO_MODEL_SHA256
    assert backend.model_path == vad.silero_model_path()


def test_bad_input_is_a_one_line_input_error(backend):
    s = vad.VadStream(backend)
    with pytest.raises(InputError, match="1-D"):
        s.feed(np.zeros((10, 2), np.float32))
    with pytest.raises(InputError, match="float"):
        s.feed(np.zeros(10, np.int16))
    x = np.zeros(1000, np.float32)
    x[700] = np.nan
    with pytest.raises(InputError, match="sample 700"):
        s.feed(x)
    with pytest.raises(InputError, match="not found"):
        vad.SileroOnnxBackend(DATA / "no_such_model.onnx")


def _word_frames(path) -> tuple[np.ndarray, np.ndarray]:
    """(inside words, outside words) frame masks from the word timings, 0.1 s from any edge."""
    rows = [ln.split("\t") for ln in path.read_text().splitlines()[1:]]
    t = (np.arange(300) + 0.5) / 30
    inside = np.zeros(300, bool)
    near = np.zeros(300, bool)
    for a, b, _ in rows:
        a, b = float(a), float(b)
        inside |= (t >= a) & (t < b)
        near |= np.abs(t - a) < 0.1
        near |= np.abs(t - b) < 0.1
    return inside & ~near, ~inside & ~near


def test_real_detector_finds_the_words_of_real_speech(backend, speech):
    p = vad.speech_probabilities(speech, backend)
    words, _ = _word_frames(DATA / "2_scott_0_1_1_f300-600.words.tsv")
    assert (p[words] >= vad.SPEECH_THRESHOLD).mean() > 0.95
    # the one pause longer than 0.5 s (4.75-5.41 s): Silero v5 lets go within 0.45 s of its start
    t = (np.arange(p.shape[0]) + 0.5) / 30
    assert (p[(t > 4.75 + 0.45) & (t < 5.41 - 0.1)] < vad.SPEECH_THRESHOLD).all()


@pytest.mark.parametrize("name", [n for n, _ in evaluate.NOISE_STRETCHES])
def test_real_detector_ignores_room_noise(backend, name):
    x = evaluate.noise_stretch(name, 4 * SR, seed=3)
    p = vad.speech_probabilities(x, backend)
    assert (p >= vad.SPEECH_THRESHOLD).mean() < 0.02, name


def test_real_detector_still_hears_speech_in_room_noise(backend, speech):
    noisy = speech + evaluate.pink_noise(speech.shape[0], -50.0, seed=1) + evaluate.mains_hum(speech.shape[0])
    p = vad.speech_probabilities(noisy, backend)
    words, _ = _word_frames(DATA / "2_scott_0_1_1_f300-600.words.tsv")
    assert (p[words] >= vad.SPEECH_THRESHOLD).mean() > 0.95


def test_motion_frame_carries_an_optional_speaking_probability():
    z = dict(poses=np.zeros(layout.POSE_DIM), trans=np.zeros(3), expressions=np.zeros(layout.EXPRESSION_DIM))
    assert MotionFrame(0.0, **z).speech_prob is None
    assert MotionFrame(0.0, **z, speech_prob=0.75).speech_prob == 0.75
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="speech_prob"):
            MotionFrame(0.0, **z, speech_prob=bad)


def test_vad_runs_without_torch():
    code = BLOCK_TORCH + (
        "import numpy as np\n"
        "from speechact.model import vad\n"
        "p = vad.speech_probabilities(np.zeros(16000, np.float32))\n"
        "assert p.shape == (30,) and (p < 0.5).all()\n"
        "assert not [m for m in sys.modules if m == 'torch' or m.startswith('torch.')]\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_batched_windows_give_exactly_the_per_block_probabilities(backend, speech):
    """The engine feeds the detector a whole code window's samples at once (process_many over
    the whole windows in them); a live stream hands over 20 ms blocks (one window at a time):
    the same windows in the same order, so the very same probabilities."""
    x = speech[:80_000]  # 5 s of real speech

    def stream(block: int) -> np.ndarray:
        s = vad.VadStream(backend)
        parts = [s.feed(x[i : i + block]) for i in range(0, x.shape[0], block)]
        return np.concatenate([*parts, s.flush()])

    per_block = stream(320)  # 20 ms: never two windows in one feed
    for block in (2133, 2134, 4267, x.shape[0]):  # a code window (133 ms) and more
        np.testing.assert_array_equal(stream(block), per_block)
    # process_many is process, window by window, bit for bit
    windows = x[: 40 * 512].reshape(40, 512)
    backend.reset()
    many = backend.process_many(windows)
    backend.reset()
    one = np.array([backend.process(w) for w in windows])
    np.testing.assert_array_equal(many, one)
    assert many.shape == (40,) and 0.0 <= many.min() and many.max() <= 1.0


def test_the_k_windows_graph_gives_the_shipped_graphs_probabilities(backend, speech):
    """With onnx installed the backend specialises Silero's graph (encoder over all windows of a call,
    then the LSTM stepping through them): on real speech, for batches of 1 to more than
    SPECIALISED_MAX_BATCH windows, exactly the probabilities and states of the shipped graph
    called once per window."""
    pytest.importorskip("onnx")
    assert backend.specialised  # the check at start passed on this CPU
    shipped = vad.SileroOnnxBackend(specialise=False)
    assert not shipped.specialised
    n = vad.SPECIALISED_MAX_BATCH + 13
    windows = speech[16_000 : 16_000 + n * 512].reshape(n, 512)
    ref = np.array([shipped.process(w) for w in windows])
    ref_state = shipped._state.copy()
    for batch in (1, 2, 3, 4, 5, 7, vad.SPECIALISED_MAX_BATCH, n):
        backend.reset()
        got = np.concatenate([backend.process_many(windows[i : i + batch]) for i in range(0, n, batch)])
        np.testing.assert_array_equal(got, ref)
        np.testing.assert_array_equal(backend._state, ref_state)
    backend.reset()  # single windows go through the same graphs
    np.testing.assert_array_equal([backend.process(w) for w in windows[:5]], ref[:5])
    # the whole stream, chunked as the engine and the live driver chunk it
    x = speech[:48_000]
    np.testing.assert_array_equal(
        vad.speech_probabilities(x, backend),
        vad.speech_probabilities(x, vad.SileroOnnxBackend(specialise=False)),
    )


def test_without_onnx_the_detector_calls_the_shipped_graph_with_the_same_probabilities(speech, tmp_path):
    """``onnx`` builds the k-windows graph; where it is not installed the detector falls back to
    the shipped graph once per window: the same probabilities, bit for bit."""
    x = speech[:32_000]
    np.save(tmp_path / "speech.npy", x)
    code = (
        "import sys\n"
        "class BlockOnnx:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'onnx' or name.startswith('onnx.'):\n"
        "            raise ImportError('onnx is blocked in this test')\n"
        "sys.meta_path.insert(0, BlockOnnx())\n"
        "import numpy as np\n"
        "from speechact.model import vad\n"
        "b = vad.SileroOnnxBackend()\n"
        "assert not b.specialised\n"
        f"p = vad.speech_probabilities(np.load({str(tmp_path / 'speech.npy')!r}), b)\n"
        "np.save(sys.argv[1], p)\n"
    )
    out = tmp_path / "probs.npy"
    r = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(np.load(out), vad.speech_probabilities(x))


def test_lag_keeps_the_probability_ready_for_the_causal_mfcc():
    """Causal MFCC frames complete at their motion frame's end, before the 512-sample window
    that covers it: the detector then reads its windows `lag` samples earlier (< 32 ms), the
    smallest lag that never holds a frame up; the centred MFCC needs none."""
    centred, causal = features.MfccConfig(), features.MfccConfig(framing="causal")
    assert vad.lag_for_features(centred) == 0
    lag = vad.lag_for_features(causal)
    assert 0 < lag < 512
    for n_samples in range(0, 60_000, 7):
        ready = vad.frames_complete(n_samples, 512, lag)
        assert features.frames_complete(n_samples, causal) <= ready <= features.num_frames(n_samples)
    # and it is the smallest such lag
    assert any(
        vad.frames_complete(s, 512, lag - 1) < features.frames_complete(s, causal) for s in range(30_000)
    )


def test_frame_window_weights_with_a_lag_by_hand():
    # lag 491: frame 0 is [-491, 42.33) -> clipped to [0, 42.33): window 0 alone
    first, w = vad.frame_window_weights(0, 512, 491)
    assert first == 0 and w.tolist() == [1.0]
    # frame 1 is [42.33, 575.67): window 0 gives 469.67, window 1 63.67, of 533.33
    first, w = vad.frame_window_weights(1, 512, 491)
    assert first == 0
    np.testing.assert_allclose(w * 1600 / 3, [512 - (1600 / 3 - 491), 3200 / 3 - 491 - 512])
    for n in range(1, 200):
        _, w = vad.frame_window_weights(n, 512, 491)
        assert w.sum() == pytest.approx(1.0) and (w > 0).all() and 2 <= w.size <= 3
    with pytest.raises(ValueError, match="lag"):
        vad.VadStream(CountingBackend(), lag_samples=534)


@settings(max_examples=20, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=20_000), max_size=10))
def test_any_chunking_with_a_lag_gives_the_offline_probabilities(cuts):
    x = np.full(20_000, 0.1, np.float32)
    offline = vad.speech_probabilities(x, CountingBackend(), lag_samples=491)
    assert offline.shape == (features.num_frames(20_000),)
    b = CountingBackend()
    s = vad.VadStream(b, lag_samples=491)
    bounds = [0, *sorted(cuts), x.shape[0]]
    parts = [s.feed(x[a:c]) for a, c in zip(bounds, bounds[1:])]
    parts.append(s.flush())
    np.testing.assert_array_equal(np.concatenate(parts), offline)
    # every whole window is scored as it arrives; flush pads one only if a frame still needs it
    assert len(b.seen) == max(x.shape[0] // 512, vad.windows_needed(offline.shape[0], 512, 491))
    # frame n's probability is frame n's at lag 0 read from the windows 491 samples earlier
    first, w = vad.frame_window_weights(10, 512, 491)
    probs = [(k % 10) / 10 for k in range(first, first + w.size)]
    assert offline[10] == pytest.approx(float(np.dot(w, probs)), abs=1e-7)
