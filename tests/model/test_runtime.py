"""The torch-free runtime: model.json validation, OnnxRunner = TorchRunner, MotionEngine chunking,
seeded sampling, offline = streaming, and a run with torch made unimportable."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from speechact.driver.audio import load_audio_16k
from speechact.errors import InputError
from speechact.model.features import frames_complete, num_frames
from speechact.model.retention import rotary_cos_sin_np
from speechact.model.runtime import (
    METADATA_FILE,
    ModelMeta,
    MotionEngine,
    OnnxRunner,
    TorchRunner,
    _zeros_state,
    decode_random_codes,
    generate_offline,
    padding_samples,
    rotary_cos_sin,
    sample_code,
)
from speechact.model.translator import sample_codes
from tests.conftest import LIBRIVOX, TAKE1
from tests.fakes.no_torch import BLOCK_TORCH
from tests.fakes.tiny_model import tiny_model
from tests.model.streaming import push_in_blocks
from tests.model.tolerance import assert_f32_close, f32_tol, torch_reductions

MOTION_KEYS = ("poses", "trans", "expressions")


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    return tiny_model(tmp_path_factory)


@pytest.fixture(scope="module")
def onnx_runner(tiny):
    return OnnxRunner(tiny.model_dir)


@pytest.fixture(scope="module")
def torch_runner(tiny):
    return TorchRunner(tiny.run_dir)


@pytest.fixture(scope="module")
def speech():
    return load_audio_16k(TAKE1.with_suffix(".wav"))


def _stream(runner, samples, blocks, **kw):
    """Push ``samples`` in blocks of the given sizes (cycled), flush; return stacked arrays."""
    engine = MotionEngine(runner, **kw)
    frames = push_in_blocks(engine, samples, blocks)
    assert [f.index for f in frames] == list(range(len(frames)))
    return {
        "poses": np.stack([f.poses for f in frames]),
        "trans": np.stack([f.trans for f in frames]),
        "expressions": np.stack([f.expressions for f in frames]),
        "codes": np.array(engine.codes),
    }


def _motion_tol(torch_runner) -> dict:
    """``n``/``layers`` for float32 rounding (tests/model/tolerance.py) once the codes agree: the
    motion then differs only by the rounding in the decoder, G_P and face networks."""
    return torch_reductions(torch_runner.vqvae.decoder, torch_runner.gp, torch_runner.face_model)


def _assert_motion_close(got, ref, torch_runner, what: str) -> None:
    tol = _motion_tol(torch_runner)
    for k in MOTION_KEYS:
        assert_f32_close(got[k], ref[k], **tol, what=f"{what}: {k}")


def test_rotary_phases_match_the_training_code_at_hour_long_positions():
    for window in (0, 1, 7, 27_000, 10**6):
        cos, sin = rotary_cos_sin(window, 16, 10000.0)
        ref_cos, ref_sin = rotary_cos_sin_np(np.array([window]), 16, 10000.0)
        assert cos.shape == (1, 8) and cos.dtype == np.float32
        np.testing.assert_array_equal(cos, ref_cos.astype(np.float32))
        np.testing.assert_array_equal(sin, ref_sin.astype(np.float32))


class _FixedUniform:
    """A stand-in for np.random.Generator that returns given uniforms (to compare algorithms)."""

    def __init__(self, values):
        self.values = list(values)

    def random(self):
        return self.values.pop(0)


def test_numpy_sampling_reproduces_the_translators_inverse_cdf():
    rng = np.random.default_rng(1)
    for trial in range(200):
        k = int(rng.integers(2, 64))
        logits = rng.normal(0, 3, k).astype(np.float32)
        temperature = float(rng.choice([0.3, 0.7, 1.0, 2.0]))
        top_k = None if trial % 3 == 0 else int(rng.integers(1, k + 1))
        gen = torch.Generator().manual_seed(trial)
        ref = int(sample_codes(torch.from_numpy(logits)[None], temperature, top_k, gen)[0])
        u = float(torch.rand(1, 1, generator=torch.Generator().manual_seed(trial))[0, 0])
        assert sample_code(logits, temperature, top_k, _FixedUniform([u])) == ref
    assert sample_code(np.array([0.0, 3.0, 1.0]), 0.0, None, None) == 1  # argmax needs no RNG


def test_onnx_runner_equals_torch_runner(onnx_runner, torch_runner, speech):
    """The same engine over both runners: argmax, and seeded sampling (codes too)."""
    for kw in ({}, {"temperature": 1.0, "seed": 3, "speaker": "lawrence"}):
        a = _stream(onnx_runner, speech, [320], **kw)
        b = _stream(torch_runner, speech, [320], **kw)
        np.testing.assert_array_equal(a["codes"], b["codes"])
        _assert_motion_close(a, b, torch_runner, f"onnxruntime vs torch {kw}")
    assert np.unique(a["codes"]).size > 3  # sampling visits many codes
    assert a["poses"].std(0).mean() > 1e-2  # the random model's motion really moves


def test_streaming_in_any_blocks_equals_offline(onnx_runner, torch_runner):
    """Odd block sizes, a clip whose length is not a whole number of windows (LibriVox, 5.3 s)."""
    x = load_audio_16k(LIBRIVOX)
    total = num_frames(x.shape[0])
    assert total % onnx_runner.meta.w_m != 0 and padding_samples(x.shape[0], 4, onnx_runner.meta.features) > 0
    ref = generate_offline(onnx_runner, x)
    assert ref["poses"].shape == (total, 165) and ref["expressions"].shape == (total, 100)
    for blocks in ([1, 7, 5000, 13], [112], [1600], [x.shape[0]]):
        got = _stream(onnx_runner, x, blocks)
        assert got["poses"].shape[0] == total
        _assert_motion_close(got, ref, torch_runner, f"blocks {blocks} vs offline")
        np.testing.assert_array_equal(got["codes"], ref["codes"])


def test_jaw_comes_from_the_face_and_trans_is_height_only(onnx_runner, torch_runner, speech):
    out = generate_offline(onnx_runner, speech[:32000])
    engine = MotionEngine(onnx_runner)
    frames = engine.push(speech[:32000]) + engine.flush()
    jaw = np.stack([f.jaw for f in frames])
    tol = _motion_tol(torch_runner)
    assert_f32_close(jaw, out["poses"][:, 66:69], **tol, what="streamed jaw vs offline poses")
    assert np.all(out["trans"][:, [0, 2]] == 0)  # G_P predicts the height only


def test_same_seed_same_motion_different_seed_different_motion(onnx_runner, torch_runner, speech):
    x = speech[:48000]
    a = generate_offline(onnx_runner, x, temperature=1.0, seed=5)
    b = generate_offline(onnx_runner, x, temperature=1.0, seed=5)
    c = generate_offline(onnx_runner, x, temperature=1.0, seed=6)
    for k in MOTION_KEYS:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["codes"], c["codes"])
    assert np.abs(a["poses"] - c["poses"]).max() > 1e-2
    # reset(seed) replays a stream
    engine = MotionEngine(onnx_runner, temperature=1.0, seed=5)
    first = engine.push(x) + engine.flush()
    engine.reset(6)
    second = engine.push(x) + engine.flush()
    engine.reset(5)
    third = engine.push(x) + engine.flush()
    assert np.array_equal(np.stack([f.poses for f in first]), np.stack([f.poses for f in third]))
    got = np.stack([f.poses for f in second])
    assert_f32_close(got, c["poses"], **_motion_tol(torch_runner), what="reset(6) stream vs offline seed 6")


def test_frames_carry_the_arrival_time_of_the_block_that_completed_their_window(onnx_runner, speech):
    engine = MotionEngine(onnx_runner)
    block = 800  # 50 ms
    seen = {}
    for i in range(0, 48000, block):
        for f in engine.push(speech[i : i + block], arrival_s=1000.0 + i):
            seen[f.index] = f.origin_s
    tail = engine.flush(arrival_s=5000.0)
    assert len(seen) + len(tail) == 90
    assert all(f.origin_s == 5000.0 for f in tail) and [f.t_s for f in tail] == [f.index / 30 for f in tail]
    for index, origin in seen.items():
        # window w = index // 4 needs MFCC frames up to 4w + 3: the first block after which
        # that many frames are complete is the one whose arrival the frame carries
        need = 4 * (index // 4 + 1)
        first = next(i for i in range(0, 48000, block) if frames_complete(i + block) >= need)
        assert origin == 1000.0 + first
    with pytest.raises(RuntimeError, match="reset"):
        engine.push(speech[:10])


def test_engine_and_offline_bad_input(onnx_runner):
    with pytest.raises(InputError, match="speaker 'nobody'.*scott, lawrence"):
        MotionEngine(onnx_runner, speaker="nobody")
    assert MotionEngine(onnx_runner, speaker="4").speaker == 1  # dataset id works too
    with pytest.raises(InputError, match="temperature"):
        MotionEngine(onnx_runner, temperature=-1)
    with pytest.raises(InputError, match="top-k"):
        MotionEngine(onnx_runner, temperature=1.0, top_k=10_000)
    x = np.zeros(8000, np.float32)
    x[4321] = np.nan
    with pytest.raises(InputError, match="NaN/inf.*sample 4321"):
        generate_offline(onnx_runner, x)
    with pytest.raises(InputError, match="NaN/inf"):
        MotionEngine(onnx_runner).push(x)
    with pytest.raises(InputError, match="shorter than one motion frame"):
        generate_offline(onnx_runner, np.zeros(100, np.float32))
    with pytest.raises(InputError, match="1-D"):
        generate_offline(onnx_runner, np.zeros((2, 8000), np.float32))


def test_random_codes_baseline(tiny):
    a = decode_random_codes(tiny.model_dir, 50, seed=1)
    b = decode_random_codes(tiny.model_dir, 50, seed=1)
    c = decode_random_codes(tiny.model_dir, 50, seed=2)
    assert (
        a["poses"].shape == (50, 165) and a["trans"].shape == (50, 3) and a["expressions"].shape == (50, 100)
    )
    np.testing.assert_array_equal(a["poses"], b["poses"])
    assert not np.array_equal(a["poses"], c["poses"])


def test_generate_offline_takes_the_call_the_evaluation_makes(tiny, speech):
    """speechact.model.evaluate calls generate_offline(Path, float32 audio, *, speaker, seed, temperature)."""
    from speechact.model import evaluate

    out = evaluate.runtime_generate(tiny.model_dir, speech[:16000], speaker=None, seed=0, temperature=0.0)
    assert out["poses"].shape == (30, 165)
    rand = evaluate.runtime_random_codes(tiny.model_dir)
    assert rand is not None and rand(12, 3)["poses"].shape == (12, 165)


# ----------------------------------------------------------------------------------- model dirs


def _copy(tiny, tmp_path):
    d = tmp_path / "model"
    shutil.copytree(tiny.model_dir, d)
    return d


def _edit(d, change):
    meta = json.loads((d / METADATA_FILE).read_text())
    change(meta)
    (d / METADATA_FILE).write_text(json.dumps(meta))


def test_model_directory_problems_name_the_file_and_key(tiny, tmp_path):
    with pytest.raises(InputError, match="model directory not found"):
        OnnxRunner(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match=r"empty/model.json: missing.*speechact export"):
        OnnxRunner(empty)
    cases = [
        (
            lambda m: m.update(format_version=99),
            r"model.json: key 'format_version' is 99, this speechact reads 1",
        ),
        (lambda m: m.update(format="other"), r"model.json: key 'format' is 'other'"),
        (
            lambda m: m.update(body_model="smplx-file.npz"),
            r"key 'body_model' is 'smplx-file.npz' but 'points.body_model'",
        ),
        (lambda m: m.update(num_points=m["num_points"] + 1), r"key 'num_points' is \d+, but 'points' lists"),
        (lambda m: m["points"]["keypoints"].append("Tail"), r"'points.keypoints' names unknown joint 'Tail'"),
        (lambda m: m.pop("w_m"), r"model.json: missing key 'w_m'"),
        (lambda m: m["translator"].update(state_shape=[1, 2]), r"key 'state_shape' must be"),
        (lambda m: m["features"].update(n_fft="big"), r"key 'features'.*n_fft"),
        (lambda m: m.update(speakers=[]), r"key 'speakers' is empty"),
    ]
    for i, (change, message) in enumerate(cases):
        d = _copy(tiny, tmp_path / f"case{i}")
        _edit(d, change)
        with pytest.raises(InputError, match=message):
            OnnxRunner(d)
    # a point count that disagrees with the graphs themselves (metadata edited consistently)
    d = _copy(tiny, tmp_path / "points")

    def fewer_points(m):
        m["points"]["indices"] = m["points"]["indices"][:-1]
        m["num_points"] -= 1

    _edit(d, fewer_points)
    with pytest.raises(
        InputError, match=r"decoder_step.onnx: output 'points' has \d+ points per frame.*'num_points'"
    ):
        OnnxRunner(d)
    # state shape that disagrees with the translator graph
    d = _copy(tiny, tmp_path / "state")
    _edit(d, lambda m: m["translator"].update(state_shape=[1, 5, 2, 17, 33], head_dim=16))
    with pytest.raises(
        InputError, match=r"translator_step.onnx: 'state' has shape .*'translator.state_shape'"
    ):
        OnnxRunner(d)
    # graph files: missing, truncated, replaced
    d = _copy(tiny, tmp_path / "missing")
    (d / "gp.onnx").unlink()
    with pytest.raises(InputError, match=r"gp.onnx: graph file missing"):
        OnnxRunner(d)
    d = _copy(tiny, tmp_path / "truncated")
    data = (d / "face_step.onnx").read_bytes()
    (d / "face_step.onnx").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"face_step.onnx: \d+ bytes, but .*'graphs.face_step.bytes'"):
        OnnxRunner(d)
    d = _copy(tiny, tmp_path / "replaced")
    (d / "face_step.onnx").write_bytes(bytes(len(data)))
    with pytest.raises(InputError, match=r"face_step.onnx: SHA-256 differs"):
        OnnxRunner(d)
    d = _copy(tiny, tmp_path / "json")
    (d / METADATA_FILE).write_text("{not json")
    with pytest.raises(InputError, match="not readable JSON"):
        ModelMeta.load(d)


def test_the_live_path_runs_without_torch(tiny, torch_runner):
    """OnnxRunner + MotionEngine + generate_offline in a process where importing torch fails."""
    tol_per_rad = f32_tol(**_motion_tol(torch_runner))  # times max |poses| in the child
    code = BLOCK_TORCH + textwrap.dedent(
        f"""
        import numpy as np
        from speechact.driver.audio import load_audio_16k
        from speechact.model.runtime import MotionEngine, OnnxRunner, generate_offline
        x = load_audio_16k({str(TAKE1.with_suffix(".wav"))!r})
        runner = OnnxRunner({str(tiny.model_dir)!r})
        engine = MotionEngine(runner)
        frames = []
        for i in range(0, x.shape[0], 320):
            frames += engine.push(x[i : i + 320])
        frames += engine.flush()
        ref = generate_offline(runner, x)
        err = np.abs(np.stack([f.poses for f in frames]) - ref["poses"]).max()
        assert len(frames) == 300 and err <= {tol_per_rad!r} * np.abs(ref["poses"]).max(), err
        try:
            import torch  # noqa: F401
        except ImportError:
            pass
        else:
            raise AssertionError("torch was importable")
        assert not [m for m in sys.modules if m == "torch" or m.startswith("torch.")]
        print("ok", len(frames))
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "ok 300"


