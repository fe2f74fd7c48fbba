"""Face generator (SpeechAct §3.2): audio -> jaw (3, axis-angle rad) + expression (100, FLAME)
per 30 fps frame, deterministic.

Two audio encoders behind one interface (``FaceConfig.encoder``):

- ``mfcc`` (the live default): a small causal convolutional encoder on the 64-d MFCC stream
  (``speechact.model.features``), left padding only, steppable with an explicit flat cache
  like the VQ decoder (``FaceGenerator.step``).
- ``wav2vec2``: the paper's frozen wav2vec 2.0, loaded with ``transformers`` from a local
  directory the user names (``wav2vec2_dir``; nothing is downloaded), its 50 Hz hidden states
  linearly resampled to 30 fps, then the adaptive module: residual conv blocks alternating with
  self-attention blocks. Offline only (whole clip at once, attention sees the whole window).
  The frozen weights are not stored in checkpoints (``persistent_state_dict``); the directory
  is recorded in the config instead.

Both add a learned speaker embedding to the per-frame features before the frame-local head.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.data.motion import SAMPLES_PER_FRAME
from speechact.model.vqvae import CacheCursor, CausalConv1d, CausalStack, cache_shapes

ENCODERS = ("mfcc", "wav2vec2")
FROZEN_PREFIX = "encoder.wav2vec2."


@dataclass(frozen=True)
class FaceConfig:
    """Sizes of the face generator."""

    num_speakers: int = 1
    encoder: str = "mfcc"
    mfcc_dim: int = 64
    width: int = 256
    blocks: int = 4
    kernel: int = 3
    dilation_growth: int = 2
    wav2vec2_dir: str | None = None
    adapt_blocks: int = 2
    attn_heads: int = 4

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise InputError(f"face.encoder must be one of {', '.join(ENCODERS)}, got {self.encoder!r}")
        for key in ("num_speakers", "mfcc_dim", "width", "kernel", "dilation_growth", "attn_heads"):
            if int(getattr(self, key)) < 1:
                raise InputError(f"face.{key} must be >= 1, got {getattr(self, key)}")
        for key in ("blocks", "adapt_blocks"):
            if int(getattr(self, key)) < 0:
                raise InputError(f"face.{key} must be >= 0, got {getattr(self, key)}")
        if self.kernel % 2 == 0:
            raise InputError(f"face.kernel must be odd, got {self.kernel}")
        if self.width % self.attn_heads:
            raise InputError(
                f"face.width ({self.width}) must be a multiple of face.attn_heads ({self.attn_heads})"
            )
        if self.encoder == "wav2vec2" and not self.wav2vec2_dir:
            raise InputError(
                "face.wav2vec2_dir must name a local wav2vec2 directory when face.encoder is wav2vec2"
            )

    def to_dict(self) -> dict:
        """The fields as a plain dict (saved in checkpoints)."""
        return asdict(self)


class MfccCausalEncoder(nn.Module):
    """MFCC (B, T, F) -> features (B, W, T), causal; normalised with ``mfcc_mean``/``mfcc_std``."""

    def __init__(self, cfg: FaceConfig) -> None:
        super().__init__()
        self.inp = CausalConv1d(cfg.mfcc_dim, cfg.width, cfg.kernel)
        self.stack = CausalStack(cfg.width, cfg.blocks, cfg.kernel, cfg.dilation_growth)
        self.register_buffer("mfcc_mean", torch.zeros(cfg.mfcc_dim))
        self.register_buffer("mfcc_std", torch.ones(cfg.mfcc_dim))

    def _norm(self, mfcc: torch.Tensor) -> torch.Tensor:
        return ((mfcc - self.mfcc_mean) / self.mfcc_std).transpose(1, 2)  # (B, F, T)

    def forward(self, mfcc: torch.Tensor) -> torch.Tensor:
        """MFCC (B, T, F) -> (B, W, T), the whole sequence from a zero history."""
        return self.stack(F.silu(self.inp(self._norm(mfcc))))

    def step(self, mfcc: torch.Tensor, cursor: CacheCursor) -> torch.Tensor:
        """The next n MFCC frames (B, n, F) -> (B, W, n); the convs' states through ``cursor``."""
        return self.stack.step(F.silu(self.inp.step(self._norm(mfcc), cursor)), cursor)


