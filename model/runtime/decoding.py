"""Per-window decoding helpers shared by the engine and whole-clip generation (NumPy only).

Sampling (``sample_code``) reproduces ``speechact.model.translator.sample_codes``: softmax of
``logits / temperature`` over the ``top_k`` largest, then inverse CDF with one uniform draw
``u`` per window, scaled by the total probability; the draws come from NumPy's PCG64 seeded
with ``seed``, so the same seed gives the same motion on every runner.

The code hold (``CodeHold``) adds ``bias`` to the previous code's logit while that code has been
chosen for at most ``repeats`` windows in a row, before argmax or sampling: a prior toward the
persistence real motion has (its codes repeat about 20 % of the time, the translator's 2 %:
each code switch is a change of motion, and too many of them make the wrists jerky). It can
hold a code for at most ``repeats`` + 1 windows on its own; longer only where the model itself
prefers the code.

Rotary phases of window ``n`` are ``n * base**(-2j / head_dim)`` computed in float64 on the
host and only then cast to float32 (``rotary_cos_sin``), so hour 1 is as exact as second 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from speechact.errors import InputError

if TYPE_CHECKING:  # metadata imports CodeHold from here
    from speechact.model.runtime.metadata import ModelMeta


def rotary_cos_sin(window: int, head_dim: int, base: float) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin (1, head_dim/2) float32 of window ``window``'s rotary phases.

    Angles ``window * base**(-2j / head_dim)`` in float64 (exact at hour-long positions), then
    cast; the same numbers as ``speechact.model.retention.rotary_cos_sin_np``.
    """
    inv_freq = np.power(float(base), -2.0 * np.arange(head_dim // 2, dtype=np.float64) / head_dim)
    angles_rad = float(int(window)) * inv_freq  # (head_dim/2,)
    return np.cos(angles_rad).astype(np.float32)[None], np.sin(angles_rad).astype(np.float32)[None]


# The largest hold bias accepted (natural-log units): beyond it the hold overrides the model.
MAX_HOLD_BIAS = 20.0
MAX_HOLD_REPEATS = 8


@dataclass(frozen=True)
class CodeHold:
    """A bias toward repeating the previous code (see the module doc); bias 0 = off.

    bias: added to the previous code's logit (natural-log units: 6 = the previous code wins
    unless another is e**6 ~ 400 times likelier). repeats: the bias helps while the previous code
    has been chosen in at most this many windows in a row.
    """

    bias: float = 0.0
    repeats: int = 0

    @property
    def active(self) -> bool:
        """True when the hold does anything (``bias`` > 0 and ``repeats`` > 0)."""
        return self.bias > 0 and self.repeats > 0

    def apply(self, logits: np.ndarray, prev: int, run: int) -> np.ndarray:
        """``logits`` (K,) with the bias on ``prev`` when 1 <= ``run`` <= repeats (``run``: windows
        in a row that chose ``prev``, 0 before the first code); the input array is not changed."""
        if not self.active or not 1 <= run <= self.repeats or not 0 <= prev < logits.shape[0]:
            return logits
        out = np.array(logits, np.float32, copy=True)
        out[prev] += np.float32(self.bias)
        return out


def check_hold(bias, repeats, where: str = "") -> CodeHold:
    """A ``CodeHold`` from user or file values; ``InputError`` naming ``where`` when out of range."""
    pre = f"{where}: " if where else ""
    try:
        b = float(bias)
    except (TypeError, ValueError):
        raise InputError(f"{pre}hold bias must be a number in 0..{MAX_HOLD_BIAS:g}, got {bias!r}") from None
    if isinstance(bias, bool) or not (math.isfinite(b) and 0 <= b <= MAX_HOLD_BIAS):
        raise InputError(f"{pre}hold bias must be a number in 0..{MAX_HOLD_BIAS:g}, got {bias!r}")
    whole = isinstance(repeats, int | np.integer) and not isinstance(repeats, bool)
    if not whole or not 0 <= repeats <= MAX_HOLD_REPEATS:
        raise InputError(f"{pre}hold repeats must be an integer in 0..{MAX_HOLD_REPEATS}, got {repeats!r}")
    return CodeHold(b, int(repeats))


# Repeats the hold allows when only a bias is given and the model names none.
DEFAULT_HOLD_REPEATS = 2


def hold_override(default: CodeHold, bias=None, repeats=None) -> CodeHold:
    """``default`` (a model's hold) with the given fields replaced (``--hold-bias``,
    ``--hold-repeats``; None keeps the model's). A bias on a model without a hold gets
    ``DEFAULT_HOLD_REPEATS``."""
    if bias is None and repeats is None:
        return default
    if repeats is None:
        repeats = default.repeats or DEFAULT_HOLD_REPEATS
    return check_hold(default.bias if bias is None else bias, repeats, "--hold-bias/--hold-repeats")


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