# --- the conv audio encoder and the onset channel (issue 16.1) ---------------------------------


@pytest.fixture(scope="module")
def conv(tmp_path_factory):
    from tests.fakes.tiny_model import tiny_conv_model

    return tiny_conv_model(tmp_path_factory)


def test_conv_encoder_model_streams_exactly_and_matches_torch(conv, speech):
    """The conv encoder's cache travels in the runner's state: streaming in odd blocks = offline,
    and onnxruntime = torch (codes equal, motion to float32 rounding); the engine's feature
    windows carry the onset channel, the face takes the 64 MFCC."""
    onnx_r, torch_r = OnnxRunner(conv.model_dir), TorchRunner(conv.run_dir)
    meta = onnx_r.meta
    assert (meta.audio_encoder, meta.features.onset, meta.features.num_features) == ("conv", True, 65)
    assert meta.encoder_cache_size == torch_r.translator.encoder_cache_size > 0
    state, _, _ = _zeros_state(meta)
    assert isinstance(state, tuple) and state[1].shape == (1, meta.encoder_cache_size)
    x = speech[:40000]
    ref = generate_offline(onnx_r, x)
    for blocks in ([1, 7, 5000, 13], [1600]):
        got = _stream(onnx_r, x, blocks)
        np.testing.assert_array_equal(got["codes"], ref["codes"])
        _assert_motion_close(got, ref, torch_r, f"conv encoder, blocks {blocks} vs offline")
    other = _stream(torch_r, x, [320])
    np.testing.assert_array_equal(other["codes"], ref["codes"])
    _assert_motion_close(other, ref, torch_r, "conv encoder, torch vs onnxruntime")


