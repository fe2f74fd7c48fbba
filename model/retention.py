"""Multi-scale retention (RetNet, Sun et al. 2023, §2.1-2.2) in three modes over one set of weights.

Per head h (key width d, value width d_v, decay ``gamma_h = 1 - 2**(-5 - h)``), position n:

    q_n = rot_n(x_n W_Q) / sqrt(d),   k_m = rot_m(x_m W_K),   v_m = x_m W_V
    A_n = sum_{m<=n} gamma^(n-m) (q_n . k_m) v_m        (unnormalised retention)
    z_n = sum_{m<=n} gamma^(n-m) (q_n . k_m)            (its row sum)
    c_n = sum_{m<=n} gamma^(n-m)                        (decay mass of row n)
    o_n = (A_n / sqrt(c_n)) / max(|z_n| / sqrt(c_n), 1)

which is the paper's normalised parallel form written out: ``D~_nm = D_nm / sqrt(c_n)`` (decay
normalisation), ``R = (Q K^T / sqrt(d)) * D~``, ``R~_nm = R_nm / max(|sum_i R_ni|, 1)`` and
``o = R~ V``. The heads are normalised one by one (GroupNorm with one group per head, affine),
gated by ``swish(x W_G)`` and projected by ``W_O``; blocks are pre-norm residual:
``y = x + MSR(LN(x))``, ``x' = y + FFN(LN(y))`` with ``FFN = W_2 gelu(W_1 .)``.

One formulation, three modes. Every mode computes ``o_n`` above *including both normalisations*,
so the three agree to rounding whatever the GroupNorm eps (we do not rely on the normalisations
cancelling inside a scale-invariant norm, which holds only for eps = 0). The recurrent mode can
do this because the state carries, besides the usual ``S = sum gamma^(n-m) k_m^T v_m``, the two
sums the normalisers need. Both come for free by appending a constant 1 to every key and value:

    state[b, layer, h] = sum_m gamma^(n-m) [k_m, 1]^T [v_m, 1]     shape (d + 1, d_v + 1)
        [:d, :d_v] = S            [:d, d_v] = sum gamma^(n-m) k_m     [d, d_v] = c_n
        ([d, :d_v] = sum gamma^(n-m) v_m is computed by the same outer product and unused)

so ``q_n @ state[:d]`` gives ``A_n`` and ``z_n`` together, and ``state[d, d_v]`` is ``c_n``. The
whole network's state is ONE tensor ``(batch, layers, heads, d + 1, d_v + 1)``, zero at the start
of a stream: no Python branch on "first step", no hidden module state.

Positions: plain rotary phases (RoPE) on q and k, ``theta_j = base**(-2j/d)``, half-split pairs
``(x[:d/2], x[d/2:])``. We do not use xPos's extra exponential scale: the per-head decay already
bounds the reach of every head, and xPos's ``zeta**n`` scale over/underflows on hour-long streams.
Angles are ``n * theta_j`` in float64 on the host (``rotary_cos_sin_np``); only cos/sin are cast to
float32, so position 10^6 is as exact as position 10 (a float32 angle at n = 27,000 would already be
off by ~1e-3 rad). The recurrent ``step`` takes cos/sin of its position as inputs: plain tensors,
static shapes, no complex numbers, no data-dependent control flow, so it exports to ONNX as is.

Decay powers ``gamma**j`` are computed in float64 and cast, matching the recurrent product of the
float32 ``gamma`` (every ``1 - 2**-k`` with k <= 24 is exact in float32).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from speechact.errors import InputError, reject_unknown_keys

__all__ = [
    "MultiScaleRetention",
    "RetNet",
    "RetentionBlock",
    "RetentionConfig",
    "decay_rates",
    "rotary_cos_sin",
    "rotary_cos_sin_np",
    "rotary_inv_freq",
]


@dataclass(frozen=True)
class RetentionConfig:
    """Sizes of a RetNet stack. Defaults: the size SpeechAct uses (2 layers x 256 wide x 8 heads).

    dim: model width. heads: retention heads (head h decays with ``1 - 2**(-5-h)``).
    layers: retention blocks. ffn_dim: hidden width of each block's FFN.
    value_factor: value width = ``value_factor * dim`` (the paper doubles it, and halves the FFN).
    dropout: on each block's two residual branches (training only).
    rotary_base: RoPE base of the phase frequencies. norm_eps: eps of the per-head GroupNorm
    (any value keeps parallel = chunkwise = recurrent: see the module docstring).
    """

    dim: int = 256
    heads: int = 8
    layers: int = 2
    ffn_dim: int = 512
    value_factor: int = 2
    dropout: float = 0.1
    rotary_base: float = 10000.0
    norm_eps: float = 1e-5

    def __post_init__(self) -> None:
        for name in ("dim", "heads", "layers", "ffn_dim", "value_factor"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InputError(f"retention.{name}: expected a positive integer, got {value!r}")
        if self.dim % self.heads:
            raise InputError(f"retention.dim: {self.dim} is not divisible by heads = {self.heads}")
        if (self.dim // self.heads) % 2:
            raise InputError(
                f"retention.dim: head width dim/heads = {self.dim // self.heads} must be even (rotary pairs)"
            )
        if not 0.0 <= float(self.dropout) < 1.0:
            raise InputError(f"retention.dropout: expected 0 <= dropout < 1, got {self.dropout!r}")
        if not float(self.rotary_base) > 1.0:
            raise InputError(f"retention.rotary_base: expected a number > 1, got {self.rotary_base!r}")
        if not float(self.norm_eps) >= 0.0:
            raise InputError(f"retention.norm_eps: expected a number >= 0, got {self.norm_eps!r}")

    @property
    def head_dim(self) -> int:
        """Key/query width per head (d)."""
        return self.dim // self.heads

    @property
    def value_dim(self) -> int:
        """Total value width (all heads)."""
        return self.value_factor * self.dim

    @property
    def value_head_dim(self) -> int:
        """Value width per head (d_v)."""
        return self.value_dim // self.heads

    def state_shape(self, batch: int) -> tuple[int, int, int, int, int]:
        """Shape of the recurrent state: (batch, layers, heads, head_dim + 1, value_head_dim + 1)."""
        return (batch, self.layers, self.heads, self.head_dim + 1, self.value_head_dim + 1)

    def to_dict(self) -> dict[str, Any]:
        """The fields as a plain dict (saved in checkpoints; ``from_dict`` reads it back)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "retention") -> RetentionConfig:
        """Build from a plain dict; unknown keys fail naming ``source``, the key and the allowed names."""
        reject_unknown_keys(source, data, [f.name for f in fields(cls)])
        return cls(**data)


