"""retarget_robot.kinematics: FK against yourdfpy's own FK, Jacobians against finite differences."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
import yourdfpy  # a dependency (pyproject): the reference FK; these tests must run, not skip

from speechact.errors import InputError
from speechact.retarget_robot.kinematics import Chain

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE_URDF = ROOT / "config" / "robots" / "urdf" / "upper_body.urdf"
EPS64 = float(np.finfo(np.float64).eps)

# Odd origins (rpy on every joint), fixed joints before, between and after the moving ones, an
# unnormalised axis, a continuous and a prismatic joint: what a hand-written URDF may hold.
ODD_URDF = """<?xml version="1.0"?>
<robot name="odd_chain">
  <link name="base"/><link name="mount"/><link name="a"/><link name="b"/><link name="b_fixed"/>
  <link name="c"/><link name="d"/><link name="e"/><link name="tip"/><link name="side"/>
  <joint name="mount_fixed" type="fixed"><parent link="base"/><child link="mount"/>
    <origin xyz="0.1 -0.05 0.3" rpy="0.2 -0.1 0.4"/></joint>
  <joint name="j1" type="revolute"><parent link="mount"/><child link="a"/>
    <origin xyz="0 0.02 0.01" rpy="0.3 0 -0.2"/><axis xyz="0 2 0"/>
    <limit lower="-1" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j2" type="continuous"><parent link="a"/><child link="b"/>
    <origin xyz="0.01 0 -0.05" rpy="0 0.5 0"/><axis xyz="1 1 0"/></joint>
  <joint name="between" type="fixed"><parent link="b"/><child link="b_fixed"/>
    <origin xyz="0 0.03 -0.1" rpy="0.1 0.2 0.3"/></joint>
  <joint name="j3" type="prismatic"><parent link="b_fixed"/><child link="c"/>
    <origin xyz="0 0 -0.02" rpy="0 0 0.7"/><axis xyz="0 0 1"/>
    <limit lower="-0.05" upper="0.05" effort="1" velocity="1"/></joint>
  <joint name="j4" type="revolute"><parent link="c"/><child link="d"/>
    <origin xyz="0.02 0 -0.15" rpy="-0.4 0.1 0"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j5" type="revolute"><parent link="d"/><child link="e"/>
    <origin xyz="0 0 -0.12" rpy="0 0 0"/><axis xyz="0.3 -0.4 0.5"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="tip_fixed" type="fixed"><parent link="e"/><child link="tip"/>
    <origin xyz="0 0.01 -0.08" rpy="0.2 0 0"/></joint>
  <joint name="side_j" type="revolute"><parent link="base"/><child link="side"/>
    <origin xyz="0 -0.2 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>
