"""``speechact generate AUDIO -o OUT.npz|OUT.bvh``: BEAT2 layout, seeds, and one-line errors with no
output left behind."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import soundfile as sf

from speechact.driver.audio import load_audio_16k
from speechact.driver.cli import main
from speechact.model.data.motion import load_motion_npz
from speechact.model.runtime import METADATA_FILE, MotionEngine, OnnxRunner, generate_offline
from tests.conftest import LIBRIVOX, TAKE1
from tests.fakes.tiny_model import tiny_model

WAV = TAKE1.with_suffix(".wav")


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    return tiny_model(tmp_path_factory)


def _gen(tiny, audio, out, *extra):
    return main(["generate", str(audio), "-o", str(out), "--model", str(tiny.model_dir), "--quiet", *extra])


def test_generate_writes_beat2_layout(tiny, tmp_path):
    out = tmp_path / "talk.npz"
    assert _gen(tiny, LIBRIVOX, out) == 0
    n = len(load_audio_16k(LIBRIVOX)) * 30 // 16000
    with np.load(out) as z:
        assert set(z.files) >= {"poses", "trans", "expressions", "betas", "mocap_frame_rate"}
        assert (
            z["poses"].shape == (n, 165) and z["trans"].shape == (n, 3) and z["expressions"].shape == (n, 100)
        )
        assert int(z["mocap_frame_rate"]) == 30 and z["poses"].dtype == np.float32
    m = load_motion_npz(out)  # the project's own BEAT2 checker accepts it
    # generate runs the streaming engine: exactly what a stream of the same audio gives, in any
    # block size; the batched offline path agrees to float rounding
    engine = MotionEngine(OnnxRunner(tiny.model_dir))
    x = load_audio_16k(LIBRIVOX)
    frames = [f for i in range(0, x.shape[0], 777) for f in engine.push(x[i : i + 777])] + engine.flush()
    np.testing.assert_array_equal(m["poses"], np.stack([f.poses for f in frames]))
    np.testing.assert_array_equal(m["expressions"], np.stack([f.expressions for f in frames]))
    ref = generate_offline(tiny.model_dir, x)
    assert np.abs(m["poses"] - ref["poses"]).max() < 1e-4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["talk.npz"]


def test_generate_bvh(tiny, tmp_path):
    out = tmp_path / "talk.bvh"
    assert _gen(tiny, WAV, out, "--speaker", "lawrence") == 0
    text = out.read_text()
    assert text.startswith("HIERARCHY") and "Frames: 300" in text


def test_seeds_and_speakers(tiny, tmp_path):
    def motion(name, *extra):
        path = tmp_path / f"{name}.npz"
        assert _gen(tiny, WAV, path, *extra) == 0
        return np.load(path)["poses"]

    a = motion("a", "--temperature", "1.0", "--seed", "4")
    b = motion("b", "--temperature", "1.0", "--seed", "4")
    c = motion("c", "--temperature", "1.0", "--seed", "5")
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-2
    assert (
        np.abs(motion("scott", "--speaker", "scott") - motion("lawrence", "--speaker", "lawrence")).max()
        > 1e-3
    )


def _one_line_error(capsys, rc, *needles):
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("speechact generate: error: ")
    for n in needles:
        assert n in err, err
    return err


def test_bad_input_gives_one_line_errors_and_no_output(tiny, tmp_path, capsys):
    out = tmp_path / "out" / "motion.npz"
    garbage = tmp_path / "garbage.wav"
    garbage.write_bytes(b"RIFF\x00\x00\x00\x00WAVEnot really audio at all")
    empty = tmp_path / "empty.wav"
    sf.write(empty, np.zeros(0, np.float32), 16000)
    nan = tmp_path / "nan.wav"
    x = load_audio_16k(WAV)[:16000].copy()
    x[8000] = np.nan
    sf.write(nan, x, 16000, subtype="FLOAT")
    tiny_clip = tmp_path / "click.wav"
    sf.write(tiny_clip, np.zeros(100, np.float32), 16000)
    cases = [
        ([str(garbage)], ["garbage.wav", "does not decode"]),
        ([str(empty)], ["empty.wav", "empty"]),
        ([str(nan)], ["nan.wav", "NaN/inf", "0.500 s"]),
        ([str(tiny_clip)], ["shorter than one motion frame"]),
        ([str(tmp_path / "absent.wav")], ["absent.wav", "not found"]),
        ([str(WAV), "--speaker", "nobody"], ["'nobody'", "scott, lawrence"]),
        ([str(WAV), "--temperature", "-2"], ["--temperature"]),
    ]
    for args, needles in cases:
        rc = main(["generate", *args, "-o", str(out), "--model", str(tiny.model_dir), "--quiet"])
        _one_line_error(capsys, rc, *needles)
    rc = main(["generate", str(WAV), "-o", str(tmp_path / "motion.csv"), "--model", str(tiny.model_dir)])
    _one_line_error(capsys, rc, ".npz", ".bvh")
    # model directories: missing, not a model, a newer export format
    rc = main(["generate", str(WAV), "-o", str(out), "--model", str(tmp_path / "nomodel")])
    _one_line_error(capsys, rc, "nomodel", "model directory not found")
    rc = main(["generate", str(WAV), "-o", str(out), "--model", str(tmp_path)])
    _one_line_error(capsys, rc, "model.json", "missing")
    newer = tmp_path / "newer"
    shutil.copytree(tiny.model_dir, newer)
    meta = json.loads((newer / METADATA_FILE).read_text())
    meta["format_version"] = 2
    (newer / METADATA_FILE).write_text(json.dumps(meta))
    rc = main(["generate", str(WAV), "-o", str(out), "--model", str(newer)])
    _one_line_error(capsys, rc, "newer/model.json", "'format_version' is 2")
    assert not out.parent.exists() or list(out.parent.iterdir()) == []


def test_without_a_bundled_model_the_error_says_to_pass_model(tmp_path, capsys, monkeypatch):
    from speechact.model.runtime import metadata  # where default_model_dir() reads it

    monkeypatch.setattr(metadata, "DEFAULT_MODEL_DIR", tmp_path / "assets" / "default")
    rc = main(["generate", str(WAV), "-o", str(tmp_path / "x.npz"), "--quiet"])
    _one_line_error(capsys, rc, "no bundled model", "--model DIR")
    assert list(tmp_path.iterdir()) == []
