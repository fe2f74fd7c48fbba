"""The code hold (``speechact.model.runtime.CodeHold``): a bounded bias toward repeating the previous
code. Streaming still equals offline with it, it holds codes where the model hesitates, the bundled
model carries its own in model.json, and bad values are refused by name."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from speechact.driver.audio import load_audio_16k
from speechact.errors import InputError
from speechact.model.runtime import (
    METADATA_FILE,
    CodeHold,
    MotionEngine,
    OnnxRunner,
    check_hold,
    default_model_dir,
    generate_offline,
    hold_override,
)
from tests.conftest import DATA, LIBRIVOX
from tests.fakes.tiny_model import tiny_model
from tests.model.streaming import push_in_blocks

UNSEEN = DATA / "2_scott_0_3_3_s10-20.wav"


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    return tiny_model(tmp_path_factory)


@pytest.fixture(scope="module")
def bundled():
    return OnnxRunner(default_model_dir())


def _runs(codes) -> list[int]:
    """Lengths of the runs of equal codes."""
    codes = np.asarray(codes)
    edges = np.flatnonzero(np.diff(codes)) + 1
    return np.diff(np.concatenate([[0], edges, [codes.size]])).tolist()


def test_apply_biases_the_previous_code_only_within_its_repeats():
    logits = np.float32([0.0, 1.0, 5.0, 2.0])
    hold = CodeHold(bias=6.0, repeats=2)
    assert hold.apply(logits, prev=1, run=0) is logits  # no code yet
    for run in (1, 2):
        got = hold.apply(logits, prev=1, run=run)
        np.testing.assert_array_equal(got, [0.0, 7.0, 5.0, 2.0])
        assert int(np.argmax(got)) == 1
    assert hold.apply(logits, prev=1, run=3) is logits  # held long enough: the model decides
    assert hold.apply(logits, prev=4, run=1) is logits  # BOS (num_codes) is not a code
    np.testing.assert_array_equal(logits, [0.0, 1.0, 5.0, 2.0])  # the input is never changed
    assert not CodeHold().active and not CodeHold(6.0, 0).active and not CodeHold(0.0, 2).active


def test_values_out_of_range_are_refused_by_name():
    assert check_hold(6, 2) == CodeHold(6.0, 2)
    for bias, repeats, what in [
        (-1, 2, "hold bias"),
        (float("nan"), 2, "hold bias"),
        (21, 2, "hold bias"),
        ("x", 2, "hold bias"),
        (True, 2, "hold bias"),
        (6, -1, "hold repeats"),
        (6, 9, "hold repeats"),
        (6, 2.5, "hold repeats"),
    ]:
        with pytest.raises(InputError, match=what):
            check_hold(bias, repeats, "here")
    model = CodeHold(6.0, 2)
    assert hold_override(model) == model
    assert hold_override(model, bias=0) == CodeHold(0.0, 2)
    assert hold_override(model, repeats=1) == CodeHold(6.0, 1)
    assert hold_override(CodeHold(), bias=3) == CodeHold(3.0, 2)  # a model without a hold


def test_streaming_with_a_hold_equals_offline(tiny):
    runner = OnnxRunner(tiny.model_dir)
    x = load_audio_16k(LIBRIVOX)
    hold = CodeHold(bias=3.0, repeats=2)
    ref = generate_offline(runner, x, hold=hold)
    plain = generate_offline(runner, x, hold=CodeHold())
    for blocks in ([1, 7, 5000, 13], [1600]):
        engine = MotionEngine(runner, hold=hold)
        frames = push_in_blocks(engine, x, blocks)
        np.testing.assert_array_equal(np.array(engine.codes), ref["codes"])
        assert len(frames) == ref["poses"].shape[0]
    for temperature in (0.0, 0.9):  # sampling: the same single draw per window on both paths
        engine = MotionEngine(runner, hold=hold, temperature=temperature, seed=3)
        push_in_blocks(engine, x, [777])
        off = generate_offline(runner, x, hold=hold, temperature=temperature, seed=3)
        np.testing.assert_array_equal(np.array(engine.codes), off["codes"])
    assert max(_runs(ref["codes"])) >= max(_runs(plain["codes"]))


def test_the_bundled_model_holds_its_codes_more_like_real_motion(bundled):
    assert bundled.meta.hold == CodeHold(6.0, 2)  # model.json: decoding.hold_bias / hold_repeats
    x = load_audio_16k(UNSEEN)  # speech the model never trained on
    held = generate_offline(bundled, x)
    off = generate_offline(bundled, x, hold=CodeHold())
    rep_held = float(np.mean(held["codes"][1:] == held["codes"][:-1]))
    rep_off = float(np.mean(off["codes"][1:] == off["codes"][:-1]))
    # without the hold the translator almost never repeats a code (real motion: ~20 %)
    assert rep_off < 0.1 and rep_held > 2 * rep_off and rep_held > 0.15
    # the hold only ever keeps the previous code: every switch it allows is one the model made
    switches = np.flatnonzero(held["codes"][1:] != held["codes"][:-1])
    assert switches.size > 0.2 * held["codes"].size


def test_model_json_decoding_section_is_checked(tiny, tmp_path):
    d = tmp_path / "model"
    shutil.copytree(tiny.model_dir, d)
    meta = json.loads((d / METADATA_FILE).read_text())
    for decoding, what in [
        ({"hold_bias": 6.0}, "missing key 'hold_repeats'"),
        ({"hold_bias": 6.0, "hold_repeats": 2, "x": 1}, "unknown key 'x'"),
        ({"hold_bias": 99.0, "hold_repeats": 2}, "key 'decoding': hold bias must be"),
        ({"hold_bias": 6.0, "hold_repeats": "2"}, "key 'hold_repeats' must be int"),
    ]:
        (d / METADATA_FILE).write_text(json.dumps({**meta, "decoding": decoding}))
        with pytest.raises(InputError, match=what):
            OnnxRunner(d)
    (d / METADATA_FILE).write_text(json.dumps({**meta, "decoding": {"hold_bias": 4.0, "hold_repeats": 1}}))
    assert OnnxRunner(d).meta.hold == CodeHold(4.0, 1)
