"""A server's event loop in its own thread, started and stopped with bounded waits.

``LoopThread(name).start(main, timeout_s, join_s)`` runs ``main(stop, ready)`` on a new asyncio
loop in a non-daemon thread (so a sink that is not closed shows up as a leaked thread) and waits
until ``main`` calls ``ready()``; ``main`` returns once ``stop`` is set, which ``stop()`` does from
any thread. ``call_soon`` hands a callable to the loop from another thread.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Awaitable, Callable

Main = Callable[[asyncio.Event, Callable[[], None]], Awaitable[None]]


class StartTimeout(Exception):
    """The loop's ``main`` did not report ready in time."""


class LoopThread:
    """One asyncio loop in one thread; ``start`` and ``stop`` never wait unbounded.

    Thread-safety: ``start`` and ``stop`` from the owning thread, ``call_soon`` from any thread.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None

    @property
    def running(self) -> bool:
        """True from ``start`` until a ``stop`` that joined the thread."""
        return self._thread is not None

    @property
    def serving(self) -> bool:
        """True while the loop runs (from just before ``main`` starts until it has returned)."""
        return self._loop is not None

    def start(self, main: Main, timeout_s: float, join_s: float) -> None:
        """Run ``main`` in the thread and wait up to ``timeout_s`` for it to call ``ready()``.

        Raises ``StartTimeout`` when it did not (the thread is asked to stop and joined for up to
        ``join_s``), or the exception ``main`` raised before calling ``ready()`` (an ``OSError``
        from binding, typically; a ``BaseException`` that is not an ``Exception`` comes wrapped
        in ``RuntimeError``). ``main``'s exceptions after ``ready()`` end the loop silently.
        """
        self._ready.clear()
        self._start_error = None
        self._thread = threading.Thread(target=self._run, args=(main,), name=self.name, daemon=False)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self._request_stop()
            self._thread.join(join_s)
            raise StartTimeout(f"{self.name}: not ready within {timeout_s:g} s")
        if self._start_error is not None:
            self._thread.join(join_s)
            self._thread = None
            e = self._start_error
            if isinstance(e, Exception):
                raise e
            raise RuntimeError(f"{type(e).__name__}: {e}") from e

    def call_soon(self, fn: Callable, *args) -> bool:
        """Schedule ``fn(*args)`` on the loop (from any thread); False when the loop is gone."""
        loop = self._loop
        if loop is None:
            return False
        try:
            loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # closed between the check and the call
            return False
        return True

    def stop(self, timeout_s: float) -> bool:
        """Set ``main``'s stop event and join the thread for up to ``timeout_s``; idempotent.

        False when the thread is still alive after ``timeout_s`` (a later ``stop`` tries again).
        """
        if self._thread is None:
            return True
        self._request_stop()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            return False
        self._thread = None
        return True

    def _request_stop(self) -> None:
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None:
            try:
                loop.call_soon_threadsafe(stop.set)
            except RuntimeError:
                pass

    def _run(self, main: Main) -> None:
        loop = asyncio.new_event_loop()
        try:
            loop.run_until_complete(self._main(main))
        except BaseException as e:  # surface start-up failures to start()
            if not self._ready.is_set():
                self._start_error = e
        finally:
            self._ready.set()
            self._loop = None
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.run_until_complete(loop.shutdown_default_executor())
            loop.close()

    async def _main(self, main: Main) -> None:
        self._stop = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        await main(self._stop, self._ready.set)
