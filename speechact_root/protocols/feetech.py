"""Feetech serial-bus servo control tables (STS/SMS and SCS series) as plain data.

Addresses and sizes from Feetech's STS/SMS and SCS memory tables (the same rows LeRobot's
Feetech tables list). The host driver (``driver.bus.feetech``) takes addresses from here and
the simulated chain (``sim.feetech_chain``) builds its register file from the same rows, so the
two agree by construction.

The two families differ in byte order and a few rows: STS/SMS send 16-bit values
little-endian (the SDK's ``PacketHandler(0)``), SCS big-endian (``PacketHandler(1)``); the lock
register that protects the EEPROM area sits at 55 (STS/SMS) or 48 (SCS). Negative values of a
few STS/SMS registers are sign-magnitude: bit 15 (positions, speeds), bit 11 (homing offset),
bit 10 (load).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from speechact.protocols.dynamixel import Register

_STS_REGISTERS: tuple[Register, ...] = (
    Register("firmware_major", 0, 1, "R", True, 3),
    Register("firmware_minor", 1, 1, "R", True, 6),
    Register("model_number", 3, 2, "R", True),
    Register("id", 5, 1, "RW", True, 1),
    Register("baud_rate", 6, 1, "RW", True, 0),  # 0 = 1 Mbps
    Register("return_delay_time", 7, 1, "RW", True, 0),  # unit 2 us
    Register("response_status_level", 8, 1, "RW", True, 1),
    Register("min_angle_limit", 9, 2, "RW", True, 0),
    Register("max_angle_limit", 11, 2, "RW", True, 4095),
    Register("max_temperature_limit", 13, 1, "RW", True, 70),
    Register("max_voltage_limit", 14, 1, "RW", True, 80),  # unit 0.1 V
    Register("min_voltage_limit", 15, 1, "RW", True, 40),
    Register("max_torque_limit", 16, 2, "RW", True, 1000),
    Register("phase", 18, 1, "RW", True, 12),
    Register("unloading_condition", 19, 1, "RW", True, 44),  # status bits that cut torque
    Register("led_alarm_condition", 20, 1, "RW", True, 47),
    Register("p_coefficient", 21, 1, "RW", True, 32),
    Register("d_coefficient", 22, 1, "RW", True, 32),
    Register("i_coefficient", 23, 1, "RW", True, 0),
    Register("minimum_startup_force", 24, 2, "RW", True, 16),
    Register("cw_dead_zone", 26, 1, "RW", True, 1),
    Register("ccw_dead_zone", 27, 1, "RW", True, 1),
    Register("protection_current", 28, 2, "RW", True, 500),
    Register("angular_resolution", 30, 1, "RW", True, 1),
    Register("homing_offset", 31, 2, "RW", True, 0),  # sign-magnitude, bit 11
    Register("operating_mode", 33, 1, "RW", True, 0),  # 0 = position servo mode
    Register("protective_torque", 34, 1, "RW", True, 20),
    Register("protection_time", 35, 1, "RW", True, 200),
    Register("overload_torque", 36, 1, "RW", True, 80),
    Register("torque_enable", 40, 1, "RW", False, 0),
    Register("acceleration", 41, 1, "RW", False, 0),  # unit 100 steps/s^2, 0 = no ramp
    Register("goal_position", 42, 2, "RW", False, 2048),  # sign-magnitude, bit 15
    Register("goal_time", 44, 2, "RW", False, 0),
    Register("goal_speed", 46, 2, "RW", False, 0),  # steps/s, 0 = top speed
    Register("torque_limit", 48, 2, "RW", False, 1000),
    Register("lock", 55, 1, "RW", False, 1),  # 1 = EEPROM writes are not kept
    Register("present_position", 56, 2, "R", False, 2048),
    Register("present_speed", 58, 2, "R", False, 0),
    Register("present_load", 60, 2, "R", False, 0),
    Register("present_voltage", 62, 1, "R", False, 74),  # unit 0.1 V
    Register("present_temperature", 63, 1, "R", False, 30),
    Register("status", 65, 1, "R", False, 0),
    Register("moving", 66, 1, "R", False, 0),
    Register("present_current", 69, 2, "R", False, 0),  # unit 6.5 mA
)

# The SCS series shares most rows; it has no current sensing and its lock sits at 48.
_SCS_REGISTERS: tuple[Register, ...] = tuple(
    r
    for r in _STS_REGISTERS
    if r.name
    not in (
        "protection_current",
        "angular_resolution",
        "homing_offset",
        "operating_mode",
        "protective_torque",
        "protection_time",
        "overload_torque",
        "torque_limit",
        "lock",
        "present_current",
        "min_angle_limit",
        "max_angle_limit",
        "goal_position",
        "present_position",
    )
) + (
    Register("min_angle_limit", 9, 2, "RW", True, 0),
    Register("max_angle_limit", 11, 2, "RW", True, 1023),
    Register("goal_position", 42, 2, "RW", False, 512),
    Register("lock", 48, 1, "RW", False, 1),
    Register("present_position", 56, 2, "R", False, 512),
)


@dataclass(frozen=True)
class Series:
    """One register family: its rows, the SDK byte order (``protocol_end``), sign-magnitude bits."""

    name: str
    registers: tuple[Register, ...]
    protocol_end: int  # scservo_sdk.PacketHandler(protocol_end): 0 little-endian, 1 big-endian
    sign_bits: dict[str, int]
    has_acceleration: bool

    @property
    def by_name(self) -> dict[str, Register]:
        return {r.name: r for r in self.registers}

    @property
    def table_size(self) -> int:
        return max(r.address + r.size for r in self.registers)

    @property
    def eeprom_end(self) -> int:
        """First address past the EEPROM area (the lock register protects below it)."""
        return self.by_name["torque_enable"].address


_STS_SIGNS = {
    "homing_offset": 11,
    "goal_position": 15,
    "goal_speed": 15,
    "present_position": 15,
    "present_speed": 15,
    "present_load": 10,
}

SERIES: dict[str, Series] = {
    "sts": Series("sts", _STS_REGISTERS, 0, _STS_SIGNS, True),
    "sms": Series("sms", _STS_REGISTERS, 0, _STS_SIGNS, True),
    # SCS speed units are not the STS steps/s: the driver leaves SCS goal speed and
    # acceleration at 0 (the servo's own maximum) and relies on the safety filter.
    "scs": Series("scs", _SCS_REGISTERS, 1, {}, False),
}

# Status register (65) bits; the error byte of every status packet uses the same layout.
STATUS_BITS: dict[int, str] = {
    0: "voltage",
    1: "angle",
    2: "overheat",
    3: "overcurrent",
    5: "overload",
}

# What scservo_sdk's PortHandler.setBaudRate accepts (it refuses any other rate).
BAUD_RATES: tuple[int, ...] = (
    4800,
    9600,
    14400,
    19200,
    38400,
    57600,
    115200,
    128000,
    250000,
    500000,
    1000000,
)

ACCELERATION_UNIT_STEPS_S2 = 100.0
ACCELERATION_MAX_UNITS = 254


def status_names(bits: int) -> list[str]:
    """Names of the set bits of a status value (unknown bits as ``bit<N>``)."""
    return [STATUS_BITS.get(b, f"bit{b}") for b in range(8) if bits & (1 << b)]


def decode_sign_magnitude(raw: int, sign_bit: int | None) -> int:
    """A register value with its sign in ``sign_bit`` (None: unsigned) -> a Python int."""
    if sign_bit is None or not raw & (1 << sign_bit):
        return int(raw)
    return -(int(raw) & ((1 << sign_bit) - 1))


def encode_sign_magnitude(value: int, sign_bit: int | None) -> int:
    """Inverse of ``decode_sign_magnitude``; raises ValueError when the magnitude does not fit."""
    value = int(value)
    if sign_bit is None:
        if value < 0:
            raise ValueError(f"{value} is negative for an unsigned register")
        return value
    if abs(value) >= 1 << sign_bit:
        raise ValueError(f"|{value}| does not fit below sign bit {sign_bit}")
    return (-value | (1 << sign_bit)) if value < 0 else value


def rad_s_to_goal_speed(v_rad_s: float, rad_per_tick: float) -> int:
    """Goal Speed (46) in steps/s for rad/s; at least 1 (0 means the servo's top speed)."""
    return max(1, min(32767, int(round(v_rad_s / rad_per_tick))))


def rad_s2_to_acceleration(a_rad_s2: float, rad_per_tick: float) -> int:
    """Acceleration (41) units (100 steps/s^2) for rad/s^2; 0 (no ramp) above the register's top.

    0 is the servo's "no ramp": a value clamped to 254 would hold the servo below what the
    safety filter plans, so an acceleration past the register's range leaves the ramp off.
    """
    units = int(math.ceil(a_rad_s2 / rad_per_tick / ACCELERATION_UNIT_STEPS_S2))
    return 0 if units > ACCELERATION_MAX_UNITS else max(1, units)
