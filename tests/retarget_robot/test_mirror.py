"""Every example description's left/right joint pairs: mirrored limits, and mirrored human poses
giving mirrored robot angles (shoulder yaw included), through the rest-relative retargeting."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from speechact.model.body import layout
from speechact.model.data.motion import load_motion_npz
from speechact.retarget_robot.description import (
    DirectionSource,
    RotationSource,
    example_robot_path,
    load_robot,
)
from speechact.retarget_robot.retarget import Retargeter
from tests.conftest import TAKE1

EXAMPLES = sorted(p.stem for p in Path(example_robot_path("dxl_upper_body")).parent.glob("*.yaml"))


def _mirror_name(name: str) -> str | None:
    for a, b in (("L_", "R_"), ("R_", "L_")):
        if name.startswith(a):
            return b + name[2:]
    return None


def mirror_pairs(robot):
    """(left joint, right joint, k): for the mirrored pose, q_right = k (q_left - off_l) + off_r."""
    pairs = []
    for jl in robot.joints:
        src = jl.source
        if isinstance(src, DirectionSource) and src.arm == "left":
            match = [
                j
                for j in robot.joints
                if isinstance(j.source, DirectionSource)
                and j.source.arm == "right"
                and j.source.quantity == src.quantity
            ]
            m = 1.0  # the retargeting mirrors the right arm into the left arm's frame
        elif isinstance(src, RotationSource) and all(_mirror_name(n) for n in src.joints):
            if not src.joints[0].startswith("L_"):
                continue
            chain = tuple(_mirror_name(n) for n in src.joints)
            match = [
                j
                for j in robot.joints
                if isinstance(j.source, RotationSource)
                and j.source.joints == chain
                and j.source.order == src.order
                and j.source.axis == src.axis
            ]
            # mirroring x -> -x keeps rotations about x and negates those about y and z
            m = 1.0 if src.axis == "X" else -1.0
        else:
            continue
        for jr in match:
            pairs.append((jl, jr, m * (jr.sign * jr.scale) / (jl.sign * jl.scale)))
    return pairs


@pytest.mark.parametrize("name", EXAMPLES)
def test_left_right_limits_are_mirror_images(name):
    robot = load_robot(example_robot_path(name))
    pairs = mirror_pairs(robot)
    arms = {j.source.arm for j in robot.joints if isinstance(j.source, DirectionSource)}
    if arms == {"left", "right"}:
        assert len(pairs) >= 4, [(a.name, b.name) for a, b, _ in pairs]
    for jl, jr, k in pairs:

        def image(x, jl=jl, jr=jr, k=k):
            return k * (x - jl.offset_rad) + jr.offset_rad

        lo, hi = sorted((image(jl.min_rad), image(jl.max_rad)))
        assert (jr.min_rad, jr.max_rad) == pytest.approx((lo, hi), abs=1e-9), (
            f"{name}: {jr.name} limits [{jr.min_rad}, {jr.max_rad}] are not the mirror of "
            f"{jl.name}'s [{jl.min_rad}, {jl.max_rad}] (sign {jl.sign:+.0f} / {jr.sign:+.0f}): "
            f"expected [{lo}, {hi}]"
        )
        assert jr.neutral_rad == pytest.approx(image(jl.neutral_rad), abs=1e-9), jr.name
        assert jr.max_velocity_rad_s == jl.max_velocity_rad_s, jr.name
        assert jr.max_acceleration_rad_s2 == jl.max_acceleration_rad_s2, jr.name


def test_the_can_example_right_shoulder_pitch_is_mirrored():
    """The bug this guards: r_shoulder_pitch had sign -1 and the left arm's [-0.8, 2.6]."""
    j = load_robot(example_robot_path("can_mit_arms")).joint("r_shoulder_pitch")
    assert j.sign == -1 and (j.min_rad, j.max_rad) == (-2.6, 0.8)


@pytest.mark.parametrize("name", EXAMPLES)
def test_mirrored_take_gives_mirrored_robot_angles(name):
    robot = load_robot(example_robot_path(name))
    pairs = mirror_pairs(robot)
    if not pairs:
        pytest.skip(f"{name} has no left/right pairs")
    poses = load_motion_npz(TAKE1.with_suffix(".npz"))["poses"].astype(np.float64)[::3]
    mirrored = layout.mirror_poses(poses)
    rt, rtm = Retargeter(robot), Retargeter(robot)
    a = np.array([rt(p) for p in poses])
    b = np.array([rtm(p) for p in mirrored])
    names = list(robot.joint_names)
    seen = set()
    for jl, jr, k in pairs:
        ql, qr_m = a[:, names.index(jl.name)], b[:, names.index(jr.name)]
        np.testing.assert_allclose(qr_m, k * (ql - jl.offset_rad) + jr.offset_rad, atol=1e-9, err_msg=jr.name)
        if isinstance(jl.source, DirectionSource):
            seen.add(jl.source.quantity)
    assert {"shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow"} <= seen
