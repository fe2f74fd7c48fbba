"""The avatar server's log lines: one line each, and a cap on lines about misbehaving clients.

A page reconnecting in a loop (bad messages, a refused origin) could otherwise flood the
operator's terminal; ``ClientLog`` prints ``MAX_CLIENT_LOG_LINES`` such lines, then one line
saying that further problems are only counted (the sink's stats keep counting), and names each
refused origin once, with the option that would accept it. ``OneLineLog``
wraps websockets' own logger so that an exception it logs is one line, not a traceback.
"""

from __future__ import annotations

import logging
import sys
from typing import TextIO

from speechact.driver.sinks.avatar_protocol import short_value
from speechact.driver.sinks.ws_access import ORIGIN_RE

MAX_CLIENT_LOG_LINES = 20


class OneLineLog(logging.LoggerAdapter):
    """websockets' logger, minus tracebacks: an exception becomes ``: Type: message`` on one line."""

    def process(self, msg, kwargs):
        """Fold ``exc_info`` into the message (at most 200 characters of it)."""
        exc = kwargs.pop("exc_info", None)
        if exc:
            e = sys.exc_info()[1] if exc is True else (exc[1] if isinstance(exc, tuple) else exc)
            if e is not None:
                msg = f"{msg}: {type(e).__name__}: {str(e)[:200]}"
        return msg, kwargs


class ClientLog:
    """Lines ``NAME: ...`` on ``stream`` (None: silent), capped at ``MAX_CLIENT_LOG_LINES``.

    Called on the server's event loop only; ``stream`` may be replaced at any time.
    """

    def __init__(self, name: str, stream: TextIO | None) -> None:
        self.name = name
        self.stream = stream
        self.lines = 0
        self._origins_logged: set[str | None] = set()

    def __call__(self, line: str) -> None:
        """Print ``line`` until the cap; past it, one line saying so, then nothing."""
        if self.stream is None:
            return
        self.lines += 1
        if self.lines <= MAX_CLIENT_LOG_LINES:
            print(f"{self.name}: {line}", file=self.stream, flush=True)
        elif self.lines == MAX_CLIENT_LOG_LINES + 1:
            print(
                f"{self.name}: further client problems are only counted in the stats",
                file=self.stream,
                flush=True,
            )

    def refused_origin(self, origin: str | None) -> None:
        """Log a browser origin refused with HTTP 403: the first time only, for up to the cap of origins."""
        if origin in self._origins_logged or len(self._origins_logged) >= MAX_CLIENT_LOG_LINES:
            return
        self._origins_logged.add(origin)
        named = origin if origin and ORIGIN_RE.fullmatch(origin.lower()) else "ORIGIN"
        self(
            f"refused a connection from origin {short_value(origin)} (HTTP 403); "
            f"--ws-allow-origin {named} would accept it"
        )
