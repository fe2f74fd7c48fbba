"""The bus kinds, in one table (as python-can's interface table): kind -> what the rest needs.

A ``BusKind`` holds, for one ``--bus`` prefix / YAML bus ``kind``:

- ``driver``: the ``Bus`` class ("module:Class", imported when first used, so that a robot
  without CAN never imports python-can's interfaces, nor one without Feetech scservo_sdk);
- ``parse``: ``--bus KIND:REST`` -> ``BusSpec`` (one-line errors), and ``override``: that spec
  applied to a one-bus robot's description;
- ``mock``: the protocol-level mock for ``--bus mock`` (in-process: started mock, bus options)
  and ``serve``: the same for ``speechact mock-bus`` (another process reaches it);
- ``scan``: ``speechact bus scan`` for this kind ("module:function" taking the spec and a
  ``ScanOptions``; None = the kind cannot be scanned) with the options it accepts;
- ``guard``: what the bus guard needs to reach the servos after this process is gone;
- ``answers_every_write``: every write is answered with the positions (CAN), so the
  controller reads every tick.

``bus_kind(name)`` looks a kind up; an unknown one is an ``InputError`` listing the known kinds.
A new bus kind is one entry here and its driver module; nothing else branches on the kind.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from speechact.driver.bus.spec import BusSpec, parse_can_spec, parse_serial_spec
from speechact.errors import InputError

MOCK_LATENCY_TIMER_MS = 4.0  # a pseudo-terminal has no USB latency timer
MOCK_REPLY_TIMEOUT_MS = 15.0  # in-process virtual CAN: thread scheduling, not the wire, sets the delay
# A reply from the in-process mock chain counts as late only past this: on a loaded 2-core host the
# mock's thread is scheduled tens of ms late while nothing is wrong with the "servo".
MOCK_LATE_MS = 30.0
# Tries per transaction against the in-process mock (a real bus: 2). On a loaded host the mock's
# thread can miss a 10 ms packet timeout twice in a row at start-up, and one unanswered
# configuration write ends the start ("write operating_mode: no reply"); the servo is not at fault.
MOCK_RETRIES = 4
# The status timeout at start-up (open, first read, torque on) against the in-process mock: each
# transaction gives up the interpreter lock several times (write, select, read on both sides), and
# behind a busy Python thread each hand-back can wait the 5 ms switch interval, so replies came
# 10-18 ms late with one busy thread (measured; the run-time timeout is 2 x 4 + 2 = 10 ms).
# 2 x 25 + 2 = 52 ms from open() to the first control tick and in the last round of the final
# torque-off (whose confirmations missed too); the control loop's run keeps MOCK_LATENCY_TIMER_MS.
MOCK_SETUP_LATENCY_TIMER_MS = 25.0


@dataclass(frozen=True)
class ScanOptions:
    """``speechact bus scan`` options; each kind takes the ones in its ``scan_options``."""

    latency_ms: float = 16.0
    ids: range | None = None
    series: str | None = None
    model: str | None = None


def _load(ref: str):
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class BusKind:
    """One bus kind (see the module docstring)."""

    name: str
    form: str  # the --bus form, for help and errors
    driver: str  # "module:Class"
    parse: Callable[[str, str, str], BusSpec]  # (kind, rest after "kind:", whole text)
    override: Callable  # (robot, bus config, spec) -> robot
    mock: Callable  # (robot, bus name, *, initial_rad, schedule) -> (started mock, bus options)
    serve: Callable  # (robot, bus config, *, schedule, robot_path, can_channel) -> (mock, text)
    guard: Callable  # (bus) -> GuardTarget
    scan: str | None = None  # "module:function" (spec, ScanOptions) -> (rows, where)
    scan_options: tuple[str, ...] = ("latency_ms",)
    answers_every_write: bool = False

    def driver_cls(self) -> type:
        """The bus class named by ``driver``, imported on first use."""
        return _load(self.driver)

    def scan_fn(self) -> Callable:
        """The scan function named by ``scan``, imported on first use; ``InputError`` if this kind cannot
        be scanned."""
        if self.scan is None:
            raise InputError(f"--bus {self.name}:...: this bus kind cannot be scanned")
        return _load(self.scan)


# ----------------------------------------------------------------- serial servo chains
def _serial_override(robot, b, spec: BusSpec):
    return robot.with_bus(b.name, port=spec.port, **({"baud": spec.baud} if spec.baud else {}))


def _serial_mock(chain_module: str):
    def start(robot, bus_name: str, *, initial_rad=None, schedule=None):
        chain_for_robot = _load(f"{chain_module}:chain_for_robot")
        chain = chain_for_robot(robot, bus_name, initial_rad=initial_rad, schedule=schedule).start()
        return chain, {
            "port": chain.path,
            "latency_timer_ms": MOCK_LATENCY_TIMER_MS,
            "late_ms": MOCK_LATE_MS,
            "retries": MOCK_RETRIES,
            "setup_latency_timer_ms": MOCK_SETUP_LATENCY_TIMER_MS,
        }

    return start


def _serial_serve(chain_module: str, kind: str, ids_hint: bool):
    def serve(robot, b, *, schedule=None, robot_path="ROBOT.yaml", can_channel=None):
        chain_for_robot = _load(f"{chain_module}:chain_for_robot")
        chain = chain_for_robot(robot, b.name, schedule=schedule).start()
        ids = f" --ids 0-{max(chain.servos)}" if ids_hint else ""
        text = (
            f"{kind} bus {b.name!r}: {len(chain.servos)} servos on {chain.path}\n"
            f"  try: speechact bus scan --bus {kind}:{chain.path}@{b.baud}{ids}\n"
            f"       speechact stream --motion REC.npz --robot {robot_path} --bus {kind}:{chain.path}"
        )
        return chain, text

    return serve


def _serial_guard(bus):
    from speechact.driver.bus.guard import GuardTarget

    series = getattr(getattr(bus, "series", None), "name", None)
    return GuardTarget(bus.kind, tuple(bus.servo_ids), port=bus.port_name, baud=bus.baud, series=series)


# ----------------------------------------------------------------- MIT-mode CAN
def _can_override(robot, b, spec: BusSpec):
    return robot.with_bus(b.name, interface=spec.interface, channel=spec.channel)


def _can_mock(robot, bus_name: str, *, initial_rad=None, schedule=None):
    from speechact.sim.mit_motors import motors_for_robot

    bank = motors_for_robot(robot, bus_name, initial_rad=initial_rad, schedule=schedule).start()
    return bank, {"interface": "virtual", "channel": bank.channel, "reply_timeout_ms": MOCK_REPLY_TIMEOUT_MS}


def _can_serve(robot, b, *, schedule=None, robot_path="ROBOT.yaml", can_channel=None):
    import can

    from speechact.sim.mit_motors import is_interface_local, motors_for_robot

    try:
        bank = motors_for_robot(
            robot, b.name, schedule=schedule, interface="udp_multicast", channel=can_channel
        ).start()
    except (can.CanError, OSError) as e:
        why = " ".join(f"{e} {e.__cause__ or ''}".split())
        raise InputError(
            f"can bus {b.name!r}: cannot open udp_multicast:{can_channel} ({why}); "
            "without IPv6 multicast, pass an IPv4 group such as --can-channel 239.74.163.2 "
            "(its traffic reaches the local network)"
        ) from None
    local = " (interface-local group)" if is_interface_local(can_channel) else ""
    text = (
        f"can bus {b.name!r}: {len(bank.motors)} MIT motors on udp_multicast:{can_channel}{local}\n"
        f"  try: speechact bus scan --bus can:udp_multicast:{can_channel}\n"
        f"       speechact stream --motion REC.npz --robot {robot_path} --bus can:udp_multicast:{can_channel}"
    )
    return bank, text


def _can_guard(bus):
    from speechact.driver.bus.guard import GuardTarget

    return GuardTarget(
        "can", tuple(bus.servo_ids), interface=bus.interface, channel=bus.channel, bitrate=bus.bitrate
    )


BUS_KINDS: dict[str, BusKind] = {
    k.name: k
    for k in (
        BusKind(
            "dynamixel",
            "dynamixel:PORT[@BAUD]",
            "speechact.driver.bus.dynamixel:DynamixelBus",
            parse_serial_spec,
            _serial_override,
            _serial_mock("speechact.sim.dxl_chain"),
            _serial_serve("speechact.sim.dxl_chain", "dynamixel", ids_hint=False),
            _serial_guard,
            scan="speechact.driver.bus.dynamixel:scan_spec",
        ),
        BusKind(
            "feetech",
            "feetech:PORT[@BAUD]",
            "speechact.driver.bus.feetech:FeetechBus",
            parse_serial_spec,
            _serial_override,
            _serial_mock("speechact.sim.feetech_chain"),
            _serial_serve("speechact.sim.feetech_chain", "feetech", ids_hint=True),
            _serial_guard,
            scan="speechact.driver.bus.feetech:scan_spec",
            scan_options=("latency_ms", "ids", "series"),
        ),
        BusKind(
            "can",
            "can:INTERFACE:CHANNEL",
            "speechact.driver.bus.can_mit:CanMitBus",
            parse_can_spec,
            _can_override,
            _can_mock,
            _can_serve,
            _can_guard,
            scan="speechact.driver.bus.can_scan:scan_spec",
            scan_options=("ids", "model"),
            answers_every_write=True,
        ),
    )
}


def known_kinds() -> str:
    """The accepted ``--bus`` kinds, comma-separated, for help and error messages."""
    return ", ".join(["mock", *sorted(BUS_KINDS)])


def bus_kind(name: str, *, what: str = "bus kind") -> BusKind:
    """The registry entry for ``name``; an unknown one -> ``InputError`` listing the known kinds."""
    try:
        return BUS_KINDS[name]
    except KeyError:
        raise InputError(f"unknown {what} {name!r}; known: {known_kinds()}") from None
