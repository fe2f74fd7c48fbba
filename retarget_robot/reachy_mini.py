"""SMPL-X frame -> Reachy Mini command: head pose, body yaw, antennas (NumPy, no I/O).

Reachy Mini (Pollen Robotics) is a head on a Stewart platform (6 motors: a 6-DOF head pose), a
body that turns about the vertical (body yaw) and two antennas. Its SDK (``reachy-mini``) takes a
head pose as a 4x4 matrix in the robot's world frame (x forward, y left, z up, metres; rotation
from extrinsic x-y-z Euler angles roll, pitch, yaw: the SDK's ``utils.create_head_pose``), the
body yaw (rad) and the antennas ``[right, left]`` (rad).

Command axes (``AXES``): the coordinates the safety filter (``retarget_robot.safety``) limits,
ramps and eases, one value each:

    head_x_cm, head_y_cm, head_z_cm     head translation offset (cm, world frame)
    head_roll_rad, head_pitch_rad       head roll and pitch (signs below)
    head_yaw_rad                        head yaw RELATIVE to the body (the SDK limits the
                                        difference: a box in these axes is its limit exactly)
    body_yaw_rad                        body yaw
    right_antenna_rad, left_antenna_rad

The filter's field names say ``rad``; for the three translations the unit is the centimetre
(its neutral tolerance of 0.02 is then 0.2 mm: ten times the daemon's forward-kinematics error,
which the shutdown's "at neutral" check reads back; in mm that check never passed).
``command_pose`` turns a command into the SDK's arguments (world head yaw = body yaw + relative
yaw), ``axes_from_state`` turns the daemon's present head pose and joints back into axes (the
start-up ramp starts from there).

Mapping (``ReachyMiniMapper``), per frame, deterministic, no state:

- Head orientation = the SMPL-X neck and head rotations composed (the head relative to the
  upper spine, Spine3), in Reachy's axes (SMPL-X: x left, y up, z forward -> Reachy: x forward,
  y left, z up, a proper rotation), decomposed like the SDK (extrinsic xyz): pitch > 0 nods down,
  yaw > 0 turns the face to the left, roll > 0 tilts the head toward the right shoulder, as the
  human does. Each angle is softly saturated (``soft_limit``: slope 1 at
  neutral, never beyond the mapping range ``MAP_RANGE``, continuous and smooth).
- Body yaw = the yaw of the spine (Spine1-3 composed, relative to the pelvis), same axes.
- Head translation = the spine's lean: the tip of a ``LEAN_ARM_CM`` spine turned by the spine's
  rotation, minus its rest position (leaning forward moves the head forward and a little down).
- Antennas: how much the person is speaking. Level s = the frame's ``speech_prob`` (the voice
  activity detector), else its ``mouth_open`` (the face stage), else 0; both antennas tilt
  further from vertical by ``ANTENNA_SPREAD_RAD * s`` (right more negative, left more positive:
  the sense of the SDK's own neutral offset): they spread while the person talks and come back
  in silence. The safety filter smooths the syllable rate of ``mouth_open``.

Non-finite inputs give NaN for the axes that depend on them (the filter holds those).

Limits (``LIMITS``) and where they come from:

- head pitch / roll +-40 deg, body yaw +-160 deg, head yaw at most 65 deg from the body yaw:
  the SDK's documented safety limits ("Core concepts & architecture", Safety limits table) and
  its kinematics (``reachy_mini/kinematics/analytical_kinematics.py``, ``max_relative_yaw =
  deg2rad(65)``, ``max_body_yaw = deg2rad(160)``, reachy-mini 1.13.0).
- antennas +-3.1 rad: the SDK's sleep pose holds them at +-3.05 rad
  (``SLEEP_ANTENNAS_JOINT_POSITIONS`` in ``reachy_mini/reachy_mini.py``); its neutral
  (``INIT_ANTENNAS_JOINT_POSITIONS``) is [-0.1745, 0.1745].
- translations: not documented by the SDK. The box is the SDK's analytical IK's solvable range
  that we probed (x, y within +-15 mm stay solvable with +-30 deg of roll and pitch; z above 0
  does not), widened only to contain the SDK's sleep pose (``SLEEP_HEAD_POSE``: x -21 mm,
  z -44 mm; read back from the daemon at sleep: x -15 mm, z -50 mm), so that the start-up ramp
  can begin from a sleeping robot. The mapping itself stays in the narrower ``MAP_RANGE``.
- velocities and accelerations: our own conservative choice (no SDK figure); the head moves at
  most 3 rad/s, the body 2 rad/s, the antennas 6 rad/s, the head's offset 10 cm/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from speechact.model.body import layout
from speechact.retarget_robot.description import SafetyConfig


@dataclass(frozen=True)
class Axis:
    """One command axis, with the safety filter's field names (cm for the translations)."""

    name: str
    min_rad: float
    max_rad: float
    max_velocity_rad_s: float
    max_acceleration_rad_s2: float
    neutral_rad: float = 0.0


