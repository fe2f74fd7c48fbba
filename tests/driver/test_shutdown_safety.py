"""Shutdown when the servos stop answering, a port lost for good, and the exit status.

Each case runs the real bus drivers against the protocol-level mocks and looks at what the
simulated servos did (torque, position), not at what the driver says it did.
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from speechact.driver.cli import main
from speechact.driver.sinks.robot import make_robot_sink
from speechact.driver.sources import MotionFileSource
from speechact.driver.stream import exit_status, run_stream
from speechact.retarget_robot.description import example_robot_path, load_robot
from tests.conftest import TAKE1
from tests.fakes.killed_stream import kill_stream_and_wait_for_torque_off

DXL = example_robot_path("dxl_upper_body")
CAN = example_robot_path("can_mit_arms")
REC = str(TAKE1.with_suffix(".npz"))


def _run(yaml, duration_s, faults, *, initial=None, bus_options=None):
    sink, cleanup = make_robot_sink(yaml, "mock", faults=faults, initial_rad=initial, bus_options=bus_options)
    sink.open()
    mock = next(iter(sink.mocks.values()))
    out = io.StringIO()
    t0 = time.monotonic()
    try:
        stats = run_stream(MotionFileSource(REC), [sink], duration_s=duration_s, out=out)
    finally:
        cleanup()
    return stats, mock, out.getvalue(), time.monotonic() - t0


def test_muted_dynamixel_chain_is_eased_to_neutral_and_torqued_off_and_the_run_says_it_is_unconfirmed():
    """The chain keeps obeying writes but stops replying at 1.5 s: the ease to neutral runs at the
    control rate (write-only), every servo gets torque-off (broadcast + per id), and because no
    servo confirmed it, the stats and the exit status say so."""
    robot = load_robot(DXL)
    stats, chain, printed, wall_s = _run(DXL, 2.5, "mute@1.5")
    bus = stats["sinks"]["robot"]["buses"]["dxl"]
    assert not any(chain.torque().values()), chain.torque()  # the broadcast reached every servo
    by_id = {j.id: j for j in robot.joints}
    for sid, p in chain.positions_rad().items():
        j = by_id[sid]
        assert p == pytest.approx(j.neutral_rad, abs=robot.safety.neutral_tolerance_rad + 0.02), j.name
    assert not bus["shutdown_timed_out"]  # the ease did not crawl at the speed of read timeouts
    assert bus["torque_off"] is False and set(bus["torque_off_unconfirmed"]) == set(robot.joint_names)
    assert stats["torque_off"] is False
    assert stats["close_errors"] and "NOT confirmed" in stats["close_errors"][0]
    assert "torque off sent to every servo but NOT confirmed by any servo (14 of 14)" in printed
    assert exit_status(stats) == 1
    assert wall_s < 2.5 + robot.safety.shutdown_timeout_s + 3.0


def test_muted_can_motors_all_get_the_exit_frame_and_the_run_says_it_is_unconfirmed():
    robot = load_robot(CAN)
    stats, bank, printed, _ = _run(CAN, 2.0, "mute@1.2")
    assert not any(m.enabled for m in bank.motors.values())  # MIT mode exited (or timed out) everywhere
    bus = stats["sinks"]["robot"]["buses"]["can"]
    assert bus["torque_off"] is False and set(bus["torque_off_unconfirmed"]) == set(robot.joint_names)
    assert "NOT confirmed" in printed and exit_status(stats) == 1


def test_one_muted_servo_is_named_and_the_others_confirm():
    stats, chain, printed, _ = _run(DXL, 1.5, "mute:14@0.5")
    bus = stats["sinks"]["robot"]["buses"]["dxl"]
    assert bus["torque_off_unconfirmed"] == ["l_elbow"]
    assert not any(chain.torque().values())
    assert "NOT confirmed by l_elbow (1 of 14)" in printed


def test_a_port_lost_for_good_is_printed_as_it_happens_and_ends_the_stream_with_status_1():
    opts = {"reconnect_timeout_s": 1.0}
    stats, chain, printed, wall_s = _run(DXL, 8.0, "vanish@1.0", bus_options=opts)
    assert stats["reason"] == "sink failed" and exit_status(stats) == 1
    assert wall_s < 6.0  # it did not stream on for the whole duration with nothing behind it
    lines = printed.splitlines()
    lost = next(i for i, s in enumerate(lines) if "port lost" in s)
    retry = next(i for i, s in enumerate(lines) if "reconnecting (attempt 1" in s)
    gave_up = next(i for i, s in enumerate(lines) if "giving up" in s)
    assert lost < retry < gave_up
    assert "torque off could NOT be sent (the port is gone)" in printed
    assert stats["torque_off"] is False and "giving up" in stats["close_errors"][0]


def test_status_line_shows_a_lost_port_and_the_recent_rate():
    opts = {"reconnect_timeout_s": 5.0}
    sink, cleanup = make_robot_sink(DXL, "mock", faults="vanish@0.5", bus_options=opts)
    sink.open()
    try:
        src = MotionFileSource(REC)
        seen = []
        for batch in src.frames():
            for f in batch:
                sink.write(f)
            seen.append(sink.stats()["status"])
            if batch and batch[-1].t_s > 1.5:
                break
        src.close()
    finally:
        try:
            cleanup()
        except Exception:
            pass
    assert any("port lost" in s and "reconnecting" in s for s in seen), seen[-5:]
    assert any(" 0Hz" in s for s in seen if "port lost" in s)  # nothing is being written
    before = [
        int(re.search(r" (\d+)Hz", s).group(1))
        for s in seen
        if "port lost" not in s and ("track" in s or "ramp" in s)
    ]
    assert before and 80 <= max(before) <= 120, seen  # before the loss: the control rate


def test_status_is_a_line_every_few_seconds_when_stderr_is_not_a_terminal(tmp_path):
    out = io.StringIO()
    run_stream(MotionFileSource(REC, realtime=False), [], status_every_s=1e-6, out=out, log_every_s=0.0)
    text = out.getvalue()
    assert "\r" not in text and text.count("\n") >= 1 and "frames=" in text


def test_exit_status_convention():
    assert exit_status({"reason": "end of stream", "close_errors": []}) == 0
    assert exit_status({"reason": "duration reached", "close_errors": []}) == 0
    assert exit_status({"reason": "end of stream", "close_errors": ["robot: x"]}) == 1
    assert exit_status({"reason": "sink failed", "close_errors": []}) == 1
    assert exit_status({"reason": "interrupted", "close_errors": []}) == 130
    assert exit_status({"reason": "terminated", "close_errors": []}) == 143


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_stream_ends_with_128_plus_the_signal_and_leaves_the_robot_safe(tmp_path, sig, code):
    stats_path = tmp_path / "stats.json"
    p = subprocess.Popen(
        [sys.executable, "-m", "speechact.driver.cli", "stream", "--motion", REC, "--robot", str(DXL),
         "--bus", "mock", "--stats-json", str(stats_path), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )  # fmt: skip
    try:
        time.sleep(4.0)  # imports, the mock chain, the start-up ramp: streaming by now (the take is 10 s)
        assert p.poll() is None, p.communicate()
        p.send_signal(sig)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == code, err
    s = json.loads(stats_path.read_text())
    assert s["reason"] in ("interrupted", "terminated") and s["torque_off"] is True
    assert s["limit_violations"] == 0


def test_fast_with_a_robot_is_refused(capsys):
    rc = main(["stream", "--motion", REC, "--robot", str(DXL), "--bus", "mock", "--fast"])
    err = capsys.readouterr().err
    assert rc == 2 and "--fast with --robot" in err and len(err.strip().splitlines()) == 1


def test_recoveries_are_not_faults():
    stats, chain, printed, _ = _run(DXL, 2.2, "silent:3@0.6-1.0")
    assert stats["faults"].get("timeout", 0) >= 1
    assert stats["recoveries"].get("recovered") == 1 and "recovered" not in stats["faults"]
    assert "answers again" in printed
    assert np.isfinite(stats["bus_hz"]) and exit_status(stats) == 0


def test_a_killed_stream_still_gets_torque_off_from_the_bus_guard():
    """SIGKILL cannot be caught: the guard process sees its pipe close and sends torque-off."""
    from speechact.sim.dxl_chain import chain_for_robot

    robot = load_robot(DXL)
    with chain_for_robot(robot) as chain:
        err = kill_stream_and_wait_for_torque_off(chain, DXL, f"dynamixel:{chain.path}", REC)
    assert "speechact guard: the stream process died" in err and "(14 confirmed)" in err


def test_the_guard_stays_quiet_after_a_normal_end_and_reaches_can_motors_after_a_death():
    from speechact.driver.bus.guard import Guard, GuardTarget, _can_torque_off
    from speechact.sim.mit_motors import motors_for_robot

    robot = load_robot(CAN)
    with motors_for_robot(robot) as bank:
        ids = tuple(j.id for j in robot.joints)
        target = GuardTarget("can", ids, interface="virtual", channel=bank.channel)
        g = Guard.start([target])  # a separate process cannot reach the in-process virtual bus,
        g.release()  # so here it only shows it starts and leaves quietly on "done"
        assert g.proc.returncode == 0
        for m in bank.motors.values():
            m.enabled = True
        sent, replied = _can_torque_off(vars(target))  # what the guard process runs after a death
        assert sent == 3 and not any(m.enabled for m in bank.motors.values())
        assert len(replied) >= 1
