"""IK retargeting against the direction mapping on a URDF robot: segment direction errors and cost.

For each real take (``tests/data/*_body.npz``, the whole of both BEAT2 takes, 30 fps) every
frame is retargeted twice on the same robot (default: ``config/robots/urdf_upper_body_ik.yaml``,
the URDF example with both arms switched to IK by its ``ik:`` section; ``--robot`` takes any
description with an ``ik:`` section):

- ``direction``: the direction mapping (``retarget.arm_angles``: the same description with its
  ``ik:`` section left out), its angles clipped to the joint limits (as the safety filter would);
- ``ik``: the Retargeter's IK arms (``retarget_robot.ik``), within the limits by construction.

Errors: the angle (deg) between the human's upper-arm / forearm directions (the rest-relative
segments the retargeting uses, in the torso frame) and the robot's, by the URDF's FK of the
angles (``kinematics.Chain``: shoulder -> elbow, elbow -> wrist links), both arms pooled:
{p50, p90, p99, max} over all frames, and over the frames where no joint of that arm is at a
limit ("reachable"); ``at_limit``: the share of arm-frames with a joint at a limit.

Cost: wall time of one ``Retargeter`` call (the whole robot, both arms) per frame, ms
{mean, p50, p99}, for the direction mapping and for IK (each frame's least over ``--repeats``
runs of the take, which also checks that every run gives the same angles), and the IK's
iterations per arm-frame.
``--ikpy N`` also solves the first N frames' arms with ``ikpy`` (if installed: it is not a
dependency) on the same URDF chains: wrist position h* and forearm axis as its target (ikpy takes
one end-effector frame: position plus one axis), from the previous frame's answer, and reports
its cost per arm-frame and its errors on those frames, with ours on the same frames.

``--variant roll-first``: the example robot with each shoulder's first two joints swapped (roll
about the forward axis first, then pitch: a common humanoid layout that the direction mapping's
assumed arm, pitch first, does not have), written to a temporary folder: the direction mapping
then commands the right angles to the wrong joints' order, IK solves the robot it is given.

``--filter``: also stream each take through the safety filter as ``benchmarks/robot_fidelity.py``
does (its ``run_one``: latency L, 100 Hz Supervisor, trajectory following) for both mappings and
report its ``retarget`` / ``limits`` / ``commanded`` rows; that benchmark's FK is the assumed arm
chain (``retarget.arm_rotation``), which the example URDF's arms reproduce exactly
(tests/retarget_robot/test_kinematics.py checks it), so use it with the example robot only.

    python benchmarks/ik_fidelity.py [--robot R.yaml | --variant roll-first] [--takes ...]
        [--ikpy 900] [--filter]

Prints one JSON line per take.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from speechact.model.body import layout
from speechact.model.data.motion import load_body_poses
from speechact.model.strict_yaml import load_yaml_file
from speechact.retarget_robot.description import example_robot_path, robot_from_dict
from speechact.retarget_robot.ik import SMPL_TO_REP103
from speechact.retarget_robot.kinematics import Chain
from speechact.retarget_robot.retarget import Retargeter

DATA = Path(__file__).resolve().parent.parent / "tests" / "data"
TAKES = ("2_scott_0_1_1_body.npz", "2_scott_0_2_2_body.npz")
EXAMPLE = "urdf_upper_body_ik"


def load_pair(path: Path | None):
    """(robot with its ik: arms, the same robot without them) from a description YAML."""
    path = Path(path) if path else example_robot_path(EXAMPLE)
    raw = load_yaml_file(path, what="robot description")
    if not raw.get("ik"):
        raise SystemExit(f"{path}: no ik: section (nothing to compare); see retarget_robot.ik")
    without = {k: v for k, v in raw.items() if k != "ik"}
    return robot_from_dict(raw, path=path), robot_from_dict(without, path=path)


def roll_first_urdf(text: str) -> str:
    """The example URDF with every arm's shoulder pitch and roll swapped in the chain: the first
    joint (at the shoulder) becomes the roll joint (its axis, limits and name), the second the
    pitch joint. Same links, same lengths."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(text)
    joints = {j.get("name"): j for j in root.iter("joint")}
    for side in ("l", "r"):
        a, b = joints[f"{side}_shoulder_pitch"], joints[f"{side}_shoulder_roll"]
        for tag in ("axis", "limit"):
            ea, eb = a.find(tag), b.find(tag)
            ea.attrib, eb.attrib = dict(eb.attrib), dict(ea.attrib)
        a.set("name", f"{side}_shoulder_roll")
        b.set("name", f"{side}_shoulder_pitch")
    return ET.tostring(root, encoding="unicode")


