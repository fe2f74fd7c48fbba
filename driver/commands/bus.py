"""`speechact bus`: talk to a real bus: ``scan`` lists the servos on a Dynamixel or Feetech port
or the MIT motors on a CAN bus (each kind's scan is its entry in ``driver.bus.registry``)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

from speechact.errors import InputError

DESCRIPTION = """\
Talk to a real bus.

  scan   list the servos on a bus and each one's id, model, firmware, present position and
         hardware error / status bits. Use it to check wiring, ids and the baud rate before
         writing a robot YAML.
           dynamixel:PORT[@BAUD]  one broadcast ping (Protocol 2.0), then a read per servo;
                                  nothing moves, torque is not touched;
           feetech:PORT[@BAUD]    a ping per id (scservo_sdk has no broadcast ping): each id
                                  that does not answer costs one status timeout (~35 ms at the
                                  adapter's default 16 ms latency timer), so --ids narrows it;
                                  nothing moves, torque is not touched;
           can:INTERFACE:CHANNEL  MIT-mode motors (T-Motor / CubeMars AK, Damiao): the protocol
                                  has no pure query, so each id (--ids, default 1-32) gets the
                                  exit-MIT-mode frame (disable), which every such firmware
                                  answers with its state: nothing moves, but a motor that
                                  something else is driving goes limp, so scan a robot at rest.
                                  --model NAME decodes the positions in that model's ranges.
"""

EXAMPLES = """\
examples:
  speechact bus scan --bus dynamixel:/dev/ttyUSB0               1 Mbps (the default)
  speechact bus scan --bus dynamixel:/dev/ttyUSB0@57600         a factory-new X-series servo
  speechact bus scan --bus dynamixel:/dev/ttyUSB0 --latency-ms 1   adapter latency timer set to 1 ms
  speechact bus scan --bus feetech:/dev/ttyACM0 --ids 1-6       an SO-101 arm (STS3215, 1 Mbps)
  speechact bus scan --bus feetech:/dev/ttyUSB0 --series scs    SCS servos (big-endian)
  speechact bus scan --bus can:socketcan:can0 --ids 1-8 --model DM-J4310   Damiao motors 1..8
"""


def register(sub) -> None:
    """Add ``speechact bus`` and its ``scan`` action to the CLI's subparsers."""
    p = sub.add_parser(
        "bus",
        help="talk to a real bus: scan for servos",
        description=DESCRIPTION,
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bsub = p.add_subparsers(dest="bus_command", metavar="ACTION")
    s = bsub.add_parser(
        "scan",
        help="list the servos on a Dynamixel or Feetech port or the MIT motors on a CAN bus",
        description=DESCRIPTION,
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument(
        "--bus",
        required=True,
        metavar="dynamixel:PORT[@BAUD] | feetech:PORT[@BAUD] | can:INTERFACE:CHANNEL",
        help="the bus to scan",
    )
    s.add_argument(
        "--latency-ms",
        type=float,
        default=16.0,
        help="serial buses: the USB adapter's latency timer (default 16, the FTDI default)",
    )
    s.add_argument("--ids", metavar="A-B", help="feetech, can: the ids to ask (default 0-252; can: 1-32)")
    s.add_argument(
        "--series",
        choices=("sts", "scs"),
        help="feetech: STS/SMS servos (little-endian, the default) or SCS servos (big-endian)",
    )
    s.add_argument("--model", metavar="NAME", help="can: the MIT model whose ranges decode the positions")
    s.add_argument("--json", action="store_true", help="print JSON instead of a table")
    s.set_defaults(func=run_scan)
    p.set_defaults(func=lambda args: _usage(p))


def _usage(p) -> int:
    p.print_help()
    return 2


def parse_ids(text: str | None) -> range:
    """``--ids A-B`` (or one id) -> a range of servo ids within 0..252."""
    if not text:
        return range(0, 253)
    a, dash, b = text.partition("-")
    try:
        lo = int(a)
        hi = int(b) if dash else lo
    except ValueError:
        raise InputError(f"--ids {text!r}: expected A-B or one id, e.g. 1-6") from None
    if not 0 <= lo <= hi <= 252:
        raise InputError(f"--ids {text!r}: expected 0 <= A <= B <= 252")
    return range(lo, hi + 1)


def run_scan(args) -> int:
    """``speechact bus scan``: list what answers on the bus as a table or ``--json``; returns 0 if anything
    was found, 1 if not. ``InputError`` for a bad ``--bus``, an option the kind does not take, or a port
    or interface that cannot be opened."""
    from speechact.driver.bus.base import BusDisconnected
    from speechact.driver.bus.registry import BUS_KINDS, ScanOptions, bus_kind
    from speechact.driver.bus.spec import parse_bus_spec

    spec = parse_bus_spec(args.bus)
    if spec.kind == "mock":
        raise InputError("--bus mock: scan the port or channel that `speechact mock-bus` prints")
    kind = bus_kind(spec.kind)
    given = {"ids": args.ids, "series": args.series, "model": args.model}
    for opt, value in given.items():
        if value is not None and opt not in kind.scan_options:
            takers = " and ".join(k.name for k in BUS_KINDS.values() if opt in k.scan_options)
            raise InputError(f"--{opt} applies to {takers} scans, not to {spec.kind}")
    options = ScanOptions(
        latency_ms=args.latency_ms,
        ids=parse_ids(args.ids) if args.ids else None,
        series=args.series,
        model=args.model,
    )
    try:
        found, where = kind.scan_fn()(spec, options)
    except BusDisconnected as e:
        raise InputError(str(e)) from None
    rows = [dataclasses.asdict(r) for r in found]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0 if found else 1
    if rows:
        for line in table(rows):
            print(line)
    print(f"found {len(found)} servo(s) on {where}")
    return 0 if found else 1


HEADS = {"servo_id": "id", "model_number": "number", "firmware": "fw"}


def _cell(key: str, value) -> list[str]:
    if key == "position_rad":
        if value is None:
            return ["-", "-"]
        return [f"{value:.4f}", f"{math.degrees(value):.1f}"]
    if value is None:
        return ["-"]
    if isinstance(value, list):
        return [",".join(value) or "-"]
    return [str(value)]


def table(rows: list[dict]) -> list[str]:
    """Scan results as aligned text columns (position also in degrees); the id comes first."""
    keys = list(rows[0])
    head = [h for k in keys for h in ([HEADS.get(k, k), "deg"] if k == "position_rad" else [HEADS.get(k, k)])]
    cells = [[c for k in keys for c in _cell(k, r[k])] for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *cells, strict=True)]
    return [
        "  ".join(x.ljust(w) for x, w in zip(line, widths, strict=True)).rstrip() for line in [head, *cells]
    ]
