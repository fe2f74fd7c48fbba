"""Robot descriptions: ``config/robots/*.yaml`` -> frozen, validated dataclasses.

A description names the buses (a Dynamixel or Feetech chain on a serial port, or MIT-mode
motors on a CAN interface), the safety settings, and one entry per joint: which servo (bus, id, model), where
its angle comes from in the SMPL-X pose (``source``), how that angle maps to the servo
(``sign * scale * source + offset_rad``), and its limits and neutral angle. All angles are the
*servo's* angles in radians, 0 = the servo's centre tick (Dynamixel) or zero position (MIT).

YAML layout (every key is checked; an unknown key is an error naming the file, the joint and
the allowed keys)::

    name: my_robot
    models: {}                 # optional: extra actuator models, see retarget_robot.actuators
    buses:
      dxl: {kind: dynamixel, port: /dev/ttyUSB0, baud: 1000000, control_hz: 100}
    safety: {watchdog_ms: 300, startup_ramp_s: 1.5}
    defaults: {model: XM430-W350, max_velocity_rad_s: 3.0, max_acceleration_rad_s2: 30.0}
    joints:
      - {name: neck_pan, id: 1, min_rad: -1.4, max_rad: 1.4,
         source: {rotation: [Neck, Head], order: YXZ, axis: Y}}

Joint ``source`` forms (see ``retarget_robot.retarget`` for the frames):

- ``{rotation: [J1, J2, ...], order: YXZ, axis: Y}``: compose the local rotations of a
  parent-to-child chain of SMPL-X joints (``[Neck, Head]`` combines neck and head), decompose
  the result into intrinsic Euler angles in ``order`` and take the one about ``axis``.
- ``{direction: shoulder_pitch | shoulder_roll | shoulder_yaw | elbow, arm: left | right}``:
  arm angles from the upper-arm and forearm directions (joint positions).
- ``null``: not driven; the joint holds ``neutral_rad``.

Optional ``urdf:`` key (``retarget_robot.urdf``): a URDF file (path relative to the YAML) that
gives the kinematic chain, each joint's axis and its limits. Every YAML joint must be a
revolute (or continuous) joint of the URDF, by name; the URDF's joint angle is the servo's
angle. ``min_rad`` / ``max_rad`` may be left out (the URDF's are used) or narrow the URDF's; a
YAML limit wider than the URDF's, or a ``max_velocity_rad_s`` above the URDF's velocity limit,
is refused. The YAML keeps ids, servo models, sources, speeds, neutral and safety. Meshes are
not loaded (missing mesh files are fine)::

    urdf: urdf/upper_body.urdf

Optional ``ik:`` section (``retarget_robot.ik``; needs ``urdf:``): arms whose direction-source
joints are solved by inverse kinematics on the URDF chain instead of the direction mapping
(optional per arm: ``base:`` the torso link, default the URDF root; ``weights: {upper_arm: 1,
forearm: 1, hand: 0.5}``). IK joints keep sign 1, scale 1, offset_rad 0::

    ik:
      left:  {shoulder: l_shoulder_link, elbow: l_forearm_link, wrist: l_hand_link}
      right: {shoulder: r_shoulder_link, elbow: r_forearm_link, wrist: r_hand_link}

Optional ``collision:`` section (``retarget_robot.collision``; every key optional and checked,
lengths in metres, defaults from the SMPL-X rest skeleton): the self-collision guard's capsules
and margin (with a URDF the capsules come from its ``<collision>`` shapes and only ``enabled``,
``margin_m`` and ``ignore`` apply). The neutral pose must keep every checked pair ``margin_m``
apart (else an error)::

    collision:
      enabled: true            # false: no self-collision guard
      margin_m: 0.02           # the closest two non-adjacent links may come
      shoulder_width_m: 0.316  # between the shoulder joints
      torso: {width_m: 0.253, depth_m: 0.174, height_m: 0.459}  # chest width, spine diameter
      head: {radius_m: 0.082, neck_m: 0.164, neck_radius_m: 0.03, forward_m: 0.01}
      upper_arm: {length_m: 0.268, radius_m: 0.035}
      forearm: {length_m: 0.253, radius_m: 0.035}
      hand: {length_m: 0.175, radius_m: 0.035}
      ignore: [[l_hand, r_hand]]  # pairs of links not checked
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields
from pathlib import Path

from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.strict_yaml import load_yaml_file
from speechact.retarget_robot.actuators import (
    ACTUATOR_MODELS,
    MIT_REPLY_FORMATS,
    DynamixelModel,
    FeetechModel,
    MitModel,
    datasheet_limits,
)
from speechact.retarget_robot.dynamixel_table import BAUD_RATES, BUS_WATCHDOG_UNIT_MS
from speechact.retarget_robot.feetech_table import BAUD_RATES as FEETECH_BAUD_RATES

BUS_KINDS = ("dynamixel", "feetech", "can")
# Which actuator kind each bus kind drives.
BUS_ACTUATOR = {"dynamixel": "dynamixel", "feetech": "feetech", "can": "mit"}
EULER_AXES = "XYZ"
DIRECTION_QUANTITIES = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow")
ARMS = ("left", "right")


def _allowed(cls) -> list[str]:
    return [f.name for f in fields(cls) if f.init]


def _shown(value) -> str:
    """A wrong value as the user wrote it, short: ``the string '4.0'``, ``true (a boolean)``."""
    if isinstance(value, bool):
        return f"{str(value).lower()} (a boolean)"
    if isinstance(value, str):
        return f"the string {value[:40]!r}" + (" (a number in quotes?)" if _looks_numeric(value) else "")
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _looks_numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _is_number(value) -> bool:
    """A real number and nothing else: no bool (YAML ``true``/``yes``), no string such as "4.0"."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _finite(where: str, key: str, value, *, positive: bool = False, nonneg: bool = False) -> float:
    if not _is_number(value):
        raise InputError(f"{where}: key {key!r} must be a number, got {_shown(value)}")
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"{where}: key {key!r} must be finite, got {value!r}")
    if positive and not v > 0:
        raise InputError(f"{where}: key {key!r} must be > 0, got {value!r}")
    if nonneg and v < 0:
        raise InputError(f"{where}: key {key!r} must be >= 0, got {value!r}")
    return v