_DEG = math.pi / 180.0
ANTENNA_NEUTRAL_RAD = 0.1745  # the SDK's INIT_ANTENNAS_JOINT_POSITIONS = [-0.1745, 0.1745]

# Tunables (units in the names).
LEAN_ARM_CM = 3.0  # the robot's "spine": how far the head moves per unit of the human's lean
ANTENNA_SPREAD_RAD = 0.6  # antennas turn out this far at full speech level
HEAD_GAIN = 1.0  # human head angle -> robot head angle
BODY_GAIN = 1.0  # human spine yaw -> body yaw

LIMITS: tuple[Axis, ...] = (
    Axis("head_x_cm", -2.5, 1.5, 10.0, 100.0),
    Axis("head_y_cm", -1.5, 1.5, 10.0, 100.0),
    Axis("head_z_cm", -5.5, 0.5, 10.0, 100.0),
    Axis("head_roll_rad", -40 * _DEG, 40 * _DEG, 3.0, 30.0),
    Axis("head_pitch_rad", -40 * _DEG, 40 * _DEG, 3.0, 30.0),
    Axis("head_yaw_rad", -65 * _DEG, 65 * _DEG, 3.0, 30.0),
    Axis("body_yaw_rad", -160 * _DEG, 160 * _DEG, 2.0, 15.0),
    Axis("right_antenna_rad", -3.1, 3.1, 6.0, 60.0, -ANTENNA_NEUTRAL_RAD),
    Axis("left_antenna_rad", -3.1, 3.1, 6.0, 60.0, ANTENNA_NEUTRAL_RAD),
)
AXES: tuple[str, ...] = tuple(a.name for a in LIMITS)
X, Y, Z, ROLL, PITCH, YAW, BODY, R_ANT, L_ANT = range(len(AXES))

# What the mapping produces (inside LIMITS, with a margin): (min, max) per axis.
MAP_RANGE: dict[str, tuple[float, float]] = {
    "head_x_cm": (-1.0, 1.0),
    "head_y_cm": (-1.0, 1.0),
    "head_z_cm": (-1.0, 0.0),
    "head_roll_rad": (-30 * _DEG, 30 * _DEG),
    "head_pitch_rad": (-30 * _DEG, 30 * _DEG),
    "head_yaw_rad": (-55 * _DEG, 55 * _DEG),
    "body_yaw_rad": (-60 * _DEG, 60 * _DEG),
    "right_antenna_rad": (-ANTENNA_NEUTRAL_RAD - ANTENNA_SPREAD_RAD, -ANTENNA_NEUTRAL_RAD),
    "left_antenna_rad": (ANTENNA_NEUTRAL_RAD, ANTENNA_NEUTRAL_RAD + ANTENNA_SPREAD_RAD),
}

# Safety settings: as the servo robots' defaults, with time for the longest ease (a sleeping
# robot's head 50 mm down, antennas folded at +-3.05 rad) at the ease speed.
SAFETY = SafetyConfig(
    watchdog_ms=300.0,
    startup_ramp_s=1.5,
    ease_speed_fraction=0.3,
    shutdown_timeout_s=8.0,
    neutral_tolerance_rad=0.02,
)

# SMPL-X (x left, y up, z forward) -> Reachy (x forward, y left, z up): rows are Reachy's axes.
SMPLX_TO_REACHY = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

_NECK, _HEAD = layout.JOINT_INDEX["Neck"], layout.JOINT_INDEX["Head"]
_SPINE = tuple(layout.JOINT_INDEX[n] for n in ("Spine1", "Spine2", "Spine3"))


def neutral() -> np.ndarray:
    """The neutral command (the SDK's init pose: head centred, antennas at +-0.1745 rad)."""
    return np.array([a.neutral_rad for a in LIMITS])


def soft_limit(x: np.ndarray, neutral_v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Smooth saturation into [lo, hi]: slope 1 at ``neutral_v``, tanh toward each end.

    Continuous with a continuous derivative; an end equal to the neutral value is a hard stop
    on that side (nothing goes past it)."""
    x = np.asarray(x, dtype=np.float64)
    up = np.maximum(hi - neutral_v, 0.0)
    dn = np.maximum(neutral_v - lo, 0.0)
    d = x - neutral_v
    with np.errstate(divide="ignore", invalid="ignore"):
        above = np.where(up > 0, up * np.tanh(d / np.where(up > 0, up, 1.0)), 0.0)
        below = np.where(dn > 0, -dn * np.tanh(-d / np.where(dn > 0, dn, 1.0)), 0.0)
    out = neutral_v + np.where(d >= 0, above, below)
    return np.where(np.isfinite(x), out, np.nan)


def _to_reachy(r: np.ndarray) -> np.ndarray:
    return SMPLX_TO_REACHY @ r @ SMPLX_TO_REACHY.T


def aa_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for one axis-angle vector (3,) -> (3, 3) (a few microseconds; SciPy's
    Rotation object costs tens of microseconds per call, five calls per frame)."""
    theta = math.sqrt(float(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))
    if theta < 1e-12:
        x, y, z = v
        return np.array([[1.0, -z, y], [z, 1.0, -x], [-y, x, 1.0]])
    x, y, z = v / theta
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k)


