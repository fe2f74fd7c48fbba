"""`speechact mock-bus`: serve simulated servos for a robot description, or preview a recording."""

from __future__ import annotations

import argparse
import ipaddress
import sys
import time

from speechact.errors import InputError

DESCRIPTION = """\
Serve the robot's buses from protocol-level simulators, so that your own setup (or another
`speechact stream`) can be tested without hardware:

- a Dynamixel bus becomes a chain of simulated X-series servos answering Protocol 2.0 on a
  pseudo-terminal: open the printed path like a U2D2 (dynamixel-sdk, Dynamixel Wizard...);
- a Feetech bus becomes a chain of simulated STS/SCS servos on a pseudo-terminal: open the
  printed path like the arm's USB adapter (scservo_sdk, LeRobot...);
- a CAN bus becomes simulated MIT-mode motors on python-can's udp_multicast interface, for
  other processes on this machine: use --bus can:udp_multicast:GROUP. The default GROUP is an
  interface-local IPv6 group (ff01::/16), which the kernel never sends on or accepts from a
  network, and the mock's own socket sends with hop limit 0 and takes only multicast datagrams.
  The other side (stream, with python-can's defaults) binds UDP port 43113 on every address:
  a host that can reach this machine's port 43113 can still send datagrams to that process
  (firewall the port on an untrusted network). A GROUP other than ff01::/16 also carries
  stream's frames onto the local network (python-can sends with TTL / hop limit 1): mock-bus
  warns when given one.

With --preview OUT.png --motion REC.npz it serves nothing: it runs the recording through the
retargeting and the safety filter and draws the commands the robot would get.
"""

FAULTS_HELP = """\
fault SPEC (comma-separated KIND[:ID][=VALUE][@START[-END]], seconds since the mock started):
  silent:3@2-4      servo 3 stops answering from 2 s to 4 s
  overload:12@5     hardware error (Dynamixel bit 5 / Feetech status bit 5 / Damiao 0xE) from 5 s on
  overheat:12@5-6   overheating (Dynamixel bit 2 / Feetech status bit 2 / Damiao 0xB)
  crc:14@3-3.5      corrupted replies
  late:13=25@1-2    replies 25 ms late
  vanish@8-9        the port vanishes and comes back (CAN: the bus goes quiet)

examples:
  speechact mock-bus --robot config/robots/dxl_upper_body.yaml
  speechact mock-bus --robot config/robots/dxl_upper_body.yaml --faults silent:3@5-8,vanish@12-13
  speechact mock-bus --robot config/robots/can_mit_arms.yaml --can-channel ff01::5350:4143:55
  speechact mock-bus --robot config/robots/so101_follower.yaml --faults overload:3@4-6
  speechact mock-bus --robot config/robots/dxl_upper_body.yaml --motion take.npz --preview take.png
"""

DEFAULT_CAN_GROUP = "ff01::5350:4143:54"  # interface-local scope: stays on this machine


def check_can_group(group: str) -> str | None:
    """Refuse a --can-channel that is not a multicast address; return a warning (or None) saying
    whether the traffic stays on this machine."""
    from speechact.sim.mit_motors import is_interface_local

    try:
        a = ipaddress.ip_address(group)
    except ValueError:
        raise InputError(
            f"--can-channel {group!r}: expected a multicast IP address, e.g. {DEFAULT_CAN_GROUP}"
        ) from None
    if not a.is_multicast:
        raise InputError(
            f"--can-channel {group}: not a multicast address (IPv6 ff00::/8 or IPv4 224.0.0.0/4), "
            f"e.g. {DEFAULT_CAN_GROUP}"
        )
    if is_interface_local(group):
        return None
    return (
        f"warning: --can-channel {group} is not an interface-local IPv6 group (ff01::/16): the "
        "frames `stream` sends to it leave this machine (python-can's TTL / hop limit 1) and hosts "
        f"on the local network can send frames to it; the default {DEFAULT_CAN_GROUP} stays here"
    )


