"""Face generator: the causal MFCC encoder streams exactly; the frozen wav2vec2 encoder trains."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from speechact.errors import InputError
from speechact.model import checkpoint as ckpt
from speechact.model.body import layout
from speechact.model.face import FROZEN_PREFIX, FaceConfig, FaceGenerator
from speechact.model.losses import face_loss
from tests.model.tolerance import assert_f32_close, torch_reductions

CFG = FaceConfig(
    num_speakers=2, width=32, blocks=3, kernel=3, dilation_growth=2, adapt_blocks=1, attn_heads=2
)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def mfcc_face() -> FaceGenerator:
    torch.manual_seed(0)
    f = FaceGenerator(CFG).eval()
    torch.nn.init.normal_(f.head2.weight, std=0.1)  # a visible output, not the near-mean start
    return f


@pytest.mark.parametrize("seed", [0, 1])
@torch.no_grad()
def test_mfcc_face_step_equals_forward_for_any_chunking(seed):
    f = mfcc_face()
    rng = np.random.default_rng(seed)
    mfcc = torch.from_numpy(rng.normal(size=(2, 45, 64)).astype(np.float32))
    spk = torch.tensor([0, 1])
    whole = f(spk, mfcc=mfcc)
    assert whole["jaw"].shape == (2, 45, layout.JAW_DIM)
    assert whole["expressions"].shape == (2, 45, layout.EXPRESSION_DIM)
    cache = f.init_cache(2)
    jaws, exprs, i = [], [], 0
    while i < 45:
        n = int(rng.integers(1, 8))
        j, e, cache = f.step(mfcc[:, i : i + n], spk, cache)
        jaws.append(j)
        exprs.append(e)
        i += n
    # float32 rounding only (tests/model/tolerance.py), sized by the network's own layers
    tol = torch_reductions(f)
    assert_f32_close(torch.cat(jaws, 1), whole["jaw"], **tol, what="stepped vs whole jaw")
    assert_f32_close(torch.cat(exprs, 1), whole["expressions"], **tol, what="stepped vs whole expressions")


@torch.no_grad()
def test_mfcc_face_is_causal_and_uses_the_speaker():
    f = mfcc_face()
    mfcc = torch.randn(1, 30, 64)
    spk = torch.tensor([0])
    base = f(spk, mfcc=mfcc)["expressions"]
    later = mfcc.clone()
    later[:, 20:] += 1.0
    out = f(spk, mfcc=later)["expressions"]
    assert torch.equal(out[:, :20], base[:, :20])
    assert (out[:, 20:] - base[:, 20:]).abs().max() > 1e-4
    assert (f(torch.tensor([1]), mfcc=mfcc)["expressions"] - base).abs().max() > 1e-4
    r = f.receptive_field_frames  # frame 29 sees frames 29 - r + 1 .. 29, exactly
    far = mfcc.clone()
    far[:, 29 - r] += 1.0
    assert torch.equal(f(spk, mfcc=far)["expressions"][:, 29], base[:, 29])
    near = mfcc.clone()
    near[:, 29 - r + 1] += 1.0
    assert (f(spk, mfcc=near)["expressions"][:, 29] - base[:, 29]).abs().max() > 0


def tiny_wav2vec2(directory) -> str:
    from transformers import Wav2Vec2Config, Wav2Vec2Model

    cfg = Wav2Vec2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        conv_dim=(16,) * 7,
        num_conv_pos_embeddings=16,
        num_conv_pos_embedding_groups=4,
    )
    torch.manual_seed(0)
    Wav2Vec2Model(cfg).save_pretrained(str(directory))
    return str(directory)


def test_wav2vec2_face_trains_a_step_with_the_frozen_encoder(tmp_path):
    import dataclasses

    cfg = dataclasses.replace(CFG, encoder="wav2vec2", wav2vec2_dir=tiny_wav2vec2(tmp_path / "w2v"))
    torch.manual_seed(0)
    f = FaceGenerator(cfg).train()
    frames = 64
    audio = torch.randn(2, round(frames * 16000 / 30))  # the audio of a 64-frame BEAT2 window
    spk = torch.tensor([0, 1])
    out = f(spk, audio=audio)
    assert out["jaw"].shape == (2, frames, 3)
    assert out["expressions"].shape == (2, frames, 100)
    frozen = {k: v.clone() for k, v in f.state_dict().items() if k.startswith(FROZEN_PREFIX)}
    trainable = {n: p.detach().clone() for n, p in f.named_parameters() if p.requires_grad}
    assert frozen and all(not n.startswith(FROZEN_PREFIX) for n in trainable)
    opt = torch.optim.Adam([p for p in f.parameters() if p.requires_grad], lr=1e-3)
    loss = face_loss(out, torch.zeros(2, frames, 3), torch.ones(2, frames, 100))["face"]
    loss.backward()
    opt.step()
    after = f.state_dict()
    assert all(torch.equal(after[k], v) for k, v in frozen.items())  # wav2vec2 stays frozen
    assert any(not torch.equal(dict(f.named_parameters())[n], v) for n, v in trainable.items())
    assert not f.encoder.wav2vec2.training  # no dropout in the frozen model, whatever the mode
    # The checkpoint keeps only the trainable part and reloads the encoder from its directory.
    saved = f.persistent_state_dict()
    assert saved and not any(k.startswith(FROZEN_PREFIX) for k in saved)
    path = ckpt.save_checkpoint(
        tmp_path / "face.pt",
        stage="face",
        config={"face": cfg.to_dict()},
        models={"face": f},
        optimizer=opt,
        step=1,
        metrics={"loss": loss.item()},
    )
    g = ckpt.build_face(ckpt.load_checkpoint(path, "face"))
    f.eval()
    with torch.no_grad():
        torch.testing.assert_close(g(spk, audio=audio)["expressions"], f(spk, audio=audio)["expressions"])
    with pytest.raises(InputError, match="offline only"):
        g.step(torch.zeros(1, 4, 64), torch.tensor([0]), g.init_cache(1))


def test_wav2vec2_needs_a_local_directory(tmp_path):
    with pytest.raises(InputError, match="face.wav2vec2_dir"):
        FaceConfig(encoder="wav2vec2")
    with pytest.raises(InputError, match="no config.json"):
        FaceGenerator(FaceConfig(encoder="wav2vec2", wav2vec2_dir=str(tmp_path)))


def test_face_inputs_are_checked():
    f = mfcc_face()
    with pytest.raises(InputError, match="mfcc"):
        f(torch.tensor([0]), mfcc=torch.zeros(1, 10, 13))
    with pytest.raises(InputError, match="face.encoder"):
        FaceConfig(encoder="lstm")
