"""Actuator models as plain data, and the unit conversions between radians and wire integers.

Three families:

- ``DynamixelModel``: a position servo on Dynamixel Protocol 2.0. Angles go to the wire as
  ticks: ``tick = centre_tick + angle_rad * ticks_per_rev / (2 pi)``. For the X series that is
  4096 ticks per revolution, centre 2048 (0.088 deg per tick).
- ``FeetechModel``: a Feetech serial-bus servo (STS/SMS or SCS series, ``speechact.
  protocols.feetech``). The same tick mapping over the model's range: STS3215 = 4096 ticks per
  360 deg, centre 2048; SCS0009 = 1024 ticks over 300 deg, centre 512.
- ``MitModel``: a quasi-direct-drive actuator in "MIT mode" (mini-cheetah firmware, T-Motor AK,
  CubeMars AK, Damiao DM-J). Every command is 8 bytes: position 16 bits, velocity 12, kp 12,
  kd 12, feed-forward torque 12, each a linear map of a per-model range onto the unsigned
  integer range. Replies carry position 16, velocity 12, torque 12 in the same ranges.

The ranges below are the firmware defaults published by the vendors (T-Motor / CubeMars AK
product pages, Damiao DM-J4310-2EC manual). Firmware can change them: a robot description may
declare its own model under ``models:`` with the values its motors report.

NumPy only, no I/O: used by ``driver.bus`` (the host side) and by ``sim`` (the simulated
actuators). The MIT-mode wire codec lives in ``speechact.protocols.mit`` (re-exported here,
its old import path), beside the Dynamixel and Feetech register tables.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from speechact.errors import InputError
from speechact.protocols.mit import (  # noqa: F401 - the codec's old import path
    DAMIAO_STATES,
    MIT_CLEAR,
    MIT_ENTER,
    MIT_EXIT,
    MIT_REPLY_FORMATS,
    MIT_ZERO,
    MitReply,
    float_to_uint,
    pack_mit_command,
    pack_mit_reply,
    uint_to_float,
    unpack_mit_command,
    unpack_mit_reply,
)

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class DynamixelModel:
    """A Dynamixel X-series servo model (Protocol 2.0, position control mode)."""

    name: str
    model_number: int
    ticks_per_rev: int = 4096
    centre_tick: int = 2048
    min_tick: int = 0
    max_tick: int = 4095
    no_load_speed_rad_s: float = 4.8  # the simulator's top speed when Profile Velocity is 0
    kind: str = "dynamixel"

    def __post_init__(self) -> None:
        if self.ticks_per_rev <= 0:
            raise InputError(f"model {self.name!r}: ticks_per_rev must be > 0, got {self.ticks_per_rev}")
        if not self.min_tick <= self.centre_tick <= self.max_tick:
            raise InputError(
                f"model {self.name!r}: centre_tick {self.centre_tick} outside "
                f"[{self.min_tick}, {self.max_tick}]"
            )
        if self.no_load_speed_rad_s <= 0:
            raise InputError(f"model {self.name!r}: no_load_speed_rad_s must be > 0")

    def rad_to_ticks(self, angle_rad: float) -> int:
        """Servo angle (rad, 0 = centre) -> goal position ticks, rounded, clipped to the tick range."""
        t = round(self.centre_tick + angle_rad * self.ticks_per_rev / TWO_PI)
        return int(min(max(t, self.min_tick), self.max_tick))

    def ticks_to_rad(self, ticks: int) -> float:
        """Present position ticks -> servo angle (rad, 0 = centre)."""
        return (int(ticks) - self.centre_tick) * TWO_PI / self.ticks_per_rev

    @property
    def rad_per_tick(self) -> float:
        """One position tick in rad (2 pi / ``ticks_per_rev``)."""
        return TWO_PI / self.ticks_per_rev


@dataclass(frozen=True)
class FeetechModel:
    """A Feetech serial-bus servo model in position servo mode.

    series: "sts", "sms" (little-endian, STS/SMS control table) or "scs" (big-endian).
    resolution: ticks over ``range_deg`` (the angle the ticks 0..resolution-1 span).
    """

    name: str
    model_number: int
    series: str = "sts"
    resolution: int = 4096
    range_deg: float = 360.0
    no_load_speed_rad_s: float = 4.7  # the simulator's top speed when Goal Speed is 0
    kind: str = "feetech"

    def __post_init__(self) -> None:
        from speechact.protocols.feetech import SERIES

        if self.series not in SERIES:
            raise InputError(
                f"model {self.name!r}: series {self.series!r} unknown; expected one of {sorted(SERIES)}"
            )
        if self.resolution < 2:
            raise InputError(f"model {self.name!r}: resolution must be >= 2, got {self.resolution}")
        if not 0 < self.range_deg <= 360:
            raise InputError(f"model {self.name!r}: range_deg must be in (0, 360], got {self.range_deg}")
        if self.no_load_speed_rad_s <= 0:
            raise InputError(f"model {self.name!r}: no_load_speed_rad_s must be > 0")

    @property
    def min_tick(self) -> int:
        """The lowest position tick (0)."""
        return 0

    @property
    def max_tick(self) -> int:
        """The highest position tick (``resolution - 1``)."""
        return self.resolution - 1

    @property
    def centre_tick(self) -> int:
        """The tick of angle 0 (``resolution // 2``)."""
        return self.resolution // 2

    @property
    def rad_per_tick(self) -> float:
        """One position tick in rad (``range_deg`` over ``resolution`` ticks)."""
        return math.radians(self.range_deg) / self.resolution

    @property
    def protocol_end(self) -> int:
        """The byte order scservo_sdk needs for this model (``PacketHandler(protocol_end)``)."""
        from speechact.protocols.feetech import SERIES

        return SERIES[self.series].protocol_end

    def rad_to_ticks(self, angle_rad: float) -> int:
        """Servo angle (rad, 0 = centre) -> goal position ticks, rounded, clipped to the tick range."""
        t = round(self.centre_tick + angle_rad / self.rad_per_tick)
        return int(min(max(t, self.min_tick), self.max_tick))

    def ticks_to_rad(self, ticks: int) -> float:
        """Present position ticks -> servo angle (rad, 0 = centre)."""
        return (int(ticks) - self.centre_tick) * self.rad_per_tick


@dataclass(frozen=True)
class MitModel:
    """An MIT-mode CAN actuator: the ranges its 8-byte command and its reply are scaled to.

    reply: ``"ak"`` = 6-byte reply (id, p16, v12, t12), T-Motor / CubeMars AK firmware;
    ``"damiao"`` = 8-byte reply whose first byte carries the state nibble (0 disabled, 1 enabled,
    8.. error codes) above the id, then p16 v12 t12, MOSFET and rotor temperature (deg C).
    """

    name: str
    p_max_rad: float = 12.5
    v_max_rad_s: float = 50.0
    t_max_nm: float = 12.0
    kp_max: float = 500.0
    kd_max: float = 5.0
    reply: str = "ak"
    kind: str = "mit"

    def __post_init__(self) -> None:
        for key in ("p_max_rad", "v_max_rad_s", "t_max_nm", "kp_max", "kd_max"):
            if not getattr(self, key) > 0:
                raise InputError(f"model {self.name!r}: {key} must be > 0, got {getattr(self, key)}")
        if self.reply not in MIT_REPLY_FORMATS:
            raise InputError(
                f"model {self.name!r}: reply {self.reply!r} unknown; expected one of "
                f"{sorted(MIT_REPLY_FORMATS)}"
            )


# Dynamixel Protocol 2.0 model numbers (ROBOTIS e-Manual, "Model Number (0)") and no-load speeds
# (e-Manual "No Load Speed" at the recommended voltage: XL330-M077 383 rpm and XL330-M288 103 rpm
# at 5 V, XL430-W250 57 rpm at 11.1 V, XC430-W150 67 rpm, XM430-W210 77 rpm, XM430-W350 46 rpm
# and XM540-W270 30 rpm at 12 V). A description's max_velocity_rad_s above them is refused.
DYNAMIXEL_MODELS: dict[str, DynamixelModel] = {
    m.name: m
    for m in (
        DynamixelModel("XL330-M077", 1190, no_load_speed_rad_s=40.0),
        DynamixelModel("XL330-M288", 1200, no_load_speed_rad_s=10.8),
        DynamixelModel("XL430-W250", 1060, no_load_speed_rad_s=6.0),
        DynamixelModel("XC430-W150", 1070, no_load_speed_rad_s=7.0),
        DynamixelModel("XM430-W210", 1030, no_load_speed_rad_s=8.1),
        DynamixelModel("XM430-W350", 1020, no_load_speed_rad_s=4.8),
        DynamixelModel("XM540-W270", 1120, no_load_speed_rad_s=3.1),
    )
}

# Feetech model numbers (Model Number, address 3) and no-load speeds from the vendor's figures:
# STS3215 0.222 s/60 deg at 7.4 V (the SO-100/SO-101 arm servo), SCS0009 0.1 s/60 deg at 6 V.
FEETECH_MODELS: dict[str, FeetechModel] = {
    m.name: m
    for m in (
        FeetechModel("sts3215", 777, "sts", no_load_speed_rad_s=4.7),
        FeetechModel("scs0009", 1284, "scs", resolution=1024, range_deg=300.0, no_load_speed_rad_s=10.4),
    )
}

MIT_MODELS: dict[str, MitModel] = {
    m.name: m
    for m in (
        MitModel("AK60-6", t_max_nm=9.0),
        MitModel("AK70-10", t_max_nm=24.8),
        MitModel("AK80-6", t_max_nm=12.0),
        MitModel("AK80-9", t_max_nm=18.0),
        MitModel("AK10-9", t_max_nm=48.0),
        MitModel("DM-J4310", v_max_rad_s=30.0, t_max_nm=10.0, reply="damiao"),
    )
}

# Dynamixel X series Profile Acceleration (108): 0..32767 in units of 214.577 rev/min^2 (ROBOTIS
# e-Manual, X-series control table): the fastest profile the servo itself can be told to run.
DYNAMIXEL_PROFILE_ACCELERATION_TOP = 32767 * 214.577 * TWO_PI / 3600.0  # rad/s^2 (~12,270)


def datasheet_limits(model: DynamixelModel | FeetechModel | MitModel) -> dict[str, tuple[float, str]]:
    """The figures a description's speeds and accelerations are checked against, per key:
    {key: (limit, where the figure comes from)}. A key without a figure is not checked.

    - Dynamixel: ``max_velocity_rad_s`` <= the no-load speed (ROBOTIS e-Manual, "No Load Speed"
      at the recommended voltage; the table above); ``max_acceleration_rad_s2`` <= the top of
      Profile Acceleration (the e-Manual's 32767 x 214.577 rev/min^2).
    - Feetech: ``max_velocity_rad_s`` <= the no-load speed (Feetech's s/60 deg figure; the table
      above). No acceleration figure: Acceleration (41) = 0 is the servo's own "no ramp".
    - MIT-mode: ``max_velocity_rad_s`` <= the velocity range of the MIT command (the firmware
      default ``v_max_rad_s`` above: a faster speed cannot be expressed on the wire). The
      vendors publish no acceleration figure.
    """
    if isinstance(model, DynamixelModel):
        return {
            "max_velocity_rad_s": (model.no_load_speed_rad_s, "no-load speed, ROBOTIS e-Manual"),
            "max_acceleration_rad_s2": (
                DYNAMIXEL_PROFILE_ACCELERATION_TOP,
                "top of Profile Acceleration (108), ROBOTIS e-Manual",
            ),
        }
    if isinstance(model, FeetechModel):
        return {"max_velocity_rad_s": (model.no_load_speed_rad_s, "no-load speed, Feetech datasheet")}
    return {"max_velocity_rad_s": (model.v_max_rad_s, "the MIT command's velocity range (firmware default)")}


ACTUATOR_MODELS: dict[str, DynamixelModel | FeetechModel | MitModel] = {
    **DYNAMIXEL_MODELS,
    **FEETECH_MODELS,
    **MIT_MODELS,
}
