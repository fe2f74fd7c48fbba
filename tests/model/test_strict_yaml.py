"""The strict YAML loader for user-written configs: what YAML 1.1 lets through and a config must not."""

from __future__ import annotations

import glob

import pytest

from speechact.errors import InputError
from speechact.model.strict_yaml import load_yaml_file, load_yaml_text
from speechact.model.train_config import load_recipe


def _err(text: str) -> str:
    with pytest.raises(InputError) as e:
        load_yaml_text(text, "c.yaml")
    msg = str(e.value)
    assert msg.startswith("c.yaml: line ") and "\n" not in msg, msg
    return msg


def test_every_shipped_config_loads():
    files = glob.glob("config/*/*.yaml")
    assert len(files) >= 5
    for f in files:
        assert isinstance(load_yaml_file(f), dict)


def test_plain_yaml_and_merge_keys_load_as_safe_load_would():
    got = load_yaml_text("a: 0x10\nb: 0\nc: 1_000\nd: 0.5\nbase: &b {x: 1, y: 2}\ne: {<<: *b, x: 3}\n", "c")
    assert got == {"a": 16, "b": 0, "c": 1000, "d": 0.5, "base": {"x": 1, "y": 2}, "e": {"x": 3, "y": 2}}


@pytest.mark.parametrize(
    "text, words",
    [
        ("a: 1\na: 2\n", ["line 2, column 1", "key 'a' appears twice in the top level", "line 1, column 1"]),
        ("s:\n  - {name: x, k: 1, k: 2}\n", ["key 'k' appears twice in s[0] (name 'x')"]),
        ("m:\n  n: {id: 010}\n", ["m.n, key 'id'", "leading zero", "octal (= 8)"]),
        ("t: 1:30\n", ["key 't'", "base-60 number", "(= 90)"]),
        ("a: &a [*a]\n", ["recursive"]),
        ("a: [1, 2\nb: 3\n", ["not valid YAML", "expected ',' or ']'"]),
        ("a: *nope\n", ["not valid YAML", "undefined alias"]),
    ],
)
def test_refusals_are_one_line_with_line_and_place(text, words):
    msg = _err(text)
    for w in words:
        assert w in msg, (w, msg)


def test_training_recipe_with_a_duplicate_key_is_refused(tmp_path):
    recipe = open("config/train/tiny.yaml").read()
    p = tmp_path / "recipe.yaml"
    p.write_text(recipe.replace("seed: 0\n", "seed: 0\nseed: 1\n", 1))
    assert "seed: 0\nseed: 1\n" in p.read_text()
    with pytest.raises(InputError, match=r"recipe.yaml: line \d+, column 1: key 'seed' appears twice"):
        load_recipe(p)


def test_a_long_document_stops_being_read_at_the_value_cap():
    text = "items:\n" + "  - {a: 1}\n" * 20_000  # 220 kB, 60k values: under the size cap
    msg = _err(text)
    assert "expands to more than 20000 values" in msg
    line = int(msg.split("line ")[1].split(",")[0])
    assert line < 8_000, msg  # it stopped about a third of the way in, not after the whole file
