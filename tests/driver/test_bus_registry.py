"""The bus-kind registry: every kind the descriptions know has an entry with a driver, a
parser, a mock and a guard target; unknown kinds are one-line errors naming the known ones; the
robot sink builds its buses through it."""

from __future__ import annotations

import pytest

from speechact.driver.bus.base import Bus
from speechact.driver.bus.registry import BUS_KINDS, bus_kind, known_kinds
from speechact.driver.bus.spec import SPEC_HELP, parse_bus_spec
from speechact.driver.sinks.robot import build_buses, guard_target
from speechact.errors import InputError
from speechact.retarget_robot.description import example_robot_path, load_robot
from speechact.sim.faults import FaultSchedule


def test_every_kind_has_a_driver_class_a_form_and_a_scan():
    assert set(BUS_KINDS) == {"dynamixel", "feetech", "can"}
    for name, kind in BUS_KINDS.items():
        cls = kind.driver_cls()
        assert issubclass(cls, Bus) and cls.kind == name
        assert kind.form.startswith(f"{name}:") and kind.form in SPEC_HELP
        assert callable(kind.scan_fn())


def test_an_unknown_kind_is_a_one_line_error_listing_the_known_kinds():
    with pytest.raises(InputError) as e:
        bus_kind("rs485")
    msg = str(e.value)
    assert "'rs485'" in msg and "known: mock, can, dynamixel, feetech" in msg and "\n" not in msg
    with pytest.raises(InputError, match=r"unknown bus kind 'rs485'; known: mock, can, dynamixel, feetech"):
        parse_bus_spec("rs485:/dev/ttyUSB0")
    assert known_kinds() == "mock, can, dynamixel, feetech"


@pytest.mark.parametrize(
    "text, fields",
    [
        ("dynamixel:/dev/ttyUSB0@57600", {"kind": "dynamixel", "port": "/dev/ttyUSB0", "baud": 57600}),
        ("feetech:/dev/ttyACM0", {"kind": "feetech", "port": "/dev/ttyACM0", "baud": None}),
        ("can:socketcan:can0", {"kind": "can", "interface": "socketcan", "channel": "can0"}),
        ("mock", {"kind": "mock"}),
    ],
)
def test_specs_parse_through_the_registry(text, fields):
    spec = parse_bus_spec(text)
    assert {k: getattr(spec, k) for k in fields} == fields


@pytest.mark.parametrize(
    "text, word",
    [("can:socketcan", "can:INTERFACE:CHANNEL"), ("dynamixel:", "missing port"), ("x", "expected")],
)
def test_bad_specs_name_the_expected_form(text, word):
    with pytest.raises(InputError, match=word):
        parse_bus_spec(text)


@pytest.mark.parametrize("example", ["dxl_upper_body", "so101_follower", "can_mit_arms"])
def test_the_robot_sink_builds_each_kind_and_its_mock_from_the_registry(example):
    robot = load_robot(example_robot_path(example))
    buses, mocks = build_buses(robot, parse_bus_spec("mock"))
    try:
        for b in robot.buses:
            kind = BUS_KINDS[b.kind]
            assert type(buses[b.name]) is kind.driver_cls()
            assert guard_target(buses[b.name]).kind == b.kind
            assert mocks[b.name].packets_heard() == 0
    finally:
        for m in mocks.values():
            m.close()


def test_the_override_applies_the_spec_to_the_description():
    robot = load_robot(example_robot_path("can_mit_arms"))
    out = bus_kind("can").override(robot, robot.buses[0], parse_bus_spec("can:virtual:abc"))
    assert (out.buses[0].interface, out.buses[0].channel) == ("virtual", "abc")
    robot = load_robot(example_robot_path("dxl_upper_body"))
    out = bus_kind("dynamixel").override(robot, robot.buses[0], parse_bus_spec("dynamixel:/dev/x@57600"))
    assert (out.buses[0].port, out.buses[0].baud) == ("/dev/x", 57600)


def test_the_mock_factory_starts_a_mock_the_driver_opens():
    robot = load_robot(example_robot_path("can_mit_arms"))
    kind = bus_kind("can")
    mock, options = kind.mock(robot, robot.buses[0].name, initial_rad={}, schedule=FaultSchedule())
    bus = kind.driver_cls()(robot.buses[0], robot.joints, **options)
    try:
        bus.open()
        assert set(bus.read_positions()) == set(robot.joint_names)
    finally:
        bus.close()
        mock.close()