def euler_xyz(r: np.ndarray) -> np.ndarray:
    """Extrinsic x-y-z angles (roll, pitch, yaw) of a rotation, the SDK's convention
    (``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, as scipy's ``from_euler("xyz", ...)``)."""
    pitch = math.asin(min(max(-float(r[2, 0]), -1.0), 1.0))
    return np.array([math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])])


def matrix_xyz(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """The rotation of extrinsic x-y-z angles: ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


class ReachyMiniMapper:
    """Frames -> command axes (``AXES`` order, before safety). See the module docstring."""

    axis_names = AXES

    def __init__(self) -> None:
        self.neutral = neutral()
        self._lo = np.array([MAP_RANGE[a][0] for a in AXES])
        self._hi = np.array([MAP_RANGE[a][1] for a in AXES])

    def __call__(
        self,
        poses: np.ndarray,
        *,
        speech_prob: float | None = None,
        mouth_open: float | None = None,
    ) -> np.ndarray:
        """One frame's raw command: poses (165,) axis-angle (BEAT2 layout) -> (9,) axes."""
        p = np.asarray(poses, dtype=np.float64).reshape(layout.NUM_JOINTS, 3)
        raw = np.full(len(AXES), np.nan)
        head_ok = np.isfinite(p[[_NECK, _HEAD]]).all()
        spine_ok = np.isfinite(p[list(_SPINE)]).all()
        if head_ok:
            head = _to_reachy(aa_to_matrix(p[_NECK]) @ aa_to_matrix(p[_HEAD]))
            raw[[ROLL, PITCH, YAW]] = HEAD_GAIN * euler_xyz(head)
        if spine_ok:
            r = np.eye(3)
            for j in _SPINE:
                r = r @ aa_to_matrix(p[j])
            spine = _to_reachy(r)
            raw[BODY] = BODY_GAIN * euler_xyz(spine)[2]
            tip = spine @ np.array([0.0, 0.0, 1.0])  # the spine's up direction, Reachy axes
            raw[[X, Y, Z]] = LEAN_ARM_CM * (tip - np.array([0.0, 0.0, 1.0]))
        level = speech_prob if speech_prob is not None else mouth_open
        level = 0.0 if level is None else float(level)
        if np.isfinite(level):
            s = min(max(level, 0.0), 1.0)
            raw[R_ANT] = -ANTENNA_NEUTRAL_RAD - ANTENNA_SPREAD_RAD * s
            raw[L_ANT] = ANTENNA_NEUTRAL_RAD + ANTENNA_SPREAD_RAD * s
        return soft_limit(raw, self.neutral, self._lo, self._hi)

    def frame(self, frame) -> np.ndarray:
        """The command for a ``MotionFrame``; any failure gives NaN (= hold)."""
        try:
            with np.errstate(all="ignore"):
                return self(frame.poses, speech_prob=frame.speech_prob, mouth_open=frame.mouth_open)
        except Exception:
            return np.full(len(AXES), np.nan)


def command_pose(q: np.ndarray) -> tuple[np.ndarray, list[float], float]:
    """Command axes -> the SDK's ``set_target`` arguments: (4x4 head pose in the world frame,
    metres; antennas [right, left] rad; body yaw rad). The world head yaw is body + relative yaw."""
    q = np.asarray(q, dtype=np.float64)
    pose = np.eye(4)
    pose[:3, :3] = matrix_xyz(q[ROLL], q[PITCH], q[BODY] + q[YAW])
    pose[:3, 3] = q[[X, Y, Z]] / 100.0
    return pose, [float(q[R_ANT]), float(q[L_ANT])], float(q[BODY])


def axes_from_state(head_pose: np.ndarray, body_yaw_rad: float, antennas_rad) -> np.ndarray:
    """The daemon's present state (4x4 head pose in the world frame, body yaw, antennas [right,
    left]) -> command axes (the inverse of ``command_pose``; relative yaw wrapped to +-pi)."""
    m = np.asarray(head_pose, dtype=np.float64).reshape(4, 4)
    roll, pitch, yaw = euler_xyz(m[:3, :3])
    rel = (yaw - body_yaw_rad + math.pi) % (2 * math.pi) - math.pi
    x, y, z = m[:3, 3] * 100.0
    right, left = (float(a) for a in antennas_rad)
    return np.array([x, y, z, roll, pitch, rel, body_yaw_rad, right, left], dtype=np.float64)
