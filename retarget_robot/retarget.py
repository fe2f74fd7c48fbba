"""SMPL-X pose -> robot joint angles (NumPy). Two mappings, both per frame.

Frames. SMPL-X world and rest frames: x = the body's left, y = up, z = forward. In the rest
pose (a T-pose) every joint's frame is aligned with these axes, so a joint's local rotation
(its axis-angle in ``poses``) is expressed in axes parallel to the world's when the parents
are at rest; a chain of local rotations composes parent first: ``R = R_parent @ R_child``.

1. Rotation mapping (``RotationSource``): compose the local rotations of a parent-to-child
   chain (``[Neck, Head]`` combines neck and head into the robot's neck: the head's rotation
   relative to the upper spine, Spine3), decompose into intrinsic Euler angles in the joint's
   ``order`` (e.g. YXZ = pan, then tilt, then roll) and take the component about ``axis``.
   With YXZ on [Neck, Head]: Y > 0 turns the face to the body's left, X > 0 nods down, Z > 0
   brings the right ear toward the right shoulder. Jaw X > 0 opens the mouth.
   Mouth: a joint whose source is the jaw's opening (``rotation: [Jaw]``, ``axis: X``) follows
   the frame's mouth openness instead when the frame has one (``mouth_open`` in [0, 1] from the
   face stage, ``speechact.model.face_live``: normalised to the speaker, closed in silence; the
   model's jaw barely moves): source = ``mouth_open * MOUTH_OPEN_FULL_JAW_RAD``, a jaw angle, so
   a description's jaw scale keeps its meaning.

2. Direction mapping (``DirectionSource``) for arms, from the upper-arm and forearm directions
   in the torso frame = the global orientation of Spine3 (pelvis, spine 1-3 local rotations
   composed). The right arm is mirrored (x -> -x) into the left arm's frame, so one set of
   definitions serves both sides.

   Relative to the rest pose: a segment's direction is its rest direction turned by the pose's
   rotations (collar and shoulder for the upper arm, then the elbow for the forearm), with the
   rest directions of both arms made mirror images of each other (the mean of the left arm's
   and the mirrored right arm's, from the body model's rest skeleton). The bundled body's rest
   skeleton is not left/right symmetric (its left elbow sits 31 mm lower): read from joint
   positions, the zero pose gave l_elbow 22.7 deg against r_elbow 6.9 deg. With symmetric rest
   directions, mirrored human poses give exactly mirrored robot angles.
   The robot arm assumed (rest: hanging straight down, -y):

       R_arm = Rx(-pitch) @ Rz(roll) @ Ry(yaw) @ Rx(-elbow)

   - shoulder_pitch: > 0 raises the arm forward (0 = down, pi/2 = straight ahead);
   - shoulder_roll: > 0 raises it sideways, away from the body;
   - shoulder_yaw: rotation about the upper arm that turns the elbow's bending plane
     (0 = the forearm bends forward when the arm hangs);
   - elbow: the angle between upper arm and forearm (0 = straight, > 0 flexed).

   With u = unit(elbow - shoulder), f = unit(wrist - elbow) in the (mirrored) torso frame:
   roll = asin(u_x), pitch = atan2(u_z, -u_y), elbow = acos(u . f), and yaw from f in the
   upper-arm frame after pitch and roll. Near singular poses these angles are undefined:
   pitch when the arm points straight sideways (cos roll -> 0), yaw when the elbow is straight
   (sin elbow -> 0). There the new value is blended with the previous frame's value by a
   smooth weight that falls to 0 (hold) at the singularity, and angles are unwrapped against
   the previous frame, so the output never jumps by 2 pi or flips sides.

3. Inverse kinematics (opt-in per arm, a description's ``ik:`` section; needs its ``urdf:``):
   the same upper-arm and forearm directions, turned into the URDF base link's axes (REP 103:
   x forward, y left, z up), are matched by the robot's own kinematics, with the hand position
   scaled to the robot's size (``retarget_robot.ik``: damped least squares within the joint
   limits, warm-started from the previous frame). No assumed joint layout: any URDF arm whose
   chain runs from the torso link through shoulder and elbow to the wrist. The solved angles are
   the URDF's, which are the servos' (sign 1, scale 1, offset 0), and go through the safety
   filter like every other joint.

A frame whose inputs are not finite gives NaN for the joints that depend on them: the safety
filter holds the last safe command for those.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from speechact.model.body import layout
from speechact.retarget_robot.description import DirectionSource, Robot, RotationSource
from speechact.retarget_robot.ik import SMPL_TO_REP103, ArmIk, IkResult

TORSO_CHAIN = ("Pelvis", "Spine1", "Spine2", "Spine3")
ARM_JOINTS = {
    "left": ("L_Shoulder", "L_Elbow", "L_Wrist"),
    "right": ("R_Shoulder", "R_Elbow", "R_Wrist"),
}
# The local rotations that turn each arm's segments, from the torso (Spine3) down.
ARM_CHAINS = {
    "left": (("L_Collar", "L_Shoulder"), "L_Elbow"),
    "right": (("R_Collar", "R_Shoulder"), "R_Elbow"),
}
# Below these, pitch (cos roll) and yaw (sin elbow) fade to "hold the previous value".
PITCH_SINGULAR_BAND = np.sin(np.deg2rad(12.0))
YAW_SINGULAR_BAND = np.sin(np.deg2rad(12.0))
MIRROR_X = np.diag([-1.0, 1.0, 1.0])
_ZERO3, _EYE3 = np.zeros(3), np.eye(3)
# The jaw angle a fully open mouth (mouth_open = 1) stands for: a wide speaking opening.
MOUTH_OPEN_FULL_JAW_RAD = 0.3


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def arm_rotation(pitch: float, roll: float, yaw: float, elbow: float) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics of the assumed arm: (upper-arm rotation, forearm rotation), left-arm frame.

    The upper arm points along ``R_upper @ (0, -1, 0)``, the forearm along ``R_fore @ (0, -1, 0)``.
    """
    r_upper = _rx(-pitch) @ _rz(roll) @ _ry(yaw)
    return r_upper, r_upper @ _rx(-elbow)


