"""``speechact bus scan --bus can:INTERFACE:CHANNEL``: which MIT-mode motors answer on a CAN bus.

MIT-mode firmware has no pure query: of the frames it answers, the exit-MIT-mode frame
(``FF..FD``, disable) is the one that cannot move anything, so each id gets that and the motors
that reply are listed (see ``scan``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import can

from speechact.driver.bus.base import BusDisconnected
from speechact.errors import InputError
from speechact.protocols.mit import DAMIAO_STATES, MIT_EXIT, MIT_REPLY_FORMATS, unpack_mit_reply
from speechact.retarget_robot.actuators import MIT_MODELS


@dataclass(frozen=True)
class ScanResult:
    """One MIT motor found by ``scan``: its id, the CAN id it answered on, the reply format
    ("ak": 6 bytes, "damiao": 8 bytes with a state nibble), its position (with ``model`` given:
    the model's ranges decode it) and its state (Damiao: the state's name; AK: none)."""

    servo_id: int
    reply_id: int
    reply: str
    position_rad: float | None
    state: str | None


SCAN_IDS = range(1, 33)


def _scan_match(mid: int, data: bytes) -> str | None:
    """The reply format of ``data`` if it is motor ``mid``'s reply, else None."""
    if len(data) == MIT_REPLY_FORMATS["ak"] and data[0] == mid & 0xFF:
        return "ak"
    if len(data) == MIT_REPLY_FORMATS["damiao"] and data[0] & 0xF == mid & 0xF:
        return "damiao"
    return None


def scan(
    interface: str,
    channel: str,
    *,
    ids: Sequence[int] = SCAN_IDS,
    bitrate: int = 1_000_000,
    reply_timeout_ms: float = 20.0,
    model: str | None = None,
) -> list[ScanResult]:
    """Ask each id on a CAN bus with the exit-MIT-mode frame (``FF..FD``: disable) and list the
    motors that answer.

    MIT-mode firmware answers the special frames with its state; of them, exit is the one that
    cannot move anything (a motor already disabled stays so; one that something else drives goes
    limp: scan a robot that is at rest). A reply belongs to the id asked when its first byte
    carries that id (AK: the id; Damiao: its low nibble, with the state above it). Costs one
    ``reply_timeout_ms`` per id that does not answer.
    """
    if model is not None and model not in MIT_MODELS:
        raise InputError(f"--model {model!r}: unknown MIT model; known: {', '.join(MIT_MODELS)}")
    decode = MIT_MODELS.get(model) if model else None
    try:
        bus = can.Bus(interface=interface, channel=channel, bitrate=bitrate)
    except (can.CanError, OSError, ValueError, ImportError) as e:
        raise BusDisconnected(f"CAN {interface}:{channel}: cannot open ({e})") from None
    out = []
    try:
        for mid in ids:
            while bus.recv(timeout=0.0) is not None:
                pass  # a late reply to the previous id
            bus.send(can.Message(arbitration_id=mid, data=MIT_EXIT, is_extended_id=False), timeout=0.05)
            deadline = time.monotonic() + reply_timeout_ms / 1000.0
            while (left := deadline - time.monotonic()) > 0:
                msg = bus.recv(timeout=left)
                if msg is None:
                    break
                data = bytes(msg.data)
                fmt = _scan_match(mid, data)
                if fmt is None:
                    continue
                pos = None
                if decode is not None and decode.reply == fmt:
                    pos = unpack_mit_reply(decode, data).p_rad
                state = None
                if fmt == "damiao":
                    code = data[0] >> 4
                    state = DAMIAO_STATES.get(code, f"{code:#x}")
                out.append(ScanResult(mid, msg.arbitration_id, fmt, pos, state))
                break
        return out
    finally:
        bus.shutdown()


def scan_spec(spec, options) -> tuple[list[ScanResult], str]:
    """``speechact bus scan --bus can:INTERFACE:CHANNEL`` (the bus-kind registry's entry)."""
    found = scan(spec.interface, spec.channel, ids=options.ids or SCAN_IDS, model=options.model)
    return found, f"can:{spec.interface}:{spec.channel}"
