"""VQ-VAE: causal decoder (no lookahead, exact receptive field, streaming = parallel), quantiser."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from speechact.errors import InputError
from speechact.model.vqvae import VQVAE, Quantizer, VQVAEConfig
from tests.model.tolerance import assert_f32_close, torch_reductions

CFG = VQVAEConfig(num_points=20, num_codes=32, code_dim=16, width=32, w_m=4, enc_blocks=1, dec_blocks=2)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make(cfg: VQVAEConfig = CFG, dtype=torch.float32) -> VQVAE:
    torch.manual_seed(0)
    return VQVAE(cfg).to(dtype).eval()


def random_codes(b: int, n: int, k: int, seed: int = 1) -> torch.Tensor:
    return torch.randint(0, k, (b, n), generator=torch.Generator().manual_seed(seed))


@torch.no_grad()
def test_decoder_frame_t_does_not_change_when_later_codes_change():
    m = make()
    codes = random_codes(3, 24, CFG.num_codes)
    base = m.decode_codes(codes)  # (3, 96, 20, 3)
    assert base.shape == (3, 24 * CFG.w_m, CFG.num_points, 3)
    for cut in (1, 7, 16, 23):
        changed = codes.clone()
        changed[:, cut:] = (
            codes[:, cut:] + 1 + random_codes(3, 24 - cut, CFG.num_codes - 1, cut)
        ) % CFG.num_codes
        out = m.decode_codes(changed)
        frame = cut * CFG.w_m
        assert torch.equal(out[:, :frame], base[:, :frame]), f"frames before {frame} saw a later code"
        assert (out[:, frame:] - base[:, frame:]).abs().max() > 1e-4  # the later frames do depend on them


@torch.no_grad()
def test_receptive_field_is_exact():
    m = make(dtype=torch.float64)
    r = m.receptive_field_codes
    assert r > 1
    t = r + 5
    codes = random_codes(2, t + 3, CFG.num_codes)
    base = m.decode_codes(codes)
    own = slice(t * CFG.w_m, (t + 1) * CFG.w_m)  # the frames of code t
    far = codes.clone()
    far[:, t - r] = (codes[:, t - r] + 1) % CFG.num_codes  # just outside the documented reach
    assert torch.equal(m.decode_codes(far)[:, own], base[:, own])
    near = codes.clone()
    near[:, t - r + 1] = (codes[:, t - r + 1] + 1) % CFG.num_codes  # the oldest code inside it
    assert (m.decode_codes(near)[:, own] - base[:, own]).abs().max() > 0


@pytest.mark.parametrize("seed", [0, 1, 2])
@torch.no_grad()
def test_decode_step_equals_parallel_decode_for_any_chunking(seed):
    m = make()
    rng = np.random.default_rng(seed)
    codes = random_codes(2, 30, CFG.num_codes, seed)
    whole = m.decode_codes(codes)
    cache = m.init_cache(2)
    assert cache.shape == (2, m.cache_size)
    parts, i = [], 0
    while i < codes.shape[1]:
        n = int(rng.integers(1, 6))
        frames, cache = m.decode_step(m.embed(codes[:, i : i + n]), cache)
        assert frames.shape[1] == min(n, codes.shape[1] - i) * CFG.w_m
        assert cache.shape == (2, m.cache_size)
        parts.append(frames)
        i += n
    # float32 rounding only (tests/model/tolerance.py), sized by the decoder's own layers
    assert_f32_close(
        torch.cat(parts, 1), whole, **torch_reductions(m.decoder), what="stepped vs whole decode"
    )


def test_decode_step_rejects_a_cache_of_the_wrong_size():
    m = make()
    with pytest.raises(InputError, match="cache"):
        m.decode_step(m.embed(random_codes(1, 1, CFG.num_codes)), torch.zeros(1, m.cache_size + 1))


def test_quantizer_picks_the_nearest_code_and_passes_gradients_straight_through():
    q = Quantizer(CFG).eval()
    z = torch.randn(2, 5, CFG.code_dim, requires_grad=True)
    zq, codes, _, _ = q(z)
    brute = torch.cdist(z.detach().reshape(-1, CFG.code_dim), q.codebook).argmin(1)
    assert torch.equal(codes.reshape(-1), brute)
    torch.testing.assert_close(zq.detach(), q.codebook[codes])
    (zq * 3.0).sum().backward()
    torch.testing.assert_close(z.grad, torch.full_like(z, 3.0))


def test_codebook_loss_mode_trains_the_codebook():
    q = Quantizer(dataclasses.replace(CFG, quantizer="loss")).train()
    assert isinstance(q.codebook, torch.nn.Parameter)
    _, _, loss, _ = q(torch.randn(4, 8, CFG.code_dim))
    loss.backward()
    assert q.codebook.grad is not None and q.codebook.grad.abs().sum() > 0


def test_ema_codebook_moves_to_the_means_of_its_latents():
    torch.manual_seed(0)
    cfg = dataclasses.replace(CFG, num_codes=4, code_dim=3, ema_decay=0.5)
    q = Quantizer(cfg).train()
    centres = torch.tensor([[3.0, 0, 0], [0, 3.0, 0], [0, 0, 3.0], [-3.0, -3.0, -3.0]])
    start = centres + 0.8 * torch.randn(4, 3)  # each code starts off its cluster's mean
    q.codebook.copy_(start)
    q.embed_sum.copy_(start)
    q.usage.fill_(1.0)
    q.initialized.fill_(1.0)
    for _ in range(30):
        z = centres.repeat(8, 1) + 0.01 * torch.randn(32, 3)
        q(z[None])
    assert (q.codebook - centres).norm(dim=1).max() < 0.02
    _, codes, _, stats = q.eval()(centres[None])
    assert codes.reshape(-1).tolist() == [0, 1, 2, 3]
    assert stats["perplexity"] == pytest.approx(4.0, rel=1e-5)


def test_dead_codes_are_restarted_on_recent_latents():
    torch.manual_seed(0)
    cfg = dataclasses.replace(CFG, num_codes=8, code_dim=2, ema_decay=0.5, dead_code_threshold=0.5)
    q = Quantizer(cfg).train()
    start = torch.cat([torch.tensor([[5.0, 5.0]]), torch.full((7, 2), -5.0) + torch.randn(7, 2)])
    q.codebook.copy_(start)  # one code where the latents are, seven far away
    q.embed_sum.copy_(start * 2.0)
    q.usage.fill_(2.0)
    q.initialized.fill_(1.0)
    z = torch.tensor([[5.0, 5.0]]).repeat(16, 1) + 0.01 * torch.randn(16, 2)
    for _ in range(4):
        _, codes, _, stats = q(z[None])
    assert set(codes.reshape(-1).tolist()) == {0}
    assert stats["dead_codes"] == 7  # usage 2 * 0.5^4 = 0.125 < 0.5
    assert q.restart_dead_codes() == 7
    assert torch.cdist(q.codebook[1:], z).min(1).values.max() < 1e-5  # each restarted code sits on a latent
    assert q.restart_dead_codes() == 0  # nothing pending until the next training forward


def test_config_errors_name_the_key():
    with pytest.raises(InputError, match="vqvae.w_m"):
        VQVAEConfig(num_points=10, w_m=3)
    with pytest.raises(InputError, match="vqvae.quantizer"):
        VQVAEConfig(num_points=10, quantizer="kmeans")
    m = make()
    with pytest.raises(InputError, match="multiple of w_m"):
        m.encode(torch.zeros(1, 10, CFG.num_points, 3))
    with pytest.raises(InputError, match=r"\(B, T, 20, 3\)"):
        m.encode(torch.zeros(1, 8, 19, 3))


def test_training_forward_reports_losses_and_usage():
    torch.manual_seed(0)
    m = VQVAE(CFG).train()
    pts = torch.randn(2, 16, CFG.num_points, 3)
    out = m(pts)
    assert out["recon"].shape == pts.shape
    assert out["codes"].shape == (2, 4)
    assert out["vq_loss"].ndim == 0 and torch.isfinite(out["vq_loss"])
    assert 1.0 <= out["perplexity"] <= 8.0  # at most 8 distinct codes in 8 positions
    assert m.quantizer.initialized.item() == 1.0
