"""The bus guard reaches Feetech servos: a stream on an SO-101 that is killed outright still gets
torque-off on every servo (Feetech servos have no bus watchdog of their own)."""

from __future__ import annotations

from speechact.driver.bus.guard import GuardTarget, _feetech_torque_off
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.sim.feetech_chain import chain_for_robot
from tests.conftest import TAKE1
from tests.fakes.killed_stream import kill_stream_and_wait_for_torque_off

SO101 = example_robot_path("so101_follower")
REC = str(TAKE1.with_suffix(".npz"))


def test_a_killed_feetech_stream_gets_torque_off_from_the_guard():
    robot = load_robot(SO101)
    with chain_for_robot(robot) as chain:
        err = kill_stream_and_wait_for_torque_off(chain, SO101, f"feetech:{chain.path}", REC)
    assert "speechact guard: the stream process died" in err and "(6 confirmed)" in err


def test_guard_feetech_torque_off_counts_a_mute_servo_as_unconfirmed():
    robot = load_robot(SO101)
    with chain_for_robot(robot) as chain:
        for s in chain.servos.values():
            s.set("torque_enable", 1)
        chain.set_fault("mute", 4)
        target = GuardTarget("feetech", tuple(range(1, 7)), port=chain.path, baud=1_000_000, series="sts")
        sent, confirmed = _feetech_torque_off(vars(target))
        assert sent == 3 and confirmed == [1, 2, 3, 5, 6]
        assert not any(chain.torque().values())  # the broadcast reached the mute one too
