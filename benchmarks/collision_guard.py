"""Self-collision guard: its cost per control tick and what it does on the real takes.

For each example robot (``--robots``): the capsule model's kinematics and pair distances for one
configuration and for a batch (a stopping path); then each real take (``tests/data/*_body.npz``,
BEAT2, 30 fps) streamed through the retargeting and the robot's ``Supervisor`` at the bus's
control rate, frames due ``--latency-ms`` after their stream time (the live path), twice: with
the guard and with the safety filter alone. Per run (one JSON line): ticks, the Supervisor's
time per tick (mean and p99, µs), commands within the margin and commands colliding (clearance
< 0), the smallest clearance, and with the guard the ticks it changed (``self_collisions_avoided``),
the ticks it ran the kinematics (``checked``) or passed on the distance bound alone (``skipped``).

    python benchmarks/collision_guard.py [--robots dxl_upper_body can_mit_arms] [--latency-ms 300]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from speechact.model.data.motion import load_body_poses
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.retarget_robot.retarget import Retargeter
from speechact.retarget_robot.safety import JointLimits, Supervisor

DATA = Path(__file__).resolve().parent.parent / "tests" / "data"
TAKES = ("2_scott_0_1_1_body.npz", "2_scott_0_2_2_body.npz")


def per_call_us(fn, repeat: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat * 1e6


def kinematics_row(robot, repeat: int) -> dict:
    m = robot.safety.collision
    q = m.neutral_rad[None]
    path = np.repeat(q, 25, axis=0)
    return {
        "robot": robot.name,
        "what": "kinematics",
        "joints": len(robot.joints),
        "capsules": len(m.capsules),
        "capsule_pairs": len(m.pair_links),
        "clearance_1_us": round(per_call_us(lambda: m.clearance(q), repeat), 1),
        "clearance_25_us": round(per_call_us(lambda: m.clearance(path), repeat), 1),
    }


def take_row(robot, take: str, latency_s: float, guard: bool) -> dict:
    m = robot.safety.collision
    poses = load_body_poses(DATA / take)
    rt = Retargeter(robot)
    targets = np.array([rt(p) for p in poses])
    lim = JointLimits.from_joints(robot.joints)
    dt = 1.0 / max(b.control_hz for b in robot.buses)
    safety = robot.safety if guard else dataclasses.replace(robot.safety, collision=None)
    sup = Supervisor(lim, safety, dt)
    sup.start(lim.neutral_rad, 0.0)
    n, i, cmds, tick_s = len(poses), 0, [], []
    for k in range(int(((n - 1) / 30 + latency_s + 0.5) / dt)):
        now = k * dt
        while i < n and i / 30 + 0.1 <= now:  # each frame 100 ms after its stream time
            sup.push(i / 30, targets[i], now, i / 30 + latency_s)
            i += 1
        t0 = time.perf_counter()
        cmds.append(sup.tick(now))
        tick_s.append(time.perf_counter() - t0)
    c = m.clearance(np.array(cmds))
    tick_us = np.array(tick_s) * 1e6
    row = {
        "robot": robot.name,
        "take": take,
        "guard": guard,
        "control_hz": round(1 / dt),
        "ticks": len(cmds),
        "tick_us": {
            "mean": round(float(tick_us.mean()), 1),
            "p99": round(float(np.percentile(tick_us, 99)), 1),
        },
        "within_margin": int((c < m.margin_m - 1e-9).sum()),
        "colliding": int((c < 0).sum()),
        "min_clearance_m": round(float(c.min()), 4),
        "margin_m": m.margin_m,
    }
    if guard:
        row["self_collisions_avoided"] = sup.self_collisions_avoided
        row["checked"] = sup.guard.checked
        row["skipped"] = sup.guard.skipped
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--robots", nargs="+", default=["dxl_upper_body", "can_mit_arms"])
    p.add_argument("--takes", nargs="+", default=list(TAKES), help="files in tests/data")
    p.add_argument("--latency-ms", type=float, default=300.0)
    p.add_argument("--repeat", type=int, default=2000, help="calls per kinematics timing")
    args = p.parse_args(argv)
    for name in args.robots:
        robot = load_robot(example_robot_path(name))
        print(json.dumps(kinematics_row(robot, args.repeat)), flush=True)
        for take in args.takes:
            for guard in (True, False):
                print(json.dumps(take_row(robot, take, args.latency_ms / 1000.0, guard)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
