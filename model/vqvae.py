"""SpeechAct's VQ-VAE over hybrid points (paper §3.1.2), with a causal, steppable decoder.

Shapes: B batch, T frames (30 fps), P points per frame (surface + keypoints), N = T / w_m
codes, D = ``code_dim``, K = ``num_codes``.

- ``Encoder``: (B, T, P, 3) -> (B, N, D). 1D convolutions over time, ``log2(w_m)`` stride-2
  stages, each followed by dilated residual blocks. Not causal: it only runs in training, on
  ground-truth motion, to produce the code targets of the translator.
- ``Quantizer``: nearest code (Euclidean), straight-through gradient; the codebook is learned
  either by exponential moving averages (``quantizer: ema``, the default) or by the codebook
  loss of Eq. 3 (``quantizer: loss``); the commitment term is ``beta * |z - sg(e)|^2`` in both.
  ``usage`` is a moving average (decay ``ema_decay``) of how many latents picked each code per
  training step; codes whose usage falls below ``dead_code_threshold`` (default 0.01: unused
  for a few hundred steps) are restarted on random encoder outputs of the last batch
  (``restart_dead_codes``, called after the optimiser step).
- ``Decoder`` (causal): code embeddings (B, N, D) -> points (B, N * w_m, P, 3). Left padding
  only: frame t depends on codes 0 .. t // w_m and never on a later code. Nearest-neighbour
  upsampling by 2 per stage keeps that property. ``decode_step`` runs it incrementally with
  an explicit flat cache tensor (see ``Decoder``), identical to the parallel form.

Points are normalised inside the model with buffers ``point_mean`` (P*3,) and ``point_std``
(scalar) that the trainer sets from the training data (``set_normalization``); the decoder
returns metres, in the hybrid points' frame (``speechact.model.body.points``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from speechact.errors import InputError


@dataclass(frozen=True)
class VQVAEConfig:
    """Sizes of the VQ-VAE. ``num_points`` = surface points + keypoints (P)."""

    num_points: int
    num_codes: int = 2048
    code_dim: int = 512
    width: int = 512
    w_m: int = 4
    enc_blocks: int = 2
    dec_blocks: int = 2
    kernel: int = 3
    dilation_growth: int = 3
    quantizer: str = "ema"
    beta: float = 0.25
    ema_decay: float = 0.99
    dead_code_threshold: float = 0.01

    def __post_init__(self) -> None:
        for key in ("num_points", "num_codes", "code_dim", "width", "w_m", "kernel", "dilation_growth"):
            if int(getattr(self, key)) < 1:
                raise InputError(f"vqvae.{key} must be >= 1, got {getattr(self, key)}")
        for key in ("enc_blocks", "dec_blocks"):
            if int(getattr(self, key)) < 0:
                raise InputError(f"vqvae.{key} must be >= 0, got {getattr(self, key)}")
        if self.w_m & (self.w_m - 1):
            raise InputError(f"vqvae.w_m must be a power of 2 (frames per code), got {self.w_m}")
        if self.num_codes < 2:
            raise InputError(f"vqvae.num_codes must be >= 2, got {self.num_codes}")
        if self.kernel % 2 == 0:
            raise InputError(f"vqvae.kernel must be odd, got {self.kernel}")
        if self.quantizer not in ("ema", "loss"):
            raise InputError(f"vqvae.quantizer must be 'ema' or 'loss', got {self.quantizer!r}")
        if not 0.0 < self.ema_decay < 1.0:
            raise InputError(f"vqvae.ema_decay must be in (0, 1), got {self.ema_decay}")
        if self.beta < 0 or self.dead_code_threshold < 0:
            raise InputError("vqvae.beta and vqvae.dead_code_threshold must be >= 0")

    def to_dict(self) -> dict:
        """The fields as a plain dict (saved in checkpoints; ``VQVAEConfig(**d)`` reads it back)."""
        return asdict(self)

    @property
    def stages(self) -> int:
        """Number of x2 time stages: log2(w_m)."""
        return int(math.log2(self.w_m))


def _act(x: torch.Tensor) -> torch.Tensor:
    return F.silu(x)


# ---------------------------------------------------------------- causal building blocks


class CacheCursor:
    """Hands out the per-layer states unpacked from a flat cache and collects the new ones.

    A flat cache is (B, S): the states (B, C_i, L_i) of the module's causal convolutions with
    L_i > 0, in ``module.modules()`` order, each flattened (C_i-major) and concatenated.
    """

    def __init__(self, cache: torch.Tensor, shapes: list[tuple[int, int]]) -> None:
        self._states: list[torch.Tensor] = []
        off = 0
        for c, length in shapes:
            n = c * length
            self._states.append(cache[:, off : off + n].reshape(cache.shape[0], c, length))  # (B, C_i, L_i)
            off += n
        if off != cache.shape[1]:
            raise InputError(f"cache has {cache.shape[1]} values per batch row, expected {off}")
        self._next = 0
        self._empty = cache
        self.new: list[torch.Tensor] = []

    def take(self) -> torch.Tensor:
        """The next layer's state (B, C_i, L_i), in the order the layers step."""
        s = self._states[self._next]
        self._next += 1
        return s

    def put(self, state: torch.Tensor) -> None:
        """Collect a layer's new state (B, C_i, L_i), flattened to (B, C_i * L_i)."""
        self.new.append(state.reshape(state.shape[0], -1))

    def packed(self) -> torch.Tensor:
        """The new flat cache (B, S), in the same layout. RuntimeError unless every state was taken."""
        if self._next != len(self._states):
            raise RuntimeError(f"step used {self._next} of {len(self._states)} cached states")
        if not self.new:
            return self._empty
        return torch.cat(self.new, dim=1)