@dataclass(frozen=True)
class RotationSource:
    """Euler component ``axis`` of the composed local rotation of ``joints`` (intrinsic ``order``)."""

    joints: tuple[str, ...]
    order: str = "YXZ"
    axis: str = "Y"
    where: str = field(default="source", compare=False, repr=False)

    def __post_init__(self) -> None:
        w = self.where
        if not self.joints:
            raise InputError(f"{w}: key 'rotation' needs at least one SMPL-X joint")
        for name in self.joints:
            if name not in layout.JOINT_INDEX:
                raise InputError(
                    f"{w}: key 'rotation': SMPL-X joint {name!r} does not exist "
                    f"(e.g. Neck, Head, Jaw, L_Shoulder, L_Elbow, L_Wrist; see speechact.model.body.layout)"
                )
        for parent, child in zip(self.joints, self.joints[1:]):
            if layout.PARENTS[layout.JOINT_INDEX[child]] != layout.JOINT_INDEX[parent]:
                raise InputError(
                    f"{w}: key 'rotation': {child!r} is not the child of {parent!r}; "
                    "list a parent-to-child chain"
                )
        if sorted(self.order) != sorted(EULER_AXES):
            raise InputError(f"{w}: key 'order' must be a permutation of XYZ (e.g. YXZ), got {self.order!r}")
        if self.axis not in EULER_AXES:
            raise InputError(f"{w}: key 'axis' must be one of X, Y, Z, got {self.axis!r}")

    @property
    def component(self) -> int:
        """The index of ``axis`` in the Euler ``order``: which decomposed angle drives the joint."""
        return self.order.index(self.axis)