def variant_description(name: str, folder: Path) -> Path:
    """Write the example description with the variant URDF into ``folder``; its YAML path."""
    src = example_robot_path(EXAMPLE)
    raw = load_yaml_file(src, what="robot description")
    urdf_src = (src.parent / raw["urdf"]).resolve()
    if name != "roll-first":
        raise SystemExit(f"--variant: unknown variant {name!r} (known: roll-first)")
    (folder / "variant.urdf").write_text(roll_first_urdf(urdf_src.read_text()))
    import yaml

    raw = {**raw, "name": f"{raw['name']}_{name}", "urdf": "variant.urdf"}
    path = folder / "variant.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def pct(x: np.ndarray) -> dict:
    if len(x) == 0:
        return {}
    return {
        "p50": round(float(np.percentile(x, 50)), 2),
        "p90": round(float(np.percentile(x, 90)), 2),
        "p99": round(float(np.percentile(x, 99)), 2),
        "max": round(float(x.max()), 2),
    }


def ms(x: np.ndarray) -> dict:
    x = np.asarray(x) * 1e3
    return {
        "mean": round(float(x.mean()), 3),
        "p50": round(float(np.percentile(x, 50)), 3),
        "p99": round(float(np.percentile(x, 99)), 3),
    }


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def timed_retarget(rt: Retargeter, poses: np.ndarray, repeats: int, ik_iterations: list | None = None):
    """Angles (T, n) and the wall time of each frame's call (s): the least of ``repeats`` runs
    of the whole take (reset between them: the same work each time), so that other processes
    on a shared machine count less."""
    out = np.empty((len(poses), len(rt.joint_names)))
    cost = np.full(len(poses), np.inf)
    for rep in range(repeats):
        rt.reset()
        for i, p in enumerate(poses):
            t0 = time.perf_counter()
            q = rt(p)
            cost[i] = min(cost[i], time.perf_counter() - t0)
            if rep == 0:
                out[i] = q
                if ik_iterations is not None:
                    ik_iterations.extend(r.iterations for r in rt.ik_results.values())
            elif not np.array_equal(q, out[i], equal_nan=True):
                raise SystemExit(f"frame {i}: run {rep + 1} gave other angles than run 1 (not deterministic)")
    return out, cost


def errors(robot, specs, q: np.ndarray, human: dict) -> dict:
    """Pooled direction errors of the arms ``specs`` for servo angles q (T, n)."""
    names = list(robot.joint_names)
    lo = np.array([j.min_rad for j in robot.joints])
    hi = np.array([j.max_rad for j in robot.joints])
    eu, ef, lim = [], [], []
    for spec in specs:
        chain = Chain(robot.urdf, spec.base, spec.wrist, (spec.shoulder, spec.elbow, spec.wrist))
        cols = [names.index(n) if n in names else -1 for n in chain.joint_names]
        qa = np.zeros((len(q), chain.n))
        for k, c in enumerate(cols):
            if c >= 0:
                qa[:, k] = q[:, c]
        s, e, w = np.moveaxis(chain.points(qa), -2, 0)
        uh, fh = human[spec.arm]
        eu.append(angle_deg(unit(e - s), uh))
        ef.append(angle_deg(unit(w - e), fh))
        arm_cols = [names.index(n) for n in spec.joints]
        lim.append(((q[:, arm_cols] <= lo[arm_cols] + 1e-9) | (q[:, arm_cols] >= hi[arm_cols] - 1e-9)).any(1))
    eu, ef, lim = np.concatenate(eu), np.concatenate(ef), np.concatenate(lim)
    return {
        "upper_arm": pct(eu),
        "forearm": pct(ef),
        "reachable": {"upper_arm": pct(eu[~lim]), "forearm": pct(ef[~lim])},
        "at_limit": round(float(lim.mean()), 4),
    }


