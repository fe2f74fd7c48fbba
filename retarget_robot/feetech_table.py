"""The old import path of ``speechact.protocols.feetech`` (the Feetech wire format moved there,
beside its driver and mock's shared codecs); kept so that existing imports keep working."""

from speechact.protocols.feetech import (  # noqa: F401 - re-exports
    ACCELERATION_MAX_UNITS,
    ACCELERATION_UNIT_STEPS_S2,
    BAUD_RATES,
    SERIES,
    STATUS_BITS,
    Series,
    decode_sign_magnitude,
    encode_sign_magnitude,
    rad_s2_to_acceleration,
    rad_s_to_goal_speed,
    status_names,
)
