"""The plain-HTTP side of the avatar server: a folder's files and generated routes (the viewer).

``HttpRoutes(static_dir, generated)`` answers GETs that are not WebSocket upgrades: the files of
``static_dir`` (subfolders included; names starting with ``.`` or ``__`` left out; ``/`` is
``index.html``) and the ``generated`` routes, ``{path: () -> (body bytes, content type)}``, each
made once, on its first request, in a worker thread (the event loop keeps serving frames
meanwhile), then cached. The viewer's folder comes with the body mesh's routes by default.
"""

from __future__ import annotations

import asyncio
import mimetypes
from collections.abc import Callable
from pathlib import Path

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Response

from speechact.driver.sinks.avatar import VIEWER_DIR
from speechact.driver.sinks.viewer_scene import body_routes


class HttpRoutes:
    """Static files and generated routes; ``served`` counts the 200 responses.

    on_error: called with one line when a generated route fails (answered with HTTP 500).
    """

    def __init__(self, static_dir: str | Path | None, generated, on_error: Callable[[str], None]) -> None:
        self.static_dir = None if static_dir is None else Path(static_dir)
        self._static: dict[str, Path] = {}
        if self.static_dir is not None:
            self._static = {
                "/" + p.relative_to(self.static_dir).as_posix(): p
                for p in sorted(self.static_dir.rglob("*"))
                if p.is_file()
                and not any(part.startswith((".", "__")) for part in p.relative_to(self.static_dir).parts)
            }
            if "/index.html" not in self._static:
                raise ValueError(f"{self.static_dir}: no index.html to serve")
            self._static["/"] = self._static["/index.html"]
        if generated is None and self.static_dir is not None and self.static_dir.resolve() == VIEWER_DIR:
            generated = body_routes()
        self._generated = dict(generated or {})
        self._generated_cache: dict[str, asyncio.Future] = {}
        self._on_error = on_error
        self.served = 0

    def respond(self, connection: ServerConnection, path: str):
        """The answer to a plain GET of ``path``: a ``Response``, a coroutine that makes one (a
        generated route; websockets awaits it), or None when nothing is served over HTTP."""
        if path in self._generated:
            return self._generated_response(connection, path)
        if self.static_dir is None:
            return None
        return self._static_response(connection, path)

    def _ok_response(self, body: bytes, ctype: str) -> Response:
        """200 with ``body``: never cached (the page and mesh change with the package), one per
        connection."""
        self.served += 1
        headers = Headers(
            [
                ("Content-Type", ctype),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-store"),
                ("Connection", "close"),
            ]
        )
        return Response(200, "OK", headers, body)

    def _static_response(self, connection: ServerConnection, path: str) -> Response:
        f = self._static.get(path)
        if f is None:
            return connection.respond(404, f"not found: {path}\n")
        body = f.read_bytes()
        ctype = mimetypes.guess_type(f.name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype == "application/javascript":
            ctype += "; charset=utf-8"
        return self._ok_response(body, ctype)

    async def _generated_response(self, connection: ServerConnection, path: str) -> Response:
        fut = self._generated_cache.get(path)
        if fut is None:  # made once, in a worker thread: the loop keeps serving frames meanwhile
            fut = asyncio.ensure_future(asyncio.to_thread(self._generated[path]))
            self._generated_cache[path] = fut
        try:
            body, ctype = await asyncio.shield(fut)
        except Exception as e:
            self._on_error(f"cannot make {path}: {type(e).__name__}: {str(e)[:200]}")
            return connection.respond(500, f"cannot make {path}\n")
        return self._ok_response(body, ctype)
