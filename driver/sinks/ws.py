"""WebSocket sink: the motion stream for avatar apps (three.js, Unity, Unreal) and the viewer.

The messages (hello, frames in JSON or binary, the client's format request) are defined in
``speechact.driver.sinks.avatar_protocol``; this module is the server that speaks them, with the
address and origin rules of ``ws_access`` and the plain-HTTP routes of ``ws_http``. Connect to
``ws://HOST:PORT/`` (or ``/ws``).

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
import hmac
import json
import logging
import socket
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import parse_qs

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
    is_loopback_host,
    normalize_origin,
    origin_filter,
    parse_endpoint,
)
from speechact.driver.sinks.ws_http import HttpRoutes
from speechact.model.body.skeleton import Skeleton, default_skeleton
from speechact.model.errors import InputError
from speechact.model.frame import MotionFrame

# The protocol's and the access policy's names, re-exported: ``from speechact.driver.sinks.ws
# import encode_json_frame, parse_endpoint`` and the like keep working.
__all__ = [
    "ANY_ORIGIN",
    "BINARY_BYTES",
    "BINARY_FIELDS",
    "BINARY_FLOATS",
    "BINARY_HEADER",
    "BINARY_MAGIC",
    "DEFAULT_HOST",
    "FORMATS",
    "JSON_DECIMALS",
    "LOOPBACK_ORIGIN_RE",
    "MAX_CLIENT_LOG_LINES",
    "MAX_CLIENT_MESSAGE_BYTES",
    "SCHEMA",
    "SCHEMA_VERSION",
    "WebSocketSink",
    "binary_layout",
    "decode_binary_frame",
    "encode_binary_frame",
    "encode_json_frame",
    "is_loopback_host",
    "normalize_origin",
    "origin_filter",
    "parse_client_message",
    "parse_endpoint",
]

# The kernel send buffer per client: with the client queue and websockets' write buffer this
# bounds how stale a slow client's stream can get before frames are dropped.
CLIENT_SNDBUF_BYTES = 64 * 1024
WRITE_LIMIT_BYTES = 32 * 1024
START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0
CLOSE_TIMEOUT_S = 1.0
FLUSH_TIMEOUT_S = 1.0
# Log lines about misbehaving clients (bad messages, refused origins) stop after this many, so
# that a page reconnecting in a loop cannot flood the operator's terminal; stats keep counting.
MAX_CLIENT_LOG_LINES = 20


class _OneLineLog(logging.LoggerAdapter):
    """websockets' logger, minus tracebacks: an exception becomes ``: Type: message`` on one line."""

    def process(self, msg, kwargs):
        exc = kwargs.pop("exc_info", None)
        if exc:
            e = sys.exc_info()[1] if exc is True else (exc[1] if isinstance(exc, tuple) else exc)
            if e is not None:
                msg = f"{msg}: {type(e).__name__}: {str(e)[:200]}"
        return msg, kwargs


