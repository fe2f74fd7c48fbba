"""Self-collision guard: a capsule model of the robot's links, checked every control tick (NumPy).

Links. The description has no link geometry of its own; its joints' sources fix the kinematic
chain (the same facts the browser viewer draws, ``driver.sinks.viewer_scene.robot_links``):

- ``torso`` (fixed): a vertical spine capsule from the pelvis to the neck base and a horizontal
  chest capsule below the shoulders;
- ``head`` (when the robot has neck joints, ``rotation: [Neck, Head]``): a neck capsule and a head
  capsule turning about the neck base in the source's Euler order;
- per arm with ``direction`` joints: ``{l,r}_upper_arm``, ``{l,r}_forearm`` and ``{l,r}_hand``,
  with the axes of ``retarget_robot.retarget.arm_rotation``
  (``R_upper = Rx(-pitch) Rz(roll) Ry(yaw)``, forearm ``R_upper Rx(-elbow)``; the right arm is the
  mirror image) and the hand turned by the wrist's ``rotation`` joints (axes as the viewer's).

Frame: origin at the neck base (the top of the torso), x = the robot's left, y = up, z = forward
(the SMPL-X axes). Shoulders at (+-shoulder_half, -SHOULDER_BELOW_NECK_M, 0) as in the viewer.
Each joint's angle is the command mapped back to its source angle,
``(command - offset_rad) / (sign * scale)``. Sizes default to the SMPL-X rest skeleton's
(segment lengths) with radii in proportion; the YAML ``collision:`` section overrides them.

Pairs: every pair of links that are not parent and child (torso-head, torso-upper arm,
upper arm-forearm and forearm-hand are joined, so not checked), minus the description's
``ignore`` pairs.

With a URDF (``UrdfCollisionModel``, chosen by ``CollisionModel.from_robot`` when the
description names one) the capsules come from the URDF's ``<collision>`` shapes instead, in the
URDF's root frame and through its kinematics (the command is the URDF joint angle):

- sphere: a capsule of zero length;
- cylinder (along its z): the capsule of its radius whose caps reach its end faces;
- box: capsules along its longest side, of radius half its thinnest side, side by side across
  the middle side (at most that radius apart), caps reaching the end faces: the box with its
  long edges rounded off;
- mesh: not loaded, not checked (``robot check`` lists the links that have capsules).

Pairs: every two links with capsules, except a link and its nearest ancestor with capsules
(joined through links without collision shapes, as a shoulder's pitch/roll/yaw links are),
links rigidly joined (no moving joint between them), and the ``ignore`` pairs (URDF link
names). The YAML ``collision:`` section takes only ``enabled``, ``margin_m`` and ``ignore``
then: the sizes are the URDF's.

Guard (``CollisionGuard.apply``), after the safety filter's step from (q, v) to (q1, v1):
a candidate command is *clear* when every checked pair is at least ``margin_m`` apart at the
candidate and along its stopping path (the positions reached braking every joint by its
acceleration limit from the candidate's velocity: where it would come to rest if braked from
the next tick on). The filter's command is kept when clear. Otherwise the guard commands the
largest fraction s of the step from the braking command qb (braking every joint from v by its
acceleration limit) toward q1 that is clear (s in {7/8, ..., 1/8, 0}); s = 0 is braking, which
stays clear whenever the last command was (its stopping path is the rest of the last one's).
Position, velocity and acceleration limits: q_s = qb + s (q1 - qb) lies between two commands
that obey every per-joint box limit of the filter (inside [min, max], |v| <= v_max,
|v - v_prev| <= a dt), so it obeys them too; the filter continues from (q_s, (q_s - q) / dt)
on the next tick. A command is never made to jump: the guard only picks a point between
braking and the filter's step. Pairs that are already within the margin at the
last command (the servos started, or were resynced, in such a pose: the robot is physically
there) are excused until they clear it, so the robot can move out; the other pairs are guarded
as usual, and from the first command that keeps every pair clear the margin holds throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from speechact.errors import InputError

SHOULDER_BELOW_NECK_M = 0.04  # the viewer's shoulder height below the neck base
DEFAULT_MARGIN_M = 0.02
FRACTIONS = np.array([7 / 8, 3 / 4, 5 / 8, 1 / 2, 3 / 8, 1 / 4, 1 / 8, 0.0])
ARM_QUANTITIES = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow")
SIDES = {"left": "l", "right": "r"}
MIRROR = np.array([-1.0, 1.0, 1.0])
_EY, _EZ = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])

# The YAML section: section key -> allowed keys (all lengths in metres).
LINK_KEYS = {
    "torso": ("width_m", "depth_m", "height_m"),
    "head": ("radius_m", "neck_m", "neck_radius_m", "forward_m"),
    "upper_arm": ("length_m", "radius_m"),
    "forearm": ("length_m", "radius_m"),
    "hand": ("length_m", "radius_m"),
}
TOP_KEYS = ("enabled", "margin_m", "shoulder_width_m", "ignore", *LINK_KEYS)


@lru_cache(maxsize=1)
def rest_dimensions() -> dict[str, float]:
    """Default sizes (m) from the bundled body's rest skeleton (the viewer's lengths)."""
    from speechact.model.body import layout
    from speechact.model.body.skeleton import default_skeleton

    r = default_skeleton().rest_joints_m
    j = layout.JOINT_INDEX

    def d(a, b):
        return float(np.linalg.norm(r[j[a]] - r[j[b]]))

    half = abs(float(r[j["L_Shoulder"], 0] - r[j["R_Shoulder"], 0])) / 2
    return {
        "shoulder_width_m": 2 * half,
        "torso.width_m": 1.6 * half,  # the chest, between the shoulder joints
        "torso.depth_m": 1.1 * half,  # the spine capsule's diameter
        "torso.height_m": float(r[j["Neck"], 1] - r[j["Pelvis"], 1]),
        "head.radius_m": 0.5 * d("Neck", "Head"),
        "head.neck_m": d("Neck", "Head"),  # neck base to the head's centre
        "head.neck_radius_m": 0.03,
        "head.forward_m": 0.01,
        "upper_arm.length_m": d("L_Shoulder", "L_Elbow"),
        "upper_arm.radius_m": 0.035,
        "forearm.length_m": d("L_Elbow", "L_Wrist"),
        "forearm.radius_m": 0.035,
        "hand.length_m": d("L_Wrist", "L_Middle1") * 1.6,
        "hand.radius_m": 0.035,
    }


def _num(where: str, key: str, value, *, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{where}: key {key!r} must be a number (metres), got {value!r}")
    v = float(value)
    if not math.isfinite(v) or (v < 0 if nonneg else v <= 0):
        raise InputError(
            f"{where}: key {key!r} must be {'>= 0' if nonneg else '> 0'} and finite, got {value!r}"
        )
    return v


def _rotate_vec(chain, src: np.ndarray, v: np.ndarray, *, mirror: bool = False) -> np.ndarray:
    """(K, 3): R_1 R_2 ... R_m v for the chain's revolute joints [(joint index, axis 0/1/2)]
    at angles src[:, index]. mirror: conjugated by M = diag(-1, 1, 1) (M R M v)."""
    k = src.shape[0]
    out = np.empty((k, 3))
    out[:] = v
    for i, axis in reversed(chain):
        a = src[:, i]
        c, s = np.cos(a), np.sin(a)
        j, l = [(1, 2), (2, 0), (0, 1)][axis]
        x, y = out[:, j].copy(), out[:, l].copy()
        if mirror and axis != 0:  # M R_axis(a) M = R_axis(-a) for the y and z axes
            s = -s
        out[:, j] = c * x - s * y
        out[:, l] = s * x + c * y
    return out


def segment_distances(p1, q1, p2, q2) -> np.ndarray:
    """Closest distances between segments p1-q1 and p2-q2 (arrays (..., 3) -> (...))."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.maximum((d1 * d1).sum(-1), 1e-12)
    e = np.maximum((d2 * d2).sum(-1), 1e-12)
    b = (d1 * d2).sum(-1)
    c = (d1 * r).sum(-1)
    f = (d2 * r).sum(-1)
    denom = a * e - b * b
    lo, hi = 0.0, 1.0
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(denom > 1e-12 * a * e, np.minimum(np.maximum((b * f - c * e) / denom, lo), hi), 0.0)
    t = (b * s + f) / e
    s = np.where(
        t < 0.0,
        np.minimum(np.maximum(-c / a, lo), hi),
        np.where(t > 1.0, np.minimum(np.maximum((b - c) / a, lo), hi), s),
    )
    t = np.minimum(np.maximum(t, lo), hi)
    gap = (p1 + d1 * s[..., None]) - (p2 + d2 * t[..., None])
    return np.sqrt((gap * gap).sum(-1))


