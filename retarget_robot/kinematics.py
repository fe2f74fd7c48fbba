"""Forward kinematics and point Jacobians of a serial chain read from a URDF (NumPy, float64).

A ``Chain`` runs from a base link to a tip link of a URDF (parsed with ``yourdfpy``): every
joint on the path contributes its fixed ``origin`` (xyz, rpy) and, unless it is ``fixed``, a
motion about (revolute, continuous) or along (prismatic) its unit ``axis`` in its own frame,
as the URDF defines them:

    T_child = T_parent @ origin @ motion(axis, q)

Fixed joints are folded into the next moving joint's origin, so the per-frame cost is that of
the moving joints only (4 for a shoulder pitch/roll/yaw + elbow arm: the joint frames take
~30 us, points and Jacobians together ~130 us per call on this project's machine). Frames are the base
link's; lengths in metres, angles in radians. ``q`` holds the chain's moving joints in
base-to-tip order (``Chain.joint_names``); every function accepts a batch ``(..., n)``.

Jacobian of a point x on a link: for each moving joint k before it (world axis z_k, joint
origin o_k), dx/dq_k = z_k x (x - o_k) for a rotation and z_k for a translation; 0 for the
joints after the link.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from speechact.errors import InputError

MOVING = ("revolute", "continuous", "prismatic")


_EYE3 = np.eye(3)


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@dataclass(frozen=True)
class ChainJoint:
    """One moving joint of a chain: its URDF name, type, unit axis and limits (rad or m)."""

    name: str
    kind: str
    axis: np.ndarray
    lower: float
    upper: float


class Chain:
    """A serial chain of a URDF from ``base`` to ``tip`` (link names).

    ``urdf``: a ``retarget_robot.urdf.UrdfModel`` (what a description's ``urdf:`` loads) or a
    ``yourdfpy.URDF``.

    ``links`` (names of links on the path, e.g. the shoulder, elbow and wrist links): the links
    whose origins ``points`` and ``point_jacobians`` return, in that order (default: the tip).
    """

    def __init__(self, urdf, base: str, tip: str, links: tuple[str, ...] | None = None) -> None:
        joints = path_joints(urdf, base, tip)
        self.base, self.tip = base, tip
        self.links = tuple(links) if links else (tip,)
        pending = np.eye(4)
        origins: list[np.ndarray] = []
        moving: list[ChainJoint] = []
        # link -> (index of the last moving joint before it, -1 = base; fixed transform after it)
        where: dict[str, tuple[int, np.ndarray]] = {base: (-1, np.eye(4))}
        for j in joints:
            origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=np.float64)
            if j.type == "fixed":
                pending = pending @ origin
                where[j.child] = (len(moving) - 1, pending.copy())
                continue
            if j.type not in MOVING:
                raise InputError(
                    f"URDF joint {j.name!r}: type {j.type!r} is not supported in a kinematic chain "
                    f"(use one of {list(MOVING)} or fixed)"
                )
            if j.mimic is not None:
                raise InputError(
                    f"URDF joint {j.name!r}: mimic joints are not supported in a kinematic chain"
                )
            axis = np.array([1.0, 0.0, 0.0]) if j.axis is None else np.asarray(j.axis, dtype=np.float64)
            norm = float(np.linalg.norm(axis))
            if not np.isfinite(norm) or norm < 1e-9:
                raise InputError(f"URDF joint {j.name!r}: axis {axis.tolist()} is not a direction")
            lo = -np.inf if j.type == "continuous" or j.lower is None else float(j.lower)
            hi = np.inf if j.type == "continuous" or j.upper is None else float(j.upper)
            moving.append(ChainJoint(j.name, j.type, axis / norm, lo, hi))
            origins.append(pending @ origin)
            pending = np.eye(4)
            where[j.child] = (len(moving) - 1, np.eye(4))
        for name in self.links:
            if name not in where:
                raise InputError(
                    f"URDF link {name!r} is not on the chain from {base!r} to {tip!r} "
                    f"(links on it: {list(where)})"
                )
        self.joints = tuple(moving)
        self.joint_names = tuple(j.name for j in moving)
        self.lower = np.array([j.lower for j in moving])
        self.upper = np.array([j.upper for j in moving])
        n = len(moving)
        self._origin_r = np.array([o[:3, :3] for o in origins]).reshape(n, 3, 3)
        self._origin_p = np.array([o[:3, 3] for o in origins]).reshape(n, 3)
        self._axis = np.array([j.axis for j in moving]).reshape(n, 3)
        self._k = np.array([_skew(a) for a in self._axis]).reshape(n, 3, 3)
        self._k2 = self._k @ self._k
        # origin rotation times the joint's rotation, Rodrigues expanded: O + sin O K + (1 - cos) O K^2
        self._ok = self._origin_r @ self._k
        self._ok2 = self._origin_r @ self._k2
        self._prismatic = np.array([j.kind == "prismatic" for j in moving], dtype=bool)
        self._link_step = np.array([where[name][0] for name in self.links], dtype=int)
        self._link_p = np.array([where[name][1][:3, 3] for name in self.links]).reshape(-1, 3)
        # (L, 1, n): joint k moves link i's origin only when k comes before the link
        self._mask = (np.arange(n)[None, :] <= self._link_step[:, None]).astype(np.float64)[:, None, :]

    @property
    def n(self) -> int:
        """Number of moving joints (the length of ``q``)."""
        return len(self.joints)

    def frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World (base-frame) rotation and origin of every moving joint's child frame.

        q: (..., n). Returns R (..., n, 3, 3) and p (..., n, 3); joint k's axis in the base
        frame is ``R[..., k, :, :] @ axis_k`` and its origin ``p[..., k, :]``.
        """
        q = np.asarray(q, dtype=np.float64)
        batch = q.shape[:-1]
        rs = np.empty((*batch, self.n, 3, 3))
        ps = np.empty((*batch, self.n, 3))
        sin, cos = np.sin(q), np.cos(q)
        r, p = _EYE3, np.zeros(3)
        for k in range(self.n):
            p = p + r @ self._origin_p[k]
            if self._prismatic[k]:
                r = r @ self._origin_r[k]
                p = p + (r @ self._axis[k]) * q[..., k, None]
            else:
                s, c = sin[..., k, None, None], cos[..., k, None, None]
                r = r @ (self._origin_r[k] + s * self._ok[k] + (1.0 - c) * self._ok2[k])
            rs[..., k, :, :] = r
            ps[..., k, :] = p
        return rs, ps

    def _link_points(self, rs: np.ndarray, ps: np.ndarray) -> np.ndarray:
        # a link before the first moving joint sits at its fixed offset in the base frame
        k = np.maximum(self._link_step, 0)
        moved = ps[..., k, :] + (rs[..., k, :, :] @ self._link_p[:, :, None])[..., 0]
        return np.where((self._link_step >= 0)[:, None], moved, self._link_p)

    def points(self, q: np.ndarray) -> np.ndarray:
        """Origins of ``links`` in the base frame: (..., len(links), 3) for q (..., n)."""
        return self._link_points(*self.frames(q))

    def point_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Origins of ``links`` (..., L, 3) and their Jacobians d point / d q (..., L, 3, n)."""
        rs, ps = self.frames(q)
        x = self._link_points(rs, ps)
        z = (rs @ self._axis[:, :, None])[..., 0]  # (..., n, 3) joint axes in the base frame
        d = x[..., :, None, :] - ps[..., None, :, :]  # (..., L, n, 3) joint origin -> point
        zb = np.broadcast_to(z[..., None, :, :], d.shape)
        cols = np.stack(  # z x d, written out (np.cross costs more than the rest on 3-vectors)
            (
                zb[..., 1] * d[..., 2] - zb[..., 2] * d[..., 1],
                zb[..., 2] * d[..., 0] - zb[..., 0] * d[..., 2],
                zb[..., 0] * d[..., 1] - zb[..., 1] * d[..., 0],
            ),
            axis=-2,
        )  # (..., L, 3, n)
        if self._prismatic.any():
            cols = np.where(self._prismatic, np.swapaxes(zb, -1, -2), cols)
        return x, cols * self._mask


@dataclass(frozen=True)
class _JointRecord:
    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray | None
    axis: np.ndarray | None
    lower: float | None
    upper: float | None
    mimic: object


def _records(urdf) -> tuple[dict[str, _JointRecord], set[str]]:
    """Joints by child link, and the link names, of a ``retarget_robot.urdf.UrdfModel`` or a
    ``yourdfpy.URDF``."""
    if hasattr(urdf, "parent_joint"):  # UrdfModel: plain records, limits already read
        recs = {
            j.child: _JointRecord(
                j.name, j.type, j.parent, j.child, j.origin, j.axis, j.lower_rad, j.upper_rad, j.mimic
            )
            for j in urdf.joints.values()
        }
        return recs, set(urdf.links)
    robot = urdf.robot  # yourdfpy
    recs = {}
    for j in robot.joints:
        lim = j.limit
        lower = None if lim is None or lim.lower is None else float(lim.lower)
        upper = None if lim is None or lim.upper is None else float(lim.upper)
        recs[j.child] = _JointRecord(
            j.name, j.type, j.parent, j.child, j.origin, j.axis, lower, upper, j.mimic
        )
    return recs, {link.name for link in robot.links}


def path_joints(urdf, base: str, tip: str) -> list[_JointRecord]:
    """The joints on the path from link ``base`` down to link ``tip`` (base first).

    ``urdf``: a ``retarget_robot.urdf.UrdfModel`` or a ``yourdfpy.URDF``."""
    by_child, links = _records(urdf)
    for name in (base, tip):
        if name not in links:
            raise InputError(f"URDF link {name!r} does not exist (links: {sorted(links)})")
    out = []
    link = tip
    while link != base:
        j = by_child.get(link)
        if j is None:
            raise InputError(f"URDF link {tip!r} is not below link {base!r}")
        out.append(j)
        link = j.parent
    return out[::-1]
