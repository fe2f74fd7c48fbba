"""Feetech in robot descriptions: the SO-101 example, `kind: feetech` buses and models, the
STS/SCS byte-order rule, and LeRobot calibration JSONs (applied, or refused in one line)."""

from __future__ import annotations

import json

import pytest
import yaml

from speechact.errors import InputError
from speechact.retarget_robot.actuators import FEETECH_MODELS, FeetechModel
from speechact.retarget_robot.calibration import apply_lerobot_calibration
from speechact.retarget_robot.description import DirectionSource, example_robot_path, load_robot

SO101 = example_robot_path("so101_follower")
NAMES = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")


def _raw() -> dict:
    return yaml.safe_load(SO101.read_text())


def _write(tmp_path, raw, name="robot.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(raw))
    return p


def _cal(**changes) -> dict:
    cal = {
        n: {"id": i + 1, "drive_mode": 0, "homing_offset": 10 * i, "range_min": 900, "range_max": 3100}
        for i, n in enumerate(NAMES)
    }
    for name, kv in changes.items():
        if kv is None:
            del cal[name]
        else:
            cal[name].update(kv)
    return cal


def _one_line_error(fn, *words):
    with pytest.raises(InputError) as e:
        fn()
    msg = str(e.value)
    assert len(msg.splitlines()) == 1, msg
    for w in words:
        assert w in msg, (w, msg)


def test_so101_example_is_six_sts3215_on_one_feetech_bus():
    r = load_robot(SO101)
    assert r.joint_names == NAMES and [b.kind for b in r.buses] == ["feetech"]
    assert all(j.model is FEETECH_MODELS["sts3215"] for j in r.joints)
    assert [j.id for j in r.joints] == [1, 2, 3, 4, 5, 6]
    assert isinstance(r.joint("shoulder_lift").source, DirectionSource)
    assert r.joint("shoulder_lift").source.arm == "right" and r.joint("gripper").source is None
    for j in r.joints:
        lo, hi = j.reachable_rad
        assert lo <= j.min_rad < j.max_rad <= hi and j.max_velocity_rad_s < j.model.no_load_speed_rad_s


def test_sts3215_ticks():
    m = FEETECH_MODELS["sts3215"]
    assert m.model_number == 777 and m.centre_tick == 2048 and m.max_tick == 4095
    assert m.rad_to_ticks(0.0) == 2048 and m.ticks_to_rad(3072) == pytest.approx(3.14159265 / 2)
    assert m.protocol_end == 0 and FEETECH_MODELS["scs0009"].protocol_end == 1


@pytest.mark.parametrize(
    "mutate, words",
    [
        (lambda r: r["buses"]["arm"].update(baud=76800), ["arm", "baud", "scservo_sdk"]),
        (lambda r: r["buses"]["arm"].update(bus_watchdog_ms=100), ["arm", "bus_watchdog_ms", "Feetech"]),
        (lambda r: r["joints"][0].update(model="XM430-W350"), ["shoulder_pan", "dynamixel", "feetech"]),
        (lambda r: r["joints"][0].update(id=253), ["shoulder_pan", "Feetech id"]),
        (lambda r: r["joints"][1].update(homing_offset_ticks=3000), ["shoulder_lift", "homing_offset_ticks"]),
        (lambda r: r["joints"][2].update(model="scs0009"), ["elbow_flex", "scs0009", "byte order"]),
        (lambda r: r.update(calibration=5), ["calibration"]),
    ],
)
def test_bad_feetech_values_are_one_line_errors(tmp_path, mutate, words):
    raw = _raw()
    mutate(raw)
    _one_line_error(lambda: load_robot(_write(tmp_path, raw)), "robot.yaml", *words)


def test_custom_feetech_model(tmp_path):
    raw = _raw()
    raw["models"] = {"sts3250": {"kind": "feetech", "model_number": 2825, "no_load_speed_rad_s": 6.0}}
    raw["joints"][0]["model"] = "sts3250"
    r = load_robot(_write(tmp_path, raw))
    assert (
        isinstance(r.joint("shoulder_pan").model, FeetechModel)
        and r.joint("shoulder_pan").model.model_number == 2825
    )
    raw["models"]["sts3250"]["series"] = "xyz"
    _one_line_error(lambda: load_robot(_write(tmp_path, raw)), "sts3250", "series")


def test_calibration_sets_homing_offsets_and_narrows_limits(tmp_path):
    cal = _cal(gripper={"range_min": 1500, "range_max": 2600}, wrist_roll={"drive_mode": 1})
    path = tmp_path / "arm.json"
    path.write_text(json.dumps(cal))
    base = load_robot(SO101)
    r = apply_lerobot_calibration(base, path)
    g, m = r.joint("gripper"), r.joint("gripper").model
    assert g.homing_offset_ticks == 50
    assert g.min_rad == pytest.approx(m.ticks_to_rad(1500)) and g.max_rad == pytest.approx(
        m.ticks_to_rad(2600)
    )
    pan = r.joint("shoulder_pan")  # the calibrated range is narrower than the YAML's
    assert pan.min_rad == pytest.approx(m.ticks_to_rad(900)) and pan.max_rad == pytest.approx(
        m.ticks_to_rad(3100)
    )
    assert r.joint("wrist_roll").sign == -base.joint("wrist_roll").sign
    assert r.joint("elbow_flex").sign == base.joint("elbow_flex").sign
    # the same through the YAML key, relative to the YAML's folder
    raw = _raw()
    raw["calibration"] = "arm.json"
    assert load_robot(_write(tmp_path, raw)).joints == r.joints


@pytest.mark.parametrize(
    "cal, words",
    [
        (_cal(gripper=None), ["missing ['gripper']"]),
        ({**_cal(), "extra_motor": _cal()["gripper"]}, ["extra_motor"]),
        (_cal(elbow_flex={"id": 9}), ["elbow_flex", "id 9", "id 3"]),
        (_cal(wrist_flex={"drive_mode": 2}), ["wrist_flex", "drive_mode"]),
        (_cal(wrist_flex={"range_min": 3000, "range_max": 100}), ["wrist_flex", "range_min"]),
        (_cal(shoulder_pan={"homing_offset": 5000}), ["shoulder_pan", "homing_offset"]),
        (_cal(shoulder_pan={"homing_offset": "12"}), ["shoulder_pan", "integer"]),
        (_cal(gripper={"range_min": 3900, "range_max": 4000}), ["gripper", "does not overlap"]),
        ([1, 2], ["expected an object of motors"]),
    ],
)
def test_bad_calibrations_are_one_line_errors(tmp_path, cal, words):
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(cal))
    _one_line_error(lambda: apply_lerobot_calibration(load_robot(SO101), path), "cal.json", *words)


def test_calibration_file_problems(tmp_path):
    robot = load_robot(SO101)
    _one_line_error(
        lambda: apply_lerobot_calibration(robot, tmp_path / "none.json"), "none.json", "cannot read"
    )
    (tmp_path / "x.json").write_text("{not json")
    _one_line_error(lambda: apply_lerobot_calibration(robot, tmp_path / "x.json"), "x.json", "not JSON")
    dxl = load_robot(example_robot_path("dxl_upper_body"))
    (tmp_path / "ok.json").write_text(json.dumps(_cal()))
    _one_line_error(lambda: apply_lerobot_calibration(dxl, tmp_path / "ok.json"), "no Feetech joints")
