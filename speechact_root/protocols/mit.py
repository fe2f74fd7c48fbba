"""MIT-mode CAN wire format (mini-cheetah firmware, T-Motor / CubeMars AK, Damiao DM-J): the
8-byte command, the replies (AK: 6 bytes; Damiao: 8 with a state nibble and temperatures), the
special frames and the Damiao states, as pure functions of a model's ranges.

The host driver (``driver.bus.can_mit``) and the simulated motors (``sim.mit_motors``) both use
these, so the two sides share one codec; the models themselves (ranges per product) are data in
``retarget_robot.actuators``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

MIT_REPLY_FORMATS = {"ak": 6, "damiao": 8}  # reply format -> reply length in bytes


class MitRanges(Protocol):
    """What the codec needs of a model (``retarget_robot.actuators.MitModel``)."""

    name: str
    p_max_rad: float
    v_max_rad_s: float
    t_max_nm: float
    kp_max: float
    kd_max: float
    reply: str


# Damiao state nibble (first reply byte, high 4 bits); codes >= 8 are faults.
DAMIAO_STATES: dict[int, str] = {
    0x0: "disabled",
    0x1: "enabled",
    0x8: "overvoltage",
    0x9: "undervoltage",
    0xA: "overcurrent",
    0xB: "mos_overheat",
    0xC: "rotor_overheat",
    0xD: "comm_lost",
    0xE: "overload",
}

# MIT-mode special frames (8 bytes): FF x7 followed by the code.
MIT_ENTER = bytes([0xFF] * 7 + [0xFC])
MIT_EXIT = bytes([0xFF] * 7 + [0xFD])
MIT_ZERO = bytes([0xFF] * 7 + [0xFE])
MIT_CLEAR = bytes([0xFF] * 7 + [0xFB])  # Damiao: clear a latched error


def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """Linear map of ``x`` clipped to [x_min, x_max] onto [0, 2**bits - 1], rounded."""
    span = x_max - x_min
    x = min(max(float(x), x_min), x_max)
    return int(round((x - x_min) * ((1 << bits) - 1) / span))


def uint_to_float(u: int, x_min: float, x_max: float, bits: int) -> float:
    """Inverse of ``float_to_uint`` (exact on the grid of representable values)."""
    return float(u) * (x_max - x_min) / ((1 << bits) - 1) + x_min


def pack_mit_command(
    model: MitRanges, p_rad: float, v_rad_s: float, kp: float, kd: float, t_nm: float
) -> bytes:
    """The 8-byte MIT command: p16 | v12 | kp12 | kd12 | t12, big-endian bit order."""
    p = float_to_uint(p_rad, -model.p_max_rad, model.p_max_rad, 16)
    v = float_to_uint(v_rad_s, -model.v_max_rad_s, model.v_max_rad_s, 12)
    kpu = float_to_uint(kp, 0.0, model.kp_max, 12)
    kdu = float_to_uint(kd, 0.0, model.kd_max, 12)
    t = float_to_uint(t_nm, -model.t_max_nm, model.t_max_nm, 12)
    return bytes(
        (
            p >> 8,
            p & 0xFF,
            v >> 4,
            ((v & 0xF) << 4) | (kpu >> 8),
            kpu & 0xFF,
            kdu >> 4,
            ((kdu & 0xF) << 4) | (t >> 8),
            t & 0xFF,
        )
    )


def unpack_mit_command(model: MitRanges, data: bytes) -> tuple[float, float, float, float, float]:
    """Decode an 8-byte MIT command to (p_rad, v_rad_s, kp, kd, t_nm): what the motor firmware does."""
    if len(data) != 8:
        raise ValueError(f"MIT command must be 8 bytes, got {len(data)}")
    p = (data[0] << 8) | data[1]
    v = (data[2] << 4) | (data[3] >> 4)
    kpu = ((data[3] & 0xF) << 8) | data[4]
    kdu = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return (
        uint_to_float(p, -model.p_max_rad, model.p_max_rad, 16),
        uint_to_float(v, -model.v_max_rad_s, model.v_max_rad_s, 12),
        uint_to_float(kpu, 0.0, model.kp_max, 12),
        uint_to_float(kdu, 0.0, model.kd_max, 12),
        uint_to_float(t, -model.t_max_nm, model.t_max_nm, 12),
    )


@dataclass(frozen=True)
class MitReply:
    """A decoded MIT-mode reply. ``state`` is the Damiao state nibble (None for AK replies)."""

    motor_id: int
    p_rad: float
    v_rad_s: float
    t_nm: float
    state: int | None = None
    t_mos_c: float | None = None
    t_rotor_c: float | None = None

    @property
    def fault(self) -> str | None:
        """The fault name for a Damiao error state, else None."""
        if self.state is None or self.state < 8:
            return None
        return DAMIAO_STATES.get(self.state, f"error_{self.state:#x}")


def pack_mit_reply(
    model: MitRanges,
    motor_id: int,
    p_rad: float,
    v_rad_s: float,
    t_nm: float,
    *,
    state: int = 1,
    t_mos_c: float = 30.0,
    t_rotor_c: float = 30.0,
) -> bytes:
    """A reply in ``model.reply`` format (what a motor sends back after each command)."""
    p = float_to_uint(p_rad, -model.p_max_rad, model.p_max_rad, 16)
    v = float_to_uint(v_rad_s, -model.v_max_rad_s, model.v_max_rad_s, 12)
    t = float_to_uint(t_nm, -model.t_max_nm, model.t_max_nm, 12)
    body = (p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF)
    if model.reply == "ak":
        return bytes((motor_id & 0xFF, *body))
    first = ((state & 0xF) << 4) | (motor_id & 0xF)
    clip = lambda c: int(min(max(round(c), 0), 255))  # noqa: E731
    return bytes((first, *body, clip(t_mos_c), clip(t_rotor_c)))


def unpack_mit_reply(model: MitRanges, data: bytes) -> MitReply:
    """Decode a reply in ``model.reply`` format; raises ValueError on a wrong length."""
    want = MIT_REPLY_FORMATS[model.reply]
    if len(data) != want:
        raise ValueError(f"{model.name} reply must be {want} bytes, got {len(data)}")
    p = (data[1] << 8) | data[2]
    v = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    values = (
        uint_to_float(p, -model.p_max_rad, model.p_max_rad, 16),
        uint_to_float(v, -model.v_max_rad_s, model.v_max_rad_s, 12),
        uint_to_float(t, -model.t_max_nm, model.t_max_nm, 12),
    )
    if model.reply == "ak":
        return MitReply(data[0], *values)
    return MitReply(data[0] & 0xF, *values, state=data[0] >> 4, t_mos_c=data[6], t_rotor_c=data[7])