class CausalConv1d(nn.Module):
    """Conv1d with left padding only: output t sees inputs t - (k-1)*dilation .. t."""

    def __init__(self, cin: int, cout: int, kernel: int, dilation: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv1d(cin, cout, kernel, dilation=dilation)
        self.context = (kernel - 1) * dilation
        self.in_channels = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, T) -> (B, C', T)
        """The whole sequence at once, zero left padding (equal to ``step`` from a zero cache)."""
        return self.conv(F.pad(x, (self.context, 0)))

    def step(self, x: torch.Tensor, cursor: CacheCursor) -> torch.Tensor:
        """x (B, C, n): the next n inputs; the last ``context`` inputs come from the cache."""
        if self.context == 0:
            return self.conv(x)
        full = torch.cat([cursor.take(), x], dim=-1)  # (B, C, context + n)
        cursor.put(full[:, :, x.shape[-1] :])  # the last `context` inputs
        return self.conv(full)


class CausalResBlock(nn.Module):
    """x + conv1x1(act(causal_conv_k(act(x))))."""

    def __init__(self, ch: int, kernel: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = CausalConv1d(ch, ch, kernel, dilation)
        self.conv2 = nn.Conv1d(ch, ch, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, T) -> (B, C, T), the whole sequence."""
        return x + self.conv2(_act(self.conv1(_act(x))))

    def step(self, x: torch.Tensor, cursor: CacheCursor) -> torch.Tensor:
        """(B, C, n) -> (B, C, n), the next n steps, its conv's state through ``cursor``."""
        return x + self.conv2(_act(self.conv1.step(_act(x), cursor)))


class CausalStack(nn.Module):
    """Dilated causal residual blocks (dilations 1, g, g^2, ...)."""

    def __init__(self, ch: int, blocks: int, kernel: int, growth: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(CausalResBlock(ch, kernel, growth**i) for i in range(blocks))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, T) -> (B, C, T), the whole sequence."""
        for b in self.blocks:
            x = b(x)
        return x

    def step(self, x: torch.Tensor, cursor: CacheCursor) -> torch.Tensor:
        """(B, C, n) -> (B, C, n), the next n steps, each block's state through ``cursor``."""
        for b in self.blocks:
            x = b.step(x, cursor)
        return x


def cache_shapes(module: nn.Module) -> list[tuple[int, int]]:
    """(C_i, L_i) of every causal conv with a left context, in ``modules()`` order."""
    return [(m.in_channels, m.context) for m in module.modules() if isinstance(m, CausalConv1d) and m.context]


# ---------------------------------------------------------------- encoder


class _ResBlock(nn.Module):
    """Non-causal residual block (symmetric padding), for the encoder."""

    def __init__(self, ch: int, kernel: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(ch, ch, kernel, dilation=dilation, padding=(kernel - 1) * dilation // 2)
        self.conv2 = nn.Conv1d(ch, ch, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(_act(self.conv1(_act(x))))


class Encoder(nn.Module):
    """Normalised points (B, P*3, T) -> latents (B, D, T / w_m)."""

    def __init__(self, cfg: VQVAEConfig) -> None:
        super().__init__()
        w, k = cfg.width, cfg.kernel
        self.inp = nn.Conv1d(cfg.num_points * 3, w, k, padding=k // 2)
        stages = []
        for _ in range(cfg.stages):
            stages.append(nn.Conv1d(w, w, 4, stride=2, padding=1))  # T -> T / 2 for even T
            stages.extend(_ResBlock(w, k, cfg.dilation_growth**i) for i in range(cfg.enc_blocks))
        self.stages = nn.Sequential(*stages)
        self.out = nn.Conv1d(w, cfg.code_dim, k, padding=k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, P*3, T) -> (B, D, T / w_m); T a multiple of w_m (each stage halves an even T)."""
        return self.out(_act(self.stages(_act(self.inp(x)))))


# ---------------------------------------------------------------- quantiser


def _dist() -> bool:
    return torch.distributed.is_available() and torch.distributed.is_initialized()


class Quantizer(nn.Module):
    """Nearest-code vector quantiser with EMA or loss-learned codebook and dead-code restart.

    Buffers: ``codebook`` (K, D) (a Parameter when ``quantizer: loss``), ``usage`` (K,) the
    moving average of how many latents chose each code per step, ``embed_sum`` (K, D) for the
    EMA, ``initialized`` (1,). Under ``torch.distributed`` the statistics are summed over
    ranks and every change to the codebook is made identically on all ranks.
    """

    def __init__(self, cfg: VQVAEConfig) -> None:
        super().__init__()
        self.cfg = cfg
        k, d = cfg.num_codes, cfg.code_dim
        book = torch.randn(k, d) / math.sqrt(d)
        if cfg.quantizer == "loss":
            self.codebook = nn.Parameter(book)
        else:
            self.register_buffer("codebook", book)
        self.register_buffer("usage", torch.zeros(k))
        self.register_buffer("embed_sum", book.clone())
        self.register_buffer("initialized", torch.zeros(1))
        self._last_latents: torch.Tensor | None = None

    def nearest(self, z: torch.Tensor) -> torch.Tensor:
        """(M, D) latents -> (M,) indices of the nearest codes."""
        with torch.no_grad():
            book = self.codebook.detach()
            d = (z * z).sum(1, keepdim=True) - 2.0 * z @ book.t() + (book * book).sum(1)[None]  # (M, K)
            return d.argmin(1)

    def embed(self, codes: torch.Tensor) -> torch.Tensor:
        """Code indices (...,) -> code vectors (..., D)."""
        return F.embedding(codes, self.codebook)

    @torch.no_grad()
    def _init_from(self, flat: torch.Tensor) -> None:
        idx = torch.randint(0, flat.shape[0], (self.cfg.num_codes,), device=flat.device)
        book = flat[idx] + 1e-3 * torch.randn_like(flat[idx])
        if _dist():
            torch.distributed.broadcast(book, 0)
        share = self._share(flat.shape[0])
        self.codebook.data.copy_(book)
        self.embed_sum.copy_(book * share)  # the EMA keeps codebook = embed_sum / usage
        self.usage.fill_(share)
        self.initialized.fill_(1.0)

    def _share(self, latents: int) -> float:
        """Uses per code per step if all ranks' latents spread evenly over the codebook."""
        world = torch.distributed.get_world_size() if _dist() else 1
        return latents * world / self.cfg.num_codes

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        """z (B, N, D) -> (quantised z with straight-through gradient, codes (B, N), L_vq, stats).

        stats: ``perplexity`` (exp of the entropy of this batch's code histogram, all ranks)
        and ``dead_codes`` (codes whose usage average is below the threshold), as floats.
        """
        b, n, d = z.shape
        flat = z.reshape(b * n, d)  # (M, D)
        if self.training and not bool(self.initialized.item()):
            self._init_from(flat.detach())
        codes = self.nearest(flat)  # (M,)
        e = self.embed(codes)  # (M, D)
        commit = F.mse_loss(flat, e.detach())
        if self.cfg.quantizer == "loss":
            loss = F.mse_loss(e, flat.detach()) + self.cfg.beta * commit
        else:
            loss = self.cfg.beta * commit
        counts = torch.bincount(codes, minlength=self.cfg.num_codes).to(z.dtype)  # (K,)
        if self.training:
            counts = self._update(flat.detach(), codes, counts)
            self._last_latents = flat.detach()
        probs = counts / counts.sum().clamp(min=1.0)
        perplexity = torch.exp(-(probs * torch.log(probs.clamp(min=1e-12))).sum())
        stats = {
            "perplexity": float(perplexity),
            "dead_codes": float((self.usage < self.cfg.dead_code_threshold).sum()),
        }
        zq = flat + (e - flat).detach()  # straight-through
        return zq.reshape(b, n, d), codes.reshape(b, n), loss, stats  # (B, N, D), (B, N)

    @torch.no_grad()
    def _update(self, flat: torch.Tensor, codes: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        decay = self.cfg.ema_decay
        if self.cfg.quantizer == "ema":
            sums = torch.zeros_like(self.embed_sum).index_add_(0, codes, flat)  # (K, D)
            if _dist():
                torch.distributed.all_reduce(counts)
                torch.distributed.all_reduce(sums)
            self.usage.mul_(decay).add_(counts, alpha=1 - decay)
            self.embed_sum.mul_(decay).add_(sums, alpha=1 - decay)
            total = self.usage.sum()
            eps = 1e-5
            smoothed = (self.usage + eps) / (total + self.cfg.num_codes * eps) * total  # Laplace
            self.codebook.copy_(self.embed_sum / smoothed[:, None])
        else:
            if _dist():
                torch.distributed.all_reduce(counts)
            self.usage.mul_(decay).add_(counts, alpha=1 - decay)
        return counts

    @torch.no_grad()
    def restart_dead_codes(self) -> int:
        """Move codes used less than the threshold onto random latents of the last batch.

        Call after the optimiser step of a training step. Returns how many were restarted
        (the same on every rank; rank 0's choice is broadcast).
        """
        if self._last_latents is None:
            return 0
        dead = self.usage < self.cfg.dead_code_threshold  # identical on all ranks (synced usage)
        num_dead = int(dead.sum())
        if num_dead:
            lat = self._last_latents
            pick = lat[torch.randint(0, lat.shape[0], (num_dead,), device=lat.device)]
            book = self.codebook.detach().clone()
            book[dead] = pick
            if _dist():
                torch.distributed.broadcast(book, 0)
            self.codebook.data.copy_(book)
            # A restarted code gets the even share of usage: time to be chosen before the next check.
            share = max(self._share(lat.shape[0]), self.cfg.dead_code_threshold)
            self.embed_sum[dead] = book[dead] * share
            self.usage[dead] = share
        self._last_latents = None
        return num_dead


# ---------------------------------------------------------------- decoder


class _UpStage(nn.Module):
    """x2 nearest upsampling (causal), a causal conv, dilated causal residual blocks."""

    def __init__(self, w: int, blocks: int, k: int, g: int) -> None:
        super().__init__()
        self.up = CausalConv1d(w, w, k)
        self.stack = CausalStack(w, blocks, k, g)

    @property
    def context(self) -> int:
        return self.up.context + sum(b.conv1.context for b in self.stack.blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.repeat_interleave(2, dim=-1)  # (B, W, n) -> (B, W, 2n)
        return self.stack(_act(self.up(x)))

    def step(self, x: torch.Tensor, cursor: CacheCursor) -> torch.Tensor:
        x = x.repeat_interleave(2, dim=-1)
        return self.stack.step(_act(self.up.step(x, cursor)), cursor)


class Decoder(nn.Module):
    """Causal decoder: code vectors (B, D, N) -> normalised points (B, P*3, N * w_m).

    Layers: a causal conv and ``dec_blocks`` dilated causal residual blocks at the code rate;
    then per x2 stage: nearest upsampling, a causal conv and residual blocks; then an output
    causal conv. Streaming cache: a flat (B, ``cache_size``) tensor holding, for each causal
    conv with kernel k and dilation d, its last (k - 1) * d inputs (``CacheCursor`` layout).
    A zero cache is exactly the zero left padding of the parallel form.

    Receptive field (``receptive_field_codes``, computed exactly from the layers): an output
    frame depends on its own code and the ``receptive_field_codes - 1`` codes before it, never
    on a later one. With kernel 3, dilation growth 3 and 2 residual blocks per rate (the
    ``small`` and ``paper`` configs): 19 codes = 76 frames = 2.5 s; ``tiny``: 9 codes.
    """

    def __init__(self, cfg: VQVAEConfig) -> None:
        super().__init__()
        w, k, g = cfg.width, cfg.kernel, cfg.dilation_growth
        self.inp = CausalConv1d(cfg.code_dim, w, k)
        self.code_stack = CausalStack(w, cfg.dec_blocks, k, g)
        # Registration order = step order: the flat cache follows ``modules()``.
        self.stages = nn.ModuleList(_UpStage(w, cfg.dec_blocks, k, g) for _ in range(cfg.stages))
        self.out = CausalConv1d(w, cfg.num_points * 3, k)
        self.shapes = cache_shapes(self)
        self.cache_size = sum(c * length for c, length in self.shapes)
        self.receptive_field_codes = self._receptive_field_codes(cfg)

    def _receptive_field_codes(self, cfg: VQVAEConfig) -> int:
        """Exact: follow the first frame of a code back through every layer's left context
        (the first frame sees furthest back); count the codes from there to its own."""
        t = 1 << 20  # any code index far from the start
        j = t * cfg.w_m - self.out.context  # earliest index at the last stage's rate
        for s in reversed(range(cfg.stages)):
            j -= self.stages[s].context
            j = j // 2  # nearest upsampling: fine index j comes from coarse index floor(j / 2)
        j -= self.inp.context + sum(b.conv1.context for b in self.code_stack.blocks)
        return t - j + 1

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        """Code vectors (B, D, N) -> normalised points (B, P*3, N * w_m), all at once."""
        x = self.code_stack(_act(self.inp(e)))  # (B, W, N)
        for stage in self.stages:
            x = stage(x)  # (B, W, 2n)
        return self.out(_act(x))  # (B, P*3, N * w_m)

    def step(self, e: torch.Tensor, cursor: CacheCursor) -> torch.Tensor:
        """The next n codes (B, D, n) -> their frames (B, P*3, n * w_m); the layers' states come
        from and go to ``cursor`` (equal to ``forward`` over the whole sequence)."""
        x = self.code_stack.step(_act(self.inp.step(e, cursor)), cursor)
        for stage in self.stages:
            x = stage.step(x, cursor)
        return self.out.step(_act(x), cursor)


# ---------------------------------------------------------------- the model


class VQVAE(nn.Module):
    """Encoder + quantiser + causal decoder over hybrid points (B, T, P, 3) in metres."""

    def __init__(self, cfg: VQVAEConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.quantizer = Quantizer(cfg)
        self.decoder = Decoder(cfg)
        self.register_buffer("point_mean", torch.zeros(cfg.num_points * 3))
        self.register_buffer("point_std", torch.ones(()))

    @property
    def codebook(self) -> torch.Tensor:
        """(K, D) code vectors."""
        return self.quantizer.codebook

    @property
    def cache_size(self) -> int:
        """Values per batch row in the decoder's streaming cache."""
        return self.decoder.cache_size

    @property
    def receptive_field_codes(self) -> int:
        """Codes that one output frame can depend on: its own code and the ones before it."""
        return self.decoder.receptive_field_codes

    @torch.no_grad()
    def set_normalization(self, points: torch.Tensor) -> None:
        """Set the input normalisation from training points (M, P, 3): per-coordinate mean,
        one scalar std over all coordinates (so the L1 weights of all points stay equal)."""
        flat = points.reshape(-1, self.cfg.num_points * 3).to(self.point_mean)
        mean = flat.mean(0)
        self.point_mean.copy_(mean)
        self.point_std.copy_((flat - mean).std().clamp(min=1e-3))

    def _check_points(self, points: torch.Tensor) -> None:
        p = self.cfg.num_points
        if points.ndim != 4 or points.shape[2:] != (p, 3):
            raise InputError(f"points must be (B, T, {p}, 3), got {tuple(points.shape)}")
        if points.shape[1] % self.cfg.w_m:
            raise InputError(f"points have {points.shape[1]} frames, not a multiple of w_m = {self.cfg.w_m}")

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        """(B, T, P, 3) metres -> latents (B, T / w_m, D), before quantisation."""
        self._check_points(points)
        b, t = points.shape[:2]
        x = (points.reshape(b, t, -1) - self.point_mean) / self.point_std  # (B, T, P*3)
        return self.encoder(x.transpose(1, 2)).transpose(1, 2)  # (B, N, D)

    def quantize(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Ground-truth code indices (B, N) and their code vectors (B, N, D), no training update."""
        z = self.encode(points)
        codes = self.quantizer.nearest(z.reshape(-1, z.shape[-1])).reshape(z.shape[:2])  # (B*N, D) -> (B, N)
        return codes, self.quantizer.embed(codes)

    def embed(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, N) code indices -> (B, N, D) code vectors."""
        return self.quantizer.embed(codes)

    def _unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        b, _, t = y.shape
        pts = y.transpose(1, 2) * self.point_std + self.point_mean  # (B, T, P*3)
        return pts.reshape(b, t, self.cfg.num_points, 3)  # (B, T, P, 3)

    def decode(self, code_emb: torch.Tensor) -> torch.Tensor:
        """(B, N, D) code vectors -> (B, N * w_m, P, 3) points, causally."""
        return self._unnormalize(self.decoder(code_emb.transpose(1, 2)))

    def decode_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, N) code indices -> (B, N * w_m, P, 3) points."""
        return self.decode(self.embed(codes))

    def init_cache(self, batch: int = 1, device=None, dtype=torch.float32) -> torch.Tensor:
        """A zero streaming cache (B, cache_size): the state before the first code."""
        return torch.zeros(batch, self.cache_size, device=device, dtype=dtype)

    def decode_step(self, code_emb: torch.Tensor, cache: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Streaming decoder step.

        code_emb: (B, n, D), the next n code vectors (n = 1 for one step); cache: (B, cache_size).
        Returns (points (B, n * w_m, P, 3) metres, the new cache). Stepping through a code
        sequence from ``init_cache`` gives exactly ``decode`` of the whole sequence.
        """
        cursor = CacheCursor(cache, self.decoder.shapes)
        y = self.decoder.step(code_emb.transpose(1, 2), cursor)  # (B, P*3, n * w_m)
        return self._unnormalize(y), cursor.packed()

    def forward(self, points: torch.Tensor) -> dict:
        """Training pass: points (B, T, P, 3) -> dict(recon (B, T, P, 3), codes (B, N),
        vq_loss scalar, perplexity, dead_codes)."""
        z = self.encode(points)
        zq, codes, vq_loss, stats = self.quantizer(z)
        return {"recon": self.decode(zq), "codes": codes, "vq_loss": vq_loss, **stats}
