"""Servo buses: one ``Bus`` contract (``base``), one lifecycle for every servo bus (``servo_bus``:
open, lose / reconnect / give up, poll, health, torque off within a time limit, close; servo states
as ``ServoState``), the serial port layer (``serial_bus``, ``serial_port``), Dynamixel on
dynamixel-sdk (``dynamixel``), Feetech STS/SCS on scservo_sdk (``feetech``), MIT-mode CAN on
python-can (``can_mit``), the bus-kind table (``registry``: driver, ``--bus`` parser, mock, scan,
guard per kind), ``--bus`` parsing (``spec``), and the control-rate loop that runs retargeted
targets through the safety filter onto a bus (``control``). The wire formats are in
``speechact.protocols``."""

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
