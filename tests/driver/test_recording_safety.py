"""Recordings that are never lost: ``--record`` replaces its target only when the stream ended
normally, keeps an incomplete stream as ``NAME.partial.EXT``, says when nothing was recorded;
the recorder and ``generate`` go through disk in blocks; output files honour the umask."""

from __future__ import annotations

import io
import os
import stat
import subprocess
import sys

import numpy as np
import pytest
import soundfile as sf

from speechact.driver.audio import load_audio_16k
from speechact.driver.cli import main
from speechact.driver.sinks.bvh import BvhRecorder, save_bvh
from speechact.driver.sinks.recorder import NpzRecorder, partial_path, save_beat2_npz
from speechact.driver.stream import run_stream
from speechact.errors import InputError
from speechact.frame import MotionFrame
from speechact.model import fileio
from speechact.model.runtime import MotionEngine, OnnxRunner
from tests.conftest import TAKE1
from tests.fakes.tiny_model import tiny_model

WAV = TAKE1.with_suffix(".wav")
KEYS = ("poses", "trans", "expressions")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_model(tmp_path_factory)


@pytest.fixture(scope="module")
def motion():
    rng = np.random.default_rng(3)
    n = 40
    return {
        "poses": (0.3 * rng.standard_normal((n, 165))).astype(np.float32),
        "trans": rng.standard_normal((n, 3)).astype(np.float32),
        "expressions": rng.standard_normal((n, 100)).astype(np.float32),
    }


def _frames(m, n=None):
    n = m["poses"].shape[0] if n is None else n
    return [MotionFrame(i / 30, m["poses"][i], m["trans"][i], m["expressions"][i], index=i) for i in range(n)]


