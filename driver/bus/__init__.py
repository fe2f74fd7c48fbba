"""Servo buses: one ``Bus`` contract (``base``), the serial servo lifecycle (``serial_bus``,
``serial_port``), Dynamixel on dynamixel-sdk (``dynamixel``), Feetech STS/SCS on scservo_sdk
(``feetech``), MIT-mode CAN on python-can (``can_mit``), ``--bus`` parsing (``spec``), and the control-rate
loop that runs retargeted targets through the safety filter onto a bus (``control``)."""

from speechact.driver.bus.base import (
    Bus,
    BusDisconnected,
    BusError,
    BusEvent,
    BusTimeout,
    CorruptReply,
    ServoError,
)
from speechact.driver.bus.spec import BusSpec, parse_bus_spec

__all__ = [
    "Bus",
    "BusDisconnected",
    "BusError",
    "BusEvent",
    "BusSpec",
    "BusTimeout",
    "CorruptReply",
    "ServoError",
    "parse_bus_spec",
]
