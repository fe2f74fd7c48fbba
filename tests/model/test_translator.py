"""Translator: modes agree, seeded decoding, contrastive loss (Eq. 5), feature queue, overfitting,
and the recurrent step through ONNX export + onnxruntime."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import onnxruntime as ort
import pytest
import soundfile as sf
import torch
import torch.nn.functional as F

from speechact.errors import InputError
from speechact.model.retention import RetentionConfig
from speechact.model.translator import (
    FeatureQueue,
    Translator,
    TranslatorConfig,
    TranslatorStep,
    contrastive_loss,
    rotary_cos_sin,
    sample_codes,
    shift_codes,
    soft_code_features,
)
from tests.conftest import TAKE1
from tests.model.tolerance import assert_f32_close

TINY = TranslatorConfig(
    num_codes=48,
    num_speakers=3,
    retention=RetentionConfig(dim=32, heads=4, layers=2, ffn_dim=64, dropout=0.0),
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors: one intra-op thread is faster, and fair on the shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _translator(cfg: TranslatorConfig = TINY, seed: int = 0) -> Translator:
    torch.manual_seed(seed)
    tr = Translator(cfg).eval()
    tr.set_mfcc_stats(torch.full((cfg.mfcc_dim,), -3.0), torch.full((cfg.mfcc_dim,), 40.0))
    return tr


def _mfcc(batch: int, windows: int, seed: int = 1) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(batch, windows * TINY.w_m, TINY.mfcc_dim, generator=gen) * 40.0 - 3.0


def test_forward_chunk_and_step_agree():
    tr = _translator()
    b, n = 2, 37
    mfcc = _mfcc(b, n)
    speaker = torch.tensor([0, 2])
    codes = torch.randint(0, TINY.num_codes, (b, n), generator=torch.Generator().manual_seed(2))
    prev = shift_codes(codes, TINY.bos)
    assert (prev[:, 0] == TINY.bos).all() and torch.equal(prev[:, 1:], codes[:, :-1])
    with torch.no_grad():
        logits = tr(mfcc, speaker, prev)
        assert logits.shape == (b, n, TINY.num_codes)
        # recurrent, one window at a time
        state = tr.init_state(b)
        cos, sin = rotary_cos_sin(np.arange(n), TINY)
        steps = []
        for i in range(n):
            window = mfcc[:, i * TINY.w_m : (i + 1) * TINY.w_m]
            lg, state = tr.step(window, speaker, prev[:, i], state, cos[i], sin[i])
            steps.append(lg)
        # chunkwise, uneven chunks
        state_c, chunks, start = tr.init_state(b), [], 0
        for size in (5, 1, 20, 11):
            sl = slice(start * TINY.w_m, (start + size) * TINY.w_m)
            lg, state_c = tr.forward_chunk(
                mfcc[:, sl], speaker, prev[:, start : start + size], state_c, start
            )
            chunks.append(lg)
            start += size
    # float32 rounding only (tests/model/tolerance.py): the audio projection's w_m * 64 inputs
    # are the longest sum; the retention layers plus the projection and the head
    tol = {"n": TINY.w_m * TINY.mfcc_dim, "layers": TINY.retention.layers + 2}
    assert_f32_close(torch.stack(steps, dim=1), logits, **tol, what="recurrent vs parallel logits")
    assert_f32_close(torch.cat(chunks, dim=1), logits, **tol, what="chunkwise vs parallel logits")


def test_greedy_generate_is_consistent_with_teacher_forcing():
    """Argmax decoding in recurrent mode, fed back as teacher forcing, is its own parallel argmax."""
    tr = _translator()
    mfcc, speaker = _mfcc(2, 25), torch.tensor([1, 0])
    codes = tr.generate(mfcc, speaker)
    assert codes.shape == (2, 25) and codes.dtype == torch.long
    assert torch.equal(codes, tr.generate(mfcc, speaker, temperature=0.0, seed=123))
    assert torch.equal(codes, tr.generate(mfcc, speaker, temperature=1.0, top_k=1, seed=5))
    with torch.no_grad():
        logits = tr(mfcc, speaker, shift_codes(codes, TINY.bos))
    assert torch.equal(logits.argmax(-1), codes)


def test_seeded_sampling_is_reproducible_and_seeds_differ():
    tr = _translator()
    mfcc, speaker = _mfcc(1, 40), torch.tensor([2])
    a = tr.generate(mfcc, speaker, temperature=1.0, seed=7)
    b = tr.generate(mfcc, speaker, temperature=1.0, seed=7)
    c = tr.generate(mfcc, speaker, temperature=1.0, seed=8)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    top = tr.generate(mfcc, speaker, temperature=1.0, top_k=3, seed=7)
    with torch.no_grad():
        logits = tr(mfcc, speaker, shift_codes(top, TINY.bos))[0]
    allowed = logits.topk(3, dim=-1).indices
    assert (allowed == top[0].unsqueeze(-1)).any(-1).all()
    assert not tr.training


def test_sampler_follows_the_distribution():
    probs = torch.tensor([0.5, 0.0, 0.3, 0.2])
    logits = probs.clamp(min=1e-30).log().expand(40_000, 4)
    gen = torch.Generator().manual_seed(0)
    codes = sample_codes(logits, temperature=1.0, generator=gen)
    freq = torch.bincount(codes, minlength=4).double() / codes.numel()
    assert freq[1] == 0
    assert (freq - probs.double()).abs().max() < 0.01  # 4 sigma at n = 40,000
    # temperature sharpens; top_k keeps only the largest
    sharp = sample_codes(logits, temperature=0.05, generator=gen)
    assert (sharp == 0).double().mean() > 0.99
    assert set(sample_codes(logits, 1.0, top_k=2, generator=gen).unique().tolist()) == {0, 2}
    with pytest.raises(InputError, match="temperature"):
        sample_codes(logits, -1.0)


def test_contrastive_loss_hand_computed():
    # cosine form: sims 0.6 (positive), 0 and -1 (negatives); tau 0.5 -> logits 1.2, 0, -2
    p = torch.tensor([[2.0, 0.0]])
    p_pos = torch.tensor([[3.0, 4.0]])
    negatives = torch.tensor([[0.0, 3.0], [-1.0, 0.0]])
    expected = math.log(math.exp(1.2) + 1.0 + math.exp(-2.0)) - 1.2
    assert contrastive_loss(p, p_pos, negatives, tau=0.5).item() == pytest.approx(expected, abs=1e-6)
    # dot-product form: pos = 1, neg = 2, tau 1
    got = contrastive_loss(torch.tensor([[1.0, 2.0]]), torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 1.0]]),
                           tau=1.0, normalize=False)  # fmt: skip
    assert got.item() == pytest.approx(math.log(math.e + math.e**2) - 1.0, abs=1e-6)
    # masking: row 0 may not use negative 1, row 1 uses none (its loss is log 1 = 0); mean of rows
    mask = torch.tensor([[True, False], [False, False]])
    p2, pos2 = torch.cat([p, p]), torch.cat([p_pos, p_pos])
    got = contrastive_loss(p2, pos2, negatives, tau=0.5, negative_mask=mask)
    assert got.item() == pytest.approx((math.log(math.exp(1.2) + 1.0) - 1.2) / 2, abs=1e-6)
    # per-row negatives (B, L, D) equal the shared form
    shared = contrastive_loss(p2, pos2, negatives, tau=0.7)
    per_row = contrastive_loss(p2, pos2, negatives.expand(2, 2, 2), tau=0.7)
    assert per_row.item() == pytest.approx(shared.item(), abs=1e-7)


def test_contrastive_loss_is_lower_far_from_the_negatives():
    torch.manual_seed(0)
    negatives = torch.randn(64, 16)
    p_pos = torch.randn(4, 16)
    near_negatives = negatives[:4] + 0.05 * torch.randn(4, 16)
    far_from_negatives = -negatives.mean(0, keepdim=True).expand(4, 16) + 0.5 * p_pos
    assert contrastive_loss(far_from_negatives, p_pos, negatives) < contrastive_loss(
        near_negatives, p_pos, negatives
    )
    # and its gradient pushes p away from the negatives, through soft codebook features
    logits = torch.zeros(1, 5, 8, requires_grad=True)
    codebook = torch.randn(8, 16)
    p = soft_code_features(logits, codebook).mean(dim=1)  # (1, 16), time average
    loss = contrastive_loss(p, codebook[:1], codebook[1:])
    loss.backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0
    with torch.no_grad():
        stepped = soft_code_features(logits - 0.5 * logits.grad, codebook).mean(dim=1)
        assert contrastive_loss(stepped, codebook[:1], codebook[1:]) < loss


def test_soft_code_features():
    codebook = torch.randn(6, 3)
    hard = torch.full((2, 4, 6), -1e4)
    hard[..., 2] = 0.0
    assert torch.allclose(soft_code_features(hard, codebook), codebook[2].expand(2, 4, 3))
    uniform = soft_code_features(torch.zeros(1, 1, 6), codebook)
    assert torch.allclose(uniform[0, 0], codebook.mean(0), atol=1e-6)
    with pytest.raises(InputError, match="codebook"):
        soft_code_features(torch.zeros(1, 1, 5), codebook)


def test_feature_queue_never_gives_the_current_clip():
    queue = FeatureQueue(size=6, dim=2)
    assert len(queue) == 0
    queue.push(
        torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]), clip_ids=[10, 11, 10], speaker_ids=[0, 1, 0]
    )
    feats, mask = queue.negatives(torch.tensor([10, 12]))
    assert feats.shape == (3, 2)
    assert mask.tolist() == [[False, True, False], [True, True, True]]
    assert queue.negatives_for_clip(10).tolist() == [[2.0, 0.0]]
    _, mask = queue.negatives([12], speaker_ids=[1], exclude_same_speaker=True)
    assert mask.tolist() == [[True, False, True]]
    # FIFO: pushing 5 more drops the 2 oldest
    queue.push(torch.arange(10.0).view(5, 2), clip_ids=[20, 21, 22, 23, 24])
    assert len(queue) == 6
    assert sorted(queue.clip_ids.tolist()) == [10, 20, 21, 22, 23, 24]
    feats, mask = queue.negatives([10])
    assert mask.sum() == 5 and (feats[~mask[0]] == torch.tensor([3.0, 0.0])).all()
    # masked entries of the current clip cannot change the loss
    p, p_pos = torch.tensor([[0.3, -1.0]]), torch.tensor([[1.0, 1.0]])
    base = contrastive_loss(p, p_pos, feats, negative_mask=mask)
    feats[~mask[0]] = torch.tensor([0.3, -1.0])  # the current clip's entry set equal to p
    assert contrastive_loss(p, p_pos, feats, negative_mask=mask).item() == pytest.approx(base.item())
    with pytest.raises(InputError, match="features must be"):
        queue.push(torch.zeros(1, 3), clip_ids=[1])


def test_translator_overfits_real_mfcc_windows():
    """A tiny translator memorises 75 code targets over a real 10 s speech slice (teacher forcing).

    MFCCs: 64 coefficients per 30 fps frame from librosa (the project's streaming MFCC is the
    training input; librosa here only makes realistic values). Codes: a fixed random sequence.
    """
    import librosa

    audio, sr = sf.read(f"{TAKE1}.wav", dtype="float32")
    mfcc = librosa.feature.mfcc(y=audio, sr=sr, n_mfcc=64, n_fft=2048, hop_length=533, n_mels=128).T
    mfcc = torch.from_numpy(np.ascontiguousarray(mfcc[:300]))[None]  # (1, 300, 64): 75 windows
    cfg = TranslatorConfig(
        num_codes=32,
        num_speakers=2,
        retention=RetentionConfig(dim=48, heads=4, layers=2, ffn_dim=96, dropout=0.0),
    )
    torch.manual_seed(0)
    tr = Translator(cfg)
    tr.set_mfcc_stats(mfcc[0].mean(0), mfcc[0].std(0))
    codes = torch.randint(0, cfg.num_codes, (1, 75), generator=torch.Generator().manual_seed(3))
    prev, speaker = shift_codes(codes, cfg.bos), torch.tensor([1])
    opt = torch.optim.Adam(tr.parameters(), lr=3e-3, betas=(0.9, 0.999))
    tr.train()
    losses = []
    for _ in range(150):
        loss = F.cross_entropy(tr(mfcc, speaker, prev).flatten(0, 1), codes.flatten())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    print(f"overfit: cross-entropy {losses[0]:.3f} -> {losses[-1]:.4f}")
    assert losses[0] > 0.8 * math.log(cfg.num_codes)
    assert losses[-1] < losses[0] / 20
    # and it decodes them back autoregressively from the audio alone
    assert (tr.generate(mfcc, speaker) == codes).float().mean() > 0.95


@pytest.mark.filterwarnings("ignore::FutureWarning")  # torch.export internals (treespec)
def test_step_exports_to_onnx_and_matches_onnxruntime(tmp_path):
    """The recurrent step exports with static shapes and real-valued rotary; 30 chained steps in
    onnxruntime (state fed back) match torch to float32 rounding (tests/model/tolerance.py)."""
    tr = _translator(seed=4)
    step = TranslatorStep(tr).eval()
    path = tmp_path / "translator_step.onnx"
    torch.onnx.export(
        step,
        step.example_inputs(batch=1),
        str(path),
        input_names=list(step.input_names),
        output_names=list(step.output_names),
        opset_version=17,
        dynamo=True,
    )
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == list(step.input_names)
    assert all(isinstance(d, int) for i in session.get_inputs() for d in i.shape)  # static shapes
    mfcc, speaker = _mfcc(1, 30, seed=9), torch.tensor([2])
    state_t, state_o = tr.init_state(1), tr.init_state(1).numpy()
    prev = torch.tensor([TINY.bos])
    for i in range(30):
        window = mfcc[:, i * TINY.w_m : (i + 1) * TINY.w_m]
        cos, sin = rotary_cos_sin(np.array([i]), TINY)
        with torch.no_grad():
            logits_t, state_t = tr.step(window, speaker, prev, state_t, cos, sin)
        logits_o, state_o = session.run(
            None,
            {
                "mfcc_window": window.numpy(),
                "speaker": speaker.numpy(),
                "prev_code": prev.numpy(),
                "state": state_o,
                "cos": cos.numpy(),
                "sin": sin.numpy(),
            },
        )
        # the state is a decayed sum over the steps so far: its error grows with i + 1 terms
        tol = {"n": max(TINY.w_m * TINY.mfcc_dim, i + 1), "layers": TINY.retention.layers + 2}
        assert_f32_close(logits_o, logits_t, **tol, what=f"step {i} logits, onnxruntime vs torch")
        assert_f32_close(state_o, state_t, **tol, what=f"step {i} state, onnxruntime vs torch")
        prev = logits_t.argmax(-1)


def test_config_round_trip_and_bad_input():
    d = TINY.to_dict()
    assert d["retention"]["dim"] == 32
    assert TranslatorConfig.from_dict(d) == TINY
    default = TranslatorConfig()
    assert (default.w_m, default.mfcc_dim, default.num_codes) == (4, 64, 2048)
    assert (default.retention.layers, default.retention.dim, default.retention.heads) == (2, 256, 8)
    with pytest.raises(InputError, match=r"ckpt/config.json.*unknown key 'codes'.*allowed: num_codes"):
        TranslatorConfig.from_dict({"codes": 3}, source="ckpt/config.json")
    with pytest.raises(InputError, match=r"translator.retention: unknown key 'depth'"):
        TranslatorConfig.from_dict({"retention": {"depth": 3}})
    with pytest.raises(InputError, match="w_m"):
        TranslatorConfig(w_m=0)
    tr = _translator()
    with pytest.raises(InputError, match=r"mfcc: expected \(B, N \* 4, 64\)"):
        tr(torch.zeros(1, 10, 64), torch.tensor([0]), torch.zeros(1, 2, dtype=torch.long))
    with pytest.raises(InputError, match="speaker"):
        tr.generate(torch.zeros(1, 8, 64), torch.tensor([3]))
    with pytest.raises(InputError, match="prev_codes"):
        tr(torch.zeros(1, 8, 64), torch.tensor([0]), torch.full((1, 2), TINY.bos + 1))
    with pytest.raises(InputError, match="std"):
        tr.set_mfcc_stats(torch.zeros(64), torch.zeros(64))


# --- the conv audio encoder, the onset channel, the lookahead (issue 16.1, 16.5) ----------------

CONV = TranslatorConfig(
    num_codes=48,
    num_speakers=3,
    retention=RetentionConfig(dim=32, heads=4, layers=2, ffn_dim=64, dropout=0.0),
    audio_encoder="conv",
    encoder_width=24,
    encoder_blocks=3,
    onset=True,
)


def _features(cfg: TranslatorConfig, batch: int, windows: int, seed: int = 1) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(batch, windows * cfg.w_m, cfg.in_features, generator=gen) * 40.0 - 3.0


def _stats_translator(cfg: TranslatorConfig, seed: int = 0) -> Translator:
    torch.manual_seed(seed)
    tr = Translator(cfg).eval()
    tr.set_mfcc_stats(torch.full((cfg.in_features,), -3.0), torch.full((cfg.in_features,), 40.0))
    return tr


@pytest.mark.parametrize(
    "cfg",
    [
        CONV,
        dataclasses.replace(CONV, lookahead_windows=2),
        dataclasses.replace(TINY, onset=True, lookahead_windows=1),
    ],
    ids=["conv-onset", "conv-onset-lookahead2", "linear-onset-lookahead1"],
)
def test_conv_encoder_onset_and_lookahead_modes_agree(cfg):
    """Parallel = chunkwise (uneven chunks, one inside the lookahead warm-up) = recurrent (warm-up
    steps, then one step per audio window) for the conv encoder with its cache, with the onset
    channel, and with a lookahead of d windows (N audio windows -> N - d codes)."""
    tr = _stats_translator(cfg)
    b, windows, d = 2, 23, cfg.lookahead_windows
    n = windows - d
    mfcc, speaker = _features(cfg, b, windows), torch.tensor([0, 2])
    codes = torch.randint(0, cfg.num_codes, (b, n), generator=torch.Generator().manual_seed(2))
    prev = shift_codes(codes, cfg.bos)
    w = cfg.w_m
    with torch.no_grad():
        logits = tr(mfcc, speaker, prev)
        assert logits.shape == (b, n, cfg.num_codes)
        state = tr.init_state(b)
        assert isinstance(state, tuple) == (cfg.audio_encoder == "conv")
        for m in range(d):
            state = tr.warmup_step(mfcc[:, m * w : (m + 1) * w], state)
        cos, sin = rotary_cos_sin(np.arange(n), cfg)
        steps = []
        for i in range(n):
            window = mfcc[:, (i + d) * w : (i + d + 1) * w]
            lg, state = tr.step(window, speaker, prev[:, i], state, cos[i], sin[i])
            steps.append(lg)
        state_c, chunks, start = tr.init_state(b), [], 0
        for size in (1, 6, 1, 15):  # audio windows per chunk
            first, stop = max(0, start - d), start + size - d
            audio = mfcc[:, start * w : (start + size) * w]
            lg, state_c = tr.forward_chunk(audio, speaker, prev[:, first : max(first, stop)], state_c, start)
            chunks.append(lg)
            start += size
        assert start == windows
        # and the training call with a carried state: the same chunks through forward(state=...)
        state_f, parts, start = tr.init_state(b), [], 0
        for size in (9, 14):
            first, stop = max(0, start - d), start + size - d
            audio = mfcc[:, start * w : (start + size) * w]
            lg, state_f = tr(audio, speaker, prev[:, first:stop], state_f, start)
            parts.append(lg)
            start += size
    enc = tr.audio_enc.receptive_field_frames if cfg.audio_encoder == "conv" else w
    tol = {"n": max(w * cfg.in_features, enc * cfg.encoder_width // 4), "layers": cfg.retention.layers + 8}
    assert_f32_close(torch.stack(steps, dim=1), logits, **tol, what="recurrent vs parallel logits")
    assert_f32_close(torch.cat(chunks, dim=1), logits, **tol, what="chunkwise vs parallel logits")
    assert_f32_close(torch.cat(parts, dim=1), logits, **tol, what="forward(state) vs parallel logits")
    assert tr.generate(mfcc, speaker).shape == (b, n)


def test_conv_encoder_is_causal_and_the_lookahead_sees_d_windows_ahead():
    """Code n changes with audio window n + d and never with a later one; the conv encoder reaches
    back over its receptive field (earlier windows matter, unlike the linear encoder's)."""
    for d in (0, 2):
        cfg = dataclasses.replace(CONV, lookahead_windows=d)
        tr = _stats_translator(cfg, seed=3)
        windows, w = 12, cfg.w_m
        mfcc, speaker = _features(cfg, 1, windows, seed=5), torch.tensor([1])
        prev = torch.full((1, windows - d), cfg.bos)
        with torch.no_grad():
            base = tr(mfcc, speaker, prev)
            for k in (3, 7):  # perturb audio window k
                other = mfcc.clone()
                other[:, k * w : (k + 1) * w] += 25.0
                changed = (tr(other, speaker, prev) - base).abs().amax(dim=(0, 2)) > 1e-4  # per code
                code = k - d  # the first code that sees window k
                assert not changed[: max(0, code)].any(), f"d={d}: window {k} leaked into an earlier code"
                assert changed[code], f"d={d}: code {code} ignores audio window {k}"
        assert tr.audio_enc.receptive_field_frames == 2 * (1 + 1 + 2 + 4) + w


@pytest.mark.filterwarnings("ignore::FutureWarning")  # torch.export internals (treespec)
def test_conv_step_exports_to_onnx_with_the_encoder_cache(tmp_path):
    """The conv encoder's step graph has the cache as an extra input/output; 12 chained steps in
    onnxruntime (state and cache fed back) match torch."""
    cfg = CONV
    tr = _stats_translator(cfg, seed=4)
    step = TranslatorStep(tr).eval()
    assert step.input_names == ("mfcc_window", "speaker", "prev_code", "state", "enc_cache", "cos", "sin")
    path = tmp_path / "translator_step.onnx"
    torch.onnx.export(
        step,
        step.example_inputs(batch=1),
        str(path),
        input_names=list(step.input_names),
        output_names=list(step.output_names),
        opset_version=17,
        dynamo=True,
    )
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    shapes = {i.name: i.shape for i in session.get_inputs()}
    assert shapes["enc_cache"] == [1, tr.encoder_cache_size] and shapes["mfcc_window"] == [1, 4, 65]
    mfcc, speaker = _features(cfg, 1, 12, seed=9), torch.tensor([2])
    state_t = tr.init_state(1)
    state_o, cache_o = (t.numpy() for t in tr.init_state(1))
    prev = torch.tensor([cfg.bos])
    for i in range(12):
        window = mfcc[:, i * cfg.w_m : (i + 1) * cfg.w_m]
        cos, sin = rotary_cos_sin(np.array([i]), cfg)
        with torch.no_grad():
            logits_t, state_t = tr.step(window, speaker, prev, state_t, cos, sin)
        feeds = {"mfcc_window": window.numpy(), "speaker": speaker.numpy(), "prev_code": prev.numpy()}
        feeds.update(state=state_o, enc_cache=cache_o, cos=cos.numpy(), sin=sin.numpy())
        logits_o, state_o, cache_o = session.run(None, feeds)
        tol = {"n": max(cfg.w_m * cfg.encoder_width * 3, i + 1), "layers": cfg.retention.layers + 8}
        assert_f32_close(logits_o, logits_t, **tol, what=f"step {i} logits, onnxruntime vs torch")
        assert_f32_close(cache_o, state_t[1], **tol, what=f"step {i} encoder cache")
        prev = logits_t.argmax(-1)


def test_conv_and_lookahead_config_validation():
    assert TranslatorConfig.from_dict(CONV.to_dict()) == CONV
    default = TranslatorConfig()
    assert (default.audio_encoder, default.onset, default.lookahead_windows) == ("linear", False, 0)
    with pytest.raises(InputError, match=r"audio_encoder: expected one of linear, conv, got 'cnn'"):
        TranslatorConfig(audio_encoder="cnn")
    with pytest.raises(InputError, match=r"lookahead_windows: expected an integer 0..3, got 4"):
        TranslatorConfig(lookahead_windows=4)
    with pytest.raises(InputError, match="encoder_blocks"):
        TranslatorConfig(encoder_blocks=-1)
    tr = _stats_translator(CONV)
    with pytest.raises(InputError, match=r"expected \(B, N \* 4, 65\).*onset"):
        tr(torch.zeros(1, 8, 64), torch.tensor([0]), torch.zeros(1, 2, dtype=torch.long))
    with pytest.raises(InputError, match="65 values"):
        tr.set_mfcc_stats(torch.zeros(64), torch.ones(64))
    la = _stats_translator(dataclasses.replace(CONV, lookahead_windows=3))
    with pytest.raises(InputError, match="needs at least 4"):
        la(torch.zeros(1, 12, 65), torch.tensor([0]), torch.zeros(1, 0, dtype=torch.long))


# --- exposure bias and warm-state training (previous-code replacement, random first code, state) ---


def test_replace_codes_swaps_the_given_fraction_for_random_codes_reproducibly():
    from speechact.model.translator import replace_codes

    prev = shift_codes(torch.full((64, 50), 7, dtype=torch.long), TINY.bos)
    assert replace_codes(prev, 0.0, TINY.num_codes) is prev  # ratio 0: today's teacher forcing
    a = replace_codes(prev, 0.5, TINY.num_codes, torch.Generator().manual_seed(3))
    b = replace_codes(prev, 0.5, TINY.num_codes, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    changed = (a != prev).float().mean().item()
    # a replaced input keeps its value with probability 1/num_codes: about 0.5 * (1 - 1/48) change
    assert 0.45 < changed < 0.53
    assert int(a.min()) >= 0 and int(a.max()) <= TINY.bos
    assert (a[:, 0] != TINY.bos).any()  # window 0 also learns to start from a random code
    assert int(a[a != prev].max()) < TINY.num_codes  # replacements are real codes, never BOS
    with pytest.raises(InputError, match="prev_code_replace"):
        replace_codes(prev, 1.0, TINY.num_codes)


def test_sampling_starts_from_a_seeded_random_code_and_argmax_from_bos():
    tr = _translator()
    with torch.no_grad():
        tr.code_emb.weight.mul_(100.0)  # make the previous code matter
    mfcc, speaker = _mfcc(1, 12), torch.tensor([1])
    greedy = tr.generate(mfcc, speaker)
    with torch.no_grad():
        assert torch.equal(tr(mfcc, speaker, shift_codes(greedy, TINY.bos)).argmax(-1), greedy)
    firsts = set()
    for seed in range(6):
        codes = tr.generate(mfcc, speaker, temperature=1.0, top_k=1, seed=seed)  # top_k 1: argmax
        first = torch.randint(0, TINY.num_codes, (1,), generator=torch.Generator().manual_seed(seed))
        prev = torch.cat([first.view(1, 1), codes[:, :-1]], dim=1)
        with torch.no_grad():
            assert torch.equal(tr(mfcc, speaker, prev).argmax(-1), codes)
        firsts.add(int(codes[0, 0]))
    assert len(firsts) > 1  # the start depends on the seed


def test_forward_with_a_state_continues_the_stream_like_one_parallel_pass():
    tr = _translator()
    mfcc, speaker = _mfcc(2, 20), torch.tensor([0, 2])
    codes = torch.randint(0, TINY.num_codes, (2, 20), generator=torch.Generator().manual_seed(4))
    prev = shift_codes(codes, TINY.bos)
    with torch.no_grad():
        whole = tr(mfcc, speaker, prev)
        a, state = tr(mfcc[:, :48], speaker, prev[:, :12], tr.init_state(2), 0)
        b, state = tr(mfcc[:, 48:], speaker, prev[:, 12:], state, 12)
    tol = {"n": TINY.w_m * TINY.mfcc_dim, "layers": TINY.retention.layers + 2}
    assert_f32_close(torch.cat([a, b], dim=1), whole, **tol, what="two chunks with the state carried")


def test_model_config_takes_onset_from_the_translator_only():
    """translator.onset is the key; features.onset in a model-size file is refused (the face
    takes the MFCC alone), naming the file and the key."""
    import yaml

    from speechact.model.train_config import model_config_from_dict, resolve_config_path

    d = yaml.safe_load(resolve_config_path("tiny", "model").read_text())
    d["translator"]["onset"] = True
    assert model_config_from_dict(d, "tiny.yaml").translator.in_features == 65
    d["features"] = {"onset": True}
    with pytest.raises(InputError, match=r"tiny.yaml: features.onset is set by translator.onset"):
        model_config_from_dict(d, "tiny.yaml")
    paper = yaml.safe_load(resolve_config_path("paper", "model").read_text())
    tc = model_config_from_dict(paper, "paper.yaml").translator
    assert (tc.retention.layers, tc.retention.dim, tc.retention.heads) == (16, 256, 16)
    assert tc.audio_encoder == "conv" and tc.onset and tc.lookahead_windows == 0