def _ignored_pairs(where: str, raw: dict, links, parent_of, missing: str) -> set[frozenset]:
    """The ``collision: ignore: [[link, link], ...]`` pairs as frozensets, checked: each entry two
    of ``links`` (else ``InputError`` ending in ``missing``), not the same or joined links
    (``parent_of(link)``: the link each one is joined to)."""
    ignore = raw.get("ignore", [])
    if not isinstance(ignore, list):
        raise InputError(f"{where}: key 'ignore' must be a list of [link, link] pairs, got {ignore!r}")
    ignored: set[frozenset] = set()
    for pair in ignore:
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(x, str) for x in pair)):
            raise InputError(f"{where}: key 'ignore': each entry must be [link, link], got {pair!r}")
        for x in pair:
            if x not in links:
                raise InputError(f"{where}: key 'ignore': link {x!r} {missing}")
        if pair[0] == pair[1] or parent_of(pair[0]) == pair[1] or parent_of(pair[1]) == pair[0]:
            raise InputError(f"{where}: key 'ignore': {pair} are joined links (never checked)")
        ignored.add(frozenset(pair))
    return ignored


class _Clearance:
    """``clearance`` and ``clearance_detail`` from a model's ``pair_distances`` (shared by the
    YAML and the URDF capsule models: ``_pi`` the checked pairs, ``pair_links`` their links)."""

    def clearance(self, q: np.ndarray) -> np.ndarray:
        """(K,) the smallest surface distance over the checked pairs (inf when none)."""
        q = np.atleast_2d(q)
        if not len(self._pi):
            return np.full(q.shape[0], np.inf)
        return self.pair_distances(q).min(axis=1)

    def clearance_detail(self, q: np.ndarray) -> tuple[np.ndarray, tuple[str, str]]:
        """(clearance (K,), the closest pair of the first configuration)."""
        d = self.pair_distances(np.atleast_2d(q))
        return d.min(axis=1), self.pair_links[int(np.argmin(d[0]))]