"""
ODD_LINKS = ("mount", "a", "b_fixed", "c", "d", "tip")


def load_yourdfpy(text: str):
    return yourdfpy.URDF.load(
        io.StringIO(text), build_scene_graph=True, load_meshes=False, build_collision_scene_graph=False
    )


def fk_bound(chain: Chain, scale_m: float) -> float:
    """float64 bound for two FK computations of one point: each joint adds a few 3x3 products
    (3-term dot products, sqrt(3) u relative each) and a rotation built from sin/cos (a few u);
    K = 8 covers both computations and the growth through the chain (see tests/model/tolerance.py)."""
    return 8.0 * (chain.n + 3) * math.sqrt(3.0) * EPS64 * scale_m


def random_q(chain: Chain, rng: np.random.Generator, k: int) -> np.ndarray:
    lo = np.where(np.isfinite(chain.lower), chain.lower, -math.pi)
    hi = np.where(np.isfinite(chain.upper), chain.upper, math.pi)
    return rng.uniform(lo, hi, size=(k, chain.n))


def reference_points(urdf, chain: Chain, q: np.ndarray, links) -> np.ndarray:
    out = np.empty((len(q), len(links), 3))
    rots = np.empty((len(q), len(links), 3, 3))
    for i, qi in enumerate(q):
        urdf.update_cfg(dict(zip(chain.joint_names, qi)))
        for k, link in enumerate(links):
            t = urdf.get_transform(link, chain.base)
            out[i, k], rots[i, k] = t[:3, 3], t[:3, :3]
    return out, rots


def test_fk_matches_yourdfpy_on_an_odd_chain():
    urdf = load_yourdfpy(ODD_URDF)
    chain = Chain(urdf, "base", "tip", ODD_LINKS)
    assert chain.joint_names == ("j1", "j2", "j3", "j4", "j5")
    assert np.isinf(chain.lower[1]) and chain.lower[2] == -0.05
    q = random_q(chain, np.random.default_rng(0), 50)
    ref, ref_rot = reference_points(urdf, chain, q, ODD_LINKS)
    got = chain.points(q)
    assert np.abs(got - ref).max() <= fk_bound(chain, 1.0)
    # the joint frames' rotations too (the link after each moving joint)
    rs, _ = chain.frames(q)
    for k, link in ((0, "a"), (3, "d"), (4, "e")):
        _, rot = reference_points(urdf, chain, q[:5], (link,))
        assert np.abs(rs[:5, k] - rot[:, 0]).max() <= fk_bound(chain, 1.0)


def test_fk_matches_yourdfpy_on_the_example_urdf_for_both_arms():
    from speechact.retarget_robot.urdf import load_urdf

    model = load_urdf(EXAMPLE_URDF)  # the project's own records (what a description loads)
    ref_urdf = yourdfpy.URDF.load(
        str(EXAMPLE_URDF), build_scene_graph=True, load_meshes=False, build_collision_scene_graph=False
    )
    rng = np.random.default_rng(1)
    for side in ("l", "r"):
        links = (f"{side}_shoulder_link", f"{side}_forearm_link", f"{side}_hand_link")
        for source in (model, ref_urdf):
            chain = Chain(source, model.root, links[-1], links)
            assert chain.joint_names == tuple(
                f"{side}_{n}" for n in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow")
            )
            q = random_q(chain, rng, 40)
            ref, _ = reference_points(ref_urdf, chain, q, links)
            got = chain.points(q)
            assert np.abs(got - ref).max() <= fk_bound(chain, 1.0)
            # angles stored as float32 (a recording's frames) move a point by at most
            # sum |q| eps32 / 2 times the arm's reach (0.3 m): the float32 bound
            q32 = q.astype(np.float32).astype(np.float64)
            got32 = chain.points(q32)
            bound32 = chain.n * math.pi * float(np.finfo(np.float32).eps) / 2 * 0.3
            assert np.abs(got32 - ref).max() <= bound32


def test_batch_equals_single_frames():
    chain = Chain(load_yourdfpy(ODD_URDF), "base", "tip", ODD_LINKS)
    q = random_q(chain, np.random.default_rng(2), 12).reshape(3, 4, chain.n)
    x, jac = chain.point_jacobians(q)
    assert x.shape == (3, 4, len(ODD_LINKS), 3) and jac.shape == (3, 4, len(ODD_LINKS), 3, chain.n)
    for i in range(3):
        for k in range(4):
            x1, j1 = chain.point_jacobians(q[i, k])
            np.testing.assert_array_equal(x1, chain.points(q[i, k]))
            assert np.abs(x1 - x[i, k]).max() <= fk_bound(chain, 1.0)
            assert np.abs(j1 - jac[i, k]).max() <= fk_bound(chain, 1.0)


@pytest.mark.parametrize("text,base,tip,links", [(ODD_URDF, "base", "tip", ODD_LINKS)])
def test_jacobian_matches_central_differences(text, base, tip, links):
    chain = Chain(load_yourdfpy(text), base, tip, links)
    h = 1e-6
    for q in random_q(chain, np.random.default_rng(3), 20):
        _, jac = chain.point_jacobians(q)
        fd = np.empty_like(jac)
        for k in range(chain.n):
            d = np.zeros(chain.n)
            d[k] = h
            fd[..., k] = (chain.points(q + d) - chain.points(q - d)) / (2 * h)
        # central differences: truncation h^2 |x'''| / 6 (|x'''| <= ~1 m for these lengths)
        # plus rounding ~ eps64 / h per point: both far below 1e-8
        assert np.abs(jac - fd).max() < 1e-8
    # a link before every moving joint does not move: its Jacobian is 0
    assert np.all(jac[..., 0, :, :] == 0.0)


def test_jacobian_columns_of_joints_after_a_link_are_zero():
    chain = Chain(load_yourdfpy(ODD_URDF), "base", "tip", ODD_LINKS)
    _, jac = chain.point_jacobians(random_q(chain, np.random.default_rng(4), 1)[0])
    # link "b_fixed" comes after j1, j2 only
    assert np.all(jac[2, :, 2:] == 0.0) and np.abs(jac[2, :, :2]).max() > 0


def test_chain_errors_name_the_link_or_joint():
    urdf = load_yourdfpy(ODD_URDF)
    with pytest.raises(InputError, match="'nope' does not exist"):
        Chain(urdf, "base", "nope")
    with pytest.raises(InputError, match="not below link 'a'"):
        Chain(urdf, "a", "side")
    with pytest.raises(InputError, match="'side' is not on the chain"):
        Chain(urdf, "base", "tip", ("a", "side"))
    floating = ODD_URDF.replace('name="j4" type="revolute"', 'name="j4" type="floating"')
    with pytest.raises(InputError, match="'j4': type 'floating' is not supported"):
        Chain(load_yourdfpy(floating), "base", "tip")


def test_the_example_urdf_arms_are_the_assumed_arm_of_the_direction_mapping():
    """FK of the example URDF = ``retarget.arm_rotation`` (SMPL-X axes -> REP 103), both arms:
    what lets benchmarks compare the direction mapping and IK on it (and reuse robot_fidelity)."""
    from speechact.retarget_robot.ik import SMPL_TO_REP103
    from speechact.retarget_robot.retarget import MIRROR_X, arm_rotation
    from speechact.retarget_robot.urdf import load_urdf

    model = load_urdf(EXAMPLE_URDF)
    down = np.array([0.0, -1.0, 0.0])
    rng = np.random.default_rng(5)
    for side, mirror in (("l", np.eye(3)), ("r", MIRROR_X)):
        links = (f"{side}_shoulder_link", f"{side}_forearm_link", f"{side}_hand_link")
        chain = Chain(model, model.root, links[-1], links)
        for q in random_q(chain, rng, 30):
            s, e, w = chain.points(q)
            r_upper, r_fore = arm_rotation(*q)
            u = SMPL_TO_REP103 @ mirror @ r_upper @ down
            f = SMPL_TO_REP103 @ mirror @ r_fore @ down
            np.testing.assert_allclose((e - s) / np.linalg.norm(e - s), u, atol=1e-12)
            np.testing.assert_allclose((w - e) / np.linalg.norm(w - e), f, atol=1e-12)
