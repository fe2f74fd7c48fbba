"""`speechact bus`: talk to a real bus: ``scan`` lists the servos on a Dynamixel or Feetech port."""

from __future__ import annotations

import argparse
import json
import math

from speechact.model.errors import InputError

DESCRIPTION = """\
Talk to a real bus.

  scan   list the servos on a serial port and each one's id, model, firmware, present position
         and hardware error / status bits. Nothing moves: torque is not touched. Use it to check
         wiring, ids and the baud rate before writing a robot YAML.
           dynamixel:PORT[@BAUD]  one broadcast ping (Protocol 2.0), then a read per servo;
           feetech:PORT[@BAUD]    a ping per id (scservo_sdk has no broadcast ping): each id
                                  that does not answer costs one status timeout (~35 ms at the
                                  adapter's default 16 ms latency timer), so --ids narrows it.
         MIT-mode CAN motors are not scanned: the protocol has no harmless query (a motor answers
         only the frames that enter MIT mode, which arms it, or commands, which move it).
"""

EXAMPLES = """\
examples:
  speechact bus scan --bus dynamixel:/dev/ttyUSB0               1 Mbps (the default)
  speechact bus scan --bus dynamixel:/dev/ttyUSB0@57600         a factory-new X-series servo
  speechact bus scan --bus dynamixel:/dev/ttyUSB0 --latency-ms 1   adapter latency timer set to 1 ms
  speechact bus scan --bus feetech:/dev/ttyACM0 --ids 1-6       an SO-101 arm (STS3215, 1 Mbps)
  speechact bus scan --bus feetech:/dev/ttyUSB0 --series scs    SCS servos (big-endian)
"""


def register(sub) -> None:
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
        help="list the servos on a Dynamixel or Feetech port",
        description=DESCRIPTION,
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument(
        "--bus", required=True, metavar="dynamixel:PORT[@BAUD] | feetech:PORT[@BAUD]", help="the port to scan"
    )
    s.add_argument(
        "--latency-ms",
        type=float,
        default=16.0,
        help="the USB adapter's latency timer (default 16, the FTDI default)",
    )
    s.add_argument("--ids", metavar="A-B", help="feetech: the ids to ping (default 0-252)")
    s.add_argument(
        "--series",
        choices=("sts", "scs"),
        default="sts",
        help="feetech: STS/SMS servos (little-endian, the default) or SCS servos (big-endian)",
    )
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
    from speechact.driver.bus.base import BusDisconnected
    from speechact.driver.bus.spec import parse_bus_spec

    spec = parse_bus_spec(args.bus)
    if spec.kind not in ("dynamixel", "feetech"):
        raise InputError(
            f"--bus {args.bus!r}: scan needs dynamixel:PORT[@BAUD] or feetech:PORT[@BAUD] (MIT-mode CAN "
            "motors only answer frames that enable or move them, so they are not scanned)"
        )
    if spec.kind == "dynamixel" and (args.ids or args.series != "sts"):
        raise InputError("--ids and --series apply to feetech:PORT scans (Dynamixel uses a broadcast ping)")
    baud = spec.baud or 1_000_000
    try:
        if spec.kind == "dynamixel":
            from speechact.driver.bus.dynamixel import scan

            found = scan(spec.port, baud, latency_timer_ms=args.latency_ms)
        else:
            from speechact.driver.bus.feetech import scan

            ids = parse_ids(args.ids)
            found = scan(spec.port, baud, ids=ids, series=args.series, latency_timer_ms=args.latency_ms)
    except BusDisconnected as e:
        raise InputError(str(e)) from None
    if args.json:
        print(json.dumps([r.__dict__ for r in found], indent=1))
        return 0 if found else 1
    if found:
        errs = "hardware_error" if spec.kind == "dynamixel" else "status"
        head = ("id", "model", "number", "fw", "position_rad", "deg", errs)
        print(f"{head[0]:>3}  {head[1]:<12} {head[2]:>6} {head[3]:>5} {head[4]:>12} {head[5]:>7}  {head[6]}")
        for r in found:
            pos = (
                f"{r.position_rad:12.4f} {math.degrees(r.position_rad):7.1f}"
                if r.position_rad is not None
                else " " * 20
            )
            bits = r.hardware_error if spec.kind == "dynamixel" else r.status
            model = r.model or "unknown"
            print(
                f"{r.servo_id:>3}  {model:<12} {r.model_number:>6} {str(r.firmware):>5} {pos}  "
                f"{','.join(bits) or '-'}"
            )
    print(f"found {len(found)} servo(s) on {spec.port} at {baud} baud")
    return 0 if found else 1
