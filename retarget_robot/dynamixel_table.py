"""The old import path of ``speechact.protocols.dynamixel`` (the Dynamixel wire format moved there,
beside its driver and mock's shared codecs); kept so that existing imports keep working."""

from speechact.protocols.dynamixel import (  # noqa: F401 - re-exports
    BAUD_RATES,
    BUS_WATCHDOG_UNIT_MS,
    BY_NAME,
    HARDWARE_ERROR_BITS,
    PROFILE_ACCELERATION_UNIT_RPM2,
    PROFILE_VELOCITY_UNIT_RPM,
    REGISTERS,
    RETURN_DELAY_UNIT_US,
    STATUS_ALERT,
    STATUS_ERRORS,
    TABLE_SIZE,
    Register,
    hardware_error_names,
    profile_acceleration_to_rad_s2,
    profile_velocity_to_rad_s,
    rad_s2_to_profile_acceleration,
    rad_s_to_profile_velocity,
)