class ArmState:
    """The previous frame's arm angles (for unwrapping and holding through singularities)."""

    def __init__(self) -> None:
        self.pitch = 0.0
        self.yaw = 0.0


def arm_angles(
    shoulder: np.ndarray,
    elbow: np.ndarray,
    wrist: np.ndarray,
    torso: np.ndarray,
    *,
    mirror: bool,
    state: ArmState,
) -> dict[str, float]:
    """Shoulder pitch/roll/yaw and elbow (rad) of one arm; see the module docstring.

    shoulder, elbow, wrist: (3,) world positions (m). torso: (3, 3) torso-to-world rotation.
    mirror: True for the right arm. Updates ``state``. Returns NaN values when the positions
    are not finite or a segment has zero length.
    """
    nan = {"shoulder_pitch": np.nan, "shoulder_roll": np.nan, "shoulder_yaw": np.nan, "elbow": np.nan}
    with np.errstate(invalid="ignore", over="ignore"):
        u = torso.T @ (elbow - shoulder)
        f = torso.T @ (wrist - elbow)
    if mirror:
        u, f = MIRROR_X @ u, MIRROR_X @ f
    nu, nf = np.linalg.norm(u), np.linalg.norm(f)
    if not (np.isfinite(nu) and np.isfinite(nf)) or nu < 1e-6 or nf < 1e-6:
        return nan
    u, f = u / nu, f / nf
    roll = float(np.arcsin(np.clip(u[0], -1.0, 1.0)))
    w_pitch = float(np.hypot(u[1], u[2]))  # = cos(roll)
    pitch_raw = float(np.arctan2(u[2], -u[1]))
    pitch = state.pitch + _smoothstep(w_pitch / PITCH_SINGULAR_BAND) * _wrap(pitch_raw - state.pitch)
    elbow_rad = float(np.arccos(np.clip(np.dot(u, f), -1.0, 1.0)))
    # Forearm in the upper-arm frame after pitch and roll: (sin yaw sin e, -cos e, cos yaw sin e).
    f_local = (_rx(-pitch) @ _rz(roll)).T @ f
    w_yaw = float(np.hypot(f_local[0], f_local[2]))  # = sin(elbow)
    yaw_raw = float(np.arctan2(f_local[0], f_local[2]))
    yaw = state.yaw + _smoothstep(w_yaw / YAW_SINGULAR_BAND) * _wrap(yaw_raw - state.yaw)
    state.pitch, state.yaw = pitch, yaw
    return {"shoulder_pitch": pitch, "shoulder_roll": roll, "shoulder_yaw": yaw, "elbow": elbow_rad}


def chain_rotation(local: np.ndarray, chain: tuple[str, ...]) -> np.ndarray:
    """Compose local rotations (55, 3, 3) along a parent-to-child chain of joint names."""
    r = np.eye(3)
    for name in chain:
        r = r @ local[layout.JOINT_INDEX[name]]
    return r


