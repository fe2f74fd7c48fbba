"""The SpeechAct translator (§3.1.3): audio windows -> codebook codes, with a retention backbone.

One step per code window of ``w_m`` motion frames (4 frames = 133 ms at 30 fps). The input of
window n is the sum of three width-``dim`` vectors:

- ``W_a @ flatten(mfcc_n)``: the window's ``w_m`` MFCC frames (64 coefficients each), normalised
  per coefficient with fixed statistics (``set_mfcc_stats``; identity until set) and flattened in
  time order to ``w_m * 64`` values, so the projection still sees the order of the frames inside
  the window (pooling would throw that away);
- a learned speaker embedding;
- the embedding of the previous window's code: the ground-truth code in training (teacher
  forcing), the decoded code at inference, and the learned index ``BOS = num_codes`` at window 0.

With ``audio_encoder: conv`` the first term is a causal audio encoder instead
(``CausalAudioEncoder``): dilated causal 1-D convolutions over the per-frame stream of
normalised features (``vqvae.CausalConv1d`` / ``CausalStack``, the face generator's design),
then a stride-``w_m`` convolution that turns the window's ``w_m`` frames into one vector, so
window n sees frames up to the end of window n and never later. Streaming carries the
convolutions' left context as an explicit flat cache (``vqvae.CacheCursor``), so the step is
exact. With ``onset: true`` each frame has a 65th value, the onset strength of
``speechact.model.features`` (``MfccConfig.onset``), normalised like the coefficients.

Lookahead (``lookahead_windows`` = d, 0..3): the code of window n is predicted from the audio
embedding of window n + d (the encoder is still causal, so that is audio up to the end of
window n + d), which adds d windows (133 ms each) of latency. ``forward`` then takes N audio
windows and N - d previous codes and returns N - d logits; ``step`` is unchanged (one audio
window in), and a streaming caller runs the first d audio windows as warm-up (encoder cache
only, ``warmup_step``) and labels the output of audio window m as code m - d.

A RetNet stack (``speechact.model.retention``) follows, then a linear head to logits over the
codebook. The same weights run in parallel mode (``forward``, training), chunkwise mode
(``forward_chunk``) and recurrent mode (``step``, streaming; ``generate``, offline decoding), and
all three agree to float rounding.

Contrastive motion learning (Eq. 5) is built from ``soft_code_features`` (p: a differentiable,
softmax-weighted mix of codebook entries), ``contrastive_loss`` and ``FeatureQueue``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from speechact.errors import InputError, reject_unknown_keys
from speechact.model.retention import RetentionConfig, RetNet
from speechact.model.retention import rotary_cos_sin as _retention_cos_sin
from speechact.model.vqvae import CacheCursor, CausalConv1d, CausalStack, cache_shapes

__all__ = [
    "AUDIO_ENCODERS",
    "CausalAudioEncoder",
    "FeatureQueue",
    "Translator",
    "TranslatorConfig",
    "TranslatorStep",
    "contrastive_loss",
    "detach_state",
    "replace_codes",
    "rotary_cos_sin",
    "sample_codes",
    "shift_codes",
    "soft_code_features",
]


AUDIO_ENCODERS = ("linear", "conv")
MAX_LOOKAHEAD_WINDOWS = 3  # 400 ms at w_m = 4


@dataclass(frozen=True)
class TranslatorConfig:
    """Sizes of the translator.

    num_codes: codebook size (the VQ-VAE's). num_speakers: speaker-embedding rows.
    w_m: motion frames (= MFCC frames) per code window. mfcc_dim: coefficients per MFCC frame.
    retention: the RetNet stack (paper size by default: 2 layers x 256 wide x 8 heads).
    prev_code_dropout: in training, the probability of replacing a previous-code input by BOS, so
    the model cannot lean on teacher forcing alone (0 = plain teacher forcing).
    audio_encoder: "linear" (one linear layer over the window's flattened frames, the default)
    or "conv" (``CausalAudioEncoder``: ``encoder_width`` channels, an input convolution and
    ``encoder_blocks`` dilated residual blocks of kernel ``encoder_kernel``, dilations
    1, g, g^2, ... with g = ``encoder_dilation_growth``). onset: one more input feature per frame,
    the onset strength (``MfccConfig.onset``). lookahead_windows: code n sees audio up to window
    n + d (0..3, see the module docstring).
    """

    num_codes: int = 2048
    num_speakers: int = 25
    w_m: int = 4
    mfcc_dim: int = 64
    retention: RetentionConfig = field(default_factory=RetentionConfig)
    prev_code_dropout: float = 0.0
    audio_encoder: str = "linear"
    encoder_width: int = 256
    encoder_blocks: int = 4
    encoder_kernel: int = 3
    encoder_dilation_growth: int = 2
    onset: bool = False
    lookahead_windows: int = 0

    def __post_init__(self) -> None:
        for name in ("num_codes", "num_speakers", "w_m", "mfcc_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InputError(f"translator.{name}: expected a positive integer, got {value!r}")
        if not isinstance(self.retention, RetentionConfig):
            raise InputError(
                f"translator.retention: expected a RetentionConfig, got {type(self.retention).__name__}"
            )
        if not 0.0 <= float(self.prev_code_dropout) < 1.0:
            raise InputError(
                f"translator.prev_code_dropout: expected 0 <= p < 1, got {self.prev_code_dropout!r}"
            )
        if self.audio_encoder not in AUDIO_ENCODERS:
            raise InputError(
                f"translator.audio_encoder: expected one of {', '.join(AUDIO_ENCODERS)}, "
                f"got {self.audio_encoder!r}"
            )
        for name in ("encoder_width", "encoder_kernel", "encoder_dilation_growth"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InputError(f"translator.{name}: expected a positive integer, got {value!r}")
        b = self.encoder_blocks
        if not isinstance(b, int) or isinstance(b, bool) or b < 0:
            raise InputError(f"translator.encoder_blocks: expected an integer >= 0, got {b!r}")
        if not isinstance(self.onset, bool):
            raise InputError(f"translator.onset: expected true or false, got {self.onset!r}")
        d = self.lookahead_windows
        if not isinstance(d, int) or isinstance(d, bool) or not 0 <= d <= MAX_LOOKAHEAD_WINDOWS:
            raise InputError(
                f"translator.lookahead_windows: expected an integer 0..{MAX_LOOKAHEAD_WINDOWS}, got {d!r}"
            )

    @property
    def in_features(self) -> int:
        """Input values per frame: ``mfcc_dim``, plus 1 with the onset channel."""
        return self.mfcc_dim + int(self.onset)

    @property
    def bos(self) -> int:
        """Index of the learned begin-of-stream code embedding (the 'previous code' of window 0)."""
        return self.num_codes

    def to_dict(self) -> dict[str, Any]:
        """The fields as a plain dict, ``retention`` nested (saved in checkpoints)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["retention"] = self.retention.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "translator") -> TranslatorConfig:
        """Build from a plain dict (e.g. a checkpoint's or a YAML file's); unknown keys fail naming
        ``source``, the key and the allowed names."""
        reject_unknown_keys(source, data, [f.name for f in fields(cls)])
        data = dict(data)
        if "retention" in data and not isinstance(data["retention"], RetentionConfig):
            data["retention"] = RetentionConfig.from_dict(data["retention"], source=f"{source}.retention")
        return cls(**data)


def rotary_cos_sin(position_index, cfg: TranslatorConfig | RetentionConfig, device=None):
    """cos/sin of window ``position_index`` (int or integer array, shape P) for ``Translator.step``.

    Phases are computed in float64 on the host and then cast to float32, so window 27,000 (an hour)
    is as exact as window 0. Returns two float32 tensors of shape (*P, head_dim/2).
    """
    ret = cfg.retention if isinstance(cfg, TranslatorConfig) else cfg
    return _retention_cos_sin(position_index, ret, device=device, dtype=torch.float32)


def shift_codes(codes: torch.Tensor, bos: int) -> torch.Tensor:
    """Teacher-forcing input: codes (B, N) -> previous codes (B, N), ``[:, 0] = bos``."""
    return torch.cat([torch.full_like(codes[:, :1], bos), codes[:, :-1]], dim=1)


def replace_codes(
    prev_codes: torch.Tensor,
    ratio: float,
    num_codes: int,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Exposure-bias training: each previous-code input (B, N) is replaced, with probability
    ``ratio``, by a code drawn uniformly from 0..num_codes-1 (BOS included: window 0 then also
    learns to start from a random code, as sampling does). ratio 0 returns the input unchanged
    and draws nothing. The draws come from ``generator`` (the global torch RNG when None)."""
    if not 0.0 <= float(ratio) < 1.0:
        raise InputError(f"prev_code_replace: expected 0 <= ratio < 1, got {ratio!r}")
    if ratio == 0:
        return prev_codes
    dev = prev_codes.device
    hit = torch.rand(prev_codes.shape, generator=generator, device=dev) < float(ratio)
    noise = torch.randint(0, int(num_codes), prev_codes.shape, generator=generator, device=dev)
    return torch.where(hit, noise, prev_codes)


def sample_codes(
    logits: torch.Tensor,
    temperature: float = 0.0,
    top_k: int | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Pick one code per row of logits (B, K) -> (B,) long.

    temperature 0: argmax (deterministic). Otherwise softmax(logits / temperature) restricted to the
    ``top_k`` largest logits, sampled by inverse CDF: one uniform u per row from ``generator``, the
    code is the first index whose cumulative probability exceeds ``u * total``. (A NumPy runner can
    reproduce the algorithm with its own uniform stream.)
    """
    if temperature < 0:
        raise InputError(f"temperature: expected >= 0, got {temperature!r}")
    if temperature == 0:
        return logits.argmax(dim=-1)
    scaled = logits.float() / float(temperature)
    if top_k is not None:
        if not 1 <= int(top_k) <= logits.shape[-1]:
            raise InputError(f"top_k: expected 1..{logits.shape[-1]}, got {top_k!r}")
        kth = torch.topk(scaled, int(top_k), dim=-1).values[..., -1:]
        scaled = scaled.masked_fill(scaled < kth, float("-inf"))
    cdf = torch.softmax(scaled, dim=-1).cumsum(dim=-1)  # (B, K)
    u = torch.rand(logits.shape[0], 1, generator=generator, device=logits.device) * cdf[:, -1:]
    return torch.searchsorted(cdf, u, right=True).squeeze(-1).clamp(max=logits.shape[-1] - 1)


def soft_code_features(logits: torch.Tensor, codebook: torch.Tensor) -> torch.Tensor:
    """Differentiable generated features: softmax(logits) (B, N, K) @ codebook (K, D) -> (B, N, D)."""
    if logits.shape[-1] != codebook.shape[0]:
        raise InputError(
            f"soft_code_features: logits have {logits.shape[-1]} codes, the codebook {codebook.shape[0]}"
        )
    return torch.softmax(logits, dim=-1) @ codebook.to(logits.dtype)


def contrastive_loss(
    p: torch.Tensor,
    p_pos: torch.Tensor,
    negatives: torch.Tensor,
    tau: float = 0.7,
    negative_mask: torch.Tensor | None = None,
    normalize: bool = True,
) -> torch.Tensor:
    """Contrastive motion loss (SpeechAct Eq. 5), InfoNCE form, mean over the batch.

        L = -log( exp(s(p, p+) / tau) / (exp(s(p, p+) / tau) + sum_l exp(s(p, p-_l) / tau)) )

    p: (B, D) time-average of the generated features (differentiable); p_pos: (B, D) time-average of
    the ground-truth quantised features; negatives: (L, D) shared by the batch, or (B, L, D);
    negative_mask: optional (B, L) bool, True where negative l may be used for row b (e.g. from
    ``FeatureQueue.negatives``: never the row's own clip). s is the cosine similarity when
    ``normalize`` (the default: unit vectors keep exp(s / tau) bounded whatever the codebook's
    scale), else the dot product (as in the authors' released training code).
    A row without usable negatives contributes log 1 = 0.
    """
    if p.dim() != 2 or p.shape != p_pos.shape:
        raise InputError(
            f"contrastive_loss: p and p_pos must both be (B, D), got {tuple(p.shape)}, {tuple(p_pos.shape)}"
        )
    if not tau > 0:
        raise InputError(f"contrastive_loss: tau must be > 0, got {tau!r}")
    if normalize:
        p, p_pos, negatives = (
            F.normalize(p, dim=-1),
            F.normalize(p_pos, dim=-1),
            F.normalize(negatives, dim=-1),
        )
    pos = (p * p_pos).sum(dim=-1, keepdim=True) / tau  # (B, 1)
    if negatives.dim() == 2:
        neg = p @ negatives.transpose(0, 1) / tau  # (B, L)
    else:
        neg = (negatives @ p.unsqueeze(-1)).squeeze(-1) / tau  # (B, L)
    if negative_mask is not None:
        neg = neg.masked_fill(~negative_mask.to(torch.bool), float("-inf"))
    logits = torch.cat([pos, neg], dim=1)  # (B, 1 + L)
    return (torch.logsumexp(logits, dim=1) - pos.squeeze(1)).mean()


class FeatureQueue:
    """FIFO of the last ``size`` generated features (detached), each tagged with its clip and speaker.

    ``negatives(clip_ids)`` returns the stored features and a mask that leaves out, per batch row,
    every entry of that row's own clip (and optionally of its speaker), so a clip is never its own
    negative. Push a batch's features *after* computing its loss.
    """

    def __init__(self, size: int = 1024, dim: int = 512, device=None, dtype: torch.dtype = torch.float32):
        if size < 1 or dim < 1:
            raise InputError(f"FeatureQueue: size and dim must be positive, got size={size}, dim={dim}")
        self.size, self.dim = int(size), int(dim)
        self._feats = torch.zeros(self.size, self.dim, device=device, dtype=dtype)
        self._clips = torch.full((self.size,), -1, dtype=torch.long, device=device)
        self._speakers = torch.full((self.size,), -1, dtype=torch.long, device=device)
        self._count = 0  # entries filled
        self._head = 0  # next slot to overwrite

    def __len__(self) -> int:
        return self._count

    @property
    def clip_ids(self) -> torch.Tensor:
        """Clip ids of the stored entries (oldest slot order not guaranteed), (len,)."""
        return self._clips[: self._count].clone()

    def push(self, features: torch.Tensor, clip_ids: torch.Tensor, speaker_ids: torch.Tensor | None = None):
        """Append features (B, D) with clip_ids (B,) and speaker_ids (B,); the oldest entries drop out."""
        if features.dim() != 2 or features.shape[1] != self.dim:
            raise InputError(
                f"FeatureQueue.push: features must be (B, {self.dim}), got {tuple(features.shape)}"
            )
        clip_ids = torch.as_tensor(clip_ids, dtype=torch.long, device=self._clips.device).reshape(-1)
        if speaker_ids is None:
            speaker_ids = torch.full_like(clip_ids, -1)
        speaker_ids = torch.as_tensor(speaker_ids, dtype=torch.long, device=self._clips.device).reshape(-1)
        if clip_ids.shape[0] != features.shape[0] or speaker_ids.shape[0] != features.shape[0]:
            raise InputError("FeatureQueue.push: features, clip_ids and speaker_ids need the same batch size")
        feats = features.detach().to(self._feats.device, self._feats.dtype)[-self.size :]
        clip_ids, speaker_ids = clip_ids[-self.size :], speaker_ids[-self.size :]
        slots = (self._head + torch.arange(feats.shape[0], device=self._clips.device)) % self.size
        self._feats[slots] = feats
        self._clips[slots] = clip_ids
        self._speakers[slots] = speaker_ids
        self._head = (self._head + feats.shape[0]) % self.size
        self._count = min(self.size, self._count + feats.shape[0])

    def negatives(
        self,
        clip_ids: torch.Tensor,
        speaker_ids: torch.Tensor | None = None,
        exclude_same_speaker: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Stored features (L, D) and a mask (B, L): True where entry l is usable for row b, i.e. it
        is not from clip ``clip_ids[b]`` (nor from speaker ``speaker_ids[b]`` when
        ``exclude_same_speaker``)."""
        clip_ids = torch.as_tensor(clip_ids, dtype=torch.long, device=self._clips.device).reshape(-1, 1)
        stored = slice(0, self._count)
        mask = self._clips[stored].unsqueeze(0) != clip_ids  # (B, L)
        if exclude_same_speaker:
            if speaker_ids is None:
                raise InputError("FeatureQueue.negatives: exclude_same_speaker needs speaker_ids")
            speaker_ids = torch.as_tensor(speaker_ids, dtype=torch.long, device=self._clips.device)
            mask &= self._speakers[stored].unsqueeze(0) != speaker_ids.reshape(-1, 1)
        return self._feats[stored].clone(), mask

    def negatives_for_clip(self, clip_id: int) -> torch.Tensor:
        """Only the stored features of other clips than ``clip_id``: (L', D)."""
        keep = self._clips[: self._count] != int(clip_id)
        return self._feats[: self._count][keep].clone()


def detach_state(state):
    """A stream state (a tensor, or the tuple (retention state, encoder cache) of a conv
    encoder) with its tensors detached from the graph."""
    if isinstance(state, tuple):
        return tuple(t.detach() for t in state)
    return state.detach()


class CausalAudioEncoder(nn.Module):
    """Per-frame features (B, T, F), normalised, -> one vector per code window (B, T / w_m, dim).

    ``CausalConv1d(F, width, k)``, SiLU, ``CausalStack(width, blocks, k, growth)``, SiLU, then
    ``Conv1d(width, dim, w_m, stride=w_m)`` over each window's frames (in time order, like the
    linear encoder's flattening). Output n depends on frames up to n * w_m + w_m - 1 only.
    ``step`` runs one or more whole windows with the explicit flat cache of the convolutions'
    left context (``cache_size`` values per batch row), equal to ``forward`` over the
    concatenated frames when started from zeros (frames before 0 are zero inputs).
    """

    def __init__(
        self, in_features: int, width: int, blocks: int, kernel: int, growth: int, w_m: int, dim: int
    ) -> None:
        super().__init__()
        self.w_m = w_m
        self.inp = CausalConv1d(in_features, width, kernel)
        self.stack = CausalStack(width, blocks, kernel, growth)
        self.pool = nn.Conv1d(width, dim, w_m, stride=w_m)
        self.shapes = cache_shapes(self)
        self.cache_size = sum(c * n for c, n in self.shapes)

    @property
    def receptive_field_frames(self) -> int:
        """Frames of history (before the window) plus the window that one output depends on."""
        return sum(n for _, n in self.shapes) + self.w_m

    def init_cache(self, batch: int, device=None, dtype=torch.float32) -> torch.Tensor:
        """Zero cache (B, cache_size) of a new stream."""
        return torch.zeros(batch, self.cache_size, device=device, dtype=dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, N * w_m, F) MFCC frames -> embeddings (B, N, dim), from a zero cache."""
        h = self.stack(F.silu(self.inp(x.transpose(1, 2))))  # (B, width, T)
        return self.pool(F.silu(h)).transpose(1, 2)  # (B, N, dim)

    def step(self, x: torch.Tensor, cache: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, n * w_m, F) -> (embeddings (B, n, dim), new cache)."""
        cursor = CacheCursor(cache, self.shapes)
        h = self.stack.step(F.silu(self.inp.step(x.transpose(1, 2), cursor)), cursor)  # (B, width, n * w_m)
        return self.pool(F.silu(h)).transpose(1, 2), cursor.packed()  # (B, n, dim), (B, cache_size)


class Translator(nn.Module):
    """Audio windows + speaker + previous code -> logits over the codebook (see the module docstring)."""

    def __init__(self, cfg: TranslatorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        dim = cfg.retention.dim
        if cfg.audio_encoder == "conv":
            self.audio_enc = CausalAudioEncoder(
                cfg.in_features,
                cfg.encoder_width,
                cfg.encoder_blocks,
                cfg.encoder_kernel,
                cfg.encoder_dilation_growth,
                cfg.w_m,
                dim,
            )
        else:
            self.audio_proj = nn.Linear(cfg.w_m * cfg.in_features, dim)
        self.speaker_emb = nn.Embedding(cfg.num_speakers, dim)
        self.code_emb = nn.Embedding(cfg.num_codes + 1, dim)  # + BOS
        self.backbone = RetNet(cfg.retention)
        self.head = nn.Linear(dim, cfg.num_codes)
        # per-coefficient MFCC statistics (saved with the weights, exported with the graph)
        self.register_buffer("mfcc_mean", torch.zeros(cfg.in_features))
        self.register_buffer("mfcc_std", torch.ones(cfg.in_features))
        nn.init.normal_(self.speaker_emb.weight, std=0.02)
        nn.init.normal_(self.code_emb.weight, std=0.02)

    # --- helpers -------------------------------------------------------------------------------

    def set_mfcc_stats(self, mean, std) -> None:
        """Fix the per-feature input normalisation (from the training data): mean, std (in_features,)
        (the MFCC coefficients, and the onset strength with ``onset``)."""
        mean = torch.as_tensor(mean, dtype=self.mfcc_mean.dtype).reshape(-1)
        std = torch.as_tensor(std, dtype=self.mfcc_std.dtype).reshape(-1)
        n = self.cfg.in_features
        if mean.shape[0] != n or std.shape[0] != n:
            raise InputError(f"set_mfcc_stats: mean and std must have {n} values (in_features)")
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all() and (std > 0).all()):
            raise InputError("set_mfcc_stats: mean must be finite and std finite and > 0")
        self.mfcc_mean.copy_(mean)
        self.mfcc_std.copy_(std)

    @property
    def encoder_cache_size(self) -> int:
        """Values per batch row in the conv encoder's streaming cache (0 for the linear encoder)."""
        return self.audio_enc.cache_size if self.cfg.audio_encoder == "conv" else 0

    def init_state(self, batch: int, device=None):
        """Zero state of a new stream: the retention state (batch, layers, heads, head_dim + 1,
        value_head_dim + 1); with the conv encoder the tuple (that, encoder cache (batch,
        encoder_cache_size)). Pass it on opaquely (``detach_state`` detaches either form)."""
        ret = self.backbone.init_state(batch, device=device)
        if self.cfg.audio_encoder != "conv":
            return ret
        return ret, self.audio_enc.init_cache(batch, device=device, dtype=ret.dtype)

    def _split_state(self, state):
        if self.cfg.audio_encoder == "conv":
            if not (isinstance(state, tuple | list) and len(state) == 2):
                raise InputError("translator state: with the conv encoder, (retention state, encoder cache)")
            return state[0], state[1]
        return state, None

    def _audio(self, mfcc: torch.Tensor, cache: torch.Tensor | None = None):
        """mfcc (B, N * w_m, in_features) raw -> (audio embeddings (B, N, dim), new encoder cache
        or None). The conv encoder runs from ``cache`` when given, else from a zero history."""
        cfg = self.cfg
        x = (mfcc - self.mfcc_mean) / self.mfcc_std
        if cfg.audio_encoder == "conv":
            if cache is None:
                return self.audio_enc(x), None
            return self.audio_enc.step(x, cache)
        b, t, _ = x.shape
        # (B, N * w_m, F) -> (B, N, w_m * F): each window's frames flattened in time order
        return self.audio_proj(x.reshape(b, t // cfg.w_m, cfg.w_m * cfg.in_features)), cache

    def _embed(self, mfcc: torch.Tensor, speaker: torch.Tensor, prev_codes: torch.Tensor) -> torch.Tensor:
        """mfcc (B, N * w_m, F), speaker (B,), prev_codes (B, N - d) -> backbone input (B, N - d, dim)
        (d = lookahead_windows: code n gets the audio embedding of window n + d)."""
        audio = self._audio(mfcc)[0][:, self.cfg.lookahead_windows :]
        return audio + self.speaker_emb(speaker).unsqueeze(1) + self.code_emb(prev_codes)

    def _embed_stream(self, mfcc, speaker, prev_codes, state, start_window: int):
        """Chunk of a stream: audio windows start_window.. -> (backbone input, retention state,
        first code index, new encoder cache). With lookahead d, the audio windows before d only
        warm the encoder cache (no code uses them)."""
        ret, cache = self._split_state(state)
        audio, cache = self._audio(mfcc, cache)
        drop = min(audio.shape[1], max(0, self.cfg.lookahead_windows - int(start_window)))
        x = audio[:, drop:] + self.speaker_emb(speaker).unsqueeze(1) + self.code_emb(prev_codes)
        return x, ret, int(start_window) + drop - self.cfg.lookahead_windows, cache

    def _join_state(self, ret, cache):
        return (ret, cache) if self.cfg.audio_encoder == "conv" else ret

    def _check(self, mfcc, speaker, prev_codes, start_window: int | None = None) -> int:
        """Validate the inputs; returns the number of codes they predict (audio windows minus
        the lookahead windows no code uses, counted from ``start_window``; None: a whole clip,
        which must have a code)."""
        cfg = self.cfg
        f = cfg.in_features
        if mfcc.dim() != 3 or mfcc.shape[2] != f or mfcc.shape[1] % cfg.w_m or mfcc.shape[1] == 0:
            raise InputError(
                f"translator mfcc: expected (B, N * {cfg.w_m}, {f}) with N >= 1, got {tuple(mfcc.shape)}"
                + (" (64 MFCC + the onset channel: features.onset)" if cfg.onset else "")
            )
        b, windows = mfcc.shape[0], mfcc.shape[1] // cfg.w_m
        n = windows - min(windows, max(0, cfg.lookahead_windows - int(start_window or 0)))
        if n < 1 and start_window is None:
            raise InputError(
                f"translator mfcc: {mfcc.shape[1] // cfg.w_m} windows, but lookahead_windows = "
                f"{cfg.lookahead_windows} needs at least {cfg.lookahead_windows + 1}"
            )
        if speaker.shape != (b,):
            raise InputError(f"translator speaker: expected ({b},), got {tuple(speaker.shape)}")
        if speaker.numel() and (int(speaker.min()) < 0 or int(speaker.max()) >= cfg.num_speakers):
            raise InputError(f"translator speaker: ids must be in 0..{cfg.num_speakers - 1}")
        if prev_codes is not None:
            if prev_codes.shape != (b, n):
                raise InputError(f"translator prev_codes: expected ({b}, {n}), got {tuple(prev_codes.shape)}")
            if prev_codes.numel() and (int(prev_codes.min()) < 0 or int(prev_codes.max()) > cfg.bos):
                raise InputError(f"translator prev_codes: codes must be in 0..{cfg.bos} (BOS = {cfg.bos})")
        return n

    # --- the three modes -----------------------------------------------------------------------

    def forward(
        self,
        mfcc: torch.Tensor,
        speaker: torch.Tensor,
        prev_codes: torch.Tensor,
        state=None,
        start_window: int = 0,
    ):
        """Parallel mode, teacher forcing: mfcc (B, N * w_m, F), speaker (B,) long, prev_codes (B, N)
        long with ``prev_codes[:, 0] = BOS`` (see ``shift_codes``) -> logits (B, N, num_codes).
        With ``lookahead_windows`` = d: prev_codes and logits have N - d codes (code n is
        predicted from audio window n + d; see the module docstring).

        With ``state`` (see ``init_state``; rows of zeros start a stream), the windows continue a
        stream at window ``start_window`` (training with the retention state carried across
        consecutive windows of a take): returns (logits, new state), as ``forward_chunk``. It is
        this method, not ``forward_chunk``, that training calls, so DDP sees the forward pass.
        """
        self._check(mfcc, speaker, prev_codes, None if state is None else int(start_window))
        if self.training and self.cfg.prev_code_dropout > 0:
            drop = torch.rand(prev_codes.shape, device=prev_codes.device) < self.cfg.prev_code_dropout
            prev_codes = prev_codes.masked_fill(drop, self.cfg.bos)
        if state is not None:
            return self.forward_chunk(mfcc, speaker, prev_codes, state, int(start_window))
        return self.head(self.backbone(self._embed(mfcc, speaker, prev_codes)))

    def forward_chunk(
        self,
        mfcc: torch.Tensor,
        speaker: torch.Tensor,
        prev_codes: torch.Tensor,
        state: torch.Tensor,
        start_window: int,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Chunkwise mode: audio windows start_window.. of a stream after ``state`` -> (logits (B, C, K),
        state). With lookahead d the chunk's codes are start_window - d.. (those >= 0): C is the
        number of audio windows minus the first d of the stream, and so is prev_codes' length."""
        self._check(mfcc, speaker, prev_codes, start_window)
        x, ret, first, cache = self._embed_stream(mfcc, speaker, prev_codes, state, start_window)
        if x.shape[1] == 0:  # lookahead warm-up only: no code yet
            return self.head(x), self._join_state(ret, cache)
        y, ret = self.backbone.forward_chunk(x, ret, first)
        return self.head(y), self._join_state(ret, cache)

    def step(
        self,
        mfcc_window: torch.Tensor,
        speaker: torch.Tensor,
        prev_code: torch.Tensor,
        state: torch.Tensor,
        cos: torch.Tensor,
        sin: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Recurrent mode, one window: mfcc_window (B, w_m, F), speaker (B,) long, prev_code (B,) long,
        state (see ``init_state``), cos/sin (B | 1, head_dim/2) of the window index from
        ``rotary_cos_sin`` -> (logits (B, num_codes), new state).

        No checks, branches or host syncs here: this is the graph that ONNX export traces.
        With lookahead d, call it with audio window m and the phases of code m - d, after d
        ``warmup_step`` calls for audio windows 0..d-1.
        """
        ret, cache = self._split_state(state)
        audio, cache = self._audio(mfcc_window, cache)
        x = audio.squeeze(1) + self.speaker_emb(speaker) + self.code_emb(prev_code)  # (B, dim)
        y, ret = self.backbone.step(x, ret, cos, sin)
        return self.head(y), self._join_state(ret, cache)

    def warmup_step(self, mfcc_window: torch.Tensor, state):
        """Lookahead warm-up: audio window m < d only advances the conv encoder's cache (the linear
        encoder has none: the state comes back unchanged)."""
        ret, cache = self._split_state(state)
        if cache is not None:
            cache = self._audio(mfcc_window, cache)[1]
        return self._join_state(ret, cache)

    @torch.no_grad()
    def generate(
        self,
        mfcc: torch.Tensor,
        speaker: torch.Tensor,
        temperature: float = 0.0,
        top_k: int | None = None,
        seed: int | None = None,
    ) -> torch.Tensor:
        """Autoregressive decoding in recurrent mode: mfcc (B, N * w_m, F), speaker (B,) -> codes
        (B, N - lookahead_windows).

        temperature 0 = argmax, from BOS; otherwise ``sample_codes`` with a ``torch.Generator``
        seeded by ``seed`` (same seed, same codes; None = fresh entropy), and the previous code of
        window 0 is a random code from the same generator instead of BOS (as the authors sample).
        Runs in eval mode (no dropout) and restores the module's mode afterwards.
        """
        n = self._check(mfcc, speaker, None)
        was_training = self.training
        self.eval()
        try:
            device = mfcc.device
            generator = None
            if temperature > 0:
                generator = torch.Generator(device=device)
                if seed is None:
                    generator.seed()
                else:
                    generator.manual_seed(int(seed))
            b, w, d = mfcc.shape[0], self.cfg.w_m, self.cfg.lookahead_windows
            cos, sin = rotary_cos_sin(np.arange(n), self.cfg, device=device)  # (N, head_dim/2)
            state = self.init_state(b, device=device)
            prev = torch.full((b,), self.cfg.bos, dtype=torch.long, device=device)
            if generator is not None:  # sampling: a seeded random first code
                prev = torch.randint(0, self.cfg.num_codes, (b,), generator=generator, device=device)
            codes = torch.empty(b, n, dtype=torch.long, device=device)
            for m in range(d):  # lookahead: audio windows no code uses warm the encoder
                state = self.warmup_step(mfcc[:, m * w : (m + 1) * w], state)
            for i in range(n):
                window = mfcc[:, (i + d) * w : (i + d + 1) * w]
                logits, state = self.step(window, speaker, prev, state, cos[i], sin[i])
                prev = sample_codes(logits, temperature, top_k, generator)
                codes[:, i] = prev
            return codes
        finally:
            self.train(was_training)


class TranslatorStep(nn.Module):
    """``Translator.step`` as a module's ``forward``, for ``torch.onnx.export``.

    Inputs: mfcc_window (B, w_m, F) float32, speaker (B,) int64, prev_code (B,) int64,
    state (B, layers, heads, head_dim + 1, value_head_dim + 1) float32, [enc_cache (B, S_a)
    float32 with the conv encoder,] cos, sin (B, head_dim/2) float32. Outputs: logits (B,
    num_codes), new state[, new_enc_cache].
    """

    LINEAR_INPUTS = ("mfcc_window", "speaker", "prev_code", "state", "cos", "sin")
    LINEAR_OUTPUTS = ("logits", "new_state")
    CONV_INPUTS = ("mfcc_window", "speaker", "prev_code", "state", "enc_cache", "cos", "sin")
    CONV_OUTPUTS = ("logits", "new_state", "new_enc_cache")
    input_names = LINEAR_INPUTS
    output_names = LINEAR_OUTPUTS

    def __init__(self, translator: Translator) -> None:
        super().__init__()
        self.translator = translator
        self.conv = translator.cfg.audio_encoder == "conv"
        if self.conv:
            self.input_names, self.output_names = self.CONV_INPUTS, self.CONV_OUTPUTS

    def forward(self, mfcc_window, speaker, prev_code, state, *rest):
        """The graph's inputs in ``input_names`` order -> its outputs in ``output_names`` order."""
        if self.conv:
            enc_cache, cos, sin = rest
            logits, (state, enc_cache) = self.translator.step(
                mfcc_window, speaker, prev_code, (state, enc_cache), cos, sin
            )
            return logits, state, enc_cache
        cos, sin = rest
        return self.translator.step(mfcc_window, speaker, prev_code, state, cos, sin)

    def example_inputs(self, batch: int = 1) -> tuple[torch.Tensor, ...]:
        """Zero/BOS inputs of the right shapes and dtypes (window 0 of a new stream)."""
        cfg = self.translator.cfg
        cos, sin = rotary_cos_sin(np.zeros(batch, dtype=np.int64), cfg)
        state = self.translator.init_state(batch)
        state = state if isinstance(state, tuple) else (state,)
        return (
            torch.zeros(batch, cfg.w_m, cfg.in_features),
            torch.zeros(batch, dtype=torch.long),
            torch.full((batch,), cfg.bos, dtype=torch.long),
            *state,
            cos,
            sin,
        )
