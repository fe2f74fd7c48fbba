"""Fidelity on the robot: how closely the commanded arms follow the human, measured from outside.

For each example robot and each real take (``tests/data/*_body.npz``, the whole of both BEAT2
takes, 30 fps), the take is streamed as the live path would: model windows of 4 frames arrive
together (window end + ``--compute-ms`` + up to ``--jitter-ms`` of random delay), each frame due
at ``t_s + L`` (``--latency-ms``, ``MotionFrame.due_s``), and the robot's ``Supervisor`` runs at
the bus's control rate. At every control tick while tracking, the robot's upper-arm and forearm
directions by FK of the commanded angles (the arm chain of ``retarget_robot.retarget``) are
compared with the human's at the audio time the command plays (tau = t - L with due times):
the human's segments are the rest-relative ones the retargeting uses (symmetric rest skeleton
turned by the pose's rotations), interpolated between frames (normalised lerp).

Rows (one JSON line each), per robot and take, direction errors in degrees {p50, p99, max}:

- ``retarget``: FK of the retargeted angles (before the safety filter, limits not applied);
- ``limits``: the same angles clipped to the joint limits;
- ``commanded``: what the filter sends to the bus (limits, velocity, acceleration);
plus the clamps by cause and phase, late frames / starved ticks, the play-out delay (wall time
minus the stream time played: L exactly with due times) and the joints whose targets leave their
limits in more than 1 % of the frames.

``--limits-scale S`` multiplies every joint's velocity and acceleration limits (what the filter
achieves where the limits allow the human's motion). ``--filter stationary`` runs the filter as
before trajectory following (targets taken as standing still); ``--playout arrival`` ignores the
due times (the arrival-based jitter buffer: one frame period plus the worst recent lateness).
Defaults: ``follow`` and ``due``.

    python benchmarks/robot_fidelity.py [--robots dxl_upper_body can_mit_arms] [--latency-ms 300]
        [--filter follow|stationary] [--playout due|arrival] [--limits-scale 1] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from speechact.model.body import layout
from speechact.model.body.skeleton import default_skeleton
from speechact.model.data.motion import load_body_poses
from speechact.retarget_robot.description import DirectionSource, example_robot_path, load_robot
from speechact.retarget_robot.retarget import MIRROR_X, Retargeter, arm_rotation
from speechact.retarget_robot.safety import CAUSES, TRACK, JointLimits, Supervisor

DATA = Path(__file__).resolve().parent.parent / "tests" / "data"
TAKES = ("2_scott_0_1_1_body.npz", "2_scott_0_2_2_body.npz")
FPS = 30.0
WINDOW = 4
DOWN = np.array([0.0, -1.0, 0.0])
QUANTITIES = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow")


def human_segments(rt: Retargeter, poses: np.ndarray, arms) -> dict[str, np.ndarray]:
    """Per arm, (T, 2, 3) upper-arm and forearm unit directions in the (mirrored) torso frame."""
    from scipy.spatial.transform import Rotation

    out = {arm: np.zeros((len(poses), 2, 3)) for arm in arms}
    for i, p in enumerate(poses):
        local = Rotation.from_rotvec(p.reshape(layout.NUM_JOINTS, 3)).as_matrix()
        for arm in arms:
            u, f = rt.arm_segments(local, arm)
            m = MIRROR_X if arm == "right" else np.eye(3)
            out[arm][i] = (m @ u, m @ f)
    return out


def arm_index(robot) -> dict[str, dict[str, int]]:
    idx: dict[str, dict[str, int]] = {}
    for i, j in enumerate(robot.joints):
        if isinstance(j.source, DirectionSource):
            idx.setdefault(j.source.arm, {})[j.source.quantity] = i
    return {a: q for a, q in idx.items() if set(q) == set(QUANTITIES)}


def robot_segments(robot, q: np.ndarray, idx: dict[str, int]) -> np.ndarray:
    """(K, 2, 3) upper-arm / forearm directions of one arm by FK of servo angles q (K, n)."""
    src = {}
    for name, i in idx.items():
        j = robot.joints[i]
        src[name] = (q[:, i] - j.offset_rad) / (j.sign * j.scale)
    out = np.zeros((q.shape[0], 2, 3))
    for k in range(q.shape[0]):
        ru, rf = arm_rotation(*(src[n][k] for n in QUANTITIES))
        out[k] = (ru @ DOWN, rf @ DOWN)
    return out


def interp_segments(seg: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Normalised lerp of (T, 2, 3) unit vectors at stream times tau (s)."""
    x = np.clip(tau * FPS, 0.0, len(seg) - 1.000001)
    i = np.floor(x).astype(int)
    a = (x - i)[:, None, None]
    v = (1 - a) * seg[i] + a * seg[i + 1]
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def stats(x: np.ndarray) -> dict:
    return {
        "p50": round(float(np.percentile(x, 50)), 2),
        "p99": round(float(np.percentile(x, 99)), 2),
        "max": round(float(x.max()), 2),
    }


