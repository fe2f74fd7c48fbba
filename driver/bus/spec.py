"""``--bus SPEC`` values: ``mock``, ``dynamixel:PORT[@BAUD]``, ``feetech:PORT[@BAUD]``,
``can:INTERFACE:CHANNEL``. Which kinds exist, and which parser each uses, is the bus-kind
registry's (``driver.bus.registry``)."""

from __future__ import annotations

from dataclasses import dataclass

from speechact.errors import InputError
from speechact.protocols.dynamixel import BAUD_RATES
from speechact.protocols.feetech import BAUD_RATES as FEETECH_BAUD_RATES

SPEC_HELP = "mock | dynamixel:PORT[@BAUD] | feetech:PORT[@BAUD] | can:INTERFACE:CHANNEL"
SERIAL_BAUDS = {"dynamixel": sorted(BAUD_RATES.values()), "feetech": list(FEETECH_BAUD_RATES)}


@dataclass(frozen=True)
class BusSpec:
    """A parsed ``--bus`` value. kind: "mock" or a registered bus kind."""

    kind: str
    port: str | None = None
    baud: int | None = None
    interface: str | None = None
    channel: str | None = None


def parse_serial_spec(kind: str, rest: str, text: str) -> BusSpec:
    """``KIND:PORT[@BAUD]`` for a serial servo chain (the baud among the kind's rates)."""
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


def parse_can_spec(kind: str, rest: str, text: str) -> BusSpec:
    """``can:INTERFACE:CHANNEL`` (any python-can interface)."""
    interface, sep, channel = rest.partition(":")
    if not interface or not sep or not channel:
        raise InputError(f"--bus {text!r}: expected can:INTERFACE:CHANNEL, e.g. can:socketcan:can0")
    return BusSpec(kind, interface=interface, channel=channel)


def parse_bus_spec(text: str) -> BusSpec:
    """Parse ``--bus``; errors name the value and the expected forms (an unknown kind: the
    known kinds)."""
    from speechact.driver.bus.registry import BUS_KINDS, known_kinds

    t = (text or "").strip()
    if t == "mock":
        return BusSpec("mock")
    kind, sep, rest = t.partition(":")
    if kind in BUS_KINDS and sep:
        return BUS_KINDS[kind].parse(kind, rest, text)
    if sep and kind and kind not in BUS_KINDS:
        raise InputError(
            f"--bus {text!r}: unknown bus kind {kind!r}; known: {known_kinds()} (expected {SPEC_HELP})"
        )
    raise InputError(f"--bus {text!r}: expected {SPEC_HELP}")
