"""Rotation conversions in NumPy: axis-angle <-> matrix <-> 6D <-> quaternion.

Conventions (used everywhere in the project, torch code included):

- axis-angle: (..., 3), angle = norm, in radians.
- matrix: (..., 3, 3), acting on column vectors.
- 6D (Zhou et al. 2019): the first two *columns* of the matrix, stored as
  (r00, r10, r20, r01, r11, r21) -> shape (..., 6). Back to a matrix by Gram-Schmidt.
- quaternion: (..., 4) scalar-last (x, y, z, w), as scipy and Unity use; unit norm.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def _flat(x: np.ndarray, tail: tuple[int, ...]) -> tuple[np.ndarray, tuple[int, ...]]:
    x = np.asarray(x, dtype=np.float64)
    if x.shape[len(x.shape) - len(tail) :] != tail:
        raise ValueError(f"expected shape (..., {', '.join(map(str, tail))}), got {x.shape}")
    batch = x.shape[: len(x.shape) - len(tail)]
    return x.reshape(-1, *tail), batch


def aa_to_matrix(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle (radians) -> (..., 3, 3) rotation matrices (float64).

    This and the other scipy-backed conversions (all but ``matrix_to_6d`` and ``sixd_to_matrix``)
    raise ``ValueError`` when the input's last axes have another shape.
    """
    flat, batch = _flat(aa, (3,))
    return Rotation.from_rotvec(flat).as_matrix().reshape(*batch, 3, 3)


def matrix_to_aa(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle, angle in [0, pi] (a matrix that is not
    orthonormal is first replaced by the nearest rotation, as scipy does)."""
    flat, batch = _flat(m, (3, 3))
    return Rotation.from_matrix(flat).as_rotvec().reshape(*batch, 3)


def matrix_to_6d(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two columns, column by column (dtype kept)."""
    m = np.asarray(m)
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def sixd_to_matrix(d6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) rotation matrices by Gram-Schmidt (float64); any 6 numbers give a
    rotation (degenerate columns are guarded by a 1e-12 floor on the norms)."""
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., 0:3], d6[..., 3:6]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), 1e-12)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), 1e-12)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def aa_to_quat(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle (radians) -> (..., 4) unit quaternions, scalar-last (x, y, z, w)."""
    flat, batch = _flat(aa, (3,))
    return Rotation.from_rotvec(flat).as_quat().reshape(*batch, 4)


def quat_to_aa(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions, scalar-last (normalised first) -> (..., 3) axis-angle, angle in [0, pi]."""
    flat, batch = _flat(q, (4,))
    return Rotation.from_quat(flat).as_rotvec().reshape(*batch, 3)


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions, scalar-last."""
    flat, batch = _flat(m, (3, 3))
    return Rotation.from_matrix(flat).as_quat().reshape(*batch, 4)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions, scalar-last (normalised first) -> (..., 3, 3) rotation matrices."""
    flat, batch = _flat(q, (4,))
    return Rotation.from_quat(flat).as_matrix().reshape(*batch, 3, 3)


def aa_to_6d(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle (radians) -> (..., 6)."""
    return matrix_to_6d(aa_to_matrix(aa))


def sixd_to_aa(d6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3) axis-angle (radians), through ``sixd_to_matrix``."""
    return matrix_to_aa(sixd_to_matrix(d6))
