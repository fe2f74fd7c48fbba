"""Robot descriptions: the shipped examples load; every kind of bad input names file, joint, key."""

from __future__ import annotations

import copy
import dataclasses
import time

import pytest
import yaml

from speechact.errors import InputError
from speechact.retarget_robot.actuators import DynamixelModel, MitModel
from speechact.retarget_robot.description import (
    DirectionSource,
    RotationSource,
    example_robot_path,
    load_robot,
)


def _raw(name: str) -> dict:
    return yaml.safe_load(example_robot_path(name).read_text())


def _write(tmp_path, raw, name="robot.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(raw))
    return p


def test_dynamixel_example_is_a_14_servo_upper_body():
    r = load_robot(example_robot_path("dxl_upper_body"))
    assert len(r.joints) == 14
    assert [b.kind for b in r.buses] == ["dynamixel"]
    names = set(r.joint_names)
    for side in ("l", "r"):
        for part in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist"):
            assert f"{side}_{part}" in names
    assert {"neck_pan", "neck_tilt", "neck_roll", "mouth"} <= names
    neck = r.joint("neck_pan").source
    assert isinstance(neck, RotationSource) and neck.joints == ("Neck", "Head")
    assert r.joint("mouth").source.joints == ("Jaw",)
    assert isinstance(r.joint("l_elbow").source, DirectionSource)
    assert all(isinstance(j.model, DynamixelModel) for j in r.joints)
    assert r.needs_joint_positions


def test_can_example_is_two_4dof_mit_arms():
    r = load_robot(example_robot_path("can_mit_arms"))
    assert len(r.joints) == 8 and r.buses[0].kind == "can"
    assert all(isinstance(j.model, MitModel) for j in r.joints)
    assert all(j.kp is not None and j.kd is not None for j in r.joints)
    assert len({j.id for j in r.joints}) == 8


def test_descriptions_are_frozen():
    r = load_robot(example_robot_path("dxl_upper_body"))
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.joints[0].min_rad = -10.0  # type: ignore[misc]


def _error(tmp_path, raw) -> str:
    p = _write(tmp_path, raw)
    with pytest.raises(InputError) as e:
        load_robot(p)
    msg = str(e.value)
    assert str(p) in msg, msg
    assert "\n" not in msg
    return msg


def test_unknown_joint_key_names_file_joint_key_and_allowed(tmp_path):
    raw = _raw("dxl_upper_body")
    raw["joints"][2]["max_speed"] = 3.0
    msg = _error(tmp_path, raw)
    assert "neck_roll" in msg and "max_speed" in msg and "max_velocity_rad_s" in msg


@pytest.mark.parametrize("section", ["top", "bus", "safety", "defaults"])
def test_unknown_keys_elsewhere(tmp_path, section):
    raw = _raw("dxl_upper_body")
    target = {"top": raw, "bus": raw["buses"]["dxl"], "safety": raw["safety"], "defaults": raw["defaults"]}
    target[section]["bogus_key"] = 1
    assert "bogus_key" in _error(tmp_path, raw)


def test_duplicate_ids(tmp_path):
    raw = _raw("dxl_upper_body")
    raw["joints"][5]["id"] = raw["joints"][4]["id"]
    msg = _error(tmp_path, raw)
    assert "l_shoulder_roll" in msg and "l_shoulder_pitch" in msg and "'id'" in msg


def test_min_not_below_max(tmp_path):
    raw = _raw("dxl_upper_body")
    raw["joints"][0]["min_rad"] = 1.4
    msg = _error(tmp_path, raw)
    assert "neck_pan" in msg and "min_rad" in msg


def test_neutral_outside_limits(tmp_path):
    raw = _raw("dxl_upper_body")
    raw["joints"][3]["neutral_rad"] = -0.2
    msg = _error(tmp_path, raw)
    assert "mouth" in msg and "neutral_rad" in msg


def test_source_joint_that_does_not_exist(tmp_path):
    raw = _raw("dxl_upper_body")
    raw["joints"][1]["source"]["rotation"] = ["Neck", "Hed"]
    msg = _error(tmp_path, raw)
    assert "neck_tilt" in msg and "'rotation'" in msg and "Hed" in msg


def test_rotation_chain_must_be_parent_to_child(tmp_path):
    raw = _raw("dxl_upper_body")
    raw["joints"][0]["source"]["rotation"] = ["Head", "Neck"]
    assert "not the child" in _error(tmp_path, raw)


@pytest.mark.parametrize(
    "mutate, words",
    [
        (
            lambda r: r["joints"][4]["source"].update(direction="shoulder_twist"),
            ["l_shoulder_pitch", "direction"],
        ),
        (lambda r: r["joints"][4]["source"].update(arm="middle"), ["l_shoulder_pitch", "arm"]),
        (lambda r: r["joints"][0]["source"].update(order="XXY"), ["neck_pan", "order"]),
        (lambda r: r["joints"][0].update(model="XM999"), ["neck_pan", "model", "XM999"]),
        (lambda r: r["joints"][0].update(model="DM-J4310", kp=10, kd=1), ["neck_pan", "model", "dynamixel"]),
        (lambda r: r["joints"][0].update(sign=2), ["neck_pan", "sign"]),
        (lambda r: r["joints"][0].update(max_velocity_rad_s=0), ["neck_pan", "max_velocity_rad_s"]),
        (lambda r: r["joints"][0].update(min_rad=-4.0), ["neck_pan", "exceed"]),
        (lambda r: r["joints"][0].update(bus="other"), ["neck_pan", "bus", "other"]),
        (lambda r: r["buses"]["dxl"].update(baud=123), ["dxl", "baud"]),
        (lambda r: r["buses"]["dxl"].update(bus_watchdog_ms=30), ["dxl", "bus_watchdog_ms"]),
        (lambda r: r["buses"]["dxl"].update(kind="rs485"), ["dxl", "kind"]),
        (lambda r: r["safety"].update(ease_speed_fraction=2.0), ["safety", "ease_speed_fraction"]),
        (lambda r: r["joints"][0].pop("id"), ["neck_pan", "id", "required"]),
        (lambda r: r["joints"][0].update(kp=3.0), ["neck_pan", "kp", "MIT"]),
    ],
)
def test_bad_values_name_joint_and_key(tmp_path, mutate, words):
    raw = copy.deepcopy(_raw("dxl_upper_body"))
    mutate(raw)
    msg = _error(tmp_path, raw)
    for w in words:
        assert w in msg, (w, msg)


def test_mit_joint_needs_gains_within_model_range(tmp_path):
    raw = _raw("can_mit_arms")
    raw["joints"][0]["kp"] = 900.0
    msg = _error(tmp_path, raw)
    assert "l_shoulder_pitch" in msg and "kp" in msg and "500" in msg
    raw = _raw("can_mit_arms")
    del raw["defaults"]["kd"]
    assert "'kd' is required" in _error(tmp_path, raw)


def test_custom_model_under_models(tmp_path):
    raw = _raw("can_mit_arms")
    raw["models"] = {"MY-AK": {"kind": "mit", "p_max_rad": 95.5, "v_max_rad_s": 30.0, "t_max_nm": 18.0}}
    raw["defaults"]["model"] = "MY-AK"
    r = load_robot(_write(tmp_path, raw))
    assert r.joints[0].model.p_max_rad == 95.5 and r.joints[0].model.reply == "ak"
    raw["models"]["MY-AK"]["reply"] = "odrive"
    assert "reply" in _error(tmp_path, raw)


def test_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_robot(tmp_path / "nope.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("joints: [\n")
    with pytest.raises(InputError, match="not valid YAML"):
        load_robot(p)


def test_with_bus_overrides_port():
    r = load_robot(example_robot_path("dxl_upper_body"))
    r2 = r.with_bus("dxl", port="/dev/ttyACM3", baud=3_000_000)
    assert r2.bus("dxl").port == "/dev/ttyACM3" and r2.bus("dxl").baud == 3_000_000
    assert r.bus("dxl").port == "/dev/ttyUSB0"


# -- the file itself: duplicate keys, YAML 1.1 traps, strict types, size and alias caps ---------

NECK = "{name: neck_pan,  id: 1, min_rad: -1.4, max_rad: 1.4,"


def _edited(tmp_path, old: str, new: str, name="robot.yaml"):
    """The shipped Dynamixel example with one piece of its text replaced."""
    text = example_robot_path("dxl_upper_body").read_text()
    assert old in text
    p = tmp_path / name
    p.write_text(text.replace(old, new, 1))
    return p


def _text_error(path) -> str:
    with pytest.raises(InputError) as e:
        load_robot(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: "), msg
    assert "\n" not in msg
    return msg


def test_duplicate_key_is_refused_not_silently_widened(tmp_path):
    p = _edited(tmp_path, NECK, "{name: neck_pan,  id: 1, min_rad: -1.4, max_rad: 1.4, max_rad: 2.9,")
    msg = _text_error(p)
    assert "key 'max_rad' appears twice in joints[0] (name 'neck_pan')" in msg, msg
    text = example_robot_path("dxl_upper_body").read_text()
    line = text[: text.index(NECK)].count("\n") + 1  # where neck_pan's entry is in the example
    assert f"line {line}," in msg, msg
    p = _edited(tmp_path, "    baud: 1000000\n", "    baud: 1000000\n    baud: 57600\n")
    assert "key 'baud' appears twice in buses.dxl" in _text_error(p)


@pytest.mark.parametrize(
    "value, words",
    [
        ('"4.0"', ["joint 'neck_pan'", "'max_velocity_rad_s'", "must be a number", "the string '4.0'"]),
        ("true", ["joint 'neck_pan'", "'max_velocity_rad_s'", "true (a boolean)"]),
        ("[4.0]", ["joint 'neck_pan'", "'max_velocity_rad_s'", "must be a number"]),
    ],
)
def test_velocity_limit_must_be_a_real_number(tmp_path, value, words):
    p = _edited(tmp_path, NECK, NECK + f" max_velocity_rad_s: {value},")
    msg = _text_error(p)
    for w in words:
        assert w in msg, (w, msg)


def test_quoted_min_rad_names_joint_and_key(tmp_path):
    p = _edited(tmp_path, NECK, '{name: neck_pan,  id: 1, min_rad: "-1.0", max_rad: 1.4,')
    msg = _text_error(p)
    assert "joint 'neck_pan': key 'min_rad' must be a number, got the string '-1.0'" in msg, msg


@pytest.mark.parametrize(
    "old, new, words",
    [
        ("id: 1,", "id: 010,", ["joints[0] (name 'neck_pan'), key 'id'", "leading zero", "octal (= 8)"]),
        ("min_rad: -1.4,", "min_rad: -1:30,", ["key 'min_rad'", "base-60"]),
        ("id: 1,", "id: true,", ["joint 'neck_pan'", "key 'id' must be an integer", "true (a boolean)"]),
        ("id: 1,", "id: 1.0,", ["joint 'neck_pan'", "key 'id' must be an integer"]),
        ("id: 1,", "id: 1, sign: true,", ["joint 'neck_pan'", "key 'sign' must be 1 or -1", "boolean"]),
        ("id: 1,", "id: 1, sign: yes,", ["joint 'neck_pan'", "key 'sign'"]),
        ("id: 1,", 'id: 1, sign: "-1",', ["joint 'neck_pan'", "key 'sign'", "string"]),
        ("id: 1,", "id: 1, model: [XM430-W350],", ["joint 'neck_pan'", "key 'model'", "a string"]),
        ("watchdog_ms: 300 ", 'watchdog_ms: "300" ', ["safety", "'watchdog_ms'", "the string '300'"]),
        ("control_hz: 100", "control_hz: on", ["bus 'dxl'", "'control_hz'", "boolean"]),
        ("port: /dev/ttyUSB0", "port: 0", ["bus 'dxl'", "'port' must be a string"]),
    ],
)
def test_yaml_traps_and_wrong_types(tmp_path, old, new, words):
    msg = _text_error(_edited(tmp_path, old, new))
    for w in words:
        assert w in msg, (w, msg)


def test_integer_and_hex_values_still_load(tmp_path):
    # 0x10 is explicit hexadecimal (not a trap); an integer where a float is meant is fine.
    r = load_robot(_edited(tmp_path, NECK, "{name: neck_pan,  id: 0x10, min_rad: -1, max_rad: 1,"))
    j = r.joint("neck_pan")
    assert j.id == 16 and j.min_rad == -1.0 and isinstance(j.min_rad, float)


def test_custom_model_values_are_typed(tmp_path):
    raw = _raw("can_mit_arms")
    raw["models"] = {"MY-AK": {"kind": "mit", "p_max_rad": "95.5"}}
    raw["defaults"]["model"] = "MY-AK"
    msg = _error(tmp_path, raw)
    assert "models: 'MY-AK'" in msg and "'p_max_rad'" in msg and "the string '95.5'" in msg


def test_not_utf8_is_one_line(tmp_path):
    p = tmp_path / "robot.yaml"
    p.write_bytes(example_robot_path("dxl_upper_body").read_bytes().replace(b"neck_pan", b"neck_p\xe4n", 1))
    msg = _text_error(p)
    text = example_robot_path("dxl_upper_body").read_text()
    line = text[: text.index("neck_pan")].count("\n") + 1
    assert "not UTF-8" in msg and "0xe4" in msg and f"line {line})" in msg, msg


def test_billion_laughs_is_refused_quickly(tmp_path):
    lines = ["l0: &l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    lines += [f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, 10)]
    p = tmp_path / "robot.yaml"
    p.write_text("\n".join(lines) + "\nname: *l9\n")
    assert p.stat().st_size < 1200
    t0 = time.perf_counter()
    msg = _text_error(p)
    assert time.perf_counter() - t0 < 1.0
    assert "expands to more than 20000 values" in msg


def test_recursive_alias_and_deep_nesting(tmp_path):
    p = tmp_path / "robot.yaml"
    p.write_text("name: &a [*a]\n")
    assert "recursive" in _text_error(p)
    p.write_text("name: " + "[" * 200_000)
    t0 = time.perf_counter()
    assert "nested more than 64 levels" in _text_error(p)
    assert time.perf_counter() - t0 < 2.0


def test_anchors_within_the_caps_are_allowed(tmp_path):
    raw_text = example_robot_path("dxl_upper_body").read_text()
    text = raw_text.replace(
        "source: {rotation: [Neck, Head], order: YXZ, axis: Y}",
        "source: &neck {rotation: [Neck, Head], order: YXZ, axis: Y}",
        1,
    )
    p = tmp_path / "robot.yaml"
    p.write_text(text)
    assert load_robot(p).joint("neck_pan").source.joints == ("Neck", "Head")


def test_file_size_is_capped_before_parsing(tmp_path):
    p = tmp_path / "robot.yaml"
    with open(p, "w") as f:
        f.write("name: big\n")
        f.write("# padding\n" * 5_000_000)  # 50 MB of comments
    t0 = time.perf_counter()
    msg = _text_error(p)
    assert time.perf_counter() - t0 < 0.5
    assert "at most 262144 (256 KiB) are read" in msg


@pytest.mark.parametrize(
    "robot, joint, key, value, limit",
    [
        ("dxl_upper_body", "l_elbow", "max_velocity_rad_s", 7.0, "6 rad/s"),  # XL430-W250: 57 rpm
        ("dxl_upper_body", "neck_pan", "max_velocity_rad_s", 5.0, "4.8 rad/s"),  # XM430-W350: 46 rpm
        ("dxl_upper_body", "mouth", "max_acceleration_rad_s2", 20000.0, "1.227e+04 rad/s^2"),
        ("so101_follower", "elbow_flex", "max_velocity_rad_s", 5.0, "4.7 rad/s"),  # STS3215
        ("can_mit_arms", "l_elbow", "max_velocity_rad_s", 31.0, "30 rad/s"),  # DM-J4310 v range
    ],
)
def test_speeds_above_the_datasheet_are_refused(tmp_path, robot, joint, key, value, limit):
    from speechact.retarget_robot.actuators import datasheet_limits

    raw = _raw(robot)
    entry = next(j for j in raw["joints"] if j["name"] == joint)
    entry[key] = value
    msg = _error(tmp_path, raw)
    model = load_robot(example_robot_path(robot)).joint(joint).model
    assert f"joint {joint!r}" in msg and f"key {key!r}" in msg and f"= {value:g}" in msg, msg
    assert model.name in msg and limit in msg, msg
    top = datasheet_limits(model)[key][0]
    entry[key] = top  # exactly the datasheet figure is allowed
    assert load_robot(_write(tmp_path, raw)).joint(joint).__getattribute__(key) == top


def test_every_example_is_within_its_servos_datasheets():
    from speechact.retarget_robot.actuators import datasheet_limits

    for name in ("dxl_upper_body", "can_mit_arms", "so101_follower"):
        for j in load_robot(example_robot_path(name)).joints:
            for key, (top, source) in datasheet_limits(j.model).items():
                assert getattr(j, key) <= top, (name, j.name, key, source)
