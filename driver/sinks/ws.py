"""WebSocket sink: the motion stream for avatar apps (three.js, Unity, Unreal) and the viewer.

The messages (hello, frames in JSON or binary, the client's format request) are defined in
``speechact.driver.sinks.avatar_protocol``; this module is the server that speaks them, with the
address and origin rules of ``ws_access``, the plain-HTTP routes of ``ws_http``, the per-client
queues and fan-out of ``ws_clients``, the loop thread of ``ws_loop`` and the capped log lines of
``ws_log``. Connect to ``ws://HOST:PORT/`` (or ``/ws``).

- Origin: browsers send the page's origin with the upgrade request, and any page the user has
  open may try to connect. Accepted by default: no ``Origin`` (non-browser clients) and the
  loopback origins ``http(s)://localhost|127.0.0.1|[::1]`` with any port (which includes the
  viewer's own page); ``allowed_origins`` (``--ws-allow-origin ORIGIN``, repeatable, or ``*``
  for any) adds more. Other origins are refused with HTTP 403 before the upgrade (by websockets'
  own ``origins`` check) and the first refusal of each origin is logged in one line.
- The server pings every 20 s; a client that does not answer within 20 s is disconnected.
- Plain HTTP GETs (with ``static_dir``, the viewer): the folder's files (subfolders included)
  and the ``generated`` routes, e.g. the viewer's ``/body.json`` and ``/body.bin`` (the skinned
  body mesh, made on first request in a worker thread, then cached).

Binding an address that is not loopback without a token prints a warning: the stream is then
readable by anyone who can reach the port.

Each client has its own bounded queue (``client_queue_frames``, default 30 = 1 s) and send
task; when a client cannot keep up its oldest queued frames are dropped and counted, so the
engine and the other clients never wait for it. The engine thread's ``write`` only hands the
frame to the server's event loop; encoding happens there, once per format per frame.
"""

from __future__ import annotations

import asyncio
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from speechact.driver.sinks.avatar_protocol import (
    BINARY_BYTES,
    BINARY_FIELDS,
    BINARY_FLOATS,
    BINARY_HEADER,
    BINARY_MAGIC,
    FORMATS,
    JSON_DECIMALS,
    MAX_CLIENT_MESSAGE_BYTES,
    SCHEMA,
    SCHEMA_VERSION,
    BadClientMessage,
    binary_layout,
    decode_binary_frame,
    encode_binary_frame,
    encode_json_frame,
    format_reply,
    hello_message,
    parse_client_message,
    short_value,
)
from speechact.driver.sinks.viewer_scene import robot_models
from speechact.driver.sinks.ws_access import (
    ANY_ORIGIN,
    DEFAULT_HOST,
    LOOPBACK_ORIGIN_RE,
    ORIGIN_RE,
    Refusal,
    check_upgrade,
    is_loopback_host,
    normalize_origin,
    origin_filter,
    parse_endpoint,
)
from speechact.driver.sinks.ws_clients import CLIENT_SNDBUF_BYTES, ClientSet
from speechact.driver.sinks.ws_http import HttpRoutes
from speechact.driver.sinks.ws_log import MAX_CLIENT_LOG_LINES, ClientLog, OneLineLog
from speechact.driver.sinks.ws_loop import LoopThread, StartTimeout
from speechact.errors import InputError
from speechact.frame import MotionFrame
from speechact.model.body.skeleton import Skeleton, default_skeleton

# The protocol's and the access policy's names, re-exported: ``from speechact.driver.sinks.ws
# import encode_json_frame, parse_endpoint`` and the like keep working.
__all__ = [
    "ANY_ORIGIN",
    "BINARY_BYTES",
    "BINARY_FIELDS",
    "BINARY_FLOATS",
    "BINARY_HEADER",
    "BINARY_MAGIC",
    "CLIENT_SNDBUF_BYTES",
    "DEFAULT_HOST",
    "FORMATS",
    "JSON_DECIMALS",
    "LOOPBACK_ORIGIN_RE",
    "MAX_CLIENT_LOG_LINES",
    "MAX_CLIENT_MESSAGE_BYTES",
    "ORIGIN_RE",
    "SCHEMA",
    "SCHEMA_VERSION",
    "WebSocketSink",
    "binary_layout",
    "check_upgrade",
    "decode_binary_frame",
    "encode_binary_frame",
    "encode_json_frame",
    "is_loopback_host",
    "normalize_origin",
    "origin_filter",
    "parse_client_message",
    "parse_endpoint",
    "short_value",
]

