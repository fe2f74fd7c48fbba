"""The avatar server's clients: one bounded queue and one send task each, and the fan-out.

``ClientSet.join`` registers a connection (its kernel send buffer capped at
``CLIENT_SNDBUF_BYTES``) with a queue of ``queue_frames`` messages; ``broadcast`` encodes a frame
once per format and offers it to every queue, dropping a slow client's oldest message rather than
waiting for it; ``leave`` stops the client's send task and keeps its counts; ``drain`` gives the
queues a bounded time to empty at close.

Thread-safety: everything runs on the server's event loop, except ``len()``, ``sent()`` and
``dropped()``, which other threads may call (they read a snapshot; a client that leaves at that
moment may be missed once).
"""

from __future__ import annotations

import asyncio
import socket
from dataclasses import dataclass, field

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed

from speechact.driver.sinks.avatar_protocol import encode_binary_frame, encode_json_frame
from speechact.frame import MotionFrame

# The kernel send buffer per client: with the client queue and websockets' write buffer this
# bounds how stale a slow client's stream can get before frames are dropped.
CLIENT_SNDBUF_BYTES = 64 * 1024


@dataclass(eq=False)
class Client:
    """One connected client: its connection, wire format, queue and counters.

    fmt: ``"json"`` or ``"binary"`` (the client may change it with a format request).
    sent: messages handed to the connection; dropped: messages dropped from a full queue.
    """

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


async def send_loop(client: Client) -> None:
    """Send ``client``'s queued messages in order until its connection closes or the task is cancelled."""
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


class ClientSet:
    """The connected clients of one server, with the counts of those that have left.

    queue_frames: each client's backlog (messages) before its oldest are dropped.
    """

    def __init__(self, queue_frames: int) -> None:
        if queue_frames < 1:
            raise ValueError(f"client_queue_frames must be >= 1, got {queue_frames}")
        self.queue_frames = queue_frames
        self._clients: set[Client] = set()
        self._sent_gone = 0
        self._dropped_gone = 0

    def __len__(self) -> int:
        return len(self._clients)

    def snapshot(self) -> list[Client]:
        """The clients connected now (a copy: safe to read from any thread)."""
        return list(self._clients)

    def join(self, ws: ServerConnection, fmt: str) -> Client:
        """Register ``ws`` (format ``fmt``) for the fan-out; its sender starts with ``start_sending``.

        Joining before the hello is sent means every frame written after the client has seen the
        hello reaches it: frames queued meanwhile wait for the sender, which starts after the hello.
        """
        sock = ws.transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, CLIENT_SNDBUF_BYTES)
        peer = ws.remote_address
        client = Client(
            ws=ws,
            peer="?" if not peer else f"{peer[0]}:{peer[1]}",
            fmt=fmt,
            queue=asyncio.Queue(self.queue_frames),
        )
        self._clients.add(client)
        return client

    def start_sending(self, client: Client) -> None:
        """Start ``client``'s send task (on the running loop)."""
        client.sender = asyncio.create_task(send_loop(client))

    async def leave(self, client: Client) -> None:
        """Remove ``client``, wait for its send task to end (cancelled), keep its counts."""
        self._clients.discard(client)
        if client.sender is not None:
            client.sender.cancel()
            await asyncio.gather(client.sender, return_exceptions=True)
        self._sent_gone += client.sent
        self._dropped_gone += client.dropped

    def broadcast(self, frame: MotionFrame, joints, robots: dict | None) -> None:
        """Offer ``frame`` to every client, encoded once per format in use.

        joints: (J, 3) joint positions in metres (the JSON encoding carries them); robots: the
        robot sinks' latest commands, ``{sink name: {joint: rad} | None}``, or None.
        """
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

    async def drain(self, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` for every queue to be sent; the number of messages left unsent."""
        waits = [c.queue.join() for c in self._clients]
        if waits:
            try:
                await asyncio.wait_for(asyncio.gather(*waits), timeout_s)
            except (TimeoutError, asyncio.TimeoutError):
                pass
        return sum(c.queue.qsize() for c in self._clients)

    def abort(self) -> None:
        """Drop every client's TCP connection at once (for clients that never read a close)."""
        for c in list(self._clients):
            c.ws.transport.abort()

    def sent(self) -> int:
        """Messages sent, to clients connected now and to those that have left."""
        return self._sent_gone + sum(c.sent for c in self.snapshot())

    def dropped(self) -> int:
        """Messages dropped from full queues, over all clients."""
        return self._dropped_gone + sum(c.dropped for c in self.snapshot())