@dataclass(frozen=True)
class Capsule:
    """One collision capsule: the segment ``a``-``b`` (m, in ``frame``) swept by a sphere of ``radius``
    (m), belonging to robot link ``link``."""

    link: str
    frame: str  # torso, head, {l,r}_upper_arm, {l,r}_forearm, {l,r}_hand
    a: tuple[float, float, float]  # end points in the frame (m)
    b: tuple[float, float, float]
    radius: float


PARENT = {"head": "torso", "l_upper_arm": "torso", "r_upper_arm": "torso"}
for _s in ("l", "r"):
    PARENT[f"{_s}_forearm"] = f"{_s}_upper_arm"
    PARENT[f"{_s}_hand"] = f"{_s}_forearm"


class CollisionModel(_Clearance):
    """The capsules of one robot and its forward kinematics (see the module docstring).

    Built by ``from_robot(robot, raw)`` (``raw``: the YAML ``collision:`` mapping or None).
    ``clearance(q)`` gives, per configuration (rows of q, servo rad in the robot's joint order),
    the smallest surface distance over the checked pairs (negative: overlapping).
    """

    def __init__(self, robot, raw: dict | None = None) -> None:
        from speechact.retarget_robot.description import DirectionSource, RotationSource

        w = "collision"
        raw = {} if raw is None else raw
        if not isinstance(raw, dict):
            raise InputError(f"{w}: expected a mapping, got {raw!r}")
        for k in raw:
            if k not in TOP_KEYS:
                raise InputError(f"{w}: unknown key {k!r}; allowed: {sorted(TOP_KEYS)}")
        enabled = raw.get("enabled", True)
        if not isinstance(enabled, bool):
            raise InputError(f"{w}: key 'enabled' must be true or false, got {enabled!r}")
        self.enabled = enabled
        self.margin_m = _num(w, "margin_m", raw.get("margin_m", DEFAULT_MARGIN_M), nonneg=True)
        dims = dict(rest_dimensions())
        if "shoulder_width_m" in raw:
            dims["shoulder_width_m"] = _num(w, "shoulder_width_m", raw["shoulder_width_m"])
        for link, keys in LINK_KEYS.items():
            sub = raw.get(link)
            if sub is None:
                continue
            if not isinstance(sub, dict):
                raise InputError(f"{w}: key {link!r} must be a mapping of {list(keys)}, got {sub!r}")
            for k, v in sub.items():
                if k not in keys:
                    raise InputError(f"{w}: {link}: unknown key {k!r}; allowed: {sorted(keys)}")
                dims[f"{link}.{k}"] = _num(f"{w}: {link}", k, v, nonneg=k == "forward_m")
        self.dims = dims
        self.joint_names = robot.joint_names
        self.neutral_rad = np.array([j.neutral_rad for j in robot.joints])
        n = len(robot.joints)
        self._gain = np.array([1.0 / (j.sign * j.scale) for j in robot.joints])
        self._offset = np.array([j.offset_rad for j in robot.joints])

        # The chain, as the viewer builds it.
        arms: dict[str, dict[str, int]] = {}
        groups: dict[tuple[str, ...], list[tuple[int, object]]] = {}
        for i, j in enumerate(robot.joints):
            if isinstance(j.source, DirectionSource):
                arms.setdefault(j.source.arm, {})[j.source.quantity] = i
            elif isinstance(j.source, RotationSource):
                groups.setdefault(j.source.joints, []).append((i, j.source))

        def ordered(items):  # revolute joints in the source's Euler order (stable in YAML order)
            return [(i, "XYZ".index(src.axis)) for i, src in sorted(items, key=lambda t: t[1].component)]

        self._head = None
        self._arms: dict[str, dict] = {}
        used: set[int] = set()
        for chain, items in groups.items():
            if chain[0] in ("Neck", "Head"):
                self._head = ordered(items)
                used.update(i for i, _ in items)
        for arm, q in arms.items():
            s = SIDES[arm]
            wrist = ordered(groups.get(("L_Wrist",) if arm == "left" else ("R_Wrist",), []))
            self._arms[s] = {
                "idx": [q.get(k, -1) for k in ARM_QUANTITIES],
                "wrist": wrist,
            }
            used.update(q.values())
            used.update(i for i, _ in wrist)
        self.moving_joints = tuple(sorted(used))
        self.n = n

        half = dims["shoulder_width_m"] / 2
        self._shoulder = np.array([half, -SHOULDER_BELOW_NECK_M, 0.0])
        caps: list[Capsule] = []
        tw, td, th = dims["torso.width_m"], dims["torso.depth_m"], dims["torso.height_m"]
        rs = td / 2
        caps.append(Capsule("torso", "torso", (0.0, -th + rs, 0.0), (0.0, -rs, 0.0), rs))
        rc = 0.6 * rs  # the chest: as wide as the shoulders allow, thinner than the spine
        chest_y = -SHOULDER_BELOW_NECK_M - rc
        caps.append(
            Capsule("torso", "torso", (-(tw / 2 - rc), chest_y, 0.0), (tw / 2 - rc, chest_y, 0.0), rc)
        )
        if self._head is not None:
            hr, hn, nr, fw = (dims[f"head.{k}"] for k in ("radius_m", "neck_m", "neck_radius_m", "forward_m"))
            caps.append(Capsule("head", "head", (0.0, 0.0, 0.0), (0.0, max(hn - hr, 1e-3), 0.0), nr))
            caps.append(Capsule("head", "head", (0.0, hn - 0.25 * hr, fw), (0.0, hn + 0.25 * hr, fw), hr))
        for s in self._arms:
            lu, lf, lh = dims["upper_arm.length_m"], dims["forearm.length_m"], dims["hand.length_m"]
            ru, rf, rh = dims["upper_arm.radius_m"], dims["forearm.radius_m"], dims["hand.radius_m"]
            caps.append(Capsule(f"{s}_upper_arm", f"{s}_upper_arm", (0, 0, 0), (0, -lu, 0), ru))
            caps.append(Capsule(f"{s}_forearm", f"{s}_forearm", (0, 0, 0), (0, -lf, 0), rf))
            caps.append(Capsule(f"{s}_hand", f"{s}_hand", (0, 0, 0), (0, -max(lh - rh, 1e-3), 0), rh))
        self.capsules = tuple(caps)
        self.links = tuple(dict.fromkeys(c.link for c in caps))

        ignored = _ignored_pairs(
            w, raw, self.links, PARENT.get, f"is not in this robot; links: {list(self.links)}"
        )
        pi, pj, names = [], [], []
        for a in range(len(caps)):
            for b in range(a + 1, len(caps)):
                la, lb = caps[a].link, caps[b].link
                if la == lb or PARENT.get(la) == lb or PARENT.get(lb) == la or frozenset((la, lb)) in ignored:
                    continue
                pi.append(a)
                pj.append(b)
                names.append((la, lb))
        self._pi, self._pj = np.array(pi, dtype=int), np.array(pj, dtype=int)
        self.pair_links = tuple(names)
        self.link_pairs = tuple(dict.fromkeys(names))
        self._radii = np.array([c.radius for c in caps])
        self._rsum = self._radii[self._pi] + self._radii[self._pj]
        self._frames = [c.frame for c in caps]
        self._local = np.array([[c.a, c.b] for c in caps], dtype=np.float64)  # (C, 2, 3)
        self._frame_caps: dict[str, np.ndarray] = {}
        for k, f in enumerate(self._frames):
            self._frame_caps.setdefault(f, []).append(k)
        self._frame_caps = {f: np.array(v) for f, v in self._frame_caps.items()}
        self._fixed_pts = np.zeros((len(caps), 2, 3))
        for c in self._frame_caps["torso"]:
            self._fixed_pts[c] = self._local[c]
        self._head_caps = list(self._frame_caps.get("head", []))
        self._arm_sides = tuple(self._arms)
        self._arm_idx = np.array(
            [[i if i >= 0 else n for i in self._arms[s]["idx"]] for s in self._arm_sides], dtype=int
        ).reshape(-1, 4)
        self._arm_caps = [
            tuple(int(self._frame_caps[f"{s}_{x}"][0]) for x in ("upper_arm", "forearm", "hand"))
            for s in self._arm_sides
        ]
        self._arm_cap_flat = np.array([c for caps_ in self._arm_caps for c in caps_], dtype=int)
        self._arm_mirror = np.array([MIRROR if s_ == "r" else np.ones(3) for s_ in self._arm_sides]).reshape(
            1, -1, 1, 1, 3
        )
        self._lu, self._lf = dims["upper_arm.length_m"], dims["forearm.length_m"]
        self._lh = max(dims["hand.length_m"] - dims["hand.radius_m"], 1e-3)
        # Per joint, how far (m) a capsule end point moves at most per radian of the command:
        # its distance from the joint's pivot times |d source / d command|.
        lever = np.zeros(n)
        if self._head is not None:
            reach = max(float(np.linalg.norm(self._local[c], axis=1).max()) for c in self._head_caps)
            for i, _ in self._head:
                lever[i] = reach
        for s_ in self._arm_sides:
            idx = self._arms[s_]["idx"]
            for i in idx[:3]:
                if i >= 0:
                    lever[i] = self._lu + self._lf + self._lh
            if idx[3] >= 0:
                lever[idx[3]] = self._lf + self._lh
            for i, _ in self._arms[s_]["wrist"]:
                lever[i] = self._lh
        self.lever_m = lever * np.abs(self._gain)

    @classmethod
    def from_robot(cls, robot, raw: dict | None = None) -> CollisionModel | UrdfCollisionModel:
        """The robot's model (a ``UrdfCollisionModel`` when it has a URDF); its neutral pose must
        keep every checked pair ``margin_m`` apart."""
        model = (
            UrdfCollisionModel(robot, raw) if getattr(robot, "urdf", None) is not None else cls(robot, raw)
        )
        if model.enabled and len(model.link_pairs):
            c, pair = model.clearance_detail(np.array([[j.neutral_rad for j in robot.joints]]))
            if c[0] < model.margin_m:
                raise InputError(
                    f"collision: the neutral pose brings {pair[0]} and {pair[1]} within {c[0]:.3f} m "
                    f"(margin_m {model.margin_m}): shrink their radii, change neutral_rad or ignore the pair"
                )
        return model

    # ----------------------------------------------------------------- kinematics
    def capsule_points(self, q: np.ndarray) -> np.ndarray:
        """(K, C, 2, 3) capsule end points (m, the torso frame) for configurations q (K, n).

        Closed-form columns of the rotations (a few dozen array operations for every link of
        every configuration at once: this runs several times a control tick)."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        k = q.shape[0]
        src = np.zeros((k, self.n + 1))  # the last column: 0 for a missing arm joint
        src[:, : self.n] = (q - self._offset) * self._gain
        pts = np.empty((k, len(self.capsules), 2, 3))
        pts[:] = self._fixed_pts  # fixed capsules (the torso); the others are overwritten
        if self._head is not None:
            ey = _rotate_vec(self._head, src, _EY)
            ez = _rotate_vec(self._head, src, _EZ)
            for c in self._head_caps:
                loc = self._local[c]  # (2, 3): points (0, y, z)
                pts[:, c] = loc[None, :, 1, None] * ey[:, None, :] + loc[None, :, 2, None] * ez[:, None, :]
        if self._arm_sides:
            ang = src[:, self._arm_idx]  # (K, A, 4): pitch, roll, yaw, elbow
            cs, sn = np.cos(ang), np.sin(ang)
            cp, cr, cy, ce = (cs[..., i] for i in range(4))
            sp, sr, sy, se = (sn[..., i] for i in range(4))
            ex = np.stack([cr * cy, cp * sr * cy - sp * sy, -sp * sr * cy - cp * sy], axis=-1)
            eyu = np.stack([-sr, cp * cr, -sp * cr], axis=-1)
            ezu = np.stack([cr * sy, cp * sr * sy + sp * cy, -sp * sr * sy + cp * cy], axis=-1)
            ce, se = ce[..., None], se[..., None]
            eyf = ce * eyu - se * ezu
            ezf = se * eyu + ce * ezu
            elbow = self._shoulder - self._lu * eyu  # (K, A, 3), the left arm's frame
            wrist = elbow - self._lf * eyf
            hand = eyf.copy()
            for a, s in enumerate(self._arm_sides):
                wr = self._arms[s]["wrist"]
                if wr:
                    w = _rotate_vec(wr, src, _EY, mirror=s == "r")
                    hand[:, a] = w[:, 0:1] * ex[:, a] + w[:, 1:2] * eyf[:, a] + w[:, 2:3] * ezf[:, a]
            tip = wrist - self._lh * hand
            shoulder = np.broadcast_to(self._shoulder, elbow.shape)
            # (K, A, 3 capsules, 2 ends, 3), mirrored (x -> -x) for the right arm
            arm = np.stack(
                [np.stack([shoulder, elbow], 2), np.stack([elbow, wrist], 2), np.stack([wrist, tip], 2)], 2
            )
            pts[:, self._arm_cap_flat] = (arm * self._arm_mirror).reshape(k, -1, 2, 3)
        return pts

    def pair_distances(self, q: np.ndarray) -> np.ndarray:
        """(K, P) surface distances of the checked capsule pairs (negative: overlapping)."""
        pts = self.capsule_points(q)
        a, b = pts[:, self._pi], pts[:, self._pj]
        return segment_distances(a[..., 0, :], a[..., 1, :], b[..., 0, :], b[..., 1, :]) - self._rsum


class CollisionGuard:
    """The guard of one bus: its joints (``names``, a subset of the robot's) in its order.

    Joints of the robot that are not on this bus are held at their neutral angle in the model,
    and pairs of links moved by such joints are not checked (one bus cannot see another bus's
    commands): ``skipped_pairs`` names them.
    """

    def __init__(self, model: CollisionModel, names: tuple[str, ...]) -> None:
        self.model = model
        self.margin = model.margin_m
        pos = {n: i for i, n in enumerate(model.joint_names)}
        self._map = np.array([pos[n] for n in names], dtype=int)
        self._full = model.neutral_rad.copy()
        mine = set(self._map.tolist())
        foreign = [i for i in model.moving_joints if i not in mine]
        self.skipped_pairs: tuple[tuple[str, str], ...] = ()
        self._keep = np.ones(len(model._pi), dtype=bool)
        if foreign:
            moved = _links_moved_by(model, set(foreign))
            keep = [not (la in moved or lb in moved) for la, lb in model.pair_links]
            self._keep = np.array(keep, dtype=bool)
            self.skipped_pairs = tuple(dict.fromkeys(p for p, k in zip(model.pair_links, keep) if not k))
        self.active = bool(self._keep.any())
        # per checked pair and bus joint: how far (m per rad) the joint can move either link
        lever = model.lever_m[self._map]
        kept = [p for p, k in zip(model.pair_links, self._keep) if k]
        moved = [_links_moved_by(model, {int(i)}) for i in self._map]
        self._pair_lever = np.array(
            [
                [lever[j] if (la in moved[j] or lb in moved[j]) else 0.0 for j in range(len(names))]
                for la, lb in kept
            ]
        ).reshape(len(kept), len(names))
        self._ref_q = np.zeros(len(names))  # the last pose checked and its pair distances
        self._ref_d = np.full(len(kept), -math.inf)
        self.skipped = 0  # ticks accepted by the distance bound alone (no kinematics)
        self.excused_pairs = 0  # at the last check: pairs within the margin at the last command
        self.checked = 0  # ticks that ran the kinematics

    def pair_distances(self, q_bus: np.ndarray) -> np.ndarray:
        """(K, P) distances of the pairs this bus checks, for bus configurations (K, n_bus)."""
        q_bus = np.atleast_2d(q_bus)
        full = np.repeat(self._full[None], q_bus.shape[0], axis=0)
        full[:, self._map] = q_bus
        return self.model.pair_distances(full)[:, self._keep]

    def clearance(self, q_bus: np.ndarray) -> np.ndarray:
        """(K,) clearance of bus configurations (K, n_bus)."""
        return self.pair_distances(q_bus).min(axis=1)

    def _paths(self, q: np.ndarray, v: np.ndarray, a: np.ndarray, dt: float, lo, hi) -> np.ndarray:
        """(B, 1 + m, n): each candidate (B, n) and every point of its stopping path (braking
        each joint by a * dt per tick until it stands: m ticks). Every point, so that braking from
        a clear command gives a command whose own path is the rest of that one (still clear)."""
        steps = np.abs(v) / (a * dt)  # (B, n)
        m = int(np.ceil(np.max(steps) - 1e-9)) if steps.size else 0
        if m <= 0:
            return q[:, None, :]
        k = np.arange(1, m + 1)
        speed = np.maximum(np.abs(v)[:, None, :] - k[None, :, None] * (a * dt), 0.0)  # (B, m, n)
        path = q[:, None, :] + np.sign(v)[:, None, :] * np.cumsum(speed, axis=1) * dt
        path = np.minimum(np.maximum(path, lo), hi)
        return np.concatenate([q[:, None, :], path], axis=1)

    def apply(self, q0, v0, q1, a_max, dt, lo, hi) -> tuple[np.ndarray, bool]:
        """(command, acted): the filter's step q0 -> q1 (q0's velocity v0), kept or shortened.

        Far from every collision no kinematics run: from the last pose checked (pair distances
        d), no capsule end point of a pair's links at q1 or along its stopping path is more than
        ``sum(lever * (|q1 - q_ref| + v1^2 / (2 a)))`` (over the joints that move those links)
        from where it was, so d minus that bound >= margin for every pair is enough (``skipped``
        counts those ticks)."""
        if not self.active:
            return q1, False
        v1 = (q1 - q0) / dt
        travel = np.abs(q1 - self._ref_q) + v1 * v1 / (2.0 * a_max)
        if (self._ref_d - self._pair_lever @ travel).min() >= self.margin:
            self.skipped += 1
            return q1, False
        self.checked += 1
        p1 = self._paths(q1[None], v1[None], a_max, dt, lo, hi)[0]
        d = self.pair_distances(np.vstack([q0[None], p1]))
        d0, d_path = d[0], d[1:]
        # pairs already within the margin at the last command (the servos started, or were
        # resynced, there) are excused until they clear it: the others are guarded as usual
        check = d0 >= self.margin
        self.excused_pairs = int((~check).sum())
        c1 = float(d_path[:, check].min()) if check.any() else math.inf
        if c1 >= self.margin:
            self._set_ref(q1, d_path[0])
            return q1, False
        vb = np.sign(v0) * np.maximum(np.abs(v0) - a_max * dt, 0.0)
        qb = np.minimum(np.maximum(q0 + vb * dt, lo), hi)
        cands = qb[None] + FRACTIONS[:, None] * (q1 - qb)[None]  # (B, n)
        paths = self._paths(cands, (cands - q0) / dt, a_max, dt, lo, hi)  # (B, S, n)
        b, s, n = paths.shape
        d_all = self.pair_distances(paths.reshape(b * s, n)).reshape(b, s, -1)
        c = d_all[:, :, check].min(axis=(1, 2))
        ok = np.nonzero(c >= self.margin)[0]
        if len(ok):
            pick = int(ok[0])  # the largest fraction that is clear
        else:  # nothing is clear (rounding, or a pair just cleared): the most clearance
            pick = int(np.argmax(c))
            if c1 > c[pick]:
                self._set_ref(q1, d_path[0])
                return q1, False
        self._set_ref(cands[pick], d_all[pick, 0])
        return cands[pick], True

    def _set_ref(self, q: np.ndarray, d: np.ndarray) -> None:
        self._ref_q = q.copy()
        self._ref_d = d.copy()


def _links_moved_by(model, joints: set[int]) -> set[str]:
    if isinstance(model, UrdfCollisionModel):
        return model.links_moved_by(joints)
    moved: set[str] = set()
    if model._head is not None and any(i in joints for i, _ in model._head):
        moved.add("head")
    for s, arm in model._arms.items():
        idx = arm["idx"]
        chain = [("upper_arm", idx[:3]), ("forearm", idx[3:]), ("hand", [i for i, _ in arm["wrist"]])]
        hit = False
        for name, js in chain:
            hit = hit or any(i in joints for i in js)
            if hit:
                moved.add(f"{s}_{name}")
    return moved


URDF_TOP_KEYS = ("enabled", "margin_m", "ignore")
# Broad phase of the URDF model: a link pair whose bounding spheres are this much beyond the
# margin in every configuration asked about gets the spheres' distance (a lower bound) instead
# of its capsules' (a URDF box is several capsules: the exact pairs cost most of a check).
BROAD_PHASE_M = 0.05


def _shape_capsules(shape) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """(a, b, radius) capsules (link frame) of one URDF collision primitive (module docstring)."""
    o = np.asarray(shape.origin, dtype=np.float64)
    r_s, c = o[:3, :3], o[:3, 3]
    if shape.kind == "sphere":
        return [(c, c, float(shape.radius))]
    if shape.kind == "cylinder":
        half = max(float(shape.length) / 2 - float(shape.radius), 0.0)
        z = r_s[:, 2]
        return [(c - half * z, c + half * z, float(shape.radius))]
    if shape.kind == "box":
        h = np.asarray(shape.size, dtype=np.float64) / 2
        thin, mid, long_ = np.argsort(h)
        r = float(h[thin])
        if r <= 0:
            return []
        half = max(float(h[long_]) - r, 0.0)
        across = max(float(h[mid]) - r, 0.0)
        k = int(math.ceil(2 * across / r - 1e-9)) + 1 if across > 0 else 1
        out = []
        for t in np.linspace(-across, across, k):
            m = c + t * r_s[:, mid]
            out.append((m - half * r_s[:, long_], m + half * r_s[:, long_], r))
        return out
    return []  # mesh: not loaded


class UrdfCollisionModel(_Clearance):
    """Capsules from a URDF's collision shapes, posed by its kinematics (see the module docstring).

    Same interface as ``CollisionModel``: ``clearance(q)`` per configuration (rows of q, servo
    rad in the robot's joint order = the URDF joint angles), ``pair_distances``, ``capsules``,
    ``links``, ``link_pairs``, ``lever_m``, ``moving_joints``. Frame: the URDF's root link.
    """

    def __init__(self, robot, raw: dict | None = None) -> None:
        w = "collision"
        raw = {} if raw is None else raw
        if not isinstance(raw, dict):
            raise InputError(f"{w}: expected a mapping, got {raw!r}")
        for k in raw:
            if k not in URDF_TOP_KEYS:
                extra = (
                    f"; this robot's capsules come from its URDF's <collision> shapes ({robot.urdf.path})"
                    if k in TOP_KEYS
                    else ""
                )
                raise InputError(f"{w}: unknown key {k!r}{extra}; allowed: {sorted(URDF_TOP_KEYS)}")
        enabled = raw.get("enabled", True)
        if not isinstance(enabled, bool):
            raise InputError(f"{w}: key 'enabled' must be true or false, got {enabled!r}")
        self.enabled = enabled
        self.margin_m = _num(w, "margin_m", raw.get("margin_m", DEFAULT_MARGIN_M), nonneg=True)
        u = robot.urdf
        self.urdf = u
        self.joint_names = robot.joint_names
        self.neutral_rad = np.array([j.neutral_rad for j in robot.joints])
        self.n = n = len(robot.joints)
        col = {name: i for i, name in enumerate(robot.joint_names)}

        caps: list[Capsule] = []
        for link in u.links:
            for shape in u.collisions[link]:
                for a, b, r in _shape_capsules(shape):
                    caps.append(Capsule(link, link, tuple(map(float, a)), tuple(map(float, b)), r))
        self.capsules = tuple(caps)
        self.links = tuple(dict.fromkeys(c.link for c in caps))
        has = set(self.links)

        # The tree: per link, its parent joint; the joints that move each link.
        movers: dict[str, set[int]] = {u.root: set()}  # link -> robot joints that move it
        self._fk: list[tuple] = []  # (parent, child, origin or None, axis, q column or -1, mult, off, type)
        lead_of = {}
        for jn, uj in u.joints.items():
            lead, mult, off = (jn, 1.0, 0.0) if uj.mimic is None else uj.mimic
            qi = col.get(lead, -1)
            lead_of[jn] = qi
            moving = uj.type in ("revolute", "continuous", "prismatic") and qi >= 0
            movers[uj.child] = movers[uj.parent] | ({qi} if moving else set())
            x, y, z = uj.axis
            kk = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
            self._fk.append(
                (
                    u.link_index(uj.parent),
                    u.link_index(uj.child),
                    None if np.array_equal(uj.origin, np.eye(4)) else uj.origin,
                    uj.axis if uj.type == "prismatic" else (kk, kk @ kk),  # cross-product matrix, square
                    qi if moving else -1,
                    mult,
                    off,
                    uj.type,
                )
            )
        self._movers = movers

        def geo_parent(link: str) -> str | None:
            while link in u.parent_joint:
                link = u.parent_joint[link].parent
                if link in has:
                    return link
            return None

        gp = {link: geo_parent(link) for link in self.links}
        ignored = _ignored_pairs(
            w,
            raw,
            self.links,
            gp.get,
            f"has no collision shapes in the URDF; links with capsules: {list(self.links)}",
        )
        pi, pj, names = [], [], []
        for a in range(len(caps)):
            for b in range(a + 1, len(caps)):
                la, lb = caps[a].link, caps[b].link
                if la == lb or gp[la] == lb or gp[lb] == la or frozenset((la, lb)) in ignored:
                    continue
                if movers[la] == movers[lb]:  # rigidly joined: their distance never changes
                    continue
                pi.append(a)
                pj.append(b)
                names.append((la, lb))
        self._pi, self._pj = np.array(pi, dtype=int), np.array(pj, dtype=int)
        self.pair_links = tuple(names)
        self.link_pairs = tuple(dict.fromkeys(names))
        self._radii = np.array([c.radius for c in caps])
        self._rsum = self._radii[self._pi] + self._radii[self._pj]
        self._cap_link = np.array([u.link_index(c.link) for c in caps], dtype=int)
        # bounding spheres per capsule link (link frame) and, per capsule pair, its link pair
        lk = {link: k for k, link in enumerate(self.links)}
        centre, radius = np.zeros((len(self.links), 3)), np.zeros(len(self.links))
        for link, k in lk.items():
            mine = [c for c in caps if c.link == link]
            ends = np.array([p for c in mine for p in (c.a, c.b)])
            centre[k] = (ends.min(0) + ends.max(0)) / 2
            radius[k] = max(
                max(np.linalg.norm(np.subtract(c.a, centre[k])), np.linalg.norm(np.subtract(c.b, centre[k])))
                + c.radius
                for c in mine
            )
        self._sphere_link = np.array([u.link_index(link) for link in self.links], dtype=int)
        self._sphere_centre = np.concatenate([centre, np.ones((len(centre), 1))], axis=1)  # (Lc, 4)
        self._sphere_radius = radius
        lp_index = {p: i for i, p in enumerate(self.link_pairs)}
        self._lp = np.array([[lk[a], lk[b]] for a, b in self.link_pairs], dtype=int).reshape(-1, 2)
        self._pair_lp = np.array([lp_index[p] for p in names], dtype=int)
        ends = np.array([[c.a, c.b] for c in caps], dtype=np.float64).reshape(-1, 2, 3)
        self._local = np.concatenate([ends, np.ones((len(caps), 2, 1))], axis=2)  # (C, 2, 4)
        self.moving_joints = tuple(sorted({i for link in self.links for i in movers[link]}))

        # lever: per joint, an upper bound (m per rad) on how far any capsule end point of the
        # links it moves can be from its axis, whatever the other joints: the sum of the joint
        # offsets down the tree to that link plus the end point's distance from its link origin
        reach_to: dict[str, float] = {}
        lever = np.zeros(n)
        for jn, uj in u.joints.items():
            qi = lead_of[jn]
            if qi < 0 or uj.type not in ("revolute", "continuous", "prismatic"):
                continue
            gain = abs(uj.mimic[1]) if uj.mimic is not None else 1.0
            reach_to.clear()
            reach_to[uj.child] = 0.0
            best = 0.0
            stack = [uj.child]
            while stack:
                link = stack.pop()
                for cj in u.joints.values():
                    if cj.parent == link:
                        reach_to[cj.child] = reach_to[link] + float(np.linalg.norm(cj.origin[:3, 3]))
                        stack.append(cj.child)
                for cap in caps:
                    if cap.link == link:
                        far = max(float(np.linalg.norm(cap.a)), float(np.linalg.norm(cap.b)))
                        best = max(best, reach_to[link] + far)
            lever[qi] += gain * (1.0 if uj.type == "prismatic" else best)
        self.lever_m = lever

    @classmethod
    def from_robot(cls, robot, raw: dict | None = None):
        """Same as ``CollisionModel.from_robot`` (which picks this class when the robot has a URDF and
        checks the neutral pose's clearance)."""
        return CollisionModel.from_robot(robot, raw)

    def links_moved_by(self, joints: set[int]) -> set[str]:
        """The capsule links that any of the robot joints (indices) ``joints`` move."""
        return {link for link in self.links if self._movers[link] & joints}

    def link_poses(self, q: np.ndarray) -> np.ndarray:
        """(K, L, 4, 4) URDF link poses (root frame) for configurations q (K, n)."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        k = q.shape[0]
        t = np.empty((k, len(self.urdf.links), 4, 4))
        t[:, 0] = np.eye(4)
        for parent, child, origin, axis, qi, mult, off, kind in self._fk:
            base = t[:, parent] if origin is None else t[:, parent] @ origin
            if qi < 0:
                t[:, child] = base
                continue
            v = mult * q[:, qi] + off
            if kind == "prismatic":
                t[:, child] = base
                t[:, child, :3, 3] += (base[:, :3, :3] @ axis) * v[:, None]
                continue
            # rotation about the child frame's origin: B R = B + sin v (B K) + (1 - cos v) (B K^2)
            kk, kk2 = axis
            b = base[:, :3, :3]
            sv, cv = np.sin(v)[:, None, None], (1.0 - np.cos(v))[:, None, None]
            t[:, child, :3, :3] = b + sv * (b @ kk) + cv * (b @ kk2)
            t[:, child, :3, 3] = base[:, :3, 3]
            t[:, child, 3] = (0.0, 0.0, 0.0, 1.0)
        return t

    def capsule_points(self, q: np.ndarray, poses: np.ndarray | None = None) -> np.ndarray:
        """(K, C, 2, 3) capsule end points (m, the URDF's root frame) for configurations q (K, n)."""
        t = (self.link_poses(q) if poses is None else poses)[:, self._cap_link]  # (K, C, 4, 4)
        return np.einsum("kcij,cej->kcei", t[:, :, :3, :], self._local)

    def pair_distances(self, q: np.ndarray) -> np.ndarray:
        """(K, P) surface distances of the checked capsule pairs (negative: overlapping).

        Exact for every pair whose links' bounding spheres come within ``margin_m +
        BROAD_PHASE_M`` in some row of q; the others get the spheres' distance, which is at most
        theirs and above the margin (so the guard decides the same)."""
        poses = self.link_poses(q)
        t = poses[:, self._sphere_link]  # (K, Lc, 4, 4)
        c = np.einsum("klij,lj->kli", t[:, :, :3, :], self._sphere_centre)
        lp = self._lp
        d_lp = np.linalg.norm(c[:, lp[:, 0]] - c[:, lp[:, 1]], axis=-1) - self._sphere_radius[lp].sum(axis=1)
        out = d_lp[:, self._pair_lp]  # (K, P) lower bounds
        near = np.nonzero(d_lp.min(axis=0) < self.margin_m + BROAD_PHASE_M)[0] if len(d_lp) else []
        if len(near):
            cols = np.nonzero(np.isin(self._pair_lp, near))[0]
            pts = self.capsule_points(q, poses)
            a, b = pts[:, self._pi[cols]], pts[:, self._pj[cols]]
            out[:, cols] = (
                segment_distances(a[..., 0, :], a[..., 1, :], b[..., 0, :], b[..., 1, :]) - self._rsum[cols]
            )
        return out