def register(sub) -> None:
    """Add ``speechact mock-bus`` and its options to the CLI's subparsers."""
    p = sub.add_parser(
        "mock-bus",
        help="serve simulated servos for a robot description (or preview a recording)",
        description=DESCRIPTION,
        epilog=FAULTS_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--robot", required=True, metavar="ROBOT.yaml", help="robot description")
    p.add_argument("--faults", metavar="SPEC", help="inject faults (see below)")
    p.add_argument(
        "--duration-s",
        "--duration",
        dest="duration",
        type=float,
        metavar="S",
        help="stop after S seconds (default: until Ctrl-C; --duration is the old spelling)",
    )
    p.add_argument(
        "--can-channel",
        default=DEFAULT_CAN_GROUP,
        metavar="GROUP",
        help=f"udp_multicast group for CAN buses (default {DEFAULT_CAN_GROUP}, interface-local: see above)",
    )
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--motion", metavar="REC.npz", help="with --preview: the recording to preview")
    p.add_argument("--preview", metavar="OUT.png", help="draw the commands for --motion instead of serving")
    p.set_defaults(func=run)


def run(args) -> int:
    """``speechact mock-bus``: serve simulated servos for every bus of ``--robot`` until Ctrl-C or
    ``--duration-s`` (or, with ``--preview`` and ``--motion``, preview a recording); the exit status.
    ``InputError`` for a bad robot file, fault SPEC, duration, or a lone ``--preview`` / ``--motion``."""
    from speechact.retarget_robot.description import load_robot
    from speechact.sim.faults import FaultSchedule

    robot = load_robot(args.robot)
    if args.preview or args.motion:
        if not (args.preview and args.motion):
            raise InputError("--preview and --motion go together")
        return _preview(robot, args)
    if args.duration is not None and args.duration <= 0:
        raise InputError(f"--duration-s must be > 0 seconds, got {args.duration}")
    FaultSchedule.parse(args.faults)
    if any(b.kind == "can" for b in robot.buses):
        note = check_can_group(args.can_channel)
        if note:
            print(note, file=sys.stderr, flush=True)
    return _serve(robot, args)


def _serve(robot, args) -> int:
    from speechact.driver.bus.registry import bus_kind
    from speechact.driver.stream import SIGNAL_EXIT, Terminated, sigterm_raises
    from speechact.sim.faults import FaultSchedule

    mocks = []
    try:
        for b in robot.buses:
            mock, text = bus_kind(b.kind).serve(
                robot,
                b,
                schedule=FaultSchedule.parse(args.faults),
                robot_path=args.robot,
                can_channel=args.can_channel,
            )
            mocks.append(mock)
            print(text, flush=True)
        t0 = time.monotonic()
        status = 0
        with sigterm_raises():
            try:
                while args.duration is None or time.monotonic() - t0 < args.duration:
                    time.sleep(0.5)
                    if not args.quiet:
                        print(
                            "\r" + "  ".join(_status(m) for m in mocks), end="", file=sys.stderr, flush=True
                        )
            except KeyboardInterrupt:
                status = SIGNAL_EXIT["interrupted"]
            except Terminated:
                status = SIGNAL_EXIT["terminated"]
        if not args.quiet:
            print(file=sys.stderr)
    finally:
        for m in mocks:
            m.close()
    return status


def _status(mock) -> str:
    torque = mock.torque()
    on = sum(torque.values())
    return f"t={mock.elapsed_s():6.1f}s torque {on}/{len(torque)} packets {mock.packets_heard()}"


def _preview(robot, args) -> int:
    import numpy as np

    from speechact.model.data.motion import load_motion_npz
    from speechact.sim.preview import render_preview, simulate_commands

    m = load_motion_npz(args.motion)
    joints = None
    if robot.needs_joint_positions:
        from speechact.model.body.models import load_body_model

        joints = load_body_model().joints(m["poses"], m["trans"], m["betas"])
    t, q = simulate_commands(robot, m["poses"], joints)
    out = render_preview(robot, t, q, args.preview, title=f"{robot.name}: {args.motion}")
    lim_ok = bool(
        np.all(
            [
                (q[:, i] >= j.min_rad - 1e-9).all() and (q[:, i] <= j.max_rad + 1e-9).all()
                for i, j in enumerate(robot.joints)
            ]
        )
    )
    print(f"preview: {out} ({len(t)} commands over {t[-1]:.1f} s, all within limits: {lim_ok})")
    return 0