def test_metadata_without_the_encoder_keys_is_the_linear_encoder(tiny, conv):
    """model.json written before the conv encoder (no audio_encoder / encoder_cache_size /
    lookahead_windows, no features.onset) means today's linear encoder; a conv model whose
    metadata lost its cache size is refused naming the key."""
    d = json.loads((tiny.model_dir / METADATA_FILE).read_text())
    for key in ("audio_encoder", "encoder_cache_size", "lookahead_windows"):
        d["translator"].pop(key, None)
    d["features"].pop("onset", None)
    meta = ModelMeta.from_dict(d, require_graphs=False)
    assert (meta.audio_encoder, meta.encoder_cache_size, meta.lookahead_windows) == ("linear", 0, 0)
    assert meta.features.num_features == 64 and meta.translator_inputs[3:5] == ("state", "cos")
    c = json.loads((conv.model_dir / METADATA_FILE).read_text())
    del c["translator"]["encoder_cache_size"]
    with pytest.raises(InputError, match=r"key 'translator': missing key 'encoder_cache_size'"):
        ModelMeta.from_dict(c, require_graphs=False)
    c["translator"].update(encoder_cache_size=10, lookahead_windows=5)
    with pytest.raises(InputError, match=r"'lookahead_windows' must be 0..3, got 5"):
        ModelMeta.from_dict(c, require_graphs=False)


