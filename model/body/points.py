"""Hybrid point representation (SpeechAct §3.1.1): K surface points + the skeleton's keypoints.

The K surface vertices are chosen once, deterministically, by farthest point sampling over the
rest-pose mesh, starting from the vertex farthest from the mesh centroid; the indices are stored
with the model (``PointSet.indices``) so every stage and the runtime use the same points.

Frame of reference (a documented choice): points are world positions minus the root's
horizontal translation, ``p - (trans_x, 0, trans_z)``. Global orientation and height stay in
the points; horizontal drift across the room does not, because speech carries no information
about where the speaker stands.

Per frame the layout is ``[K surface points, then the keypoints in KEYPOINT_JOINTS order]``,
each (x, y, z) in metres: shape (T, K + 52, 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from speechact.model.body import layout
from speechact.model.body.models import KEYPOINT_JOINTS, BodyModel

KEYPOINT_INDICES = np.array([layout.JOINT_INDEX[n] for n in KEYPOINT_JOINTS])


def farthest_point_sampling(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` points of (N, 3) ``points`` chosen by farthest point sampling.

    Deterministic: the first point is the one farthest from the centroid; ties break to the
    lowest index (``argmax``).
    """
    points = np.asarray(points, dtype=np.float64)
    n = points.shape[0]
    if not 0 < k <= n:
        raise ValueError(f"k must be in 1..{n}, got {k}")
    first = int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = first
    dist = np.linalg.norm(points - points[first], axis=1)
    for i in range(1, k):
        nxt = int(np.argmax(dist))
        chosen[i] = nxt
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return chosen


@dataclass(frozen=True)
class PointSet:
    """Which points make up the hybrid representation; saved with every model."""

    body_model: str
    indices: tuple[int, ...]  # surface vertex indices (K)
    keypoints: tuple[str, ...] = KEYPOINT_JOINTS

    @property
    def num_points(self) -> int:
        """K surface points + J keypoint joints."""
        return len(self.indices) + len(self.keypoints)

    def to_dict(self) -> dict:
        """The JSON form saved with checkpoints and in model.json (``from_dict`` reads it)."""
        return {
            "body_model": self.body_model,
            "indices": list(self.indices),
            "keypoints": list(self.keypoints),
        }

    @classmethod
    def from_dict(cls, d: dict) -> PointSet:
        """The point set of ``to_dict``'s form; KeyError when a key is missing."""
        return cls(d["body_model"], tuple(int(i) for i in d["indices"]), tuple(d["keypoints"]))


def make_point_set(body: BodyModel, num_surface: int = 256) -> PointSet:
    """``num_surface`` rest-pose vertices spread by farthest-point sampling (deterministic for a
    body model), plus the keypoint joints. ValueError unless 1 <= num_surface <= V."""
    return PointSet(
        body.name, tuple(int(i) for i in farthest_point_sampling(body.rest_vertices(), num_surface))
    )


def hybrid_points(
    body: BodyModel, points: PointSet, poses: np.ndarray, trans: np.ndarray, betas: np.ndarray
) -> np.ndarray:
    """(T, K + J, 3) hybrid points of a BEAT2-layout sequence (float32)."""
    if points.body_model != body.name:
        raise ValueError(f"point set was made for body model {points.body_model!r}, got {body.name!r}")
    trans = np.asarray(trans, dtype=np.float64)
    surf = body.vertices(poses, trans, betas, np.asarray(points.indices))  # (T, K, 3)
    joints = body.joints(poses, trans, betas)  # (T, 55, 3)
    kp = joints[:, [layout.JOINT_INDEX[n] for n in points.keypoints]]  # (T, J, 3)
    out = np.concatenate([surf, kp], axis=1)
    ground = trans * np.array([1.0, 0.0, 1.0])  # (T, 3)
    return (out - ground[:, None, :]).astype(np.float32)