class _ConvBlock(nn.Module):
    def __init__(self, w: int, k: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(w)
        self.conv1 = nn.Conv1d(w, w, k, padding=k // 2)
        self.conv2 = nn.Conv1d(w, w, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, W)
        h = F.silu(self.norm(x)).transpose(1, 2)
        return x + self.conv2(F.silu(self.conv1(h))).transpose(1, 2)


class _AttentionBlock(nn.Module):
    def __init__(self, w: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(w)
        self.attn = nn.MultiheadAttention(w, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(w)
        self.ff = nn.Sequential(nn.Linear(w, 2 * w), nn.SiLU(), nn.Linear(2 * w, w))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, W)
        h = self.norm1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.ff(self.norm2(x))


def load_wav2vec2(directory: str | Path):
    """A ``transformers`` Wav2Vec2Model from a local directory (config.json + weights), frozen."""
    directory = Path(directory)
    if not (directory / "config.json").is_file():
        raise InputError(
            f"{directory}: not a wav2vec2 model directory (no config.json); nothing is downloaded"
        )
    try:
        from transformers import Wav2Vec2Model
    except ImportError as e:  # pragma: no cover - depends on the install
        raise InputError("the wav2vec2 face encoder needs `pip install speechact[wav2vec2]`") from e
    try:
        model = Wav2Vec2Model.from_pretrained(str(directory), local_files_only=True)
    except Exception as e:
        raise InputError(f"{directory}: cannot load wav2vec2 ({type(e).__name__}: {e})") from e
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


class Wav2Vec2Encoder(nn.Module):
    """Audio (B, S) 16 kHz -> features (B, W, T): frozen wav2vec2 + adaptive module."""

    def __init__(self, cfg: FaceConfig) -> None:
        super().__init__()
        self.wav2vec2 = load_wav2vec2(cfg.wav2vec2_dir)
        hidden = int(self.wav2vec2.config.hidden_size)
        self.proj = nn.Linear(hidden, cfg.width)
        blocks: list[nn.Module] = []
        for _ in range(cfg.adapt_blocks):
            blocks += [_ConvBlock(cfg.width, cfg.kernel), _AttentionBlock(cfg.width, cfg.attn_heads)]
        self.adapt = nn.Sequential(*blocks)

    def train(self, mode: bool = True):
        """Set the training mode of the adapter; the frozen wav2vec2 always stays in eval mode."""
        super().train(mode)
        self.wav2vec2.eval()  # frozen: no dropout, whatever the mode
        return self

    def forward(self, audio: torch.Tensor, num_frames: int) -> torch.Tensor:
        """Audio (B, S) at 16 kHz -> features (B, W, num_frames), wav2vec2's 50 Hz frames
        linearly resampled to ``num_frames``. Not causal: each clip is normalised as a whole."""
        # Per-clip zero mean / unit variance, as wav2vec2 feature extractors do.
        x = (audio - audio.mean(-1, keepdim=True)) / (audio.std(-1, keepdim=True) + 1e-7)
        with torch.no_grad():
            h = self.wav2vec2(x).last_hidden_state  # (B, S / 320, H) at 50 Hz
        h = F.interpolate(h.transpose(1, 2), size=num_frames, mode="linear", align_corners=False)  # (B, H, T)
        return self.adapt(self.proj(h.transpose(1, 2))).transpose(1, 2)  # (B, W, T)


class FaceGenerator(nn.Module):
    """Audio -> jaw + expressions. ``forward(speaker, mfcc=..., audio=...)`` -> dict(jaw (B, T, 3),
    expressions (B, T, 100)). The ``mfcc`` encoder needs ``mfcc`` (B, T, 64); the ``wav2vec2``
    encoder needs ``audio`` (B, S) at 16 kHz and makes T = round(S * 30 / 16000) frames (or
    ``num_frames``). Buffers ``jaw_mean``/``expr_mean`` (training-data means) offset the head.
    """

    def __init__(self, cfg: FaceConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        if cfg.encoder == "mfcc":
            self.encoder: nn.Module = MfccCausalEncoder(cfg)
        else:
            self.encoder = Wav2Vec2Encoder(cfg)
        self.speaker = nn.Embedding(cfg.num_speakers, w)
        self.head1 = nn.Conv1d(w, w, 1)
        self.head2 = nn.Conv1d(w, layout.JAW_DIM + layout.EXPRESSION_DIM, 1)
        nn.init.normal_(self.head2.weight, std=1e-3)
        nn.init.zeros_(self.head2.bias)
        self.register_buffer("jaw_mean", torch.zeros(layout.JAW_DIM))
        self.register_buffer("expr_mean", torch.zeros(layout.EXPRESSION_DIM))
        self.shapes = cache_shapes(self.encoder) if cfg.encoder == "mfcc" else []
        self.cache_size = sum(c * length for c, length in self.shapes)
        # MFCC frames one output frame depends on (itself and the ones before); the encoder's
        # causal convs are chained at one rate, so their contexts add up.
        self.receptive_field_frames = 1 + sum(length for _, length in self.shapes)

    @torch.no_grad()
    def set_normalization(
        self, mfcc: torch.Tensor | None, jaw: torch.Tensor, expressions: torch.Tensor
    ) -> None:
        """From training data: mfcc (M, F) (ignored by wav2vec2), jaw (M, 3), expressions (M, 100)."""
        if self.cfg.encoder == "mfcc" and mfcc is not None:
            self.encoder.mfcc_mean.copy_(mfcc.mean(0))
            self.encoder.mfcc_std.copy_(mfcc.std(0).clamp(min=1e-3))
        self.jaw_mean.copy_(jaw.mean(0))
        self.expr_mean.copy_(expressions.mean(0))

    def persistent_state_dict(self) -> dict[str, torch.Tensor]:
        """The state to save: everything but the frozen wav2vec2 weights."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith(FROZEN_PREFIX)}

    def load_persistent_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Load ``persistent_state_dict``'s form; raises ``InputError`` when keys are missing or
        unexpected (the frozen wav2vec2 weights excepted)."""
        missing, unexpected = self.load_state_dict(state, strict=False)
        missing = [k for k in missing if not k.startswith(FROZEN_PREFIX)]
        if missing or unexpected:
            raise InputError(
                f"face weights do not fit the config: missing {missing}, unexpected {unexpected}"
            )

    def _head(self, feats: torch.Tensor, speaker: torch.Tensor) -> dict[str, torch.Tensor]:
        h = feats + self.speaker(speaker)[:, :, None]  # (B, W, T)
        y = self.head2(F.silu(self.head1(F.silu(h)))).transpose(1, 2)  # (B, T, 103)
        return {
            "jaw": y[..., : layout.JAW_DIM] + self.jaw_mean,
            "expressions": y[..., layout.JAW_DIM :] + self.expr_mean,
        }

    def forward(
        self,
        speaker: torch.Tensor,
        mfcc: torch.Tensor | None = None,
        audio: torch.Tensor | None = None,
        num_frames: int | None = None,
    ) -> dict[str, torch.Tensor]:
        """speaker (B,) -> {"jaw": (B, T, 3) axis-angle, "expressions": (B, T, 100)} (see the
        class docstring for the inputs). Raises ``InputError`` when the encoder's input is missing
        or has the wrong shape."""
        if self.cfg.encoder == "mfcc":
            if mfcc is None or mfcc.ndim != 3 or mfcc.shape[-1] != self.cfg.mfcc_dim:
                shape = None if mfcc is None else tuple(mfcc.shape)
                raise InputError(f"the mfcc face encoder needs mfcc (B, T, {self.cfg.mfcc_dim}), got {shape}")
            feats = self.encoder(mfcc)
        else:
            if audio is None or audio.ndim != 2:
                raise InputError("the wav2vec2 face encoder needs audio (B, samples) at 16 kHz")
            if num_frames is None:
                num_frames = round(audio.shape[1] / SAMPLES_PER_FRAME)
            feats = self.encoder(audio, num_frames)
        return self._head(feats, speaker)

    def init_cache(self, batch: int = 1, device=None, dtype=torch.float32) -> torch.Tensor:
        """A zero streaming cache (B, cache_size) for ``step``."""
        return torch.zeros(batch, self.cache_size, device=device, dtype=dtype)

    def step(
        self, mfcc: torch.Tensor, speaker: torch.Tensor, cache: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Streaming step of the mfcc encoder: mfcc (B, n, 64), speaker (B,), cache (B, cache_size)
        -> (jaw (B, n, 3), expressions (B, n, 100), new cache); equal to ``forward`` over the
        concatenated frames when started from ``init_cache``."""
        if self.cfg.encoder != "mfcc":
            raise InputError("the wav2vec2 face encoder is offline only; streaming needs face.encoder: mfcc")
        cursor = CacheCursor(cache, self.shapes)
        out = self._head(self.encoder.step(mfcc, cursor), speaker)
        return out["jaw"], out["expressions"], cursor.packed()
