"""Who may connect to the avatar stream: listen addresses, browser origins, loopback checks.

Pure functions (no websockets import): ``parse_endpoint`` reads ``HOST:PORT`` options (also
used by the VMC sink), ``origin_filter`` builds the ``origins`` list websockets checks before
the upgrade, ``is_loopback_host`` decides whether listening without a token needs a warning,
``check_upgrade`` decides an upgrade request (path, token, format, client limit).
"""

from __future__ import annotations

import hmac
import ipaddress
import re
from collections.abc import Sequence
from typing import NamedTuple
from urllib.parse import parse_qs

from speechact.driver.sinks.avatar_protocol import FORMATS
from speechact.errors import InputError

DEFAULT_HOST = "127.0.0.1"
# Origins accepted without being named: none (non-browser clients send no Origin header) and a
# page served from this machine's loopback names, any port.
LOOPBACK_ORIGIN_RE = re.compile(r"https?://(localhost|127\.0\.0\.1|\[::1\])(:[0-9]{1,5})?")
ORIGIN_RE = re.compile(r"[a-z][a-z0-9+.-]*://[^/\s?#]+")
ANY_ORIGIN = "*"


def parse_endpoint(
    spec: str, *, option: str, default_port: int, default_host: str = DEFAULT_HOST
) -> tuple[str, int]:
    """``"HOST:PORT"``, ``":PORT"``, ``"PORT"`` or ``"[v6]:PORT"`` -> (host, port).

    The host defaults to ``default_host`` (localhost), the port to ``default_port``.
    """
    s = str(spec).strip()
    host, port_s = default_host, s
    if s.startswith("["):
        end = s.find("]")
        if end < 0 or not s[end + 1 :].startswith(":"):
            raise InputError(f"{option} {spec!r}: expected [IPv6]:PORT")
        host, port_s = s[1:end], s[end + 2 :]
    elif ":" in s:
        h, _, port_s = s.rpartition(":")
        host = h or default_host
    if port_s == "":
        port_s = str(default_port)
    try:
        port = int(port_s)
    except ValueError:
        raise InputError(
            f"{option} {spec!r}: expected HOST:PORT or PORT (e.g. 127.0.0.1:{default_port})"
        ) from None
    if not 0 <= port <= 65535:
        raise InputError(f"{option} {spec!r}: port must be 0..65535, got {port}")
    return host, port


def normalize_origin(value: str, *, option: str = "--ws-allow-origin") -> str:
    """An origin as browsers send it (``scheme://host[:port]``, lower case), or ``*`` (any).

    ``null`` (sent by pages opened from files and sandboxed frames) is accepted only when named.
    """
    s = str(value).strip()
    if s == ANY_ORIGIN or s == "null":
        return s
    s = s.lower().removesuffix("/")
    if not ORIGIN_RE.fullmatch(s):
        raise InputError(
            f"{option} {value!r}: expected SCHEME://HOST[:PORT] without a path "
            "(e.g. https://app.example:8443), null, or * for any origin"
        )
    return s


def origin_filter(allowed_origins: Sequence[str] = ()) -> list | None:
    """The ``origins`` list for websockets' ``serve``: None (no check) if ``*`` is among them."""
    extra = [normalize_origin(o) for o in allowed_origins]
    if ANY_ORIGIN in extra:
        return None
    return [None, LOOPBACK_ORIGIN_RE, *extra]


def is_loopback_host(host: str) -> bool:
    """True for a loopback address or the name ``localhost``."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return False


class Refusal(NamedTuple):
    """An upgrade request refused: the HTTP status and the one-line body that says why."""

    status: int
    text: str


def check_upgrade(
    target: str, authorization: str, *, token: str | None, clients: int, max_clients: int
) -> str | Refusal:
    """The wire format an upgrade request to ``target`` (path and query) asks for, or a refusal.

    Refused: a path other than ``/`` or ``/ws`` (404), a missing or wrong token when ``token`` is
    set (401; given as ``?token=`` or ``authorization`` ``Bearer ...``, compared in constant
    time), a ``format=`` not in ``FORMATS`` (400), ``clients`` already at ``max_clients`` (503).
    """
    path, _, query = target.partition("?")
    params = parse_qs(query)
    if path not in ("/", "/ws"):
        return Refusal(404, f"no WebSocket at {path}; use / or /ws\n")
    if token is not None:
        given = params.get("token", [""])[0]
        if not given and authorization.lower().startswith("bearer "):
            given = authorization[7:].strip()
        if not hmac.compare_digest(given.encode(), token.encode()):
            return Refusal(401, "missing or wrong token\n")
    fmt = params.get("format", ["json"])[0]
    if fmt not in FORMATS:
        return Refusal(400, f"format={fmt!r}: expected one of {', '.join(FORMATS)}\n")
    if clients >= max_clients:
        return Refusal(503, f"too many clients (max {max_clients})\n")
    return fmt