# websockets' write buffer per client: with the client queue and the kernel send buffer
# (CLIENT_SNDBUF_BYTES) this bounds how stale a slow client's stream can get before drops.
WRITE_LIMIT_BYTES = 32 * 1024
START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0
CLOSE_TIMEOUT_S = 1.0
FLUSH_TIMEOUT_S = 1.0


class WebSocketSink:
    """Serves the motion stream over WebSocket (and, with ``static_dir``, a web page over HTTP).

    host, port: where to listen (port 0 picks a free one; see ``.port`` after ``open``).
    token: if set, clients must present it (query ``token=`` or ``Authorization: Bearer``).
    static_dir: serve the files in this folder for plain HTTP GETs (``/`` is index.html).
    generated: more HTTP routes, ``{path: () -> (body bytes, content type)}``; each is made
        once, on its first request, off the event loop, and cached. Default: none, except for
        the viewer's folder (``avatar.VIEWER_DIR``), which comes with the body mesh's routes.
    robot_sinks: sinks with ``last_command_rad() -> dict | None``; their latest commands go into
        each JSON frame's ``robots``.
    skeleton: for joint positions of frames that lack them (default: the bundled body model).
    client_queue_frames: per-client backlog before the oldest frames are dropped.
    max_clients: further connections are refused with HTTP 503.
    allowed_origins: browser origins accepted besides the loopback ones (``"*"``: any origin).
    option: the command-line option named in error messages (default ``--NAME``).
    announce: where ``open`` prints the URL, and where warnings and dropped clients are
        logged, one line each (None: silent).
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = 8765,
        *,
        token: str | None = None,
        name: str = "ws",
        static_dir: str | Path | None = None,
        generated=None,
        robot_sinks=(),
        skeleton: Skeleton | None = None,
        client_queue_frames: int = 30,
        max_clients: int = 64,
        allowed_origins: Sequence[str] = (),
        option: str | None = None,
        announce=sys.stderr,
    ):
        self._clients = ClientSet(client_queue_frames)  # ValueError unless >= 1
        if token is not None and not token:
            raise InputError("--ws-token: the token must not be empty")
        self.name = name
        self.option = option or f"--{name}"
        self.origins = origin_filter(allowed_origins)
        self.host, self._port_requested = host, int(port)
        self.token = token
        self._log = ClientLog(name, announce)
        self._http = HttpRoutes(static_dir, generated, on_error=self._http_error)
        self.static_dir = self._http.static_dir
        self.robot_sinks = tuple(robot_sinks)
        self.skeleton = skeleton
        self.client_queue_frames = client_queue_frames
        self.max_clients = max_clients
        self.port: int | None = None
        self._bound_hosts: list[str] = []
        self.bound_address: tuple | None = None  # (host, port) the socket is bound to, after open
        self._server = LoopThread(f"{name}-server")
        self._hello_base: dict | None = None
        # counters (written by the loop thread, read by anyone)
        self.frames_in = 0
        self.frames_lost_closed = 0
        self.clients_total = 0
        self.rejected_token = 0
        self.rejected_other = 0
        self.closed_bad_input = 0
        self.rejected_origin = 0
        self.client_errors = 0
        self.unsent_at_close = 0
        self.frames_not_finite = 0

    # -- Sink protocol -----------------------------------------------------------------------

    @property
    def announce(self):
        """Where ``open`` prints the URL and client problems are logged (None: silent)."""
        return self._log.stream

    @announce.setter
    def announce(self, stream) -> None:
        self._log.stream = stream

    @property
    def http_served(self) -> int:
        """Plain HTTP responses served (200s)."""
        return self._http.served

    @property
    def url(self) -> str:
        """The WebSocket URL clients connect to (after ``open``)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}/"

    @property
    def http_url(self) -> str:
        """The HTTP URL of the served page (with ``static_dir``)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def open(self) -> None:
        """Start the server thread and wait until it listens; ``InputError`` when it cannot."""
        if self.skeleton is None:
            self.skeleton = default_skeleton()
        self._hello_base = hello_message(
            "json",
            self.skeleton.rest_joints_m,
            [s.name for s in self.robot_sinks],
            robot_models(self.robot_sinks),
        )
        where = f"{self.option} {self.host}:{self._port_requested}"
        try:
            self._server.start(self._serve, START_TIMEOUT_S, STOP_TIMEOUT_S)
        except StartTimeout:
            raise InputError(f"{where}: server did not start in time") from None
        except Exception as e:
            raise InputError(f"{where}: cannot listen ({e})") from e
        exposed = sorted({a for a in self._bound_hosts if not is_loopback_host(a)})
        if exposed and self.token is None and self.announce is not None:
            print(
                f"{self.name}: warning: listening on {', '.join(exposed)} port {self.port} without a "
                f"token: anyone who can reach this port can read the stream (add --ws-token)",
                file=self.announce,
                flush=True,
            )
        if self.announce is not None:
            where = self.http_url if self.static_dir is not None else self.url
            hint = (
                "open it in a browser"
                if self.static_dir is not None
                else "JSON frames; ?format=binary for float32"
            )
            tok = " (needs ?token=...)" if self.token else ""
            print(f"{self.name}: serving {where} ({hint}){tok}", file=self.announce, flush=True)

    def write(self, frame: MotionFrame) -> None:
        """Hand ``frame`` to the server thread; never blocks on clients."""
        self.frames_in += 1
        if not self._server.serving or not self._clients:
            return
        robots = None
        if self.robot_sinks:
            robots = {}
            for s in self.robot_sinks:
                cmd = s.last_command_rad()
                robots[s.name] = None if cmd is None else dict(cmd)
        if not self._server.call_soon(self._fanout, frame, robots):
            self.frames_lost_closed += 1  # the loop is gone: the sink is shutting down

    def close(self) -> None:
        """Stop the server (clients get up to FLUSH_TIMEOUT_S for queued frames); idempotent.

        Raises ``RuntimeError`` when the server thread does not stop within STOP_TIMEOUT_S.
        """
        if not self._server.stop(STOP_TIMEOUT_S):
            raise RuntimeError(f"{self.name}: server thread did not stop within {STOP_TIMEOUT_S} s")

    def stats(self) -> dict:
        """Counters: clients, frames in, messages sent, drops, refusals, HTTP requests."""
        clients = self._clients.snapshot()
        dropped = self._clients.dropped()
        return {
            "url": None
            if self.port is None
            else (self.http_url if self.static_dir is not None else self.url),
            "clients": len(clients),
            "clients_total": self.clients_total,
            "frames_in": self.frames_in,
            "messages_sent": self._clients.sent(),
            "frames_dropped": dropped,
            "client_dropped": [c.dropped for c in clients],
            "rejected_token": self.rejected_token,
            "rejected_other": self.rejected_other,
            "closed_bad_input": self.closed_bad_input,
            "rejected_origin": self.rejected_origin,
            "client_errors": self.client_errors,
            "http_served": self._http.served,
            "unsent_at_close": self.unsent_at_close,
            "frames_not_finite": self.frames_not_finite,
            "status": f"{self.name} {len(clients)} cl drop {dropped}",
        }

    # -- server thread -------------------------------------------------------------------------

    async def _serve(self, stop: asyncio.Event, ready) -> None:
        server = await serve(
            self._handler,
            self.host,
            self._port_requested,
            compression=None,  # encode once, send the same bytes to every client
            process_request=self._process_request,
            process_response=self._process_response,
            origins=self.origins,
            logger=OneLineLog(logging.getLogger("websockets.server"), {}),
            max_size=MAX_CLIENT_MESSAGE_BYTES,
            write_limit=WRITE_LIMIT_BYTES,
            close_timeout=CLOSE_TIMEOUT_S,
            ping_interval=20,
            ping_timeout=20,
        )  # an OSError (address in use, ...) reaches open() through LoopThread.start
        self.bound_address = tuple(server.sockets[0].getsockname()[:2])
        self._bound_hosts = [s.getsockname()[0] for s in server.sockets]
        self.port = self.bound_address[1]
        ready()
        try:
            await stop.wait()
            # Give clients up to FLUSH_TIMEOUT_S to receive what is queued (the stream's last frames).
            self.unsent_at_close = await self._clients.drain(FLUSH_TIMEOUT_S)
        finally:
            server.close(close_connections=True)
            try:
                await asyncio.wait_for(server.wait_closed(), 2 * CLOSE_TIMEOUT_S)
            except (TimeoutError, asyncio.TimeoutError):
                self._clients.abort()  # clients that never read: drop the TCP connection
                await asyncio.wait_for(server.wait_closed(), CLOSE_TIMEOUT_S)

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if "websocket" not in request.headers.get("Upgrade", "").lower():
            path = request.path.partition("?")[0]
            return self._http.respond(connection, path)  # None: websockets answers 426 Upgrade Required
        auth = request.headers.get("Authorization", "")
        fmt = check_upgrade(
            request.path, auth, token=self.token, clients=len(self._clients), max_clients=self.max_clients
        )
        if isinstance(fmt, Refusal):
            if fmt.status == 401:
                self.rejected_token += 1
            else:
                self.rejected_other += 1
            return connection.respond(fmt.status, fmt.text)
        connection.speechact_format = fmt
        return None

    def _process_response(self, connection: ServerConnection, request: Request, response: Response):
        # websockets' origin check answers 403 before our handler exists: count and log it here.
        if response.status_code == 403:
            self.rejected_origin += 1
            self._log.refused_origin(request.headers.get("Origin"))
        return None

    def _http_error(self, line: str) -> None:
        """A generated HTTP route failed: count it with the client errors and log it."""
        self.client_errors += 1
        self._log(line)

    def _hello(self, fmt: str) -> str:
        return json.dumps({**self._hello_base, "format": fmt}, separators=(",", ":"))

    async def _handler(self, ws: ServerConnection) -> None:
        client = self._clients.join(ws, getattr(ws, "speechact_format", "json"))
        self.clients_total += 1
        try:
            await ws.send(self._hello(client.fmt))
            self._clients.start_sending(client)
            async for message in ws:
                try:
                    client.fmt = parse_client_message(message)
                except BadClientMessage as e:
                    self.closed_bad_input += 1
                    self._log(f"dropped client {client.peer}: {e.reason} (close code {e.code})")
                    await ws.close(e.code, e.reason)
                    break
                await ws.send(format_reply(client.fmt))
        except ConnectionClosed as e:
            if e.sent is not None and e.sent.code == 1009:  # websockets' max_size check
                self.closed_bad_input += 1
                too_big = f"message over {MAX_CLIENT_MESSAGE_BYTES} bytes"
                self._log(f"dropped client {client.peer}: {too_big} (close code 1009)")
        except Exception as e:  # a bug or the unforeseen: drop this client, keep serving the others
            self.client_errors += 1
            self._log(f"dropped client {client.peer}: {type(e).__name__}: {str(e)[:200]}")
            await ws.close(1011, "internal error")
        finally:
            await self._clients.leave(client)

    def _fanout(self, frame: MotionFrame, robots: dict | None) -> None:
        if not self._clients:
            return
        joints = frame.joints
        if joints is None:
            joints = self.skeleton.forward(frame.poses, frame.trans)[0]
        if not all(np.isfinite(a).all() for a in (frame.poses, frame.trans, frame.expressions, joints)):
            self.frames_not_finite += 1  # NaN/inf is not JSON; skip the frame rather than break clients
            return
        self._clients.broadcast(frame, joints, robots)
