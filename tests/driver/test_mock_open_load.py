"""Start-up against the in-process mock survives a busy Python thread (the interpreter lock).

Each transaction with the pty mock hands the interpreter lock back and forth several times
(write, select, read on both sides); behind a CPU-bound Python thread each hand-back can wait
the 5 ms switch interval, so replies come 10-18 ms late, past the run's 10 ms status timeout.
The mock's buses use a longer status timeout from ``open()`` until the first control tick only.
"""

from __future__ import annotations

import threading
import time

import pytest

from speechact.driver.sinks.robot import (
    MOCK_LATENCY_TIMER_MS,
    MOCK_SETUP_LATENCY_TIMER_MS,
    make_robot_sink,
)
from speechact.retarget_robot.description import example_robot_path

DXL = example_robot_path("dxl_upper_body")
SO101 = example_robot_path("so101_follower")


@pytest.fixture
def busy_thread():
    stop = threading.Event()

    def spin():
        x = 0
        while not stop.is_set():
            x += 1

    t = threading.Thread(target=spin, name="test-busy", daemon=True)
    t.start()
    yield
    stop.set()
    t.join(timeout=2.0)


@pytest.mark.parametrize("yaml", [DXL, SO101], ids=["dynamixel", "feetech"])
def test_mock_start_up_beside_a_busy_thread_then_the_run_timeouts(yaml, busy_thread):
    for _ in range(2):
        sink, cleanup = make_robot_sink(yaml, "mock")
        try:
            sink.open()  # open, first read, torque on: every reply in time
            bus = next(iter(sink.controllers.values())).bus
            assert bus.setup_latency_timer_ms == MOCK_SETUP_LATENCY_TIMER_MS
            t_end = time.monotonic() + 2.0
            while bus._starting and time.monotonic() < t_end:
                time.sleep(0.01)
            # the control loop's first poll put the run's timeout back
            assert not bus._starting and bus._port.latency_timer_ms == MOCK_LATENCY_TIMER_MS
        finally:
            cleanup()
        assert sink.close_error is None
        assert next(iter(sink.stats()["buses"].values()))["torque_off"]
