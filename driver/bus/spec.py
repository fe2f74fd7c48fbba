"""``--bus SPEC`` values: ``mock``, ``dynamixel:PORT[@BAUD]``, ``feetech:PORT[@BAUD]``,
``can:INTERFACE:CHANNEL``."""

from __future__ import annotations

from dataclasses import dataclass

from speechact.model.errors import InputError
from speechact.retarget_robot.dynamixel_table import BAUD_RATES
from speechact.retarget_robot.feetech_table import BAUD_RATES as FEETECH_BAUD_RATES

SPEC_HELP = "mock | dynamixel:PORT[@BAUD] | feetech:PORT[@BAUD] | can:INTERFACE:CHANNEL"
SERIAL_BAUDS = {"dynamixel": sorted(BAUD_RATES.values()), "feetech": list(FEETECH_BAUD_RATES)}


@dataclass(frozen=True)
class BusSpec:
    """A parsed ``--bus`` value. kind: "mock", "dynamixel", "feetech" or "can"."""

    kind: str
    port: str | None = None
    baud: int | None = None
    interface: str | None = None
    channel: str | None = None


def parse_bus_spec(text: str) -> BusSpec:
    """Parse ``--bus``; errors name the value and the expected forms."""
    t = (text or "").strip()
    if t == "mock":
        return BusSpec("mock")
    kind, sep, rest = t.partition(":")
    if kind in SERIAL_BAUDS and sep and rest:
        port, at, baud_s = rest.rpartition("@") if "@" in rest else (rest, "", "")
        if not port:
            raise InputError(f"--bus {text!r}: missing port, e.g. {kind}:/dev/ttyUSB0@1000000")
        baud = None
        if at:
            try:
                baud = int(baud_s)
            except ValueError:
                raise InputError(f"--bus {text!r}: baud {baud_s!r} is not an integer") from None
            if baud not in SERIAL_BAUDS[kind]:
                raise InputError(f"--bus {text!r}: baud {baud} not one of {SERIAL_BAUDS[kind]}")
        return BusSpec(kind, port=port, baud=baud)
    if kind == "can" and sep:
        interface, sep2, channel = rest.partition(":")
        if not interface or not sep2 or not channel:
            raise InputError(f"--bus {text!r}: expected can:INTERFACE:CHANNEL, e.g. can:socketcan:can0")
        return BusSpec("can", interface=interface, channel=channel)
    raise InputError(f"--bus {text!r}: expected {SPEC_HELP}")