@dataclass(frozen=True)
class DirectionSource:
    """An arm angle from joint positions (see ``retarget_robot.retarget.arm_angles``)."""

    quantity: str
    arm: str
    where: str = field(default="source", compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.quantity not in DIRECTION_QUANTITIES:
            raise InputError(
                f"{self.where}: key 'direction' must be one of {list(DIRECTION_QUANTITIES)}, "
                f"got {self.quantity!r}"
            )
        if self.arm not in ARMS:
            raise InputError(f"{self.where}: key 'arm' must be one of {list(ARMS)}, got {self.arm!r}")


Source = RotationSource | DirectionSource | None


def parse_source(raw, where: str) -> Source:
    """A YAML ``source`` value -> a source object (None = not driven)."""
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise InputError(f"{where}: key 'source' must be a mapping or null, got {raw!r}")
    if "rotation" in raw:
        allowed = {"rotation", "order", "axis"}
        bad = sorted(set(raw) - allowed)
        if bad:
            raise InputError(f"{where}: source key {bad[0]!r} unknown; allowed: {sorted(allowed)}")
        joints = raw["rotation"]
        if isinstance(joints, str):
            joints = [joints]
        if not isinstance(joints, list) or not all(isinstance(j, str) for j in joints):
            raise InputError(f"{where}: key 'rotation' must be a list of SMPL-X joint names, got {joints!r}")
        return RotationSource(
            tuple(joints), str(raw.get("order", "YXZ")).upper(), str(raw.get("axis", "Y")).upper(), where
        )
    if "direction" in raw:
        allowed = {"direction", "arm"}
        bad = sorted(set(raw) - allowed)
        if bad:
            raise InputError(f"{where}: source key {bad[0]!r} unknown; allowed: {sorted(allowed)}")
        if "arm" not in raw:
            raise InputError(f"{where}: source 'direction' needs key 'arm' (left or right)")
        return DirectionSource(str(raw["direction"]), str(raw["arm"]), where)
    raise InputError(
        f"{where}: key 'source' needs 'rotation' or 'direction' (or null), got keys {sorted(raw)}"
    )


@dataclass(frozen=True)
class BusConfig:
    """One bus. Dynamixel, Feetech: ``port``, ``baud``. CAN: ``interface``, ``channel``, ``bitrate``.

    control_hz: rate of the control loop on this bus (frames are interpolated up to it).
    bus_watchdog_ms: Dynamixel Bus Watchdog (98), multiple of 20 ms, 0 = off: servos stop by
        themselves this long after the host goes quiet (Feetech servos have none).
    latency_timer_ms: the USB adapter's latency timer (FTDI default 16 ms; set 1 ms on Linux
        through /sys/bus/usb-serial/devices/ttyUSB*/latency_timer for fast loops); used for the
        status-packet timeout.
    read_every: read present positions every N control ticks.
    reply_timeout_ms: CAN: how long to wait for each tick's replies.
    motor_timeout_ms: CAN: the motors' own CAN timeout (set in the motor firmware with the vendor
        tool; the simulated motors honour it): a motor that hears no command for this long disables.
    timeout_ticks: CAN: missed replies in a row before a motor is reported silent.
    """

    name: str
    kind: str
    control_hz: float = 100.0
    port: str | None = None
    baud: int = 1_000_000
    bus_watchdog_ms: int = 100
    latency_timer_ms: float = 16.0
    read_every: int = 3
    interface: str | None = None
    channel: str | None = None
    bitrate: int = 1_000_000
    reply_timeout_ms: float = 5.0
    motor_timeout_ms: float = 200.0
    timeout_ticks: int = 3

    def __post_init__(self) -> None:
        w = f"bus {self.name!r}"
        for key in ("port", "interface"):
            v = getattr(self, key)
            if v is not None and not isinstance(v, str):
                raise InputError(f"{w}: key {key!r} must be a string, got {_shown(v)}")
        if self.kind not in BUS_KINDS:
            raise InputError(f"{w}: key 'kind' must be one of {list(BUS_KINDS)}, got {self.kind!r}")
        hz = _finite(w, "control_hz", self.control_hz, positive=True)
        if hz > 1000:
            raise InputError(f"{w}: key 'control_hz' must be <= 1000, got {self.control_hz}")
        if self.kind == "dynamixel":
            if self.baud not in BAUD_RATES.values():
                raise InputError(
                    f"{w}: key 'baud' must be one of {sorted(BAUD_RATES.values())}, got {self.baud}"
                )
            wd = int(self.bus_watchdog_ms)
            if wd < 0 or wd % BUS_WATCHDOG_UNIT_MS or wd > 127 * BUS_WATCHDOG_UNIT_MS:
                raise InputError(
                    f"{w}: key 'bus_watchdog_ms' must be 0 (off) or a multiple of 20 up to 2540, got {wd}"
                )
            _finite(w, "latency_timer_ms", self.latency_timer_ms, positive=True)
            if int(self.read_every) < 1:
                raise InputError(f"{w}: key 'read_every' must be >= 1, got {self.read_every}")
        elif self.kind == "feetech":
            if self.baud not in FEETECH_BAUD_RATES:
                raise InputError(
                    f"{w}: key 'baud' must be one of {list(FEETECH_BAUD_RATES)} (what scservo_sdk opens), "
                    f"got {self.baud}"
                )
            _finite(w, "latency_timer_ms", self.latency_timer_ms, positive=True)
            if int(self.read_every) < 1:
                raise InputError(f"{w}: key 'read_every' must be >= 1, got {self.read_every}")
        else:
            if not self.interface:
                raise InputError(f"{w}: key 'interface' is required for a CAN bus (e.g. socketcan)")
            if self.channel is None:
                raise InputError(f"{w}: key 'channel' is required for a CAN bus (e.g. can0)")
            _finite(w, "reply_timeout_ms", self.reply_timeout_ms, positive=True)
            _finite(w, "motor_timeout_ms", self.motor_timeout_ms, positive=True)
            if int(self.timeout_ticks) < 1:
                raise InputError(f"{w}: key 'timeout_ticks' must be >= 1, got {self.timeout_ticks}")

    @property
    def period_s(self) -> float:
        """One control period, in seconds (1 / ``control_hz``)."""
        return 1.0 / self.control_hz


@dataclass(frozen=True)
class SafetyConfig:
    """Safety filter settings shared by every bus of a robot.

    watchdog_ms: no frame for this long -> ease to neutral (resumes when frames return).
    startup_ramp_s: minimum duration of the start-up ramp from the present positions.
    ease_speed_fraction: ramps, watchdog and shutdown move at this fraction of each joint's
        velocity and acceleration limits.
    shutdown_timeout_s: shutdown stops easing after this long and disables torque anyway.
    neutral_tolerance_rad: "at neutral" means every joint within this of its neutral angle.
    """

    watchdog_ms: float = 300.0
    startup_ramp_s: float = 1.5
    ease_speed_fraction: float = 0.3
    shutdown_timeout_s: float = 4.0
    neutral_tolerance_rad: float = 0.02
    # The robot's self-collision model (``retarget_robot.collision.CollisionModel``), built from
    # the description's optional ``collision:`` section; None: no guard. Not a ``safety:`` key.
    collision: object = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        w = "safety"
        for key in ("watchdog_ms", "startup_ramp_s", "shutdown_timeout_s", "neutral_tolerance_rad"):
            object.__setattr__(self, key, _finite(w, key, getattr(self, key), positive=True))
        f = _finite(w, "ease_speed_fraction", self.ease_speed_fraction, positive=True)
        if f > 1:
            raise InputError(f"{w}: key 'ease_speed_fraction' must be in (0, 1], got {f}")


@dataclass(frozen=True)
class JointConfig:
    """One robot joint = one servo. Angles in the servo's radians (0 = centre)."""

    name: str
    bus: str
    id: int
    model: DynamixelModel | FeetechModel | MitModel
    source: Source
    min_rad: float
    max_rad: float
    max_velocity_rad_s: float
    max_acceleration_rad_s2: float
    neutral_rad: float = 0.0
    sign: float = 1.0
    offset_rad: float = 0.0
    scale: float = 1.0
    kp: float | None = None
    kd: float | None = None
    reply_id: int | None = None
    homing_offset_ticks: int | None = None  # Feetech STS/SMS Homing Offset (31), e.g. from LeRobot

    def __post_init__(self) -> None:
        w = f"joint {self.name!r}"
        for key in ("min_rad", "max_rad", "neutral_rad", "offset_rad", "scale"):
            object.__setattr__(self, key, _finite(w, key, getattr(self, key)))
        for key in ("max_velocity_rad_s", "max_acceleration_rad_s2"):
            object.__setattr__(self, key, _finite(w, key, getattr(self, key), positive=True))
        if not _is_number(self.sign) or self.sign not in (1, -1):
            raise InputError(f"{w}: key 'sign' must be 1 or -1, got {_shown(self.sign)}")
        object.__setattr__(self, "sign", float(self.sign))
        if self.scale == 0:
            raise InputError(f"{w}: key 'scale' must not be 0")
        if not self.min_rad < self.max_rad:
            raise InputError(f"{w}: key 'min_rad' ({self.min_rad}) must be < 'max_rad' ({self.max_rad})")
        if not self.min_rad <= self.neutral_rad <= self.max_rad:
            raise InputError(
                f"{w}: key 'neutral_rad' ({self.neutral_rad}) outside [min_rad, max_rad] = "
                f"[{self.min_rad}, {self.max_rad}]"
            )
        units = {"max_velocity_rad_s": "rad/s", "max_acceleration_rad_s2": "rad/s^2"}
        for key, (top, source) in datasheet_limits(self.model).items():
            v = getattr(self, key)
            if v > top * (1 + 1e-9):
                raise InputError(
                    f"{w}: key {key!r} = {v:g} is above what model {self.model.name!r} can do: "
                    f"{top:.4g} {units[key]} ({source})"
                )
        lo, hi = self.reachable_rad
        if self.min_rad < lo - 1e-9 or self.max_rad > hi + 1e-9:
            raise InputError(
                f"{w}: limits [{self.min_rad}, {self.max_rad}] exceed what model {self.model.name!r} "
                f"can be commanded to: [{lo:.4f}, {hi:.4f}] rad"
            )
        if isinstance(self.model, MitModel):
            for key, top in (("kp", self.model.kp_max), ("kd", self.model.kd_max)):
                v = getattr(self, key)
                if v is None:
                    raise InputError(f"{w}: key {key!r} is required for MIT-mode model {self.model.name!r}")
                v = _finite(w, key, v, nonneg=True)
                object.__setattr__(self, key, v)
                if v > top:
                    raise InputError(f"{w}: key {key!r} = {v} exceeds {self.model.name} range [0, {top}]")
            if not 1 <= self.id <= 0x7FF:
                raise InputError(f"{w}: key 'id' must be a CAN id in 1..2047, got {self.id}")
        else:
            for key in ("kp", "kd", "reply_id"):
                if getattr(self, key) is not None:
                    raise InputError(f"{w}: key {key!r} only applies to MIT-mode (CAN) models")
            vendor = "Feetech" if isinstance(self.model, FeetechModel) else "Dynamixel"
            if not 0 <= self.id <= 252:
                raise InputError(f"{w}: key 'id' must be a {vendor} id in 0..252, got {self.id}")
        h = self.homing_offset_ticks
        if h is not None:
            if not isinstance(self.model, FeetechModel) or self.model.series == "scs":
                raise InputError(f"{w}: key 'homing_offset_ticks' only applies to Feetech STS/SMS models")
            if not -2047 <= h <= 2047:
                raise InputError(f"{w}: key 'homing_offset_ticks' must be in -2047..2047, got {h}")

    @property
    def reachable_rad(self) -> tuple[float, float]:
        """(low, high) rad the servo itself can be commanded to: its tick range for a Dynamixel or Feetech
        model, +-``p_max_rad`` (the command range) otherwise. Not the joint limits."""
        m = self.model
        if isinstance(m, (DynamixelModel, FeetechModel)):
            return m.ticks_to_rad(m.min_tick), m.ticks_to_rad(m.max_tick)
        return -m.p_max_rad, m.p_max_rad

    def from_source(self, source_rad: float) -> float:
        """Servo angle for a source angle: ``sign * scale * source + offset``."""
        if self.source is None:
            return self.neutral_rad
        return self.sign * self.scale * source_rad + self.offset_rad

    @property
    def mit_reply_id(self) -> int:
        """CAN arbitration id of this motor's replies (Damiao default: id + 0x10; AK: 0)."""
        if self.reply_id is not None:
            return self.reply_id
        assert isinstance(self.model, MitModel)
        return self.id + 0x10 if self.model.reply == "damiao" else 0


@dataclass(frozen=True)
class Robot:
    """A validated robot description. ``joints`` keep the YAML order (the command vector order)."""

    name: str
    buses: tuple[BusConfig, ...]
    joints: tuple[JointConfig, ...]
    safety: SafetyConfig = SafetyConfig()
    path: Path | None = None
    # The parsed URDF (``retarget_robot.urdf.UrdfModel``) when the description names one.
    urdf: object = field(default=None, compare=False, repr=False)
    # Where each joint's limits came from, for a URDF or a calibration:
    # {joint: {"min_rad": "urdf" | "yaml" | "calibration", "max_rad": ...}}.
    limit_origin: dict = field(default_factory=dict, compare=False, repr=False)
    # Arms retargeted by inverse kinematics (``retarget_robot.ik.IkArmSpec``), from ``ik:``.
    ik: tuple = field(default=(), compare=False, repr=False)

    def __post_init__(self) -> None:
        if not self.joints:
            raise InputError("key 'joints' must list at least one joint")
        bus_names = [b.name for b in self.buses]
        seen: dict[str, int] = {}
        ids: dict[tuple[str, int], str] = {}
        reply_keys: dict[tuple[str, int, int], str] = {}
        for j in self.joints:
            if j.name in seen:
                raise InputError(f"joint {j.name!r}: key 'name' is used twice")
            seen[j.name] = 1
            if j.bus not in bus_names:
                raise InputError(f"joint {j.name!r}: key 'bus' names {j.bus!r}; buses are {bus_names}")
            bus = self.bus(j.bus)
            want = BUS_ACTUATOR[bus.kind]
            if j.model.kind != want:
                raise InputError(
                    f"joint {j.name!r}: key 'model': {j.model.name!r} is a {j.model.kind} actuator "
                    f"but bus {bus.name!r} is {bus.kind}"
                )
            key = (j.bus, j.id)
            if key in ids:
                raise InputError(
                    f"joint {j.name!r}: key 'id' {j.id} duplicates joint {ids[key]!r} on bus {j.bus!r}"
                )
            ids[key] = j.name
            if want == "mit":
                rk = (j.bus, j.mit_reply_id, j.id & (0xF if j.model.reply == "damiao" else 0xFF))
                if rk in reply_keys:
                    raise InputError(
                        f"joint {j.name!r}: its replies (CAN id {rk[1]:#x}, motor {rk[2]}) cannot be told "
                        f"apart from joint {reply_keys[rk]!r}'s; set key 'reply_id'"
                    )
                reply_keys[rk] = j.name
        for b in self.buses:
            if not any(j.bus == b.name for j in self.joints):
                raise InputError(f"bus {b.name!r} has no joints")
        # scservo_sdk keeps the byte order in a module global (PacketHandler(end)): one process
        # talks either to STS/SMS servos (little-endian) or to SCS servos (big-endian), not both.
        feetech = [j for j in self.joints if isinstance(j.model, FeetechModel)]
        ends = {j.model.protocol_end for j in feetech}
        if len(ends) > 1:
            a = next(j for j in feetech if j.model.protocol_end == 0)
            b = next(j for j in feetech if j.model.protocol_end == 1)
            raise InputError(
                f"joint {b.name!r}: key 'model': {b.model.name} (SCS, big-endian) cannot share a process "
                f"with joint {a.name!r}'s {a.model.name} (STS/SMS, little-endian): scservo_sdk has one "
                "byte order per process; drive them from two processes"
            )

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The joints' names, in the robot's joint order."""
        return tuple(j.name for j in self.joints)

    def bus(self, name: str) -> BusConfig:
        """The bus named ``name``; ``KeyError`` if there is none."""
        for b in self.buses:
            if b.name == name:
                return b
        raise KeyError(name)

    def joints_on(self, bus_name: str) -> tuple[JointConfig, ...]:
        """The joints on bus ``bus_name``, in the robot's joint order (empty for an unknown name)."""
        return tuple(j for j in self.joints if j.bus == bus_name)

    def joint(self, name: str) -> JointConfig:
        """The joint named ``name``; ``KeyError`` if there is none."""
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(name)

    @property
    def neutral_rad(self) -> dict[str, float]:
        """{joint: neutral rad} for every joint."""
        return {j.name: j.neutral_rad for j in self.joints}

    @property
    def needs_joint_positions(self) -> bool:
        """True when some joint uses a direction source (joint positions from a body model)."""
        return any(isinstance(j.source, DirectionSource) for j in self.joints)

    def with_bus(self, name: str, **changes) -> Robot:
        """A copy with bus ``name``'s settings changed (``--bus`` overrides the YAML port)."""
        buses = []
        for b in self.buses:
            if b.name == name:
                kw = {f.name: getattr(b, f.name) for f in fields(b)}
                kw.update(changes)
                b = BusConfig(**kw)
            buses.append(b)
        from dataclasses import replace

        return replace(self, buses=tuple(buses))


TOP_KEYS = (
    "name",
    "description",
    "urdf",
    "ik",
    "calibration",
    "models",
    "buses",
    "safety",
    "collision",
    "defaults",
    "joints",
)
JOINT_KEYS = tuple(_allowed(JointConfig))
DEFAULT_KEYS = tuple(
    k for k in JOINT_KEYS if k not in ("name", "id", "source", "reply_id", "homing_offset_ticks")
)


def _check_keys(where: str, raw: dict, allowed) -> None:
    if not isinstance(raw, dict):
        raise InputError(f"{where}: expected a mapping, got {type(raw).__name__}")
    for k in raw:
        if k not in allowed:
            raise InputError(f"{where}: unknown key {k!r}; allowed: {sorted(allowed)}")


def _typed(where: str, cls, raw: dict) -> dict:
    """The keys of ``raw`` (other than ``kind``) checked against ``cls``'s field types, strictly."""
    types = {f.name: str(f.type) for f in fields(cls)}
    out = {}
    for k, v in raw.items():
        if k == "kind":
            continue
        t = types[k]
        if t == "int":
            v = _as_int(where, k, v)
        elif t == "float":
            v = _finite(where, k, v)
        elif t == "str" and not isinstance(v, str):
            raise InputError(f"{where}: key {k!r} must be a string, got {_shown(v)}")
        out[k] = v
    return out


def _build_model(name: str, raw: dict) -> DynamixelModel | FeetechModel | MitModel:
    w = f"models: {name!r}"
    if not isinstance(raw, dict):
        raise InputError(f"{w}: expected a mapping, got {_shown(raw)}")
    kind = raw.get("kind")
    if kind == "dynamixel":
        _check_keys(w, raw, ["kind", *(k for k in _allowed(DynamixelModel) if k not in ("name", "kind"))])
        if "model_number" not in raw:
            raise InputError(f"{w}: key 'model_number' is required for a Dynamixel model")
        return DynamixelModel(name=name, **_typed(w, DynamixelModel, raw))
    if kind == "feetech":
        _check_keys(w, raw, ["kind", *(k for k in _allowed(FeetechModel) if k not in ("name", "kind"))])
        if "model_number" not in raw:
            raise InputError(f"{w}: key 'model_number' is required for a Feetech model")
        return FeetechModel(name=name, **_typed(w, FeetechModel, raw))
    if kind == "mit":
        _check_keys(w, raw, ["kind", *(k for k in _allowed(MitModel) if k not in ("name", "kind"))])
        m = MitModel(name=name, **_typed(w, MitModel, raw))
        if m.reply not in MIT_REPLY_FORMATS:
            raise InputError(f"{w}: key 'reply' must be one of {sorted(MIT_REPLY_FORMATS)}")
        return m
    raise InputError(f"{w}: key 'kind' must be 'dynamixel', 'feetech' or 'mit', got {kind!r}")


def robot_from_dict(raw: dict, *, path: Path | None = None) -> Robot:
    """Build and validate a ``Robot`` from a parsed YAML mapping (errors name file, joint, key)."""
    prefix = f"{path}: " if path else ""
    try:
        return _robot_from_dict(raw, path)
    except InputError as e:
        raise InputError(prefix + str(e)) from None
    except (TypeError, ValueError) as e:
        raise InputError(f"{prefix}{e}") from None


def _robot_from_dict(raw: dict, path: Path | None) -> Robot:
    _check_keys("top level", raw, TOP_KEYS)
    if "name" not in raw or not isinstance(raw["name"], str):
        raise InputError("key 'name' (a string) is required")
    models = dict(ACTUATOR_MODELS)
    custom = raw.get("models") or {}
    _check_keys("models", custom, list(custom))
    for mname, mraw in custom.items():
        models[str(mname)] = _build_model(str(mname), mraw or {})

    buses_raw = raw.get("buses")
    if not isinstance(buses_raw, dict) or not buses_raw:
        raise InputError("key 'buses' must map bus names to settings (at least one bus)")
    bus_keys = [k for k in _allowed(BusConfig) if k != "name"]
    buses = []
    for bname, braw in buses_raw.items():
        _check_keys(f"bus {bname!r}", braw, bus_keys)
        if "kind" not in braw:
            raise InputError(f"bus {bname!r}: key 'kind' is required ({' or '.join(BUS_KINDS)})")
        if braw.get("kind") == "feetech" and "bus_watchdog_ms" in braw:
            raise InputError(
                f"bus {bname!r}: key 'bus_watchdog_ms': Feetech servos have no bus watchdog "
                "(the bus guard turns torque off if the stream dies)"
            )
        kw = dict(braw)
        for ik in ("baud", "bitrate", "bus_watchdog_ms", "read_every", "timeout_ticks"):
            if ik in kw:
                kw[ik] = _as_int(f"bus {bname!r}", ik, kw[ik])
        if "channel" in kw:
            if isinstance(kw["channel"], bool) or not isinstance(kw["channel"], (str, int)):
                raise InputError(
                    f"bus {bname!r}: key 'channel' must be a string or an integer, got "
                    f"{_shown(kw['channel'])}"
                )
            kw["channel"] = str(kw["channel"])
        buses.append(BusConfig(name=str(bname), **kw))

    safety_raw = raw.get("safety") or {}
    _check_keys("safety", safety_raw, [k for k in _allowed(SafetyConfig) if k != "collision"])
    safety = SafetyConfig(**safety_raw)

    defaults = raw.get("defaults") or {}
    _check_keys("defaults", defaults, DEFAULT_KEYS)

    joints_raw = raw.get("joints")
    if not isinstance(joints_raw, list) or not joints_raw:
        raise InputError("key 'joints' must be a list of joints")
    urdf = _load_description_urdf(raw.get("urdf"), path)
    limit_origin: dict[str, dict[str, str]] = {}
    joints = []
    for i, jraw in enumerate(joints_raw):
        if not isinstance(jraw, dict):
            raise InputError(f"joints[{i}]: expected a mapping, got {jraw!r}")
        jname = jraw.get("name")
        if not isinstance(jname, str) or not jname:
            raise InputError(f"joints[{i}]: key 'name' (a string) is required")
        w = f"joint {jname!r}"
        _check_keys(w, jraw, JOINT_KEYS)
        merged = {**defaults, **jraw}
        if urdf is not None:
            limit_origin[jname] = _limits_from_urdf(w, merged, urdf)
        if "bus" not in merged:
            if len(buses) != 1:
                raise InputError(f"{w}: key 'bus' is required when the robot has several buses")
            merged["bus"] = buses[0].name
        for key in ("id", "min_rad", "max_rad", "max_velocity_rad_s", "max_acceleration_rad_s2", "model"):
            if key not in merged:
                raise InputError(f"{w}: key {key!r} is required (here or under 'defaults')")
        mname = merged["model"]
        if not isinstance(mname, str):
            raise InputError(f"{w}: key 'model' must be a model name (a string), got {_shown(mname)}")
        if mname not in models:
            raise InputError(f"{w}: key 'model': unknown model {mname!r}; known: {sorted(models)}")
        merged["model"] = models[mname]
        merged["id"] = _as_int(w, "id", merged["id"])
        for ik in ("reply_id", "homing_offset_ticks"):
            if merged.get(ik) is not None:
                merged[ik] = _as_int(w, ik, merged[ik])
        merged["source"] = parse_source(jraw.get("source"), w)
        if not isinstance(merged["bus"], str):
            raise InputError(f"{w}: key 'bus' must be a bus name (a string), got {_shown(merged['bus'])}")
        joints.append(JointConfig(**merged))
    robot = Robot(raw["name"], tuple(buses), tuple(joints), safety, path)
    calibration = raw.get("calibration")
    if calibration is not None:
        if not isinstance(calibration, str) or not calibration:
            raise InputError(
                f"key 'calibration' must be a path to a LeRobot calibration JSON, got {_shown(calibration)}"
            )
        from speechact.retarget_robot.calibration import apply_lerobot_calibration

        cal = Path(calibration).expanduser()
        if not cal.is_absolute() and path is not None:
            cal = Path(path).parent / cal
        before = {j.name: (j.min_rad, j.max_rad) for j in robot.joints}
        robot = apply_lerobot_calibration(robot, cal)
        for j in robot.joints:  # limits the calibration's ranges narrowed
            origin = limit_origin.setdefault(j.name, {"min_rad": "yaml", "max_rad": "yaml"})
            for k, key in enumerate(("min_rad", "max_rad")):
                if getattr(j, key) != before[j.name][k]:
                    origin[key] = "calibration"
    if urdf is not None or limit_origin:
        from dataclasses import replace

        robot = replace(robot, urdf=urdf, limit_origin=limit_origin)
    if raw.get("ik") is not None:
        from dataclasses import replace

        from speechact.retarget_robot.ik import parse_ik_section

        robot = replace(robot, ik=parse_ik_section(raw["ik"], robot))
    return with_collision_model(robot, raw.get("collision"))


def _load_description_urdf(value, path: Path | None):
    """The ``urdf:`` key -> a ``UrdfModel`` (None when absent). Imports yourdfpy only here."""
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise InputError(f"key 'urdf' must be a path to a URDF file, got {_shown(value)}")
    from speechact.retarget_robot.urdf import load_urdf

    p = Path(value).expanduser()
    if not p.is_absolute() and path is not None:
        p = Path(path).parent / p
    return load_urdf(p, named_by=f"urdf: {value}")


def _limits_from_urdf(w: str, merged: dict, urdf) -> dict[str, str]:
    """Fill ``merged``'s missing limits from the URDF joint of the same name; refuse wider ones.

    Returns where each limit came from ({"min_rad": "urdf" | "yaml", "max_rad": ...})."""
    name = merged["name"]
    uj = urdf.joints.get(name)
    if uj is None:
        raise InputError(
            f"{w}: not a joint of the URDF {urdf.path}; its revolute joints: {list(urdf.rotary_joints)}"
        )
    if not uj.rotary:
        raise InputError(
            f"{w}: the URDF {urdf.path} has it as a {uj.type} joint; a servo drives a revolute "
            "(or continuous) joint"
        )
    if uj.mimic is not None:
        raise InputError(
            f"{w}: the URDF {urdf.path} has it mimic {uj.mimic[0]!r}; drive {uj.mimic[0]!r} instead"
        )
    origin = {}
    for key, bound, side in (("min_rad", uj.lower_rad, "lower"), ("max_rad", uj.upper_rad, "upper")):
        if key not in merged:
            if bound is None:
                raise InputError(
                    f"{w}: the URDF {urdf.path} gives no {side} limit ({uj.type} joint): set key {key!r}"
                )
            merged[key] = bound
            origin[key] = "urdf"
            continue
        v = _finite(w, key, merged[key])
        origin[key] = "yaml"
        if bound is not None and (v < bound - 1e-9 if side == "lower" else v > bound + 1e-9):
            raise InputError(
                f"{w}: key {key!r} {v:g} is wider than the URDF's {side} limit {bound:g} ({urdf.path}); "
                "narrow it or leave it out to use the URDF's"
            )
    vmax = uj.velocity_rad_s
    if vmax is not None and "max_velocity_rad_s" in merged:
        v = _finite(w, "max_velocity_rad_s", merged["max_velocity_rad_s"], positive=True)
        if v > vmax + 1e-9:
            raise InputError(
                f"{w}: key 'max_velocity_rad_s' {v:g} is above the URDF's velocity limit {vmax:g} rad/s "
                f"({urdf.path})"
            )
    return origin


def with_collision_model(robot: Robot, raw=None) -> Robot:
    """``robot`` with its self-collision model (``retarget_robot.collision``) in ``safety.collision``,
    from the ``collision:`` mapping ``raw`` (None: the defaults; ``enabled: false``: no guard)."""
    from dataclasses import replace

    from speechact.retarget_robot.collision import CollisionModel

    model = CollisionModel.from_robot(robot, raw)
    return replace(robot, safety=replace(robot.safety, collision=model if model.enabled else None))


def _as_int(where: str, key: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InputError(f"{where}: key {key!r} must be an integer, got {_shown(value)}")
    return int(value)


def load_robot(path: str | Path) -> Robot:
    """Read and validate a robot description YAML.

    Read with ``speechact.model.strict_yaml.load_yaml_file``: at most 256 KiB of UTF-8, no key
    twice, no octal (``010``) or base-60 numbers, aliases bounded. Every value is checked
    strictly (a number in quotes, ``true`` where a number belongs, are errors). Any problem is
    an ``InputError`` of one line naming the file, the joint (or bus, or section) and the key.
    """
    path = Path(path)
    raw = load_yaml_file(path, what="robot description")
    if not isinstance(raw, dict):
        raise InputError(f"{path}: expected a mapping at the top level")
    return robot_from_dict(raw, path=path)


def example_robot_path(name: str) -> Path:
    """Path of a shipped example description (``config/robots/<name>.yaml``)."""
    from importlib import resources

    return Path(str(resources.files("speechact.config") / "robots" / f"{name}.yaml"))
