"""Dynamixel X-series control table (Protocol 2.0) as plain data.

Addresses, sizes and defaults from the ROBOTIS e-Manual control tables of the X series
(XL330, XL430, XM430, XM540 share this layout for the registers listed here). The host driver
(``driver.bus.dynamixel``) takes addresses from here; the simulated chain (``sim.dxl_chain``)
builds its register file from the same rows, so the two agree by construction and the
simulator checks access rights (EEPROM writable only with torque off, read-only registers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Register:
    """One control-table entry. ``access``: "R" or "RW"; ``eeprom``: only writable with torque off."""

    name: str
    address: int
    size: int
    access: str
    eeprom: bool
    default: int = 0
    signed: bool = False


REGISTERS: tuple[Register, ...] = (
    Register("model_number", 0, 2, "R", True),
    Register("model_information", 2, 4, "R", True),
    Register("firmware_version", 6, 1, "R", True, 48),
    Register("id", 7, 1, "RW", True, 1),
    Register("baud_rate", 8, 1, "RW", True, 1),
    Register("return_delay_time", 9, 1, "RW", True, 250),  # unit 2 us
    Register("drive_mode", 10, 1, "RW", True, 0),
    Register("operating_mode", 11, 1, "RW", True, 3),  # 3 = position control
    Register("secondary_id", 12, 1, "RW", True, 255),
    Register("protocol_type", 13, 1, "RW", True, 2),
    Register("homing_offset", 20, 4, "RW", True, 0, signed=True),
    Register("moving_threshold", 24, 4, "RW", True, 10),
    Register("temperature_limit", 31, 1, "RW", True, 80),
    Register("max_voltage_limit", 32, 2, "RW", True, 160),
    Register("min_voltage_limit", 34, 2, "RW", True, 95),
    Register("pwm_limit", 36, 2, "RW", True, 885),
    Register("current_limit", 38, 2, "RW", True, 1193),
    Register("velocity_limit", 44, 4, "RW", True, 200),
    Register("max_position_limit", 48, 4, "RW", True, 4095),
    Register("min_position_limit", 52, 4, "RW", True, 0),
    Register("shutdown", 63, 1, "RW", True, 0x34),  # overload | electrical shock | overheating
    Register("torque_enable", 64, 1, "RW", False, 0),
    Register("led", 65, 1, "RW", False, 0),
    Register("status_return_level", 68, 1, "RW", False, 2),
    Register("registered_instruction", 69, 1, "R", False, 0),
    Register("hardware_error_status", 70, 1, "R", False, 0),
    Register("velocity_i_gain", 76, 2, "RW", False, 1920),
    Register("velocity_p_gain", 78, 2, "RW", False, 100),
    Register("position_d_gain", 80, 2, "RW", False, 0),
    Register("position_i_gain", 82, 2, "RW", False, 0),
    Register("position_p_gain", 84, 2, "RW", False, 800),
    Register("feedforward_2nd_gain", 88, 2, "RW", False, 0),
    Register("feedforward_1st_gain", 90, 2, "RW", False, 0),
    Register("bus_watchdog", 98, 1, "RW", False, 0, signed=True),  # unit 20 ms; -1 = tripped
    Register("goal_pwm", 100, 2, "RW", False, 885, signed=True),
    Register("goal_current", 102, 2, "RW", False, 1193, signed=True),
    Register("goal_velocity", 104, 4, "RW", False, 0, signed=True),
    Register("profile_acceleration", 108, 4, "RW", False, 0),  # unit 214.577 rev/min^2
    Register("profile_velocity", 112, 4, "RW", False, 0),  # unit 0.229 rev/min
    Register("goal_position", 116, 4, "RW", False, 2048, signed=True),
    Register("realtime_tick", 120, 2, "R", False, 0),
    Register("moving", 122, 1, "R", False, 0),
    Register("moving_status", 123, 1, "R", False, 0),
    Register("present_pwm", 124, 2, "R", False, 0, signed=True),
    Register("present_current", 126, 2, "R", False, 0, signed=True),
    Register("present_velocity", 128, 4, "R", False, 0, signed=True),
    Register("present_position", 132, 4, "R", False, 2048, signed=True),
    Register("velocity_trajectory", 136, 4, "R", False, 0, signed=True),
    Register("position_trajectory", 140, 4, "R", False, 2048, signed=True),
    Register("present_input_voltage", 144, 2, "R", False, 120),
    Register("present_temperature", 146, 1, "R", False, 30),
)

BY_NAME: dict[str, Register] = {r.name: r for r in REGISTERS}
TABLE_SIZE = 147  # bytes up to and including Present Temperature

# Hardware Error Status (70) bits; Shutdown (63) uses the same bit layout.
HARDWARE_ERROR_BITS: dict[int, str] = {
    0: "input_voltage",
    2: "overheating",
    3: "motor_encoder",
    4: "electrical_shock",
    5: "overload",
}

# Status packet error byte: bit 7 = hardware alert, low 7 bits = the error number.
STATUS_ALERT = 0x80
STATUS_ERRORS: dict[int, str] = {
    1: "result_fail",
    2: "instruction",
    3: "crc",
    4: "data_range",
    5: "data_length",
    6: "data_limit",
    7: "access",
}

# Baud Rate (8) register value -> bit/s.
BAUD_RATES: dict[int, int] = {
    0: 9600,
    1: 57600,
    2: 115200,
    3: 1_000_000,
    4: 2_000_000,
    5: 3_000_000,
    6: 4_000_000,
    7: 4_500_000,
}

BUS_WATCHDOG_UNIT_MS = 20
PROFILE_VELOCITY_UNIT_RPM = 0.229
PROFILE_ACCELERATION_UNIT_RPM2 = 214.577
RETURN_DELAY_UNIT_US = 2


def hardware_error_names(bits: int) -> list[str]:
    """Names of the set bits of a Hardware Error Status value (unknown bits as ``bit<N>``)."""
    return [HARDWARE_ERROR_BITS.get(b, f"bit{b}") for b in range(8) if bits & (1 << b)]


def rad_s_to_profile_velocity(v_rad_s: float) -> int:
    """Profile Velocity (112) units (0.229 rpm) for a speed in rad/s; at least 1 (0 = unlimited)."""
    rpm = v_rad_s * 60.0 / (2.0 * math.pi)
    return max(1, int(round(rpm / PROFILE_VELOCITY_UNIT_RPM)))


def profile_velocity_to_rad_s(units: int) -> float:
    return units * PROFILE_VELOCITY_UNIT_RPM * 2.0 * math.pi / 60.0


def rad_s2_to_profile_acceleration(a_rad_s2: float) -> int:
    """Profile Acceleration (108) units (214.577 rev/min^2) for rad/s^2; at least 1 (0 = unlimited)."""
    rev_min2 = a_rad_s2 * 3600.0 / (2.0 * math.pi)
    return max(1, int(round(rev_min2 / PROFILE_ACCELERATION_UNIT_RPM2)))


def profile_acceleration_to_rad_s2(units: int) -> float:
    return units * PROFILE_ACCELERATION_UNIT_RPM2 * 2.0 * math.pi / 3600.0