def test_a_conv_graph_behind_linear_metadata_is_refused(conv, tmp_path):
    d = tmp_path / "model"
    shutil.copytree(conv.model_dir, d)
    meta = json.loads((d / METADATA_FILE).read_text())
    meta["translator"]["audio_encoder"] = "linear"
    (d / METADATA_FILE).write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"translator_step.onnx: graph inputs .*enc_cache.*encoder: linear"):
        OnnxRunner(d)


class _PrevCodes:
    """Our runner, recording the previous code each translator step is given."""

    def __init__(self, runner):
        self._runner, self.prev = runner, []

    def __getattr__(self, name):
        return getattr(self._runner, name)

    def translator_step(self, mfcc_window, speaker, prev_code, state, cos, sin):
        self.prev.append(int(prev_code))
        return self._runner.translator_step(mfcc_window, speaker, prev_code, state, cos, sin)


def test_sampling_starts_from_a_seeded_random_code_and_argmax_from_bos(onnx_runner, speech):
    meta = onnx_runner.meta
    x = speech[:8000]
    for temperature in (0.0, 1.0):
        rng = np.random.Generator(np.random.PCG64(3))
        first = meta.bos if temperature == 0 else int(rng.integers(meta.num_codes))
        offline = _PrevCodes(onnx_runner)
        generate_offline(offline, x, temperature=temperature, seed=3)
        streamed = _PrevCodes(onnx_runner)
        engine = MotionEngine(streamed, temperature=temperature, seed=3)
        engine.push(x)
        engine.flush()
        assert offline.prev[0] == streamed.prev[0] == first
        assert offline.prev[1:] == streamed.prev[1 : len(offline.prev)]