def human_segments(rt: Retargeter, poses: np.ndarray, arms) -> dict:
    """Per arm, (T, 3) upper-arm and forearm unit directions in the URDF base frame (REP 103)."""
    out = {arm: (np.empty((len(poses), 3)), np.empty((len(poses), 3))) for arm in arms}
    for i, p in enumerate(poses):
        local = Rotation.from_rotvec(p.reshape(layout.NUM_JOINTS, 3)).as_matrix()
        for arm in arms:
            u, f = rt.arm_segments(local, arm)
            out[arm][0][i] = SMPL_TO_REP103 @ u
            out[arm][1][i] = SMPL_TO_REP103 @ f
    return out


def ikpy_row(robot, specs, human: dict, n: int) -> dict:
    """ikpy on the first n frames: cost per arm-frame and its errors (see the module docstring)."""
    import warnings

    import ikpy.chain

    rt = Retargeter(robot)
    ours_eu, ours_ef, eu, ef, cost = [], [], [], [], []
    for spec in specs:
        chain = Chain(robot.urdf, spec.base, spec.wrist, (spec.shoulder, spec.elbow, spec.wrist))
        # ikpy follows the chain given as alternating link and joint names from the base
        elements = [spec.base]
        for name in robot.urdf.chain(spec.wrist)[len(robot.urdf.chain(spec.base)) :]:
            elements += [name, robot.urdf.joints[name].child]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ch = ikpy.chain.Chain.from_urdf_file(str(robot.urdf.path), base_elements=elements)
            names = [link.name for link in ch.links]
            mask = [name in chain.joint_names for name in names]
            ch = ikpy.chain.Chain.from_urdf_file(
                str(robot.urdf.path), base_elements=elements, active_links_mask=mask
            )
        ik = next(a.solver for a in rt._ik if a.arm == spec.arm)
        lo, hi = ik.lower, ik.upper
        for link, m, k in zip(ch.links, mask, range(len(mask))):
            if m:  # the description's (narrower) limits, as ours
                c = chain.joint_names.index(names[k])
                link.bounds = (float(lo[c]), float(hi[c]))
        uh, fh = human[spec.arm]
        s = chain.points(ik.q_neutral)[0]
        q_full = np.zeros(len(ch.links))
        for k, m in enumerate(mask):
            if m:
                q_full[k] = ik.q_neutral[chain.joint_names.index(names[k])]
        q_ours = ik.q_neutral.copy()
        sel = np.array(mask)
        order = [chain.joint_names.index(names[k]) for k in np.flatnonzero(sel)]
        qs, qo = [], []
        for u, f in zip(uh[:n], fh[:n]):
            h = s + ik.upper_arm_m * u + ik.forearm_m * f
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                # the wrist link's -z runs along the forearm in the example URDF
                q_full = ch.inverse_kinematics(h, -f, orientation_mode="Z", initial_position=q_full)
            cost.append(time.perf_counter() - t0)
            qa = np.zeros(chain.n)
            qa[order] = q_full[sel]
            qs.append(qa)
            q_ours = ik.solve(u, f, q_ours).q
            qo.append(q_ours)
        for q, (lu, lf) in ((np.array(qs), (eu, ef)), (np.array(qo), (ours_eu, ours_ef))):
            ps, pe, pw = np.moveaxis(chain.points(q), -2, 0)
            lu.append(angle_deg(unit(pe - ps), uh[:n]))
            lf.append(angle_deg(unit(pw - pe), fh[:n]))
    return {
        "frames": n,
        "ms_per_arm_frame": ms(np.array(cost)),
        "ikpy": {"upper_arm": pct(np.concatenate(eu)), "forearm": pct(np.concatenate(ef))},
        "ours": {"upper_arm": pct(np.concatenate(ours_eu)), "forearm": pct(np.concatenate(ours_ef))},
    }