def run_one(robot, poses, args, rng) -> dict:
    t0 = time.perf_counter()
    rest = default_skeleton()
    rt = Retargeter(robot, rest=rest)
    targets = np.array([rt(p) for p in poses])
    idx = arm_index(robot)
    human = human_segments(Retargeter(robot, rest=rest), poses, idx)
    lim = JointLimits.from_joints(robot.joints)
    if args.limits_scale != 1.0:  # what-if: faster servos (velocity and acceleration limits scaled)
        lim = JointLimits(
            lim.names,
            lim.min_rad,
            lim.max_rad,
            lim.max_velocity_rad_s * args.limits_scale,
            lim.max_acceleration_rad_s2 * args.limits_scale,
            lim.neutral_rad,
        )
    hz = max(b.control_hz for b in robot.buses)
    dt = 1.0 / hz
    L = args.latency_ms / 1000.0
    sup = Supervisor(lim, robot.safety, dt, follow_trajectory=args.filter == "follow")
    sup.start(lim.neutral_rad, 0.0)
    n = len(poses)
    arrivals = np.empty(n)
    for w in range(0, n, WINDOW):
        end = min(w + WINDOW, n) / FPS
        arrivals[w : w + WINDOW] = end + args.compute_ms / 1000.0 + rng.uniform(0, args.jitter_ms / 1000.0)
    arrivals = np.maximum.accumulate(arrivals)  # frames are delivered in order
    cmds, taus, live = [], [], []
    i, k = 0, 0
    end_s = (n - 1) / FPS + L
    while k * dt < end_s:
        now = k * dt
        while i < n and arrivals[i] <= now:
            due = i / FPS + L if args.playout == "due" else None
            sup.push(i / FPS, targets[i], arrivals[i], due)
            i += 1
        c = sup.tick(now)
        if sup.phase == TRACK and sup.tau_s is not None and 0.0 <= sup.tau_s <= (n - 1) / FPS:
            cmds.append(c)
            taus.append(sup.tau_s)
            live.append(now)
        k += 1
    cmds, taus, live = np.array(cmds), np.array(taus), np.array(live)
    # the retargeted and the clipped target at the same stream times (the timeline's curve is
    # exact at frames; between frames compare like with like: interpolate the angles linearly)
    x = np.clip(taus * FPS, 0.0, n - 1.000001)
    fi = np.floor(x).astype(int)
    a = (x - fi)[:, None]
    raw = (1 - a) * targets[fi] + a * targets[fi + 1]
    clipped = np.clip(raw, lim.min_rad, lim.max_rad)
    row = {"robot": robot.name, "control_hz": hz, "ticks": int(len(cmds))}
    for label, q in (("retarget", raw), ("limits", clipped), ("commanded", cmds)):
        for seg_i, seg_name in ((0, "upper_arm"), (1, "forearm")):
            errs = []
            for arm, ix in idx.items():
                ref = interp_segments(human[arm], taus)[:, seg_i]
                errs.append(angle_deg(robot_segments(robot, q, ix)[:, seg_i], ref))
            row.setdefault(label, {})[seg_name] = stats(np.concatenate(errs))
    row["clamps"] = {"by_cause": sup.clamps_by_cause, "by_phase": sup.clamps_by_phase}
    row["clamped_fraction_tracking"] = round(
        sup.clamps_by_phase["tracking"] / max(1, sup.phase_counts[TRACK] * len(lim)), 4
    )
    row["late_frames"] = sup.late_frames
    row["starved_ticks"] = sup.starved_ticks
    row["playout_delay_ms"] = stats((live - taus) * 1e3)  # wall time - stream time played: L with due times
    pinned = {}
    for j_i, j in enumerate(robot.joints):
        frac = float(np.mean((targets[:, j_i] < j.min_rad - 1e-9) | (targets[:, j_i] > j.max_rad + 1e-9)))
        if frac > 0.01:
            pinned[j.name] = round(frac, 3)
    row["targets_outside_limits"] = pinned
    row["causes"] = list(CAUSES.values())
    row["seconds"] = round(time.perf_counter() - t0, 1)
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--robots", nargs="+", default=["dxl_upper_body", "can_mit_arms"])
    p.add_argument("--takes", nargs="+", default=list(TAKES), help="files in tests/data")
    p.add_argument("--latency-ms", type=float, default=300.0, help="the stream's fixed delay L")
    p.add_argument("--compute-ms", type=float, default=30.0, help="window end -> frames at the sink")
    p.add_argument("--jitter-ms", type=float, default=40.0, help="random extra delay per window")
    p.add_argument("--filter", choices=("follow", "stationary"), default="follow")
    p.add_argument("--playout", choices=("due", "arrival"), default="due")
    p.add_argument(
        "--limits-scale",
        type=float,
        default=1.0,
        help="scale every joint's velocity and acceleration limits (what-if: faster servos)",
    )
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    for name in args.robots:
        robot = load_robot(example_robot_path(name))
        for take in args.takes:
            row = run_one(robot, load_body_poses(DATA / take), args, np.random.default_rng(args.seed))
            row.update(
                take=take,
                filter=args.filter,
                playout=args.playout,
                latency_ms=args.latency_ms,
                limits_scale=args.limits_scale,
            )
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