def euler_intrinsic(r: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles (rad) of a rotation matrix in ``order`` (e.g. "YXZ")."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock: scipy still returns a valid decomposition
        return Rotation.from_matrix(r).as_euler(order.upper())


def symmetric_rest_directions(rest) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per arm, (upper-arm, forearm) rest directions (unit, SMPL-X rest frame) made mirror images.

    ``rest``: a ``speechact.model.body.skeleton.Skeleton``. Each is the mean of the left arm's
    rest direction and the mirrored right arm's; the right arm gets the mirror image.
    """
    off = np.asarray(rest.offsets_m, dtype=np.float64)

    def unit(v: np.ndarray) -> np.ndarray:
        return v / np.linalg.norm(v)

    seg = {
        arm: tuple(unit(off[layout.JOINT_INDEX[n]]) for n in names[1:]) for arm, names in ARM_JOINTS.items()
    }
    upper = unit(seg["left"][0] + MIRROR_X @ seg["right"][0])
    fore = unit(seg["left"][1] + MIRROR_X @ seg["right"][1])
    return {"left": (upper, fore), "right": (MIRROR_X @ upper, MIRROR_X @ fore)}


class Retargeter:
    """One robot's mapping from an SMPL-X frame to its joint angles (servo rad, YAML order).

    Call with ``poses`` (165,). Arm directions come from the pose's rotations and the rest
    skeleton ``rest`` (a ``speechact.model.body.skeleton.Skeleton``; default: the bundled body's,
    ``default_skeleton()``), made left/right symmetric (see the module docstring). The arms in
    the description's ``ik:`` section (``robot.ik``) are solved by IK on its URDF (their angles
    stay within the joint limits; ``ik_results`` holds the last frame's solve per arm); the
    others by the direction mapping. The output is *before* the safety filter: it may exceed
    limits and may hold NaN.
    """

    def __init__(self, robot: Robot, rest=None) -> None:
        self.robot = robot
        self.joint_names = robot.joint_names
        self._rotation_keys: dict[tuple[tuple[str, ...], str], list[tuple[int, int]]] = {}
        self._direction: dict[str, list[tuple[int, str]]] = {}
        self._fixed: list[int] = []
        needed: set[str] = set()
        for i, j in enumerate(robot.joints):
            src = j.source
            if isinstance(src, RotationSource):
                self._rotation_keys.setdefault((src.joints, src.order), []).append((i, src.component))
                needed.update(src.joints)
            elif isinstance(src, DirectionSource):
                self._direction.setdefault(src.arm, []).append((i, src.quantity))
            else:
                self._fixed.append(i)
        self._ik = [_IkArm(robot, spec) for spec in getattr(robot, "ik", ()) or ()]
        for ik in self._ik:
            self._direction.pop(ik.arm, None)
        self.ik_results: dict[str, IkResult] = {}  # the last frame's solve per IK arm
        self._rest_dirs: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if self._direction or self._ik:
            needed.update(TORSO_CHAIN)
            for arm in [*self._direction, *(ik.arm for ik in self._ik)]:
                upper, elbow = ARM_CHAINS[arm]
                needed.update((*upper, elbow))
            if rest is None:
                from speechact.model.body.skeleton import default_skeleton

                rest = default_skeleton()
            self._rest_dirs = symmetric_rest_directions(rest)
        self._needed = np.array(sorted(layout.JOINT_INDEX[n] for n in needed), dtype=int)
        self._arm_state = {arm: ArmState() for arm in ARM_JOINTS}
        self._sign = np.array([j.sign for j in robot.joints])
        self._scale = np.array([j.scale for j in robot.joints])
        self._offset = np.array([j.offset_rad for j in robot.joints])
        self._neutral = np.array([j.neutral_rad for j in robot.joints])
        self._fixed_set = set(self._fixed)
        self._mouth = [  # jaw-opening joints: they follow the frame's mouth openness when it has one
            i
            for i, j in enumerate(robot.joints)
            if isinstance(j.source, RotationSource) and j.source.joints == ("Jaw",) and j.source.axis == "X"
        ]

    @property
    def needs_joint_positions(self) -> bool:
        """False: arm directions come from the pose's rotations and the rest skeleton."""
        return False

    def arm_segments(self, local: np.ndarray, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """(upper-arm, forearm) unit directions in the torso frame from local rotations (55, 3, 3)."""
        upper, elbow = ARM_CHAINS[arm]
        d_upper, d_fore = self._rest_dirs[arm]
        r_upper = chain_rotation(local, upper)
        r_fore = r_upper @ local[layout.JOINT_INDEX[elbow]]
        return r_upper @ d_upper, r_fore @ d_fore

    def reset(self) -> None:
        """Forget the previous frame (start of a new stream)."""
        self._arm_state = {arm: ArmState() for arm in ARM_JOINTS}
        for ik in self._ik:
            ik.solver.reset()
        self.ik_results = {}

    def source_angles(
        self, poses: np.ndarray, joints: np.ndarray | None = None, mouth_open: float | None = None
    ) -> np.ndarray:
        """The SMPL-X source angle of every robot joint (rad), before sign/scale/offset.

        ``joints`` (joint positions) is accepted for callers that still pass it and not used:
        arm directions come from the rotations (rest-relative). ``mouth_open``: the frame's
        mouth openness (``MotionFrame.mouth_open``); when given, the jaw-opening joints follow
        it (module docstring)."""
        poses = np.asarray(poses, dtype=np.float64).reshape(layout.NUM_JOINTS, 3)
        out = np.full(len(self.joint_names), np.nan)
        local = np.zeros((layout.NUM_JOINTS, 3, 3))
        sel = self._needed
        finite = np.isfinite(poses[sel]).all(axis=1)
        if len(sel):
            good = sel[finite]
            if len(good):
                local[good] = Rotation.from_rotvec(poses[good]).as_matrix()
            local[sel[~finite]] = np.nan
        for (chain, order), targets in self._rotation_keys.items():
            r = chain_rotation(local, chain)
            if not np.isfinite(r).all():
                continue
            e = euler_intrinsic(r, order)
            for i, comp in targets:
                out[i] = e[comp]
        if self._direction:
            torso = chain_rotation(local, TORSO_CHAIN)
            for arm, targets in self._direction.items():
                u, f = self.arm_segments(local, arm)
                if np.isfinite(torso).all() and np.isfinite(u).all() and np.isfinite(f).all():
                    # u, f are already in the torso frame: positions 0, u, u + f in it
                    state = self._arm_state[arm]
                    angles = arm_angles(_ZERO3, u, u + f, _EYE3, mirror=arm == "right", state=state)
                else:
                    angles = {q: np.nan for _, q in targets}
                for i, q in targets:
                    out[i] = angles[q]
        if mouth_open is not None and self._mouth:
            out[self._mouth] = float(mouth_open) * MOUTH_OPEN_FULL_JAW_RAD
        for ik in self._ik:
            # the chain's other joints at this frame's servo angles (their own sources), then solve
            other = ik.fixed_q.copy()
            for k, i in ik.other:
                other[k] = self._neutral[i] if i in self._fixed_set else self._servo(i, out[i])
            u, f = self.arm_segments(local, ik.arm)
            res = ik.solver(SMPL_TO_REP103 @ u, SMPL_TO_REP103 @ f, other)
            self.ik_results[ik.arm] = res
            out[ik.out_index] = res.q[ik.solved]
        return out

    def _servo(self, i: int, source: float) -> float:
        return float(self._sign[i] * self._scale[i] * source + self._offset[i])

    def __call__(
        self, poses: np.ndarray, joints: np.ndarray | None = None, mouth_open: float | None = None
    ) -> np.ndarray:
        """Joint angles (servo rad), YAML order: ``sign * scale * source + offset``; neutral if undriven."""
        src = self.source_angles(poses, joints, mouth_open)
        q = self._sign * self._scale * src + self._offset
        q[self._fixed] = self._neutral[self._fixed]
        return q

    def as_dict(self, q: np.ndarray) -> dict[str, float]:
        """``q`` (rad, in ``joint_names`` order) as {joint: rad} of Python floats."""
        return {n: float(v) for n, v in zip(self.joint_names, q)}


class _IkArm:
    """One arm of a description's ``ik:`` section: its solver and where its angles go."""

    def __init__(self, robot: Robot, spec) -> None:
        from speechact.retarget_robot.kinematics import Chain

        chain = Chain(robot.urdf, spec.base, spec.wrist, (spec.shoulder, spec.elbow, spec.wrist))
        index = {n: i for i, n in enumerate(robot.joint_names)}
        self.arm = spec.arm
        solved = np.array([n in spec.joints for n in chain.joint_names], dtype=bool)
        lower, upper = chain.lower.copy(), chain.upper.copy()
        q0 = np.zeros(chain.n)
        # URDF joints on the chain but not in the description stay at 0; the description's
        # other joints there move with their own sources (``other``: chain slot, output index)
        self.other: list[tuple[int, int]] = []
        for k, name in enumerate(chain.joint_names):
            if name not in index:
                continue
            j = robot.joints[index[name]]
            if solved[k]:
                lower[k], upper[k] = j.min_rad, j.max_rad
            else:
                self.other.append((k, index[name]))
            q0[k] = j.neutral_rad
        self.solved = solved
        self.out_index = np.array([index[n] for n in np.array(chain.joint_names)[solved]], dtype=int)
        self.fixed_q = np.zeros(chain.n)
        self.solver = ArmIk(
            chain, lower=lower, upper=upper, q_neutral=q0, weights=spec.weights, variable=solved
        )