def run_take(robot, plain, poses: np.ndarray, args) -> dict:
    specs = robot.ik
    rt_dir, rt_ik = Retargeter(plain), Retargeter(robot)
    human = human_segments(rt_ik, poses, [s.arm for s in specs])
    q_dir, cost_dir = timed_retarget(rt_dir, poses, args.repeats)
    lo = np.array([j.min_rad for j in plain.joints])
    hi = np.array([j.max_rad for j in plain.joints])
    iterations: list[int] = []
    q_ik, cost_ik = timed_retarget(rt_ik, poses, args.repeats, iterations)
    row = {
        "robot": robot.name,
        "frames": len(poses),
        "arms": [s.arm for s in specs],
        "direction": errors(plain, specs, np.clip(q_dir, lo, hi), human),
        "ik": errors(robot, specs, q_ik, human),
        "ms_per_frame": {"direction": ms(cost_dir), "ik": ms(cost_ik)},
        "ik_iterations_per_arm": {
            "mean": round(float(np.mean(iterations)), 2),
            "max": int(np.max(iterations)),
        },
        "max_step_deg_per_frame": {
            "direction": round(float(np.degrees(np.abs(np.diff(np.clip(q_dir, lo, hi), axis=0)).max())), 1),
            "ik": round(float(np.degrees(np.abs(np.diff(q_ik, axis=0)).max())), 1),
        },
    }
    if args.filter:
        import sys

        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import robot_fidelity

        ns = argparse.Namespace(
            limits_scale=1.0,
            latency_ms=300.0,
            compute_ms=30.0,
            jitter_ms=40.0,
            filter="follow",
            playout="due",
        )
        row["safety_filter"] = {}
        for label, r in (("direction", plain), ("ik", robot)):
            full = robot_fidelity.run_one(r, poses, ns, np.random.default_rng(0))
            row["safety_filter"][label] = {k: full[k] for k in ("retarget", "limits", "commanded")}
    if args.ikpy:
        try:
            import ikpy  # noqa: F401
        except ImportError:
            row["ikpy"] = "not installed (python3 -m pip install ikpy)"
        else:
            row["ikpy"] = ikpy_row(robot, specs, human, min(args.ikpy, len(poses)))
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--robot", type=Path, default=None, help="a description YAML with urdf: (default: the example)"
    )
    p.add_argument("--takes", nargs="+", default=list(TAKES), help="files in tests/data")
    p.add_argument(
        "--ikpy",
        type=int,
        default=0,
        metavar="N",
        help="also solve the first N frames with ikpy (if installed)",
    )
    p.add_argument(
        "--filter",
        action="store_true",
        help="also the commanded angles after the safety filter (example robot)",
    )
    p.add_argument("--repeats", type=int, default=3, help="runs per take for the cost (least per frame)")
    p.add_argument("--variant", choices=("roll-first",), default=None, help="a variant of the example robot")
    args = p.parse_args(argv)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = variant_description(args.variant, Path(tmp)) if args.variant else args.robot
        robot, plain = load_pair(path)
    for take in args.takes:
        row = run_take(robot, plain, load_body_poses(DATA / take), args)
        row["take"] = take
        if args.variant:
            row["variant"] = args.variant
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
