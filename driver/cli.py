"""``speechact`` command line: one subcommand per module in ``speechact.driver.commands``."""

from __future__ import annotations

import argparse
import signal
import sys

from speechact import __version__
from speechact.driver.commands import COMMANDS
from speechact.driver.stream import Terminated, sigterm_raises
from speechact.errors import InputError, NotBuiltError

EPILOG = """\
examples:
  speechact demo                                   speech -> model -> simulated robot + viewer
  speechact generate talk.wav -o talk.npz          whole file, offline
  speechact stream --audio mic --ws 127.0.0.1:8765 live, to avatars
  speechact stream --audio mic:ReSpeaker --vmc --play   a USB mic array, voice monitor in sync
  speechact say "Hello, I am a robot." --viewer 8080     text to speech, in sync
  speechact devices                                audio inputs and outputs
  speechact stream --motion take.npz --robot config/robots/dxl_upper_body.yaml --bus mock
  speechact bus scan --bus dynamixel:/dev/ttyUSB0@1000000

Run `speechact COMMAND --help` for each command's options.
"""


def build_parser() -> argparse.ArgumentParser:
    """The ``speechact`` argument parser with every command's subparser (``COMMANDS``)."""
    p = argparse.ArgumentParser(
        prog="speechact",
        description="Live speech to whole-body SMPL-X motion (SpeechAct), for robots and avatars.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"speechact {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the ``speechact`` command in ``argv`` (default ``sys.argv[1:]``) and return its exit status: the
    command's own, 2 for no command or an ``InputError`` (printed as one line), 3 for a command not
    built yet, 128 + the signal for Ctrl-C or SIGTERM (SIGTERM is caught only when called from the main
    thread)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        with sigterm_raises():
            return int(args.func(args) or 0)
    except InputError as e:
        print(f"speechact {args.command}: error: {e}", file=sys.stderr)
        return 2
    except NotBuiltError as e:
        print(f"speechact {args.command}: not built yet: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"speechact {args.command}: interrupted", file=sys.stderr)
        return 128 + signal.SIGINT
    except Terminated:
        print(f"speechact {args.command}: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
