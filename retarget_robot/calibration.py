"""A LeRobot calibration JSON applied to a robot description's Feetech joints.

LeRobot (``lerobot-calibrate``) writes one JSON per arm, one entry per motor::

    {"shoulder_pan": {"id": 1, "drive_mode": 0, "homing_offset": -1470,
                      "range_min": 758, "range_max": 3292}, ...}

``homing_offset`` is the value LeRobot writes to the servo's Homing Offset register (31) so that
the pose the user held during calibration (each joint in the middle of its travel) reads as the
half-turn tick 2047/2048; ``range_min`` / ``range_max`` are the present positions (in that offset
frame) at the ends of the travel the user showed. Taken here as:

- ``homing_offset`` -> the joint's ``homing_offset_ticks``: the driver writes it to the servo
  (only when it differs; an arm calibrated by LeRobot already holds it), so the joint's zero
  (the centre tick) is the calibration pose;
- ``range_min`` / ``range_max`` -> the joint's limits narrowed to that travel (the description's
  own limits still apply where they are narrower); ``neutral_rad`` is clipped into it;
- ``drive_mode`` 1 -> the joint's ``sign`` is flipped (LeRobot counts that joint the other way).

The motors must match the description's Feetech joints exactly (names and ids): anything else
is a one-line ``InputError`` naming the file and the motor.
"""

from __future__ import annotations

import dataclasses
import json
import numbers
from pathlib import Path

from speechact.errors import InputError
from speechact.retarget_robot.actuators import FeetechModel

MOTOR_KEYS = ("id", "drive_mode", "homing_offset", "range_min", "range_max")
MAX_BYTES = 1 << 20


def _int(where: str, key: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InputError(f"{where}: key {key!r} must be an integer, got {value!r}")
    return int(value)


def load_lerobot_calibration(path: str | Path) -> dict[str, dict[str, int]]:
    """Read and check a LeRobot calibration JSON.

    Returns {motor: {id, drive_mode, homing_offset, range_min, range_max}}."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"calibration {path}: cannot read ({e.strerror or e})") from None
    if len(data) > MAX_BYTES:
        raise InputError(f"calibration {path}: {len(data)} bytes, more than a calibration ({MAX_BYTES})")
    try:
        raw = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"calibration {path}: not JSON ({e})") from None
    if not isinstance(raw, dict) or not raw:
        raise InputError(
            f'calibration {path}: expected an object of motors, e.g. {{"shoulder_pan": {{...}}}}'
        )
    out: dict[str, dict[str, int]] = {}
    for name, m in raw.items():
        w = f"calibration {path}: motor {name!r}"
        if not isinstance(m, dict):
            raise InputError(f"{w}: expected an object with keys {list(MOTOR_KEYS)}")
        missing = [k for k in MOTOR_KEYS if k not in m]
        extra = sorted(set(m) - set(MOTOR_KEYS))
        if missing or extra:
            raise InputError(f"{w}: keys must be {list(MOTOR_KEYS)} (missing {missing}, unknown {extra})")
        v = {k: _int(w, k, m[k]) for k in MOTOR_KEYS}
        if v["drive_mode"] not in (0, 1):
            raise InputError(f"{w}: key 'drive_mode' must be 0 or 1, got {v['drive_mode']}")
        if not -2047 <= v["homing_offset"] <= 2047:
            raise InputError(f"{w}: key 'homing_offset' must be in -2047..2047, got {v['homing_offset']}")
        if not 0 <= v["range_min"] < v["range_max"] <= 4095:
            raise InputError(
                f"{w}: keys 'range_min' < 'range_max' within 0..4095 expected, got "
                f"{v['range_min']}..{v['range_max']}"
            )
        out[str(name)] = v
    return out


def apply_lerobot_calibration(robot, path: str | Path):
    """A copy of ``robot`` whose Feetech joints take the calibration's offsets, ranges and directions."""
    path = Path(path)
    cal = load_lerobot_calibration(path)
    feetech = {j.name: j for j in robot.joints if isinstance(j.model, FeetechModel)}
    if not feetech:
        raise InputError(f"calibration {path}: robot {robot.name!r} has no Feetech joints to calibrate")
    missing = sorted(set(feetech) - set(cal))
    extra = sorted(set(cal) - set(feetech))
    if missing or extra:
        raise InputError(
            f"calibration {path}: motors do not match robot {robot.name!r}'s Feetech joints "
            f"(missing {missing}, not in the robot {extra})"
        )
    joints = []
    for j in robot.joints:
        if j.name not in cal:
            joints.append(j)
            continue
        c = cal[j.name]
        w = f"calibration {path}: motor {j.name!r}"
        if c["id"] != j.id:
            raise InputError(f"{w}: id {c['id']} but the description's joint has id {j.id}")
        if j.model.series == "scs":
            raise InputError(f"{w}: {j.model.name} (SCS) has no homing offset register to calibrate")
        lo = max(j.min_rad, j.model.ticks_to_rad(c["range_min"]))
        hi = min(j.max_rad, j.model.ticks_to_rad(c["range_max"]))
        if not lo < hi:
            raise InputError(
                f"{w}: range {c['range_min']}..{c['range_max']} ticks "
                f"({j.model.ticks_to_rad(c['range_min']):.3f}.."
                f"{j.model.ticks_to_rad(c['range_max']):.3f} rad) "
                f"does not overlap the description's limits [{j.min_rad}, {j.max_rad}]"
            )
        joints.append(
            dataclasses.replace(
                j,
                min_rad=lo,
                max_rad=hi,
                neutral_rad=min(max(j.neutral_rad, lo), hi),
                sign=-j.sign if c["drive_mode"] else j.sign,
                homing_offset_ticks=c["homing_offset"],
            )
        )
    return type(robot)(robot.name, robot.buses, tuple(joints), robot.safety, robot.path)
