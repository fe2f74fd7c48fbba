"""Retention: parallel = chunkwise = recurrent over the same weights, explicit state, exact phases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from speechact.errors import InputError
from speechact.model.retention import (
    RetentionConfig,
    RetNet,
    decay_rates,
    rotary_cos_sin,
    rotary_cos_sin_np,
)
from tests.model.tolerance import assert_f32_close

SMALL = RetentionConfig(dim=32, heads=4, layers=2, ffn_dim=64, dropout=0.0)
PAPER = RetentionConfig(dropout=0.0)  # 2 layers x 256 wide x 8 heads, value width 512


def _close(a, b, cfg: RetentionConfig, positions: int, *, scale=None, what="outputs"):
    """Two modes over the same weights differ by float32 rounding only (tests/model/tolerance.py).

    The longest sum in a layer: the FFN's or the value projection's inputs, or (parallel and
    chunkwise retention) the positions summed into one output.
    """
    n = max(cfg.dim, cfg.ffn_dim, cfg.value_factor * cfg.dim, positions)
    return assert_f32_close(a, b, n=n, layers=cfg.layers, scale=scale, what=what)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors: one intra-op thread is faster, and fair on the shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _net(cfg: RetentionConfig, seed: int = 0) -> RetNet:
    torch.manual_seed(seed)
    net = RetNet(cfg).eval()
    # non-trivial norms and biases, so that a mode that skipped one would show
    with torch.no_grad():
        for p in net.parameters():
            if p.dim() == 1:
                p.add_(0.3 * torch.randn_like(p))
    return net


def _recurrent(net: RetNet, x: torch.Tensor, start: int = 0, state=None):
    state = net.init_state(x.shape[0]) if state is None else state
    cos, sin = rotary_cos_sin(np.arange(start, start + x.shape[1]), net.cfg)
    ys = []
    for n in range(x.shape[1]):
        y, state = net.step(x[:, n], state, cos[n], sin[n])
        ys.append(y)
    return torch.stack(ys, dim=1), state


def _chunked(net: RetNet, x: torch.Tensor, sizes: list[int]):
    state, start, outs = net.init_state(x.shape[0]), 0, []
    for size in sizes:
        y, state = net.forward_chunk(x[:, start : start + size], state, start)
        outs.append(y)
        start += size
    return torch.cat(outs, dim=1), state


def test_decay_rates_are_the_papers():
    assert decay_rates(3).tolist() == [1 - 2**-5, 1 - 2**-6, 1 - 2**-7]
    # exact in float32, so the recurrent product and the float64 powers use the same gamma
    g = decay_rates(8)
    assert np.array_equal(g.astype(np.float32).astype(np.float64), g)


@pytest.mark.parametrize("cfg", [SMALL, PAPER], ids=["small", "paper"])
def test_three_modes_agree(cfg):
    net = _net(cfg)
    torch.manual_seed(1)
    x = torch.randn(2, 150, cfg.dim)
    with torch.no_grad():
        y_par = net(x)
        y_rec, s_rec = _recurrent(net, x)
        y_chk, s_chk = net.forward_chunkwise(x, chunk_size=16)
    _close(y_rec, y_par, cfg, x.shape[1], what="recurrent vs parallel")
    _close(y_chk, y_par, cfg, x.shape[1], what="chunkwise vs parallel")
    # the states agree too (unnormalised sums over the positions: relative to their size)
    _close(s_chk, s_rec, cfg, x.shape[1], what="chunkwise vs recurrent state")


@settings(max_examples=15, deadline=None)
@given(
    sizes=st.lists(st.integers(min_value=1, max_value=40), min_size=1, max_size=8),
    seed=st.integers(min_value=0, max_value=2**16),
)
def test_any_chunking_equals_parallel(sizes, seed):
    net = _net(SMALL, seed=3)
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(1, sum(sizes), SMALL.dim, generator=gen) * 2.0
    with torch.no_grad():
        y_par = net(x)
        y_chk, _ = _chunked(net, x, sizes)
    _close(y_chk, y_par, SMALL, x.shape[1])


def test_chunks_continue_a_recurrent_stream():
    """Modes can be mixed mid-stream: steps, then a chunk, then steps, all on one state."""
    net = _net(SMALL)
    x = torch.randn(1, 60, SMALL.dim)
    with torch.no_grad():
        y_par = net(x)
        y1, s = _recurrent(net, x[:, :17])
        y2, s = net.forward_chunk(x[:, 17:41], s, 17)
        y3, _ = _recurrent(net, x[:, 41:], start=41, state=s)
    _close(torch.cat([y1, y2, y3], dim=1), y_par, SMALL, x.shape[1])


def test_step_is_a_pure_function():
    """The state is an explicit input and output: the module holds none, so replaying is exact."""
    net = _net(SMALL)
    x = torch.randn(3, SMALL.dim)
    state = torch.randn(SMALL.state_shape(3)).abs()
    cos, sin = rotary_cos_sin(np.array([5, 9, 123]), SMALL)  # one position per batch row
    before = {k: v.clone() for k, v in net.state_dict().items()}
    with torch.no_grad():
        y_a, s_a = net.step(x, state, cos, sin)
        y_b, s_b = net.step(x, state, cos, sin)
    assert torch.equal(y_a, y_b) and torch.equal(s_a, s_b)
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    assert s_a.shape == SMALL.state_shape(3)
    # batch rows are independent streams: row 1 alone gives the same answer, up to rounding (a
    # batch of 1 takes other matrix kernels than a batch of 3: AVX-512 showed 1.19e-6 here)
    with torch.no_grad():
        y_1, s_1 = net.step(x[1:2], state[1:2], cos[1:2], sin[1:2])
    _close(y_1, y_a[1:2], SMALL, 1, what="row 1 alone vs in the batch")
    _close(s_1, s_a[1:2], SMALL, 1, what="row 1's state alone vs in the batch")


def test_phases_are_exact_far_into_a_stream():
    """Rotary phases are computed in float64: window 10**6 is as exact as window 0.

    Retention depends on relative positions only, so the same input at positions 0.. and at
    10**6.. must give the same output. With float32 angles (n * theta rounded to 24 bits) the
    error at n = 10**6 would be ~0.03 rad and this test would fail by far.
    """
    cos, sin = rotary_cos_sin_np(np.array([10**6, 27_000]), SMALL.head_dim, SMALL.rotary_base)
    theta0 = 1.0  # theta_0 = base**0
    assert abs(cos[0, 0] - math.cos(10**6 * theta0)) < 1e-12
    assert abs(sin[1, 0] - math.sin(27_000 * theta0)) < 1e-12
    net = _net(SMALL)
    x = torch.randn(1, 40, SMALL.dim)
    with torch.no_grad():
        y_near = net(x)
        _close(net(x, start=10**6), y_near, SMALL, x.shape[1], what="parallel at 10**6 vs at 0")
        y_far, _ = _recurrent(net, x, start=10**6)
    _close(y_far, y_near, SMALL, x.shape[1], what="recurrent at 10**6 vs parallel at 0")


@pytest.mark.slow
def test_hour_long_recurrent_stream_tail_matches_parallel():
    """27,000 recurrent steps (one hour of 133 ms windows), then the tail against parallel mode.

    The recurrent run carries the whole history in its state; the parallel reference sees only
    the last 1,536 positions, from a zero state, at positions 0..1535 (retention is relative, so
    this also checks that phases at n ~ 27,000 have not drifted). The two differ only by the
    history before the tail, which head h has decayed by gamma_h**j at tail index j; with the
    tiny config's 2 heads gamma_max = 1 - 2**-6, so at j >= 1,024 the missing history weighs
    gamma_max**1024 ~ 1e-7 relative (in the outputs and in the decay mass c_n alike). We therefore
    expect, and assert, float32 rounding only (the bound of tests/model/tolerance.py over the
    tail's positions) on the last 512 outputs and everywhere after j = 1,024. The float32 state
    stays bounded (it is a decayed sum: at most 1/(1-gamma) = 64 times one step's outer
    product), so no error accumulates over the hour.
    """
    cfg = RetentionConfig(dim=8, heads=2, layers=1, ffn_dim=16, value_factor=1, dropout=0.0)
    net = _net(cfg, seed=7)
    n_steps, tail = 27_000, 1_536
    torch.manual_seed(8)
    x = torch.randn(1, n_steps, cfg.dim)
    cos, sin = rotary_cos_sin(np.arange(n_steps), cfg)
    with torch.inference_mode():
        state = net.init_state(1)
        ys = []
        for n in range(n_steps):
            y, state = net.step(x[:, n], state, cos[n], sin[n])
            ys.append(y)
        y_rec = torch.cat(ys)[n_steps - tail :]
        y_par = net(x[:, n_steps - tail :])[0]
    err = (y_rec - y_par).abs().max(dim=-1).values
    _close(y_rec[1024:], y_par[1024:], cfg, tail, what="tail after j = 1024")
    _close(y_rec[-512:], y_par[-512:], cfg, tail, what="last 512 outputs")
    assert torch.isfinite(state).all() and state.abs().max() < 1e4
    # and the tail really needs the decay: right after the tail's start the history still shows
    assert err[:8].max() > 1e-3


def test_gradients_flow_in_parallel_mode():
    cfg = RetentionConfig(dim=16, heads=2, layers=2, ffn_dim=32, dropout=0.1)
    net = RetNet(cfg).train()
    x = torch.randn(2, 12, cfg.dim, requires_grad=True)
    net(x).pow(2).mean().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())


def test_config_validation_and_round_trip():
    assert RetentionConfig.from_dict(SMALL.to_dict()) == SMALL
    assert PAPER.dim == 256 and PAPER.layers == 2 and PAPER.heads == 8
    assert PAPER.state_shape(1) == (1, 2, 8, 33, 65)
    with pytest.raises(InputError, match="heads"):
        RetentionConfig(dim=30, heads=4)
    with pytest.raises(InputError, match="even"):
        RetentionConfig(dim=12, heads=4)
    with pytest.raises(InputError, match="dropout"):
        RetentionConfig(dropout=1.5)
    with pytest.raises(InputError, match=r"unknown key 'width'.*allowed: dim"):
        RetentionConfig.from_dict({"width": 3}, source="config/model/x.yaml:retention")
    with pytest.raises(InputError, match="integers"):
        rotary_cos_sin_np(np.array([0.5]), 8, 10000.0)