def test_lookahead_model_streams_exactly_and_delays_its_frames_by_d_windows(tmp_path_factory, speech):
    """lookahead_windows = 2 (issue 16.5): the engine decodes code n when audio window n + 2 is in,
    so frames leave two windows (267 ms) later than without it; streaming = offline, and the codes
    are the torch translator's own ``generate`` over the same features (training's semantics)."""
    from speechact.model.features import mfcc_frames
    from tests.fakes.tiny_model import tiny_conv_model

    la = tiny_conv_model(tmp_path_factory, lookahead_windows=2)
    onnx_r, torch_r = OnnxRunner(la.model_dir), TorchRunner(la.run_dir)
    meta = onnx_r.meta
    assert meta.lookahead_windows == 2 and abs(meta.lookahead_s - 8 / 30) < 1e-12
    x = speech[:24000]  # 45 frames: 12 windows, the last one partial
    ref = generate_offline(onnx_r, x, vad=False, idle=False)
    assert ref["poses"].shape[0] == num_frames(x.shape[0]) and ref["codes"].shape == (12,)
    for blocks in ([1, 7, 5000, 13], [533]):
        got = _stream(onnx_r, x, blocks, vad=False, idle=False)
        np.testing.assert_array_equal(got["codes"], ref["codes"])
        _assert_motion_close(got, ref, torch_r, f"lookahead 2, blocks {blocks} vs offline")
    # the same codes as the torch translator decoding the padded features itself
    pad = padding_samples(x.shape[0], 4, meta.features, extra_windows=2)
    feats = mfcc_frames(np.concatenate([x, np.zeros(pad, np.float32)]), meta.features)[: (12 + 2) * 4]
    with torch.no_grad():
        codes = torch_r.translator.generate(torch.from_numpy(feats)[None], torch.tensor([0]))
    np.testing.assert_array_equal(codes[0].numpy(), ref["codes"])
    # frames of window n leave with the block that completes audio window n + 2
    engine = MotionEngine(onnx_r, vad=False, idle=False)
    block, seen = 800, {}
    for i in range(0, 24000, block):
        for f in engine.push(x[i : i + block], arrival_s=float(i)):
            seen[f.index] = f.origin_s
    assert engine.stats()["lookahead_ms"] == pytest.approx(266.667, abs=1e-3)
    assert seen and max(seen) < 4 * (12 - 2)  # the last two windows wait for the flush
    for index, origin in seen.items():
        need = 4 * (index // 4 + 1 + 2)
        first = next(i for i in range(0, 24000, block) if frames_complete(i + block) >= need)
        assert origin == float(first), f"frame {index}"
    tail = engine.flush(arrival_s=1e6)
    assert len(seen) + len(tail) == num_frames(x.shape[0])


def test_engine_analyses_the_audio_once_per_window_from_its_own_copy(onnx_runner, speech):
    """Between windows push only keeps the samples; the MFCC, VAD, levels and face analysis run
    once per code window on all of them (one warm pass instead of one cold pass per block). The
    samples are copied at push: a caller that reuses its block buffer changes nothing."""
    x = speech[:48000]
    ref = MotionEngine(onnx_runner)
    want = []
    for i in range(0, x.shape[0], 320):
        want += ref.push(x[i : i + 320].copy())
    want += ref.flush()
    engine = MotionEngine(onnx_runner)
    buf = np.empty(320, np.float32)  # one buffer for every block, as audio callbacks do
    got, empty = [], 0
    for i in range(0, x.shape[0], 320):
        buf[:] = x[i : i + 320]
        out = engine.push(buf)
        empty += not out
        got += out
        buf[:] = np.nan  # overwritten before the next block arrives
    got += engine.flush()
    assert len(got) == len(want) == num_frames(x.shape[0])
    for f, g in zip(want, got):
        for k in ("poses", "trans", "expressions", "speech_prob", "visemes", "blink", "mouth_open"):
            np.testing.assert_array_equal(getattr(g, k), getattr(f, k), err_msg=f"frame {f.index} {k}")
    windows = engine.stats()["windows"]
    assert empty >= x.shape[0] // 320 - windows  # no frames between windows
    # the features ran once per window (and at the flush), not once per block (150 blocks)
    assert len(engine.stage_s["features"].values) <= windows + 1 < x.shape[0] // 320
    assert len(engine.stage_s["vad"].values) <= windows + 1
    assert engine.stats()["samples"] == x.shape[0]
    # analysis="early" also analyses at the push before a window completes: the same frames,
    # and the push that completes a window analyses only its own block
    early = MotionEngine(onnx_runner, analysis="early")
    got, passes = [], []
    for i in range(0, x.shape[0], 320):
        before = early._pending_len
        out = early.push(x[i : i + 320])
        if out:
            passes.append(before)
        got += out
    got += early.flush()
    assert len(got) == len(want)
    for f, g in zip(want, got):
        for k in ("poses", "trans", "expressions", "speech_prob", "visemes", "blink", "mouth_open"):
            np.testing.assert_array_equal(getattr(g, k), getattr(f, k), err_msg=f"early, frame {f.index} {k}")
    assert passes and max(passes) == 0  # nothing left over from earlier blocks at a window
    assert windows + 1 < len(early.stage_s["features"].values) <= 2 * windows + 1
    with pytest.raises(InputError, match="analysis"):
        MotionEngine(onnx_runner, analysis="sometimes")


@pytest.fixture(scope="module")
def causal(tmp_path_factory):
    """The tiny model with the causal MFCC framing (frames complete at their frame's end)."""
    import yaml

    from speechact.model.export import export_model, write_random_checkpoints
    from speechact.model.train_config import resolve_config_path
    from tests.fakes.tiny_model import SPEAKERS, TinyModel

    base = tmp_path_factory.mktemp("tiny-causal")
    cfg = yaml.safe_load(resolve_config_path("tiny", "model").read_text())
    cfg["features"] = {**(cfg.get("features") or {}), "framing": "causal"}
    (base / "model.yaml").write_text(yaml.safe_dump(cfg))
    write_random_checkpoints(base / "run", base / "model.yaml", speakers=SPEAKERS, seed=0)
    export_model(base / "run", base / "model", progress=False, verify=False)
    return TinyModel(base / "run", base / "model")


def test_causal_features_model_streams_exactly_with_the_vad(causal, torch_runner, speech):
    """Causal MFCC frames complete at their motion frame's end, up to 32 ms before Silero's
    window over it: the engine reads the VAD with a lag instead of waiting for it, so frames
    leave as soon as their MFCC is complete, and streaming = offline, speaking probabilities
    bit for bit."""
    from speechact.model import vad

    r = OnnxRunner(causal.model_dir)
    cfg = r.meta.features
    assert cfg.framing == "causal"
    lag = vad.lag_for_features(cfg)
    assert 0 < lag < 512
    x = speech[:48000]
    ref = generate_offline(r, x)
    np.testing.assert_array_equal(
        ref["speech_prob"], np.clip(vad.speech_probabilities(x, lag_samples=lag), 0, 1).astype(np.float32)
    )
    assert ref["speech_prob"].max() > 0.9  # the detector hears the speech
    for blocks in ([320], [1, 7, 5000, 13], [160]):
        got = _stream(r, x, blocks)
        np.testing.assert_array_equal(got["codes"], ref["codes"])
        _assert_motion_close(got, ref, torch_runner, f"causal, blocks {blocks} vs offline")
    engine = MotionEngine(r)
    seen = {}
    for i in range(0, x.shape[0], 320):
        for f in engine.push(x[i : i + 320], arrival_s=float(i)):
            seen[f.index] = (f.origin_s, f.speech_prob)
    tail = engine.flush()
    assert engine.stats()["vad_lag_ms"] == pytest.approx(1e3 * lag / 16000)
    probs = [p for _, p in seen.values()] + [f.speech_prob for f in tail]
    np.testing.assert_array_equal(np.array(probs, np.float32), ref["speech_prob"])
    for index, (origin, _) in seen.items():
        # the block that completed the window's last MFCC frame (at that frame's end): no wait
        need = 4 * (index // 4 + 1)
        first = next(i for i in range(0, x.shape[0], 320) if frames_complete(i + 320, cfg) >= need)
        assert origin == float(first), f"frame {index}"


def test_a_nan_is_reported_by_the_push_that_completes_its_window(onnx_runner):
    engine = MotionEngine(onnx_runner)
    x = np.zeros(320, np.float32)
    assert engine.push(x) == []  # 20 ms: no window yet
    bad = x.copy()
    bad[17] = np.inf
    assert engine.push(bad) == []  # kept, not analysed yet
    with pytest.raises(InputError, match="NaN/inf sample at stream sample 337"):
        for _ in range(20):  # a window (133 ms + the MFCC lookahead) completes within 400 ms
            engine.push(x)
    engine.reset()
    with pytest.raises(InputError, match="NaN/inf sample at stream sample 0"):
        engine.push(np.full(8000, np.nan, np.float32))
        engine.flush()
