"""Per-window decoding helpers shared by the engine and whole-clip generation (NumPy only).

Sampling (``sample_code``) reproduces ``speechact.model.translator.sample_codes``: softmax of
``logits / temperature`` over the ``top_k`` largest, then inverse CDF with one uniform draw
``u`` per window, scaled by the total probability; the draws come from NumPy's PCG64 seeded
with ``seed``, so the same seed gives the same motion on every runner.

Rotary phases of window ``n`` are ``n * base**(-2j / head_dim)`` computed in float64 on the
host and only then cast to float32 (``rotary_cos_sin``), so hour 1 is as exact as second 1.
"""

from __future__ import annotations

import math

import numpy as np

from speechact.model.errors import InputError
from speechact.model.runtime.metadata import ModelMeta


def rotary_cos_sin(window: int, head_dim: int, base: float) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin (1, head_dim/2) float32 of window ``window``'s rotary phases.

    Angles ``window * base**(-2j / head_dim)`` in float64 (exact at hour-long positions), then
    cast; the same numbers as ``speechact.model.retention.rotary_cos_sin_np``.
    """
    inv_freq = np.power(float(base), -2.0 * np.arange(head_dim // 2, dtype=np.float64) / head_dim)
    angles_rad = float(int(window)) * inv_freq  # (head_dim/2,)
    return np.cos(angles_rad).astype(np.float32)[None], np.sin(angles_rad).astype(np.float32)[None]


def sample_code(logits: np.ndarray, temperature: float, top_k: int | None, rng: np.random.Generator) -> int:
    """One code from logits (K,): argmax at temperature 0, else inverse-CDF sampling (see module doc).

    Exactly one draw from ``rng`` when temperature > 0, none otherwise.
    """
    if temperature == 0:
        return int(np.argmax(logits))
    scaled = np.asarray(logits, np.float64) / float(temperature)
    if top_k is not None:
        kth = np.partition(scaled, scaled.shape[0] - int(top_k))[scaled.shape[0] - int(top_k)]
        scaled = np.where(scaled < kth, -np.inf, scaled)
    p = np.exp(scaled - scaled.max())
    cdf = np.cumsum(p)
    u = rng.random() * cdf[-1]
    return int(min(np.searchsorted(cdf, u, side="right"), logits.shape[0] - 1))


def _check_decoding(meta: ModelMeta, temperature: float, top_k: int | None) -> tuple[float, int | None]:
    try:
        t = float(temperature)
    except (TypeError, ValueError):
        raise InputError(f"--temperature must be a number >= 0, got {temperature!r}") from None
    if not (math.isfinite(t) and t >= 0):
        raise InputError(f"--temperature must be a finite number >= 0, got {temperature!r}")
    if top_k is not None:
        if (
            isinstance(top_k, bool)
            or not isinstance(top_k, int | np.integer)
            or not 1 <= top_k <= meta.num_codes
        ):
            raise InputError(f"--top-k must be an integer in 1..{meta.num_codes}, got {top_k!r}")
        top_k = int(top_k)
    return t, top_k
