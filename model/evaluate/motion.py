"""One clip's motion in the BEAT2 layout (``Motion``), its joints, and the check of what a
generator returned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from speechact.errors import InputError
from speechact.model.body import layout


@dataclass(frozen=True)
class Motion:
    """BEAT2-layout parameters of one clip at 30 fps."""

    poses: np.ndarray  # (T, 165) axis-angle, rad
    trans: np.ndarray  # (T, 3) m
    expressions: np.ndarray  # (T, 100)
    betas: np.ndarray  # (B,)

    def __post_init__(self) -> None:
        t = self.poses.shape[0]
        if self.poses.shape != (t, layout.POSE_DIM) or self.trans.shape != (t, 3):
            raise ValueError(
                f"poses (T,165) / trans (T,3) expected, got {self.poses.shape}, {self.trans.shape}"
            )
        if self.expressions.shape != (t, layout.EXPRESSION_DIM):
            raise ValueError(f"expressions (T,100) expected, got {self.expressions.shape}")

    @classmethod
    def from_dict(cls, d: dict, betas: np.ndarray | None = None) -> Motion:
        """From a dict with ``poses`` and optional ``trans``, ``expressions`` (zeros when absent),
        ``betas``."""
        t = np.asarray(d["poses"]).shape[0]
        expr = d.get("expressions")
        return cls(
            poses=np.asarray(d["poses"], dtype=np.float64),
            trans=np.asarray(d.get("trans", np.zeros((t, 3))), dtype=np.float64),
            expressions=np.asarray(
                np.zeros((t, layout.EXPRESSION_DIM)) if expr is None else expr, dtype=np.float64
            ),
            betas=np.asarray(d.get("betas", np.zeros(10)) if betas is None else betas, dtype=np.float64),
        )

    @property
    def frames(self) -> int:
        """Number of frames T."""
        return int(self.poses.shape[0])

    def cut(self, s: slice) -> Motion:
        """The frames ``s`` of this motion (same betas)."""
        return Motion(self.poses[s], self.trans[s], self.expressions[s], self.betas)

    def as_dict(self) -> dict:
        """The arrays as a dict (the npz layout)."""
        return {
            "poses": self.poses,
            "trans": self.trans,
            "expressions": self.expressions,
            "betas": self.betas,
        }


def joints_of(body, m: Motion) -> np.ndarray:
    """(T, 55, 3) joints with the root translation removed (see ``metrics.TRANSLATION_REMOVED``)."""
    return np.asarray(body.joints(m.poses, np.zeros_like(m.trans), m.betas), dtype=np.float64)


def generated_motion(d, betas: np.ndarray, source: str) -> Motion:
    """Check what a generator returned (a dict with ``poses`` (T, 165), optional ``trans`` (T, 3),
    ``expressions`` (T, 100), all finite) and make it a :class:`Motion`; ``InputError`` naming
    ``source`` otherwise."""
    if not isinstance(d, dict) or "poses" not in d:
        raise InputError(f"{source}: returned {type(d).__name__}, expected a dict with 'poses' (T, 165)")
    try:
        m = Motion.from_dict(d, betas=betas)
    except (ValueError, TypeError, IndexError) as e:
        raise InputError(f"{source}: returned motion of the wrong shape ({e})") from e
    for key, arr in (("poses", m.poses), ("trans", m.trans), ("expressions", m.expressions)):
        if not np.isfinite(arr).all():
            raise InputError(f"{source}: returned NaN/inf in {key!r}")
    return m