def _load(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _hidden(folder):
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


@pytest.fixture
def good(tmp_path):
    """An existing good 159-frame recording that nothing may overwrite with less."""
    rng = np.random.default_rng(9)
    path = tmp_path / "rec.npz"
    save_beat2_npz(path, rng.standard_normal((159, 165)), np.zeros((159, 3)), np.zeros((159, 100)))
    return path, path.read_bytes()


# --- block mechanics ------------------------------------------------------------------------


def test_frames_go_to_disk_in_blocks_and_the_file_equals_the_in_memory_writers(tmp_path, motion):
    npz, bvh = (
        NpzRecorder(tmp_path / "a.npz", block_frames=7),
        BvhRecorder(tmp_path / "a.bvh", block_frames=7),
    )
    for rec in (npz, bvh):
        rec.open()
        staging = rec._staging
        for i, f in enumerate(_frames(motion)):
            rec.write(f)
            # never more than one block in memory; everything before it is on disk
            assert staging.filled == (i + 1) % 7 and staging.blocks_written == (i + 1) // 7
            assert staging.file("poses").stat().st_size == (i + 1) // 7 * 7 * 165 * 4
        rec.close()
        assert not staging.dir.exists() and _hidden(tmp_path) == []
        assert rec.written == rec.path and not rec.partial and rec.stats()["frames"] == 40
    save_beat2_npz(tmp_path / "b.npz", motion["poses"], motion["trans"], motion["expressions"])
    a, b = _load(tmp_path / "a.npz"), _load(tmp_path / "b.npz")
    assert list(a) == list(b)
    for k in b:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
    save_bvh(tmp_path / "b.bvh", motion["poses"], motion["trans"])
    assert (tmp_path / "a.bvh").read_bytes() == (tmp_path / "b.bvh").read_bytes()


def test_a_folder_as_the_target_is_refused_before_the_stream_starts(tmp_path):
    with pytest.raises(InputError, match="is a directory"):
        NpzRecorder(tmp_path).open()
    assert list(tmp_path.iterdir()) == []


def test_a_stream_with_no_frame_writes_nothing(tmp_path):
    rec = NpzRecorder(tmp_path / "none.npz")
    rec.open()
    rec.close()
    assert rec.written is None and list(tmp_path.iterdir()) == []


# --- incomplete streams keep a .partial file and leave the target alone ---------------------


class _Source:
    """Yields ``frames`` in batches of 5, then raises ``stop`` (or ends)."""

    def __init__(self, frames, stop=None):
        self._frames, self._stop = frames, stop

    def frames(self):
        for i in range(0, len(self._frames), 5):
            yield self._frames[i : i + 5]
        if self._stop is not None:
            raise self._stop

    def close(self):
        pass

    def stats(self):
        return {}


@pytest.mark.parametrize("suffix", [".npz", ".bvh"])
def test_an_interrupted_stream_keeps_a_partial_file_and_never_touches_the_target(tmp_path, motion, suffix):
    target = tmp_path / f"rec{suffix}"
    target.write_bytes(b"a good recording")
    make = NpzRecorder if suffix == ".npz" else BvhRecorder
    out = io.StringIO()
    rec = make(target, out=out)
    stats = run_stream(_Source(_frames(motion, 12), KeyboardInterrupt()), [rec])
    assert stats["reason"] == "interrupted"
    assert target.read_bytes() == b"a good recording"
    part = tmp_path / f"rec.partial{suffix}"
    assert rec.written == part and rec.partial and stats["sinks"][rec.name]["partial"] is True
    if suffix == ".npz":
        assert np.array_equal(_load(part)["poses"], motion["poses"][:12])
    else:
        assert "Frames: 12\n" in part.read_text()
    msg = out.getvalue()
    assert msg.count("\n") == 1 and "interrupted" in msg and "12 frames" in msg and str(part) in msg
    assert f"{target} left as it was" in msg
    # a second incomplete stream does not overwrite the first partial file either
    first = part.read_bytes()
    rec2 = make(target, out=io.StringIO())
    run_stream(_Source(_frames(motion, 3), KeyboardInterrupt()), [rec2])
    assert part.read_bytes() == first and rec2.written == tmp_path / f"rec.partial.2{suffix}"
    assert _hidden(tmp_path) == []


def test_an_error_keeps_a_partial_file_and_the_error_propagates(tmp_path, motion, good):
    target, before = good
    out = io.StringIO()
    rec = NpzRecorder(target, out=out)
    with pytest.raises(InputError, match="bad sample"):
        run_stream(_Source(_frames(motion, 12), InputError("bad sample")), [rec])
    assert target.read_bytes() == before
    assert _load(partial_path(target))["poses"].shape == (12, 165)
    assert "recording incomplete (the stream failed)" in out.getvalue()


def test_an_interruption_before_the_first_frame_says_nothing_was_recorded(tmp_path, good):
    target, before = good
    out = io.StringIO()
    rec = NpzRecorder(target, out=out)
    run_stream(_Source([], KeyboardInterrupt()), [rec])
    assert rec.written is None and target.read_bytes() == before
    assert "nothing recorded" in out.getvalue() and sorted(p.name for p in tmp_path.iterdir()) == ["rec.npz"]


def test_a_failure_before_the_first_frame_leaves_its_error_alone(tmp_path, good):
    target, before = good
    out = io.StringIO()
    with pytest.raises(InputError):
        run_stream(_Source([], InputError("no audio")), [NpzRecorder(target, out=out)])
    assert out.getvalue() == "" and target.read_bytes() == before and _hidden(tmp_path) == []


def test_a_normal_end_replaces_the_target(tmp_path, motion, good):
    target, _ = good
    stats = run_stream(_Source(_frames(motion, 12)), [NpzRecorder(target)])
    assert stats["reason"] == "end of stream" and _load(target)["poses"].shape == (12, 165)
    assert not partial_path(target).exists()


def _stream(tiny, audio, rec, *extra):
    argv = ["stream", "--audio", str(audio), "--fast", "--model", str(tiny.model_dir), "--quiet"]
    return main([*argv, "--record", str(rec), *extra])


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_stream_cli_bad_audio_keeps_the_good_recording(tiny, tmp_path, capsys, good, bad):
    target, before = good
    x = load_audio_16k(WAV)[:32000].copy()
    x[20000] = bad
    audio = tmp_path / "bad.wav"
    sf.write(audio, x, 16000, subtype="FLOAT")
    rc = _stream(tiny, audio, target)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and target.read_bytes() == before
    assert err[-1].startswith("speechact stream: error: ") and "NaN/inf" in err[-1]
    part = partial_path(target)
    assert any("recording incomplete (the stream failed)" in line and str(part) in line for line in err), err
    got = _load(part)
    n = got["poses"].shape[0]
    assert 0 < n <= 20000 * 30 // 16000
    # what was kept is exactly the start of the complete recording of the good audio
    engine = MotionEngine(OnnxRunner(tiny.model_dir))
    ref = [f for f in engine.push(x[:16384]) + engine.flush()][:n]
    np.testing.assert_array_equal(got["poses"], np.stack([f.poses for f in ref]))
    assert _hidden(tmp_path) == []


def test_stream_cli_less_than_a_frame_records_nothing_and_fails(tiny, tmp_path, capsys, good):
    target, before = good
    click = tmp_path / "click.wav"
    sf.write(click, np.zeros(100, np.float32), 16000)
    rc = _stream(tiny, click, target)
    err = capsys.readouterr().err
    assert rc == 1 and "nothing recorded" in err and str(target) in err
    assert target.read_bytes() == before and not partial_path(target).exists() and _hidden(tmp_path) == []
    assert "recording:" not in capsys.readouterr().out


def test_stream_cli_odd_length_stdin_keeps_a_partial_file(tiny, tmp_path, good):
    target, before = good
    raw = load_audio_16k(WAV)[:50_000].astype("<f4").tobytes() + b"\x00\x01\x02"
    cmd = [sys.executable, "-m", "speechact.driver.cli", "stream", "--audio", "-", "--fast", "--quiet"]
    cmd += ["--model", str(tiny.model_dir), "--record", str(target)]
    r = subprocess.run(cmd, input=raw, capture_output=True, timeout=120)
    err = r.stderr.decode()
    assert r.returncode == 2 and "mid-sample" in err and "recording incomplete" in err, err
    assert target.read_bytes() == before and _hidden(tmp_path) == []
    assert 0 < _load(partial_path(target))["poses"].shape[0] <= 50_000 * 30 // 16000


# --- generate: the streaming engine, blocks in and out --------------------------------------


def test_generate_reads_audio_in_blocks_and_equals_the_stream_recording(tiny, tmp_path, monkeypatch):
    from speechact.driver import audio as audio_mod
    from speechact.driver.commands import generate

    reads = []
    real = audio_mod.FileAudioSource.blocks

    def counting(self):
        for block, t in real(self):
            reads.append(block.shape[0])
            yield block, t

    monkeypatch.setattr(audio_mod.FileAudioSource, "blocks", counting)
    monkeypatch.setattr(generate, "READ_BLOCK_MS", 250.0)
    gen, rec = tmp_path / "gen.npz", tmp_path / "rec.npz"
    assert main(["generate", str(WAV), "-o", str(gen), "--model", str(tiny.model_dir), "--quiet"]) == 0
    assert len(reads) == 40 and max(reads) == 4000  # 10 s of audio in 250 ms blocks
    assert _stream(tiny, WAV, rec) == 0
    a, b = _load(gen), _load(rec)
    for k in b:
        assert np.array_equal(a[k], b[k]), k


def test_generate_error_leaves_the_target_and_no_partial(tiny, tmp_path, capsys, good):
    target, before = good
    x = load_audio_16k(WAV)[:40000].copy()
    x[30000] = np.nan
    audio = tmp_path / "nan.wav"
    sf.write(audio, x, 16000, subtype="FLOAT")
    rc = main(["generate", str(audio), "-o", str(target), "--model", str(tiny.model_dir), "--quiet"])
    assert rc == 2 and "NaN/inf" in capsys.readouterr().err
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nan.wav", "rec.npz"]


def test_generate_help_examples_use_the_bundled_model(capsys):
    with pytest.raises(SystemExit):
        main(["generate", "--help"])
    text = capsys.readouterr().out
    examples = text[text.index("examples") :].splitlines()[1:]
    assert examples and all(
        line.strip().startswith("speechact generate") for line in examples if line.strip()
    )
    assert "models/small" not in text and not any("--model" in line for line in examples)
    assert "--model DIR" in text


# --- permissions: the umask, like any other tool --------------------------------------------


@pytest.fixture
def umask():
    old = os.umask(0o022)
    os.umask(old)

    def set_(mask):
        os.umask(mask)

    yield set_
    os.umask(old)


def _mode(path):
    return stat.S_IMODE(path.stat().st_mode)


def test_current_umask_reads_without_changing_it(umask, monkeypatch):
    umask(0o027)
    assert fileio.current_umask() == 0o027 and fileio.new_file_mode() == 0o640

    def no_proc(*a, **k):
        raise OSError("no /proc here")

    monkeypatch.setattr(fileio, "open", no_proc, raising=False)  # the fallback: os.umask under a lock
    assert fileio.current_umask() == 0o027
    assert os.umask(0o027) == 0o027  # restored


@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_output_files_honour_the_umask(tiny, tmp_path, motion, umask, mask):
    umask(mask)
    want = 0o666 & ~mask
    paths = [
        fileio.atomic_write_json(tmp_path / "stats.json", {"a": 1}),
        save_beat2_npz(tmp_path / "s.npz", motion["poses"], motion["trans"], motion["expressions"]),
        save_bvh(tmp_path / "s.bvh", motion["poses"], motion["trans"]),
    ]
    for suffix, make in ((".npz", NpzRecorder), (".bvh", BvhRecorder)):
        rec = make(tmp_path / f"rec{suffix}")
        rec.open()
        for f in _frames(motion, 5):
            rec.write(f)
        rec.close()
        part = make(tmp_path / f"cut{suffix}", out=io.StringIO())
        run_stream(_Source(_frames(motion, 5), KeyboardInterrupt()), [part])
        paths += [rec.written, part.written]
    if mask == 0o022:  # the command line, once
        gen = tmp_path / "gen.bvh"
        assert main(["generate", str(WAV), "-o", str(gen), "--model", str(tiny.model_dir), "--quiet"]) == 0
        paths.append(gen)
    for p in paths:
        assert _mode(p) == want, (p.name, oct(_mode(p)))


def test_replacing_a_file_keeps_its_permissions(tmp_path, umask):
    umask(0o022)
    path = tmp_path / "private.json"
    fileio.atomic_write_json(path, {"v": 1})
    path.chmod(0o640)  # neither the umask's 0644 nor mkstemp's 0600
    fileio.atomic_write_json(path, {"v": 2})
    assert _mode(path) == 0o640 and path.read_text().count("2") == 1


def test_preview_png_and_checkpoint_honour_the_umask(tmp_path, umask):
    pytest.importorskip("matplotlib")
    torch = pytest.importorskip("torch")
    from speechact.model.checkpoint import save_checkpoint
    from speechact.retarget_robot.description import example_robot_path, load_robot
    from speechact.sim.preview import render_preview

    umask(0o002)
    robot = load_robot(example_robot_path("dxl_upper_body"))
    q = np.zeros((3, len(robot.joints)))
    png = render_preview(robot, np.arange(3) / 30, q, tmp_path / "p.png", frames=2)
    assert _mode(png) == 0o664
    ck = save_checkpoint(
        tmp_path / "face.pt",
        stage="face",
        config={},
        models={"face": torch.nn.Linear(2, 2)},
        optimizer=None,
        step=0,
        metrics={},
    )
    assert _mode(ck) == 0o664 and _mode(ck.with_suffix(".json")) == 0o664


def test_atomic_writes_are_flushed_to_disk_before_the_rename(tmp_path, monkeypatch):
    calls = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (calls.append("replace"), real_replace(a, b))[1])
    fileio.atomic_write_text(tmp_path / "x.txt", "hello")
    assert calls == ["fsync", "replace", "fsync"]  # the file, the rename, the folder
