"""``speechact robot check R.yaml``: what a robot description says and what a real pose gives."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from speechact.errors import InputError

DESCRIPTION = """\
Check a robot description before it drives anything. `robot check` loads the YAML (and the URDF
it names, if any) with every rule the stream uses, then prints per joint: bus and id, servo
model, the SMPL-X source, the limits and where each came from (URDF or YAML), neutral, speed
and acceleration limits, and what a test pose gives: the motion is retargeted frame by frame
(the bundled BEAT2 idle motion unless --motion names a take) and the test pose is the frame
farthest from neutral (or --frame N); its commanded angle is shown with the limit it would be
clipped to, and the share of all frames outside each joint's limits. Nothing is sent to a bus.
--preview draws the robot (from its URDF, or the viewer's model of a YAML-only robot) in
neutral and in the test pose into a PNG.
A bad file is one line naming the file, joint and key, and exit status 2.
"""

EXAMPLES = """\
examples:
  speechact robot check config/robots/urdf_upper_body.yaml
  speechact robot check my.yaml --motion tests/data/2_scott_0_1_1_f300-600.npz --preview my.png
  speechact robot check my.yaml --frame 120 --json        per-joint rows as JSON (for scripts)
"""

# A joint's share of frames outside its limits above this is flagged in the table.
CLIP_WARN_FRACTION = 0.05
PREVIEW_SIZE_IN = (10.0, 5.6)
PREVIEW_DPI = 100
ROBOT_RGBA = (0.42, 0.55, 0.72, 1.0)  # shapes without a URDF colour


def register(sub) -> None:
    """Add ``speechact robot`` and its ``check`` action to the CLI's subparsers."""
    p = sub.add_parser(
        "robot",
        help="check a robot description (limits, sources, a test pose, a preview image)",
        description="Robot description tools.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    rsub = p.add_subparsers(dest="robot_command", metavar="SUBCOMMAND")
    c = rsub.add_parser(
        "check",
        help="print per joint the source, limits (URDF or YAML), neutral and a test pose; --preview PNG",
        description=DESCRIPTION,
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    c.add_argument("robot", metavar="R.yaml", help="robot description (config/robots/*.yaml)")
    c.add_argument(
        "--motion",
        metavar="TAKE.npz",
        help="SMPL-X motion to retarget (BEAT2 layout, `poses` (T, 165) or a body-only (T, <=165)); "
        "default: the bundled BEAT2 idle motion",
    )
    c.add_argument(
        "--frame",
        type=int,
        metavar="N",
        help="the test pose's frame (default: the one farthest from neutral)",
    )
    c.add_argument("--preview", metavar="OUT.png", help="draw neutral and the test pose into this PNG")
    c.add_argument("--json", action="store_true", help="print the report as JSON instead of a table")
    c.set_defaults(func=run_check)
    p.set_defaults(func=lambda args: _no_subcommand(p))


def _no_subcommand(parser) -> int:
    parser.print_help(sys.stderr)
    return 2


def _source_text(src) -> str:
    from speechact.retarget_robot.description import DirectionSource, RotationSource

    if isinstance(src, RotationSource):
        return f"rotation {'+'.join(src.joints)} {src.order}:{src.axis}"
    if isinstance(src, DirectionSource):
        return f"direction {src.arm} {src.quantity}"
    return "none (holds neutral)"


def _load_motion(path: str | None) -> tuple[np.ndarray, str]:
    from speechact.model.data.motion import load_body_poses

    if path is None:
        from speechact.model.idle import DEFAULT_LIBRARY

        return load_body_poses(DEFAULT_LIBRARY), "the bundled BEAT2 idle motion"
    p = Path(path)
    if not p.is_file():
        raise InputError(f"--motion {path}: no such file")
    try:
        poses = load_body_poses(p)
    except (OSError, ValueError, KeyError) as e:
        raise InputError(f"--motion {path}: not a motion .npz with key 'poses' ({e})") from None
    if len(poses) == 0:
        raise InputError(f"--motion {path}: no frames")
    return poses, str(p)


def check_robot(robot, poses: np.ndarray, frame: int | None = None) -> dict:
    """The report of ``robot check`` as a dict (see ``DESCRIPTION``); ``poses`` (T, 165)."""
    from speechact.retarget_robot.retarget import Retargeter

    retarget = Retargeter(robot)
    q = np.array([retarget(p) for p in poses])  # (T, J) servo rad, before the safety filter
    lo = np.array([j.min_rad for j in robot.joints])
    hi = np.array([j.max_rad for j in robot.joints])
    neutral = np.array([j.neutral_rad for j in robot.joints])
    finite = np.isfinite(q)
    outside = finite & ((q < lo) | (q > hi))
    if frame is None:
        span = np.maximum(hi - lo, 1e-9)
        far = np.where(finite, ((q - neutral) / span) ** 2, 0.0).sum(axis=1)
        frame = int(np.argmax(far))
    elif not 0 <= frame < len(q):
        raise InputError(f"--frame {frame}: the motion has frames 0..{len(q) - 1}")
    ik_arm = {
        name: f"ik ({spec.arm} arm: {spec.base} -> {spec.wrist})"
        for spec in getattr(robot, "ik", ()) or ()
        for name in spec.joints
    }
    joints = []
    for k, j in enumerate(robot.joints):
        origin = robot.limit_origin.get(j.name, {"min_rad": "yaml", "max_rad": "yaml"})
        v = float(q[frame, k])
        if not math.isfinite(v):
            clip, commanded = "nan: the filter holds the last safe command", None
        elif v < j.min_rad:
            clip, commanded = "min", j.min_rad
        elif v > j.max_rad:
            clip, commanded = "max", j.max_rad
        else:
            clip, commanded = None, v
        row = {
            "name": j.name,
            "bus": j.bus,
            "id": j.id,
            "model": j.model.name,
            "source": ik_arm[j.name] if j.name in ik_arm else _source_text(j.source),
            "min_rad": j.min_rad,
            "max_rad": j.max_rad,
            "min_from": origin["min_rad"],
            "max_from": origin["max_rad"],
            "neutral_rad": j.neutral_rad,
            "max_velocity_rad_s": j.max_velocity_rad_s,
            "max_acceleration_rad_s2": j.max_acceleration_rad_s2,
            "sign": j.sign,
            "scale": j.scale,
            "offset_rad": j.offset_rad,
            "test_rad": v if math.isfinite(v) else None,
            "commanded_rad": commanded,
            "clipped": clip,
            "outside_fraction": float(outside[:, k].mean()),
            "motion_min_rad": float(np.nanmin(q[:, k])) if finite[:, k].any() else None,
            "motion_max_rad": float(np.nanmax(q[:, k])) if finite[:, k].any() else None,
        }
        if robot.urdf is not None:
            uj = robot.urdf.joints[j.name]
            row["urdf_limits_rad"] = [uj.lower_rad, uj.upper_rad]
            row["urdf_axis"] = [float(a) for a in uj.axis]
        joints.append(row)
    report: dict = {
        "robot": robot.name,
        "path": str(robot.path) if robot.path else None,
        "buses": [
            {
                "name": b.name,
                "kind": b.kind,
                "port": b.port or f"{b.interface}:{b.channel}",
                "control_hz": b.control_hz,
            }
            for b in robot.buses
        ],
        "frames": int(len(q)),
        "test_frame": frame,
        "joints": joints,
        "test_command_rad": {r["name"]: r["commanded_rad"] for r in joints},
    }
    cm = robot.safety.collision
    report["collision"] = (
        None
        if cm is None
        else {"margin_m": cm.margin_m, "pairs": len(cm.link_pairs), "links": list(cm.links)}
    )
    if cm is not None and robot.urdf is not None:  # links drawn but without collision primitives
        shaped = [n for n in robot.urdf.links if robot.urdf.visuals[n] or robot.urdf.collisions[n]]
        report["collision"]["unchecked_links"] = [n for n in shaped if n not in cm.links]
    if robot.urdf is not None:
        u = robot.urdf
        report["urdf"] = {
            "path": str(u.path),
            "name": u.name,
            "links": len(u.links),
            "rotary_joints": list(u.rotary_joints),
            "not_driven": [n for n in u.rotary_joints if n not in robot.joint_names],
            "meshes": {name: (str(found) if found else None) for name, found in u.mesh_files().items()},
        }
    if getattr(robot, "ik", ()):
        report["ik_arms"] = [spec.arm for spec in robot.ik]
    return report


def _table(report: dict, motion_name: str) -> str:
    out = [f"robot {report['robot']}  ({report['path']})"]
    u = report.get("urdf")
    if u:
        extra = f"; not driven: {', '.join(u['not_driven'])}" if u["not_driven"] else "; all driven"
        found = sum(1 for v in u["meshes"].values() if v)
        meshes = f"; {len(u['meshes'])} mesh file(s), {found} found, not loaded" if u["meshes"] else ""
        out.append(
            f"  urdf: {u['path']}  ({u['name']}: {u['links']} links, "
            f"{len(u['rotary_joints'])} revolute joints{extra}{meshes})"
        )
    else:
        out.append("  urdf: none (limits from the YAML; the viewer's model of the source chain)")
    for b in report["buses"]:
        out.append(f"  bus {b['name']}: {b['kind']} {b['port']}, {b['control_hz']:g} Hz")
    c = report["collision"]
    out.append(
        "  self-collision guard: off"
        if c is None
        else f"  self-collision guard: margin {c['margin_m']:g} m, {c['pairs']} link pairs "
        f"({', '.join(c['links'])})"
    )
    if c is not None and c.get("unchecked_links"):
        out.append(f"  not checked (no box/cylinder/sphere <collision>): {', '.join(c['unchecked_links'])}")
    if report.get("ik_arms"):
        out.append(f"  arms by inverse kinematics: {', '.join(report['ik_arms'])}")
    out.append(
        f"  test pose: frame {report['test_frame']} of {report['frames']} of {motion_name} "
        "(retargeted, before the safety filter)"
    )
    head = (
        f"{'joint':<18} {'bus:id':<8} {'model':<11} {'source':<40} {'min rad':>13} {'max rad':>13} "
        f"{'neutral':>7} {'v/s':>5} {'a/s2':>5} {'test rad':>9}  {'clipped':<12} {'out of limits':>13}"
    )
    out.append(head)
    for r in report["joints"]:
        test = "nan" if r["test_rad"] is None else f"{r['test_rad']:+.3f}"
        if r["clipped"] in ("min", "max"):
            clip = f"-> {r['commanded_rad']:+.3f} {r['clipped']}"
        elif r["clipped"]:
            clip = "held (nan)"
        else:
            clip = "-"
        frac = f"{100 * r['outside_fraction']:.1f} %" + (
            " !" if r["outside_fraction"] > CLIP_WARN_FRACTION else ""
        )
        out.append(
            f"{r['name']:<18} {r['bus'] + ':' + str(r['id']):<8} {r['model']:<11} {r['source'][:40]:<40} "
            f"{r['min_rad']:+7.3f} {r['min_from']:<5} {r['max_rad']:+7.3f} {r['max_from']:<5} "
            f"{r['neutral_rad']:+7.3f} {r['max_velocity_rad_s']:5.1f} {r['max_acceleration_rad_s2']:5.0f} "
            f"{test:>9}  {clip:<12} {frac:>13}"
        )
    out.append(
        "  min/max from: urdf = the URDF's limit, yaml = the description's; out of limits: share of the "
        f"motion's frames the filter clips (! above {100 * CLIP_WARN_FRACTION:.0f} %)"
    )
    return "\n".join(out)


# -- preview -----------------------------------------------------------------------------------


def _shape_triangles(shape: dict) -> np.ndarray:
    """Triangles (N, 3, 3) of a viewer shape in its node's axes (m)."""
    c = np.asarray(shape.get("center", (0.0, 0.0, 0.0)), dtype=np.float64)
    if shape["type"] == "box":
        h = np.asarray(shape["size"], dtype=np.float64) / 2
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        tris = [(q[0], q[1], q[2]) for q in quads] + [(q[0], q[2], q[3]) for q in quads]
        return corners[np.array(tris)] + c
    if shape["type"] == "cylinder":
        n = 18
        a = np.linspace(0, 2 * np.pi, n, endpoint=False)
        r, h = shape["radius"], shape["length"] / 2
        ring = np.stack([r * np.cos(a), np.zeros(n), r * np.sin(a)], axis=1)
        top, bot = ring + [0, h, 0], ring - [0, h, 0]
        tris = []
        for k in range(n):
            m = (k + 1) % n
            tris += [(bot[k], bot[m], top[m]), (bot[k], top[m], top[k])]
            tris += [((0, h, 0), top[k], top[m]), ((0, -h, 0), bot[m], bot[k])]
        return np.array(tris, dtype=np.float64) + c
    # sphere
    r = shape["radius"]
    th = np.linspace(0, np.pi, 9)
    ph = np.linspace(0, 2 * np.pi, 17)
    pts = np.array([[[np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)] for p in ph] for t in th]) * r
    tris = []
    for i in range(len(th) - 1):
        for k in range(len(ph) - 1):
            tris += [
                (pts[i, k], pts[i + 1, k], pts[i + 1, k + 1]),
                (pts[i, k], pts[i + 1, k + 1], pts[i, k + 1]),
            ]
    return np.array(tris) + c


# viewer axes (x left, y up, z forward) -> matplotlib's (X = the robot's right, Y = forward, Z = up)
_TO_MPL = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


def _robot_triangles(chain: dict, commands: dict) -> tuple[np.ndarray, np.ndarray]:
    """(triangles (N, 3, 3) in matplotlib axes, RGBA per triangle (N, 4)) of the posed chain."""
    from speechact.driver.sinks.viewer_scene import pose_links

    poses = pose_links(chain, commands)
    tris, colours = [], []
    for link, t in zip(chain["links"], poses):
        shape = link.get("shape")
        if not shape:
            continue
        local = _shape_triangles(shape)
        world = local @ t[:3, :3].T + t[:3, 3]
        tris.append(world @ _TO_MPL.T)
        rgba = shape.get("rgba") or ROBOT_RGBA
        colours.append(np.tile(rgba, (len(world), 1)))
    if not tris:
        return np.zeros((0, 3, 3)), np.zeros((0, 4))
    return np.concatenate(tris), np.concatenate(colours)


def render_preview(robot, test_command: dict, out: str | Path, *, title: str = "") -> Path:
    """Draw ``robot`` in neutral and at ``test_command`` ({joint: rad}) into the PNG ``out``
    (written to a temporary name in the same folder, then renamed)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from speechact.driver.sinks.viewer_scene import robot_links

    out = Path(out)
    if not out.parent.is_dir():
        raise InputError(f"--preview {out}: folder {out.parent} does not exist")
    chain = robot_links(robot)
    neutral = robot.neutral_rad
    views = [
        ("neutral", neutral),
        ("test pose", {**neutral, **{k: v for k, v in test_command.items() if v is not None}}),
    ]
    fig = Figure(figsize=PREVIEW_SIZE_IN, dpi=PREVIEW_DPI)
    light = np.array([0.4, 0.8, 0.6]) / np.linalg.norm([0.4, 0.8, 0.6])
    all_pts = []
    posed = [_robot_triangles(chain, cmd) for _, cmd in views]
    for tris, _ in posed:
        if len(tris):
            all_pts.append(tris.reshape(-1, 3))
    pts = np.concatenate(all_pts) if all_pts else np.zeros((1, 3))
    centre = (pts.max(0) + pts.min(0)) / 2
    half = max(float((pts.max(0) - pts.min(0)).max()) / 2, 0.05)
    for k, ((label, _), (tris, colours)) in enumerate(zip(views, posed)):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        if len(tris):
            normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
            norm = np.linalg.norm(normals, axis=1, keepdims=True)
            shade = 0.45 + 0.55 * np.abs((normals / np.maximum(norm, 1e-12)) @ light)
            face = colours.copy()
            face[:, :3] *= shade[:, None]
            ax.add_collection3d(Poly3DCollection(tris, facecolors=np.clip(face, 0, 1), edgecolors="none"))
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=12, azim=65)
        ax.set_xlabel("right (m)")
        ax.set_ylabel("forward (m)")
        ax.set_zlabel("up (m)")
        ax.set_title(label)
    fig.suptitle(title or robot.name)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, out)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise InputError(f"--preview {out}: cannot write ({e.strerror or e})") from None
    return out


def run_check(args) -> int:
    """``speechact robot check``: per joint the source, limits, neutral and a test pose retargeted from
    ``--motion`` (a table, or ``--json``), and with ``--preview`` a PNG; returns 0. ``InputError`` for a
    bad robot file, motion or ``--frame``."""
    from speechact.retarget_robot.description import load_robot

    robot = load_robot(args.robot)
    poses, motion_name = _load_motion(args.motion)
    report = check_robot(robot, poses, args.frame)
    report["motion"] = motion_name
    if args.preview:
        path = render_preview(
            robot,
            report["test_command_rad"],
            args.preview,
            title=f"{robot.name}: neutral and frame {report['test_frame']} of "
            + (Path(args.motion).name if args.motion else motion_name),
        )
        report["preview"] = str(path)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(_table(report, motion_name))
        if args.preview:
            print(f"  preview: {report['preview']}")
    return 0
