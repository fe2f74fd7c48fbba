"""Avatar sink options for ``speechact stream``: ``--ws``, ``--vmc``, ``--viewer`` (issue #6).

- ``--ws [HOST:PORT]``: WebSocket stream of frames (``speechact.driver.sinks.ws``), default
  127.0.0.1:8765; another host (e.g. 0.0.0.0) only when named, with a warning when there is no
  token. ``--ws-token`` (or the environment variable ``SPEECHACT_WS_TOKEN``) makes clients
  present a token. Browser pages may connect only from loopback origins (any port) unless
  ``--ws-allow-origin ORIGIN`` (repeatable, or ``*``) names theirs; others get HTTP 403.
- ``--vmc [HOST:PORT]``: VMC protocol over OSC/UDP (``speechact.driver.sinks.vmc``), default
  127.0.0.1:39539, ``--vmc-fps`` messages per second (default 30).
- ``--viewer PORT``: a live browser viewer on http://127.0.0.1:PORT/ (same WebSocket protocol,
  page and stream on one port; always localhost): the body as a skinned 3D mesh (orbit, zoom)
  and each robot sink's links as its servos are commanded, drawn with three.js vendored in
  ``driver/viewer/vendor/three`` (no network needed); the mesh comes from ``/body.json`` and
  ``/body.bin`` (``speechact.driver.sinks.viewer_scene``).
"""

from __future__ import annotations

import os
from pathlib import Path

from speechact.errors import InputError

VIEWER_DIR = Path(__file__).resolve().parent.parent / "viewer"
TOKEN_ENV = "SPEECHACT_WS_TOKEN"
WS_DEFAULT = "127.0.0.1:8765"
VMC_DEFAULT = "127.0.0.1:39539"

EPILOG = """\
avatar examples:
  --ws                      ws://127.0.0.1:8765/ (JSON; add ?format=binary for float32)
  --ws 0.0.0.0:9000 --ws-token s3cret   reachable from the LAN, clients add ?token=s3cret
  --ws --ws-allow-origin https://app.example:8443   a web app served from elsewhere may connect
  --vmc                     VMC to a VTuber app on this machine (VSeeFace: receiver port 39539)
  --vmc 192.168.1.20:39540 --vmc-fps 60
  --viewer 8080             open http://127.0.0.1:8080/ in a browser
"""


def add_arguments(p) -> None:
    """Add the avatar options (``--ws*``, ``--vmc*``, ``--viewer``) to parser ``p`` as one group."""
    g = p.add_argument_group(
        "avatar",
        "Stream to virtual avatars. The WebSocket protocol (hello, JSON or binary frames) is "
        "documented in speechact/driver/sinks/avatar_protocol.py, the VMC mapping in sinks/vmc.py.",
    )
    g.add_argument(
        "--ws",
        metavar="HOST:PORT",
        nargs="?",
        const=WS_DEFAULT,
        help=f"serve frames over WebSocket (bare --ws: {WS_DEFAULT}; host defaults to 127.0.0.1)",
    )
    g.add_argument(
        "--ws-token",
        metavar="TOKEN",
        help=f"clients must send ?token=TOKEN or 'Authorization: Bearer TOKEN' (also ${TOKEN_ENV})",
    )
    g.add_argument(
        "--ws-allow-origin",
        metavar="ORIGIN",
        action="append",
        default=[],
        help="also accept browser pages from ORIGIN (SCHEME://HOST[:PORT]; repeatable; * for any); "
        "by default only pages on localhost/127.0.0.1/[::1] (and non-browser clients) may connect",
    )
    g.add_argument(
        "--vmc",
        metavar="HOST:PORT",
        nargs="?",
        const=VMC_DEFAULT,
        help=f"send VMC (OSC over UDP) to a VTuber app (bare --vmc: {VMC_DEFAULT})",
    )
    g.add_argument("--vmc-fps", metavar="HZ", type=float, default=30.0, help="VMC send rate (default 30)")
    g.add_argument(
        "--viewer",
        metavar="PORT",
        type=int,
        help="serve the live 3D browser viewer (body mesh, robot links) on http://127.0.0.1:PORT/ "
        "(0: any free port)",
    )
    if p.epilog is None:
        p.epilog = EPILOG
    else:
        p.epilog += "\n" + EPILOG


def from_args(args, robot_sinks=()) -> list:
    """The avatar sinks the command line asks for (none if no avatar option is given).

    robot_sinks: robot sinks already built; their ``last_command_rad()`` goes to the viewer and
    to WebSocket clients.
    """
    from speechact.driver.sinks.ws import WebSocketSink, parse_endpoint

    token = getattr(args, "ws_token", None) or os.environ.get(TOKEN_ENV) or None
    origins = tuple(getattr(args, "ws_allow_origin", None) or ())
    sinks: list = []
    if getattr(args, "ws", None):
        host, port = parse_endpoint(args.ws, option="--ws", default_port=8765)
        sinks.append(
            WebSocketSink(
                host, port, token=token, name="ws", robot_sinks=robot_sinks, allowed_origins=origins
            )
        )
    if getattr(args, "vmc", None):
        from speechact.driver.sinks.vmc import DEFAULT_PORT, VmcSink

        host, port = parse_endpoint(args.vmc, option="--vmc", default_port=DEFAULT_PORT)
        sinks.append(VmcSink(host, port, rate_hz=args.vmc_fps))
    if getattr(args, "viewer", None) is not None:
        if not 0 <= args.viewer <= 65535:
            raise InputError(f"--viewer {args.viewer}: port must be 0..65535")
        sinks.append(
            WebSocketSink(
                "127.0.0.1",
                args.viewer,
                token=token,
                name="viewer",
                static_dir=VIEWER_DIR,
                robot_sinks=robot_sinks,
                allowed_origins=origins,
            )
        )
    return sinks