@dataclass(eq=False)
class _Client:
    ws: ServerConnection
    peer: str
    fmt: str
    queue: asyncio.Queue
    sent: int = 0
    dropped: int = 0
    sender: asyncio.Task | None = field(default=None, repr=False)

    def offer(self, message) -> bool:
        """Queue ``message``; if the queue is full drop the oldest one. False if one was dropped."""
        dropped = False
        if self.queue.full():
            self.queue.get_nowait()
            self.queue.task_done()
            self.dropped += 1
            dropped = True
        self.queue.put_nowait(message)
        return not dropped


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
        if client_queue_frames < 1:
            raise ValueError(f"client_queue_frames must be >= 1, got {client_queue_frames}")
        if token is not None and not token:
            raise InputError("--ws-token: the token must not be empty")
        self.name = name
        self.option = option or f"--{name}"
        self.origins = origin_filter(allowed_origins)
        self.host, self._port_requested = host, int(port)
        self.token = token
        self._http = HttpRoutes(static_dir, generated, on_error=self._http_error)
        self.static_dir = self._http.static_dir
        self.robot_sinks = tuple(robot_sinks)
        self.skeleton = skeleton
        self.client_queue_frames = client_queue_frames
        self.max_clients = max_clients
        self.announce = announce
        self.port: int | None = None
        self._bound_hosts: list[str] = []
        self.bound_address: tuple | None = None  # (host, port) the socket is bound to, after open
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._stop: asyncio.Event | None = None
        self._clients: set[_Client] = set()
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
        self._log_lines = 0
        self._origins_logged: set = set()
        self.unsent_at_close = 0
        self.frames_not_finite = 0
        self._sent_gone = 0
        self._dropped_gone = 0

    # -- Sink protocol -----------------------------------------------------------------------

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
        self._thread = threading.Thread(target=self._thread_main, name=f"{self.name}-server", daemon=False)
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S):
            self._request_stop()
            self._thread.join(STOP_TIMEOUT_S)
            raise InputError(
                f"{self.option} {self.host}:{self._port_requested}: server did not start in time"
            )
        if self._start_error is not None:
            self._thread.join(STOP_TIMEOUT_S)
            e = self._start_error
            raise InputError(f"{self.option} {self.host}:{self._port_requested}: cannot listen ({e})") from e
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
        loop = self._loop
        if loop is None or not self._clients:
            return
        robots = None
        if self.robot_sinks:
            robots = {}
            for s in self.robot_sinks:
                cmd = s.last_command_rad()
                robots[s.name] = None if cmd is None else dict(cmd)
        try:
            loop.call_soon_threadsafe(self._fanout, frame, robots)
        except RuntimeError:  # loop already closed: the sink is shutting down
            self.frames_lost_closed += 1

    def close(self) -> None:
        """Stop the server (clients get up to FLUSH_TIMEOUT_S for queued frames); idempotent."""
        if self._thread is None:
            return
        self._request_stop()
        self._thread.join(STOP_TIMEOUT_S)
        if self._thread.is_alive():
            raise RuntimeError(f"{self.name}: server thread did not stop within {STOP_TIMEOUT_S} s")
        self._thread = None

    def stats(self) -> dict:
        """Counters: clients, frames in, messages sent, drops, refusals, HTTP requests."""
        clients = list(self._clients)
        sent = self._sent_gone + sum(c.sent for c in clients)
        dropped = self._dropped_gone + sum(c.dropped for c in clients)
        return {
            "url": None
            if self.port is None
            else (self.http_url if self.static_dir is not None else self.url),
            "clients": len(clients),
            "clients_total": self.clients_total,
            "frames_in": self.frames_in,
            "messages_sent": sent,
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

    def _request_stop(self) -> None:
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None:
            try:
                loop.call_soon_threadsafe(stop.set)
            except RuntimeError:
                pass

    def _thread_main(self) -> None:
        loop = asyncio.new_event_loop()
        try:
            loop.run_until_complete(self._serve())
        except BaseException as e:  # surface start-up failures to open()
            if not self._ready.is_set():
                self._start_error = e
        finally:
            self._ready.set()
            self._loop = None
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.run_until_complete(loop.shutdown_default_executor())
            loop.close()

    async def _serve(self) -> None:
        self._stop = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        try:
            server = await serve(
                self._handler,
                self.host,
                self._port_requested,
                compression=None,  # encode once, send the same bytes to every client
                process_request=self._process_request,
                process_response=self._process_response,
                origins=self.origins,
                logger=_OneLineLog(logging.getLogger("websockets.server"), {}),
                max_size=MAX_CLIENT_MESSAGE_BYTES,
                write_limit=WRITE_LIMIT_BYTES,
                close_timeout=CLOSE_TIMEOUT_S,
                ping_interval=20,
                ping_timeout=20,
            )
        except OSError as e:
            self._start_error = e
            self._ready.set()
            return
        self.bound_address = tuple(server.sockets[0].getsockname()[:2])
        self._bound_hosts = [s.getsockname()[0] for s in server.sockets]
        self.port = self.bound_address[1]
        self._ready.set()
        try:
            await self._stop.wait()
            await self._drain()
        finally:
            server.close(close_connections=True)
            try:
                await asyncio.wait_for(server.wait_closed(), 2 * CLOSE_TIMEOUT_S)
            except (TimeoutError, asyncio.TimeoutError):
                for c in list(self._clients):  # clients that never read: drop the TCP connection
                    c.ws.transport.abort()
                await asyncio.wait_for(server.wait_closed(), CLOSE_TIMEOUT_S)

    async def _drain(self) -> None:
        """Give clients up to FLUSH_TIMEOUT_S to receive what is queued (the stream's last frames)."""
        waits = [c.queue.join() for c in self._clients]
        if waits:
            try:
                await asyncio.wait_for(asyncio.gather(*waits), FLUSH_TIMEOUT_S)
            except (TimeoutError, asyncio.TimeoutError):
                pass
        self.unsent_at_close = sum(c.queue.qsize() for c in self._clients)

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        path, _, query = request.path.partition("?")
        params = parse_qs(query)
        upgrade = "websocket" in request.headers.get("Upgrade", "").lower()
        if not upgrade:
            return self._http.respond(connection, path)  # None: websockets answers 426 Upgrade Required
        if path not in ("/", "/ws"):
            self.rejected_other += 1
            return connection.respond(404, f"no WebSocket at {path}; use / or /ws\n")
        if self.token is not None:
            given = params.get("token", [""])[0]
            auth = request.headers.get("Authorization", "")
            if not given and auth.lower().startswith("bearer "):
                given = auth[7:].strip()
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                self.rejected_token += 1
                return connection.respond(401, "missing or wrong token\n")
        fmt = params.get("format", ["json"])[0]
        if fmt not in FORMATS:
            self.rejected_other += 1
            return connection.respond(400, f"format={fmt!r}: expected one of {', '.join(FORMATS)}\n")
        if len(self._clients) >= self.max_clients:
            self.rejected_other += 1
            return connection.respond(503, f"too many clients (max {self.max_clients})\n")
        connection.speechact_format = fmt
        return None

    def _process_response(self, connection: ServerConnection, request: Request, response: Response):
        # websockets' origin check answers 403 before our handler exists: count and log it here.
        if response.status_code == 403:
            self.rejected_origin += 1
            origin = request.headers.get("Origin")
            if origin not in self._origins_logged and len(self._origins_logged) < MAX_CLIENT_LOG_LINES:
                self._origins_logged.add(origin)
                named = origin if origin and ORIGIN_RE.fullmatch(origin.lower()) else "ORIGIN"
                self._log(
                    f"refused a connection from origin {short_value(origin)} (HTTP 403); "
                    f"--ws-allow-origin {named} would accept it"
                )
        return None

    def _log(self, line: str) -> None:
        """One line on the log stream, until MAX_CLIENT_LOG_LINES; then one line saying so."""
        if self.announce is None:
            return
        self._log_lines += 1
        if self._log_lines <= MAX_CLIENT_LOG_LINES:
            print(f"{self.name}: {line}", file=self.announce, flush=True)
        elif self._log_lines == MAX_CLIENT_LOG_LINES + 1:
            print(
                f"{self.name}: further client problems are only counted in the stats",
                file=self.announce,
                flush=True,
            )

    def _http_error(self, line: str) -> None:
        """A generated HTTP route failed: count it with the client errors and log it."""
        self.client_errors += 1
        self._log(line)

    def _hello(self, fmt: str) -> str:
        return json.dumps({**self._hello_base, "format": fmt}, separators=(",", ":"))

    async def _handler(self, ws: ServerConnection) -> None:
        sock = ws.transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, CLIENT_SNDBUF_BYTES)
        peer = ws.remote_address
        client = _Client(
            ws=ws,
            peer="?" if not peer else f"{peer[0]}:{peer[1]}",
            fmt=getattr(ws, "speechact_format", "json"),
            queue=asyncio.Queue(self.client_queue_frames),
        )
        # Join the fan-out before the hello goes out: every frame written after the client has
        # seen the hello reaches it. Frames queued meanwhile wait for the sender, after the hello.
        self._clients.add(client)
        self.clients_total += 1
        try:
            await ws.send(self._hello(client.fmt))
            client.sender = asyncio.create_task(self._send_loop(client))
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
            self._clients.discard(client)
            if client.sender is not None:
                client.sender.cancel()
                await asyncio.gather(client.sender, return_exceptions=True)
            self._sent_gone += client.sent
            self._dropped_gone += client.dropped

    async def _send_loop(self, client: _Client) -> None:
        try:
            while True:
                message = await client.queue.get()
                try:
                    await client.ws.send(message)
                    client.sent += 1
                finally:
                    client.queue.task_done()
        except ConnectionClosed:
            pass

    def _fanout(self, frame: MotionFrame, robots: dict | None) -> None:
        if not self._clients:
            return
        joints = frame.joints
        if joints is None:
            joints = self.skeleton.forward(frame.poses, frame.trans)[0]
        if not all(np.isfinite(a).all() for a in (frame.poses, frame.trans, frame.expressions, joints)):
            self.frames_not_finite += 1  # NaN/inf is not JSON; skip the frame rather than break clients
            return
        encoded: dict[str, str | bytes] = {}
        for c in self._clients:
            m = encoded.get(c.fmt)
            if m is None:
                m = (
                    encode_json_frame(frame, joints, robots)
                    if c.fmt == "json"
                    else encode_binary_frame(frame, joints)
                )
                encoded[c.fmt] = m
            c.offer(m)
