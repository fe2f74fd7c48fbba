"""The avatar server's loop thread (``ws_loop.LoopThread``): every start and stop is bounded."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from speechact.driver.sinks.ws_loop import LoopThread, StartTimeout

# Generous for a loaded machine; the waits under test are far shorter than these.
JOIN_S = 5.0


async def _serve_until_stopped(stop: asyncio.Event, ready) -> None:
    ready()
    await stop.wait()


def test_start_call_soon_stop():
    lt = LoopThread("t-loop")
    assert not lt.serving
    lt.start(_serve_until_stopped, JOIN_S, JOIN_S)
    assert lt.running and lt.serving
    ran = threading.Event()
    assert lt.call_soon(ran.set)
    assert ran.wait(JOIN_S)
    assert lt.stop(JOIN_S) and not lt.running and not lt.serving
    assert lt.stop(JOIN_S)  # idempotent
    assert not lt.call_soon(ran.set)  # the loop is gone


def test_an_error_before_ready_reaches_start_and_the_thread_ends():
    async def fails(stop, ready):
        raise OSError("address in use")

    lt = LoopThread("t-loop")
    with pytest.raises(OSError, match="address in use"):
        lt.start(fails, JOIN_S, JOIN_S)
    assert not lt.running
    assert not any(t.name == "t-loop" for t in threading.enumerate())


def test_not_ready_in_time_raises_and_a_stop_ends_the_thread():
    async def slow(stop, ready):
        await stop.wait()  # never calls ready()

    lt = LoopThread("t-loop")
    t0 = time.monotonic()
    with pytest.raises(StartTimeout):
        lt.start(slow, 0.2, JOIN_S)
    assert time.monotonic() - t0 < JOIN_S  # the start's stop request reached main: no full join wait
    assert lt.stop(JOIN_S) and not lt.running


def test_stop_reports_a_thread_that_does_not_end():
    release = threading.Event()

    async def stuck(stop, ready):
        ready()
        await stop.wait()
        release.wait(JOIN_S)  # blocks the loop thread past stop()'s timeout

    lt = LoopThread("t-loop")
    lt.start(stuck, JOIN_S, JOIN_S)
    assert not lt.stop(0.05) and lt.running
    release.set()
    assert lt.stop(JOIN_S) and not lt.running