def decay_rates(heads: int) -> np.ndarray:
    """Per-head decay ``gamma_h = 1 - 2**(-5 - h)``, float64, shape (heads,)."""
    return 1.0 - np.exp2(-5.0 - np.arange(heads, dtype=np.float64))


def rotary_inv_freq(head_dim: int, base: float) -> np.ndarray:
    """Rotary frequencies ``theta_j = base**(-2j / head_dim)`` (rad per position), float64, (head_dim/2,)."""
    return np.power(float(base), -2.0 * np.arange(head_dim // 2, dtype=np.float64) / head_dim)


def rotary_cos_sin_np(positions, head_dim: int, base: float) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of ``position * theta_j`` computed in float64 (NumPy only; the runtime mirrors this).

    positions: integer position(s), any shape P. Returns two float64 arrays of shape (*P, head_dim/2).
    """
    pos = np.asarray(positions)
    if pos.dtype.kind not in "iu":
        raise InputError(f"rotary positions: expected integers, got dtype {pos.dtype}")
    angles_rad = pos.astype(np.float64)[..., None] * rotary_inv_freq(head_dim, base)
    return np.cos(angles_rad), np.sin(angles_rad)


def rotary_cos_sin(
    positions, cfg: RetentionConfig, device=None, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Torch tensors of ``rotary_cos_sin_np`` (phases in float64 on the host, then cast to ``dtype``)."""
    cos, sin = rotary_cos_sin_np(positions, cfg.head_dim, cfg.rotary_base)
    return (
        torch.from_numpy(cos).to(device=device, dtype=dtype),
        torch.from_numpy(sin).to(device=device, dtype=dtype),
    )


def _rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate half-split pairs (x[..., :d/2], x[..., d/2:]) by the angles whose cos/sin are given."""
    half = x.shape[-1] // 2
    x1, x2 = x[..., :half], x[..., half:]
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


def _append_one(x: torch.Tensor) -> torch.Tensor:
    """(..., n) -> (..., n + 1) with a trailing constant 1 (the normaliser channel of the state)."""
    return torch.cat([x, torch.ones_like(x[..., :1])], dim=-1)


def _append_zero(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([x, torch.zeros_like(x[..., :1])], dim=-1)


class MultiScaleRetention(nn.Module):
    """Multi-scale retention: per-head retention, per-head GroupNorm, swish gate, output projection."""

    def __init__(self, cfg: RetentionConfig) -> None:
        super().__init__()
        self.cfg = cfg
        # W_Q, W_K, W_V and W_G as one matrix: one matmul per step (rows q | k | v | g)
        self.in_proj = nn.Linear(cfg.dim, 2 * cfg.dim + 2 * cfg.value_dim, bias=False)
        self.out_proj = nn.Linear(cfg.value_dim, cfg.dim, bias=False)
        self.norm_weight = nn.Parameter(torch.ones(cfg.value_dim))
        self.norm_bias = nn.Parameter(torch.zeros(cfg.value_dim))
        gamma = decay_rates(cfg.heads)
        # float32 gamma for the recurrent product, float64 log-gamma for exact powers in the other modes
        self.register_buffer("gamma", torch.tensor(gamma, dtype=torch.float32), persistent=False)
        self.register_buffer("log_gamma", torch.tensor(np.log(gamma), dtype=torch.float64), persistent=False)

    # --- shared pieces -------------------------------------------------------------------------

    def _project(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor):
        """x (B, T, D); cos/sin (T, d/2) or (B, T, d/2) -> q, k (B, H, T, d) rotated, q scaled by
        1/sqrt(d); v (B, H, T, d_v); gate pre-activation g (B, T, value_dim)."""
        b, t, _ = x.shape
        h, d, dv = self.cfg.heads, self.cfg.head_dim, self.cfg.value_head_dim
        qk, v, g = self.in_proj(x).split([2 * self.cfg.dim, self.cfg.value_dim, self.cfg.value_dim], dim=-1)
        qk = qk.view(b, t, 2 * h, d).transpose(1, 2)  # (B, 2H, T, d): heads of q, then of k
        qk = _rotate(qk, cos.unsqueeze(-3), sin.unsqueeze(-3))  # same angles for every head
        q, k = qk.split([h, h], dim=1)  # (B, H, T, d) each
        v = v.view(b, t, h, dv).transpose(1, 2)  # (B, H, T, d_v)
        return q * (1.0 / math.sqrt(d)), k, v, g

    def _finish(self, g: torch.Tensor, o: torch.Tensor) -> torch.Tensor:
        """gate pre-activation g (B, T, value_dim), per-head retention o (B, H, T, d_v)
        -> GroupNorm per head, swish gate, W_O: (B, T, D)."""
        b, h, t, dv = o.shape
        mean = o.mean(dim=-1, keepdim=True)
        var = o.var(dim=-1, unbiased=False, keepdim=True)
        o = (o - mean) * torch.rsqrt(var + self.cfg.norm_eps)
        o = o.transpose(1, 2).reshape(b, t, h * dv)  # (B, T, value_dim)
        o = o * self.norm_weight + self.norm_bias
        return self.out_proj(F.silu(g) * o)

    def _powers(self, exponents: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """gamma_h ** exponents in float64, cast: exponents (...) -> (H, ...)."""
        log_g = self.log_gamma.view(-1, *([1] * exponents.dim()))
        return torch.exp(log_g * exponents.to(torch.float64)).to(dtype)

    @staticmethod
    def _normalise(a: torch.Tensor, c: torch.Tensor, dv: int) -> torch.Tensor:
        """a (..., d_v + 1) = [A_n, z_n], c (...) = c_n -> o_n = (A/sqrt c) / max(|z|/sqrt c, 1)."""
        inv_sqrt_c = torch.rsqrt(c).unsqueeze(-1)
        num = a[..., :dv] * inv_sqrt_c
        den = torch.clamp(torch.abs(a[..., dv:]) * inv_sqrt_c, min=1.0)
        return num / den

    # --- the three modes -----------------------------------------------------------------------

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        """Parallel mode, from a zero state: x (B, T, D), cos/sin (T, d/2) -> (B, T, D).

        This is the paper's normalised parallel form, literally: D~, R, R~, R~ V.
        """
        t = x.shape[1]
        q, k, v, g = self._project(x, cos, sin)
        idx = torch.arange(t, device=x.device)
        lag = idx[:, None] - idx[None, :]  # (T, T), n - m
        decay = self._powers(lag.clamp(min=0), torch.float64) * (lag >= 0)  # (H, T, T) float64
        decay = decay / decay.sum(dim=-1, keepdim=True).sqrt()  # D~
        r = (q @ k.transpose(-1, -2)) * decay.to(q.dtype)  # (B, H, T, T)
        r = r / torch.clamp(r.sum(dim=-1, keepdim=True).abs(), min=1.0)  # R~
        return self._finish(g, r @ v)

    def forward_chunk(
        self, x: torch.Tensor, state: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Chunkwise mode: one chunk of any length C after ``state``.

        x (B, C, D), state (B, H, d + 1, d_v + 1), cos/sin (C, d/2) of the chunk's absolute positions.
        Returns (B, C, D) and the state after the chunk.
        """
        c_len = x.shape[1]
        d, dv = self.cfg.head_dim, self.cfg.value_head_dim
        q, k, v, g = self._project(x, cos, sin)
        k_aug, v_aug = _append_one(k), _append_one(v)  # (B, H, C, d+1), (B, H, C, d_v+1)
        idx = torch.arange(c_len, device=x.device)
        lag = idx[:, None] - idx[None, :]  # (C, C), i - j
        inner_decay = self._powers(lag.clamp(min=0), torch.float64) * (lag >= 0)  # (H, C, C)
        cross_decay = self._powers(idx + 1, x.dtype)  # (H, C): gamma^(j+1)
        inner = ((q @ k.transpose(-1, -2)) * inner_decay.to(x.dtype)) @ v_aug  # (B, H, C, d_v+1)
        cross = cross_decay.unsqueeze(-1) * (_append_zero(q) @ state)  # (B, H, C, d_v+1)
        c_mass = inner_decay.sum(dim=-1).to(x.dtype) + cross_decay * state[:, :, None, d, dv]  # (B, H, C)
        o = self._normalise(inner + cross, c_mass, dv)
        # state after the chunk: gamma^C S + sum_i gamma^(C-1-i) k_i^T v_i
        weight = self._powers(c_len - 1 - idx, x.dtype).unsqueeze(-1)  # (H, C, 1)
        chunk_decay = self._powers(torch.tensor(c_len, device=x.device), x.dtype)  # (H,)
        # (1, H, 1, 1) * (B, H, d+1, d_v+1) + (B, H, d+1, C) @ (B, H, C, d_v+1)
        new_state = chunk_decay.view(1, -1, 1, 1) * state + (k_aug * weight).transpose(-1, -2) @ v_aug
        return self._finish(g, o), new_state

    def step(
        self, x: torch.Tensor, state: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Recurrent mode, one position: x (B, D), state (B, H, d + 1, d_v + 1), cos/sin (B | 1, d/2).

        Returns (B, D) and the new state. Export-friendly: fixed shapes, no branches.
        """
        h, d, dv = self.cfg.heads, self.cfg.head_dim, self.cfg.value_head_dim
        q, k, v, g = self._project(x.unsqueeze(1), cos.unsqueeze(-2), sin.unsqueeze(-2))  # T = 1
        q, k, v = q.squeeze(2), k.squeeze(2), v.squeeze(2)  # (B, H, d), (B, H, d), (B, H, d_v)
        k_aug, v_aug = _append_one(k), _append_one(v)
        gamma = self.gamma.to(x.dtype).view(1, h, 1, 1)
        new_state = gamma * state + k_aug.unsqueeze(-1) * v_aug.unsqueeze(-2)  # (B, H, d+1, d_v+1)
        a = (_append_zero(q).unsqueeze(-2) @ new_state).squeeze(-2)  # (B, H, d_v+1): [A_n, z_n]
        o = self._normalise(a, new_state[:, :, d, dv], dv)  # (B, H, d_v)
        y = self._finish(g, o.unsqueeze(2))  # (B, 1, D)
        return y.squeeze(1), new_state


class RetentionBlock(nn.Module):
    """Pre-norm residual block: ``y = x + MSR(LN(x))``, ``x' = y + FFN(LN(y))``."""

    def __init__(self, cfg: RetentionConfig) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.dim)
        self.retention = MultiScaleRetention(cfg)
        self.norm2 = nn.LayerNorm(cfg.dim)
        self.ffn = nn.Sequential(nn.Linear(cfg.dim, cfg.ffn_dim), nn.GELU(), nn.Linear(cfg.ffn_dim, cfg.dim))
        self.dropout = nn.Dropout(cfg.dropout)

    def _ffn(self, y: torch.Tensor) -> torch.Tensor:
        return y + self.dropout(self.ffn(self.norm2(y)))

    def forward(self, x, cos, sin):
        """Parallel mode from a zero state: x (B, T, D), cos/sin (T, d/2) -> (B, T, D)."""
        return self._ffn(x + self.dropout(self.retention(self.norm1(x), cos, sin)))

    def forward_chunk(self, x, state, cos, sin):
        """Chunkwise mode: x (B, C, D) after ``state`` (B, H, d + 1, d_v + 1) -> (B, C, D), state."""
        r, state = self.retention.forward_chunk(self.norm1(x), state, cos, sin)
        return self._ffn(x + self.dropout(r)), state

    def step(self, x, state, cos, sin):
        """Recurrent mode, one position: x (B, D), state, cos/sin (B | 1, d/2) -> (B, D), state."""
        r, state = self.retention.step(self.norm1(x), state, cos, sin)
        return self._ffn(x + self.dropout(r)), state


class RetNet(nn.Module):
    """A stack of retention blocks and a final LayerNorm; parallel, chunkwise and recurrent modes.

    All three modes take and return width ``cfg.dim`` features; the state of the whole stack is
    one tensor of shape ``cfg.state_shape(batch)``, zeros at the start of a stream.
    """

    def __init__(self, cfg: RetentionConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.blocks = nn.ModuleList(RetentionBlock(cfg) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(cfg.dim)

    def init_state(self, batch: int, device=None, dtype: torch.dtype | None = None) -> torch.Tensor:
        """The zero state of a new stream, (batch, layers, heads, head_dim + 1, value_head_dim + 1)."""
        ref = self.norm.weight
        return torch.zeros(self.cfg.state_shape(batch), device=device or ref.device, dtype=dtype or ref.dtype)

    def _phases(self, start: int, length: int, like: torch.Tensor):
        return rotary_cos_sin(np.arange(start, start + length), self.cfg, like.device, like.dtype)

    def forward(self, x: torch.Tensor, start: int = 0) -> torch.Tensor:
        """Parallel mode from a zero state: x (B, T, dim) at positions start.. -> (B, T, dim)."""
        cos, sin = self._phases(start, x.shape[1], x)
        for block in self.blocks:
            x = block(x, cos, sin)
        return self.norm(x)

    def forward_chunk(
        self, x: torch.Tensor, state: torch.Tensor, start: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Chunkwise mode: x (B, C, dim) at absolute positions start..start+C-1 after ``state``.

        Returns (B, C, dim) and the new state. Any C >= 1; chunks may differ in length.
        """
        cos, sin = self._phases(start, x.shape[1], x)
        new_states = []
        for i, block in enumerate(self.blocks):
            x, s = block.forward_chunk(x, state[:, i], cos, sin)
            new_states.append(s)
        return self.norm(x), torch.stack(new_states, dim=1)

    def forward_chunkwise(
        self, x: torch.Tensor, chunk_size: int, state: torch.Tensor | None = None, start: int = 0
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Whole sequence in chunks of ``chunk_size`` (the last may be shorter) -> (B, T, dim), state."""
        if chunk_size < 1:
            raise InputError(f"chunk_size: expected a positive integer, got {chunk_size!r}")
        if state is None:
            state = self.init_state(x.shape[0], x.device, x.dtype)
        outs = []
        for c0 in range(0, x.shape[1], chunk_size):
            y, state = self.forward_chunk(x[:, c0 : c0 + chunk_size], state, start + c0)
            outs.append(y)
        return torch.cat(outs, dim=1), state

    def step(
        self, x: torch.Tensor, state: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Recurrent mode: x (B, dim), state, cos/sin (B | 1, head_dim/2) of this position -> (B, dim), state.

        Get cos/sin from ``rotary_cos_sin(position, cfg)`` (float64 phases, then cast).
        """
        new_states = []
        for i, block in enumerate(self.blocks):
            x, s = block.step(x, state[:, i], cos, sin)
            new_states.append(s)
        return self.norm(x), torch.stack(new_states, dim=1)
