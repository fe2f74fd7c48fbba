"""What the serial-servo buses (Dynamixel, Feetech) share about their port: the SDK ``PortHandler``
with the adapter's latency timer as a parameter, opening with typed errors, and closing quietly.

dynamixel-sdk and scservo_sdk (Feetech's fork of it) have ``PortHandler`` classes with the same
attributes, so one mixin serves both: ``class Port(LatencyTimer, scservo_sdk.PortHandler)``.
"""

from __future__ import annotations

import select
import termios

from speechact.driver.bus.base import BusDisconnected

IO_ERRORS = (OSError, termios.error)  # pyserial's SerialException is an OSError
TORQUE_OFF_ROUNDS = 3  # broadcast + per-id torque-off rounds at shutdown
PROBE_SPACING_S = 0.05  # at most one silent servo is pinged this often: a ping that times out costs
# a whole status timeout, and many silent servos must not eat the control rate


class LatencyTimer:
    """Mixin for an SDK ``PortHandler``: the status-packet timeout from the adapter's latency timer.

    The SDKs assume the FTDI default of 16 ms; with the adapter set to 1 ms (or on a
    pseudo-terminal) a smaller value makes a missing servo cost milliseconds instead of ~35 ms.
    Reads wait briefly for data instead of spinning.
    """

    def __init__(self, port_name: str, latency_timer_ms: float) -> None:
        super().__init__(port_name)
        self.latency_timer_ms = float(latency_timer_ms)

    def setPacketTimeout(self, packet_length):  # noqa: N802 - SDK method name
        """Start the status-packet timeout, in ms: the packet's bytes on the wire plus twice the adapter's
        latency timer plus 2 ms (the SDK uses a fixed 16 ms latency)."""
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + self.latency_timer_ms * 2.0 + 2.0

    def readPort(self, length):  # noqa: N802 - SDK method name
        """Up to ``length`` bytes that have arrived; when there are none, wait up to 0.2 ms for input so
        the SDK's polling loop does not spin."""
        data = self.ser.read(length)
        if not data:
            select.select([self.ser.fileno()], [], [], 0.0002)
        return data


def open_port(port, baud: int):
    """Open an SDK port at ``baud``; ``BusDisconnected`` naming the port when it cannot be."""
    try:
        if not port.openPort() or not port.setBaudRate(baud):
            raise BusDisconnected(f"{port.port_name}: cannot open at {baud} baud")
    except IO_ERRORS as e:
        raise BusDisconnected(f"{port.port_name}: cannot open ({e})") from None
    return port


def close_port(port) -> None:
    """Close an SDK port, ignoring a device that is already gone."""
    if port is None:
        return
    try:
        if port.ser is not None:
            port.closePort()
    except IO_ERRORS:
        pass


def torque_off_rounds(
    servos: list, broadcast, confirm, rounds: int = TORQUE_OFF_ROUNDS, before_last=None, time_left_s=None
) -> list:
    """Torque-off rounds: ``broadcast()`` (no reply), then ``confirm(servo)`` for each unconfirmed
    servo (True when its reply came back); returns the servos that never confirmed. I/O errors
    propagate to the caller (the port is gone). ``before_last()``, if given, runs before the last
    round (e.g. a longer status timeout for the servos still unconfirmed). ``time_left_s()``, if
    given, bounds the whole: once it is <= 0 no further confirmation is asked for (the first
    broadcast always goes out), so it ends at most one status timeout past the deadline."""
    left = list(servos)
    for k in range(rounds):
        if k and time_left_s is not None and time_left_s() <= 0:
            break
        if before_last is not None and k == rounds - 1:
            before_last()
        broadcast()
        still = []
        for s in left:
            if (time_left_s is not None and time_left_s() <= 0) or not confirm(s):
                still.append(s)
        left = still
        if not left:
            break
    return left
