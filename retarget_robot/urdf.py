"""URDF robot geometry: joints, limits, axes, links and shapes, with NumPy forward kinematics.

A robot description (``retarget_robot.description``) may name a URDF (``urdf: robot.urdf``).
The file is parsed with ``yourdfpy`` (a maintained URDF parser; it pulls ``trimesh``, so it is
imported here only when a URDF is loaded, ~0.9 s) and turned into plain frozen records: the
kinematic tree, each joint's origin, axis and limits, and each link's visual and collision
primitives. Forward kinematics is our own (a few 4x4 products per joint, batched over poses),
so the control loop never calls into the parser.

Meshes are optional: mesh files are not loaded (a missing mesh file is not an error); a mesh
shape keeps its file name and scale, and the viewer and the collision model skip it.

Frames: the URDF's own (REP 103: x forward, y left, z up), poses relative to the root link.
Joint angles in radians; lengths in metres.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from speechact.errors import InputError
from speechact.model.strict_yaml import read_user_file

MAX_URDF_BYTES = 8 * 1024 * 1024  # a URDF is a few kB to a few hundred kB; meshes are separate files
# Joint types whose angle a servo can drive (continuous: revolute without limits).
ROTARY_TYPES = ("revolute", "continuous")
SHAPE_KINDS = ("box", "cylinder", "sphere", "mesh")


@dataclass(frozen=True)
class UrdfJoint:
    """One URDF joint. ``origin``: parent link -> joint frame (4x4); ``axis``: unit, joint frame.

    ``lower_rad`` / ``upper_rad``: None where the URDF gives none (continuous joints).
    ``velocity_rad_s``: the URDF's velocity limit, None where absent or 0.
    ``mimic``: (joint, multiplier, offset) when this joint follows another.
    """

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower_rad: float | None = None
    upper_rad: float | None = None
    velocity_rad_s: float | None = None
    effort: float | None = None
    mimic: tuple[str, float, float] | None = None

    @property
    def rotary(self) -> bool:
        """True for a revolute or continuous joint."""
        return self.type in ROTARY_TYPES


@dataclass(frozen=True)
class Shape:
    """A visual or collision primitive of one link, placed by ``origin`` (link frame, 4x4).

    box: ``size`` (x, y, z); cylinder: ``radius``, ``length`` (along its z); sphere: ``radius``;
    mesh: ``filename`` and ``size`` = its scale (x, y, z), not loaded.
    """

    link: str
    kind: str
    origin: np.ndarray
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0
    length: float = 0.0
    filename: str | None = None
    rgba: tuple[float, float, float, float] | None = None


class UrdfModel:
    """A parsed URDF: the tree, joints, shapes and forward kinematics (see the module docstring).

    ``links``: every link, parents before children (``links[0]`` is the root).
    ``joints``: name -> ``UrdfJoint`` in the same order (each joint before its child's joints).
    ``visuals`` / ``collisions``: link -> tuple of ``Shape``.
    """

    def __init__(
        self,
        name: str,
        joints: list[UrdfJoint],
        links: list[str],
        visuals: dict[str, tuple[Shape, ...]],
        collisions: dict[str, tuple[Shape, ...]],
        path: Path | None = None,
    ) -> None:
        self.name = name
        self.path = path
        where = str(path) if path else "URDF"
        children = {j.child for j in joints}
        roots = [link for link in links if link not in children]
        if len(roots) != 1:
            raise InputError(
                f"{where}: a URDF needs exactly one root link (a link that is no joint's child), "
                f"found {roots[:6]}"
            )
        by_parent: dict[str, list[UrdfJoint]] = {}
        for j in joints:
            if j.parent not in links or j.child not in links:
                missing = j.parent if j.parent not in links else j.child
                raise InputError(f"{where}: joint {j.name!r} names link {missing!r}, which is not defined")
            by_parent.setdefault(j.parent, []).append(j)
        order: list[str] = [roots[0]]
        ordered_joints: list[UrdfJoint] = []
        i = 0
        while i < len(order):  # breadth first: parents before children
            for j in by_parent.get(order[i], []):
                ordered_joints.append(j)
                order.append(j.child)
            i += 1
        if len(order) != len(links):
            loose = sorted(set(links) - set(order))
            raise InputError(f"{where}: links not connected to the root {roots[0]!r}: {loose[:6]}")
        self.root = roots[0]
        self.links = tuple(order)
        self.joints = {j.name: j for j in ordered_joints}
        self.parent_joint = {j.child: j for j in ordered_joints}
        self.visuals = {link: visuals.get(link, ()) for link in self.links}
        self.collisions = {link: collisions.get(link, ()) for link in self.links}
        for j in ordered_joints:
            if j.mimic is not None and j.mimic[0] not in self.joints:
                raise InputError(f"{where}: joint {j.name!r} mimics {j.mimic[0]!r}, which is not defined")
        self._link_index = {link: k for k, link in enumerate(self.links)}
        # FK tables: per joint, the parent link's index, the child's, origin and axis.
        self._parent_idx = np.array([self._link_index[j.parent] for j in ordered_joints], dtype=int)
        self._child_idx = np.array([self._link_index[j.child] for j in ordered_joints], dtype=int)
        self._origin = np.array([j.origin for j in ordered_joints]).reshape(-1, 4, 4)
        self._axis = np.array([j.axis for j in ordered_joints]).reshape(-1, 3)
        self._kind = [j.type for j in ordered_joints]

    @property
    def rotary_joints(self) -> tuple[str, ...]:
        """Names of the revolute and continuous joints (those a servo can drive), tree order."""
        return tuple(n for n, j in self.joints.items() if j.rotary and j.mimic is None)

    def chain(self, link: str) -> tuple[str, ...]:
        """Joint names from the root down to ``link``."""
        out = []
        while link in self.parent_joint:
            j = self.parent_joint[link]
            out.append(j.name)
            link = j.parent
        return tuple(reversed(out))

    def mesh_files(self) -> dict[str, Path | None]:
        """Every mesh file the URDF names (visual or collision) -> where it is found, or None.

        ``package://PKG/rest`` is looked for as ``rest`` beside the URDF and in the folders
        above it (the usual ``PKG/urdf/robot.urdf`` + ``PKG/meshes/...`` layout); ``file://``
        and plain paths relative to the URDF's folder. Meshes are never loaded."""
        out: dict[str, Path | None] = {}
        base = self.path.parent if self.path is not None else Path(".")
        for shapes in (*self.visuals.values(), *self.collisions.values()):
            for shape in shapes:
                if shape.kind != "mesh" or shape.filename in out:
                    continue
                name = shape.filename
                candidates: list[Path] = []
                if name.startswith("package://"):
                    rest = name[len("package://") :].split("/", 1)
                    tail = rest[1] if len(rest) > 1 else rest[0]
                    candidates = [d / tail for d in (base, *base.parents[:3])]
                    candidates += [d / "/".join(rest) for d in (base, *base.parents[:3])]
                else:
                    plain = Path(name[len("file://") :] if name.startswith("file://") else name)
                    candidates = [plain if plain.is_absolute() else base / plain]
                out[name] = next((c for c in candidates if c.is_file()), None)
        return out

    def link_index(self, link: str) -> int:
        """The link's index in ``links``; ``KeyError`` for an unknown link."""
        return self._link_index[link]

    def joint_values(self, q: np.ndarray, names) -> np.ndarray:
        """Every URDF joint's value (N, J) from ``q`` (N, len(names)) given for joints ``names``;
        joints not named are 0, mimic joints follow their leader."""
        q = np.asarray(q, dtype=np.float64)
        out = np.zeros((q.shape[0], len(self.joints)))
        col = {n: k for k, n in enumerate(self.joints)}
        for k, n in enumerate(names):
            if n in col:
                out[:, col[n]] = q[:, k]
        for n, j in self.joints.items():
            if j.mimic is not None:
                lead, mult, off = j.mimic
                out[:, col[n]] = mult * out[:, col[lead]] + off
        return out

    def fk_batch(self, q: np.ndarray, names) -> np.ndarray:
        """Link poses (N, L, 4, 4) in the root frame, links in ``self.links`` order.

        ``q``: (N, len(names)) joint values (rad; m for prismatic) for the joints ``names``."""
        values = self.joint_values(np.atleast_2d(q), names)
        n = values.shape[0]
        poses = np.empty((n, len(self.links), 4, 4))
        poses[:, 0] = np.eye(4)
        for k in range(len(self._kind)):
            motion = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
            kind = self._kind[k]
            if kind in ROTARY_TYPES:
                motion[:, :3, :3] = _axis_rotations(self._axis[k], values[:, k])
            elif kind == "prismatic":
                motion[:, :3, 3] = values[:, k, None] * self._axis[k]
            # fixed (and the unsupported floating / planar): no motion
            poses[:, self._child_idx[k]] = poses[:, self._parent_idx[k]] @ self._origin[k] @ motion
        return poses

    def fk(self, q: dict[str, float] | None = None) -> dict[str, np.ndarray]:
        """Link poses {link: 4x4} in the root frame for joint values ``q`` (missing joints: 0)."""
        q = q or {}
        names = list(q)
        poses = self.fk_batch(np.array([[float(q[n]) for n in names]]).reshape(1, -1), names)[0]
        return {link: poses[k] for k, link in enumerate(self.links)}


def _axis_rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) about the unit ``axis`` by ``angles`` (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def _origin(raw) -> np.ndarray:
    if raw is None:
        return np.eye(4)
    m = np.asarray(raw, dtype=np.float64).reshape(4, 4)
    return m


def _shape(link: str, geometry, origin, rgba=None) -> Shape | None:
    if geometry is None:
        return None
    o = _origin(origin)
    if geometry.box is not None:
        size = tuple(float(v) for v in np.asarray(geometry.box.size, dtype=float).reshape(3))
        return Shape(link, "box", o, size=size, rgba=rgba)
    if geometry.cylinder is not None:
        return Shape(
            link,
            "cylinder",
            o,
            radius=float(geometry.cylinder.radius),
            length=float(geometry.cylinder.length),
            rgba=rgba,
        )
    if geometry.sphere is not None:
        return Shape(link, "sphere", o, radius=float(geometry.sphere.radius), rgba=rgba)
    if geometry.mesh is not None:
        scale = geometry.mesh.scale
        if scale is None:
            size = (1.0, 1.0, 1.0)
        else:
            s = np.broadcast_to(np.asarray(scale, dtype=float).reshape(-1), (3,))
            size = tuple(float(v) for v in s)
        return Shape(link, "mesh", o, size=size, filename=str(geometry.mesh.filename), rgba=rgba)
    return None


def _opt(v) -> float | None:
    return None if v is None else float(v)


def _import_yourdfpy(named_by: str):
    try:
        import yourdfpy
    except ImportError:
        raise InputError(
            f"the description names a URDF ({named_by}): that needs yourdfpy: pip install 'speechact[urdf]'"
        ) from None
    return yourdfpy


def load_urdf(path: str | Path, *, named_by: str | None = None) -> UrdfModel:
    """Parse a URDF file into a ``UrdfModel``. Problems are one-line ``InputError``s naming the file.

    The XML is read strictly first (no DTD or entities, no network, at most 8 MiB); meshes are
    not loaded. ``named_by``: how the description named it (for the missing-yourdfpy error).
    """
    path = Path(path)
    data = read_user_file(path, what="URDF file", max_bytes=MAX_URDF_BYTES, expected="a .urdf file")
    yourdfpy = _import_yourdfpy(named_by or str(path))
    from lxml import etree  # a dependency of yourdfpy

    parser = etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False, huge_tree=False)
    try:
        root = etree.fromstring(data, parser=parser)
    except etree.XMLSyntaxError as e:
        raise InputError(f"{path}: not valid XML: {e}") from None
    if root.getroottree().docinfo.internalDTD is not None or b"<!ENTITY" in data:
        raise InputError(f"{path}: a URDF must not declare a DTD or entities")
    if root.tag != "robot":
        raise InputError(f"{path}: expected a URDF <robot> element at the top, got <{root.tag}>")
    if not root.get("name"):
        raise InputError(f"{path}: the <robot> element needs a 'name' attribute")
    for tag in ("joint", "link"):
        for el in root.findall(tag):
            if not el.get("name"):
                raise InputError(f"{path}: line {el.sourceline}: <{tag}> without a 'name' attribute")
    for el in root.findall("joint"):
        for sub in ("parent", "child"):
            s = el.find(sub)
            if s is None or not s.get("link"):
                raise InputError(f"{path}: joint {el.get('name')!r}: <{sub} link=...> is required")
        if el.get("type") not in ("revolute", "continuous", "prismatic", "fixed", "floating", "planar"):
            raise InputError(
                f"{path}: joint {el.get('name')!r}: type {el.get('type')!r} is not a URDF joint type "
                "(revolute, continuous, prismatic, fixed, floating, planar)"
            )

    try:
        urdf = yourdfpy.URDF.load(
            io.BytesIO(data),
            build_scene_graph=False,
            build_collision_scene_graph=False,
            load_meshes=False,
            load_collision_meshes=False,
            mesh_dir=str(path.parent),
        )
    except (ValueError, KeyError, TypeError, AttributeError, IndexError) as e:
        raise InputError(f"{path}: cannot parse the URDF: {e}") from None
    robot = urdf.robot
    where = str(path)
    names = [link.name for link in robot.links]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"{where}: link {dup!r} is defined twice")
    materials = {m.name: m for m in robot.materials if m.name}
    joints: list[UrdfJoint] = []
    seen: set[str] = set()
    for j in robot.joints:
        w = f"{where}: joint {j.name!r}"
        if j.name in seen:
            raise InputError(f"{w}: defined twice")
        seen.add(j.name)
        axis = (
            np.array([1.0, 0.0, 0.0]) if j.axis is None else np.asarray(j.axis, dtype=np.float64).reshape(3)
        )
        norm = float(np.linalg.norm(axis))
        if j.type in ("revolute", "continuous", "prismatic") and not (math.isfinite(norm) and norm > 1e-9):
            raise InputError(f"{w}: axis {axis.tolist()} is not a direction")
        axis = axis / norm if norm > 1e-9 else axis
        lim = j.limit
        lower = upper = vel = eff = None
        if lim is not None:
            lower, upper, vel, eff = _opt(lim.lower), _opt(lim.upper), _opt(lim.velocity), _opt(lim.effort)
        if j.type == "continuous":
            lower = upper = None  # the URDF spec ignores limits on continuous joints
        if j.type == "revolute":
            if lower is None or upper is None:
                raise InputError(f"{w}: a revolute joint needs <limit lower=... upper=...>")
            if not (math.isfinite(lower) and math.isfinite(upper)) or lower > upper:
                raise InputError(f"{w}: limit lower {lower} must be <= upper {upper} (finite)")
        if vel is not None and not (math.isfinite(vel) and vel > 0):
            vel = None  # 0 or missing: no velocity limit stated
        mimic = None
        if j.mimic is not None:
            mult = 1.0 if j.mimic.multiplier is None else float(j.mimic.multiplier)
            off = 0.0 if j.mimic.offset is None else float(j.mimic.offset)
            mimic = (str(j.mimic.joint), mult, off)
        joints.append(
            UrdfJoint(
                j.name, j.type, j.parent, j.child, _origin(j.origin), axis, lower, upper, vel, eff, mimic
            )
        )
    visuals: dict[str, tuple[Shape, ...]] = {}
    collisions: dict[str, tuple[Shape, ...]] = {}
    for link in robot.links:
        vs = []
        for v in link.visuals:
            rgba = None
            mat = v.material
            if mat is not None and mat.color is None and mat.name in materials:
                mat = materials[mat.name]
            if mat is not None and mat.color is not None:
                rgba = tuple(float(c) for c in np.asarray(mat.color.rgba, dtype=float).reshape(4))
            s = _shape(link.name, v.geometry, v.origin, rgba)
            if s is not None:
                vs.append(s)
        cs = [s for c in link.collisions if (s := _shape(link.name, c.geometry, c.origin)) is not None]
        visuals[link.name] = tuple(vs)
        collisions[link.name] = tuple(cs)
    return UrdfModel(robot.name, joints, names, visuals, collisions, path=path)
