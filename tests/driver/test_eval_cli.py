"""`speechact eval` end to end on the real BEAT2 slices, and its one-line errors."""

from __future__ import annotations

import json
import sys

import numpy as np

from speechact.driver.cli import main
from speechact.model import evaluate
from tests.conftest import TAKE1, TAKE2
from tests.model.test_metrics import make_fake_smplx_npz

NPZ1, WAV1 = str(TAKE1.with_suffix(".npz")), str(TAKE1.with_suffix(".wav"))
NPZ2 = str(TAKE2.with_suffix(".npz"))


def _one_line_error(capsys, rc: int, code: int, *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert rc == code, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, err
    return err


def test_eval_writes_report_with_floor_baselines_and_plots(tmp_path, capsys):
    out, plots = tmp_path / "r" / "report.json", tmp_path / "plots"
    rc = main(
        ["eval", "--pred", NPZ2, "--audio", WAV1, "--gt", NPZ1, "--out", str(out), "--plots", str(plots)]
    )
    printed = capsys.readouterr().out
    assert rc == 0
    report = json.loads(out.read_text())
    assert set(report["rows"]) == set(evaluate.ROWS)
    assert report["rows"]["ground_truth"]["fid_k"] < 1e-3
    assert report["rows"]["random_codes"]["source"].startswith("gt_segments_shuffled")
    assert report["windows"]["fid_k"]["size_s"] == 2.0 and report["inputs"]["gt"] == NPZ1
    assert report["face"]["space"].startswith("params(") and "why" in report["face"]
    for row in evaluate.ROWS:
        assert row in printed
    assert (plots / "beats.png").stat().st_size > 0 and (plots / "kinetic.png").stat().st_size > 0
    assert [p.name for p in out.parent.iterdir()] == ["report.json"]  # written atomically


def test_eval_face_on_smplx_landmarks_and_custom_windows(tmp_path, capsys):
    smplx = make_fake_smplx_npz(tmp_path / "SMPLX_FAKE.npz")
    out = tmp_path / "report.json"
    args = ["eval", "--pred", NPZ1, "--audio", WAV1, "--gt", NPZ1, "--smplx", str(smplx), "--out", str(out)]
    rc = main(args + ["--window-s", "3", "--hop-s", "1", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    report = json.loads(out.read_text())
    assert report["face"]["space"] == "smplx_landmarks(jaw_line:17+lips:20)"
    assert report["windows"]["fid_k"] == {"size_s": 3.0, "hop_s": 1.0, "count": 8}
    assert report["rows"]["generated"]["ld"] == 0.0 and report["rows"]["mean_pose"]["ld"] > 0.0


def test_eval_bad_inputs_are_one_line_errors(tmp_path, capsys):
    out = tmp_path / "report.json"
    rc = main(["eval", "--pred", str(tmp_path / "missing.npz"), "--audio", WAV1, "--out", str(out)])
    _one_line_error(capsys, rc, 2, "missing.npz", "not found")
    np.savez(tmp_path / "bad.npz", poses=np.zeros((300, 10)), trans=np.zeros((300, 3)))
    rc = main(["eval", "--pred", str(tmp_path / "bad.npz"), "--audio", WAV1])
    _one_line_error(capsys, rc, 2, "bad.npz", "'poses'", "(T, 165)")
    np.savez(tmp_path / "long.npz", poses=np.zeros((600, 165)), trans=np.zeros((600, 3)))
    rc = main(["eval", "--pred", str(tmp_path / "long.npz"), "--audio", WAV1])
    _one_line_error(capsys, rc, 2, "audio is 10.000 s", "audio shorter")
    np.savez(tmp_path / "short.npz", poses=np.zeros((200, 165)), trans=np.zeros((200, 3)))
    rc = main(["eval", "--pred", NPZ1, "--audio", WAV1, "--gt", str(tmp_path / "short.npz")])
    _one_line_error(capsys, rc, 2, "short.npz", "same audio")
    rc = main(["eval", "--pred", NPZ1])
    _one_line_error(capsys, rc, 2, "--audio")
    rc = main(["eval", "--pred", NPZ1, "--audio", WAV1, "--window-s", "20"])
    _one_line_error(capsys, rc, 2, "windows need at least 600 frames")
    rc = main(["eval", "--pred", NPZ1, "--audio", WAV1, "--hop-s", "0"])
    _one_line_error(capsys, rc, 2, "--hop-s")
    rc = main(["eval", "--pred", NPZ1, "--audio", WAV1, "--data", str(tmp_path)])
    _one_line_error(capsys, rc, 2, "not both")
    rc = main(["eval", "--pred", NPZ1, "--audio", WAV1, "--smplx", str(tmp_path / "SMPLX.npz")])
    _one_line_error(capsys, rc, 2, "SMPL-X model file not found")
    rc = main(["eval", "--pred", NPZ1, "--audio", WAV1, "--gt", NPZ1, "--model", str(tmp_path / "m")])
    _one_line_error(capsys, rc, 2, "model directory not found")
    (tmp_path / "noise.wav").write_bytes(b"RIFF not really a wav")
    rc = main(["eval", "--pred", NPZ1, "--audio", str(tmp_path / "noise.wav")])
    _one_line_error(capsys, rc, 2, "noise.wav", "does not decode")
    assert not out.exists()


def test_eval_model_mode_checks_inputs_then_needs_the_runtime(tmp_path, capsys, monkeypatch):
    rc = main(["eval", "--model", str(tmp_path / "nomodel"), "--data", str(tmp_path)])
    _one_line_error(capsys, rc, 2, "model directory not found")
    (tmp_path / "model").mkdir()
    rc = main(["eval", "--model", str(tmp_path / "model"), "--data", str(tmp_path / "nodata")])
    _one_line_error(capsys, rc, 2, "nodata", "data folder not found")
    rc = main(["eval", "--data", str(tmp_path)])
    _one_line_error(capsys, rc, 2, "--model DIR and --data DIR go together")
    data = tmp_path / "data"
    data.mkdir()
    for ext in (".npz", ".wav"):
        (data / ("2_scott_0_1_1" + ext)).write_bytes(TAKE1.with_suffix(ext).read_bytes())
    monkeypatch.setattr(evaluate.generator, "RUNTIME_MODULE", "speechact.model.no_such_runtime")
    rc = main(["eval", "--model", str(tmp_path / "model"), "--data", str(data), "--clip-s", "1"])
    _one_line_error(capsys, rc, 3, "not built yet", "no_such_runtime")


class _BlockLibrosa:
    def find_spec(self, name, path=None, target=None):
        if name == "librosa" or name.startswith("librosa."):
            raise ImportError(f"librosa is blocked in this test ({name})")
        return None


def test_eval_without_the_eval_extra_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "meta_path", [_BlockLibrosa(), *sys.meta_path])
    for name in [m for m in sys.modules if m == "librosa" or m.startswith("librosa.")]:
        monkeypatch.delitem(sys.modules, name)
    rc = main(["eval", "--pred", NPZ1, "--audio", WAV1, "--out", str(tmp_path / "r.json")])
    _one_line_error(capsys, rc, 2, "librosa", "'eval' extra", "pip install '.[eval]'")
    assert not (tmp_path / "r.json").exists()
