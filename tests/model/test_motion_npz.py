"""load_motion_npz: reads only the keys it needs, checks sizes and headers before reading, and
refuses every malformed key with one line naming the file, the key and what was expected."""

from __future__ import annotations

import io
import tracemalloc
import zipfile

import numpy as np
import pytest

from speechact.errors import InputError
from speechact.model.data.motion import MAX_MOTION_FRAMES, load_motion_npz
from tests.conftest import TAKE1


def _take() -> dict[str, np.ndarray]:
    with np.load(TAKE1.with_suffix(".npz")) as z:
        return {k: z[k] for k in z.files}


def _save(tmp_path, **override) -> str:
    z = _take()
    z.update(override)
    path = tmp_path / "m.npz"
    np.savez(path, **{k: v for k, v in z.items() if v is not None})
    return str(path)


def _refused(path) -> str:
    with pytest.raises(InputError) as e:
        load_motion_npz(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg, msg
    return msg


def _npy_header(shape, dtype="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()  # magic, header length, header


def test_a_good_file_loads_as_float32_with_the_same_values(tmp_path):
    z = _take()
    m = load_motion_npz(TAKE1.with_suffix(".npz"))
    for key in ("poses", "trans", "expressions", "betas"):
        assert m[key].dtype == np.float32
        np.testing.assert_array_equal(m[key], z[key].astype(np.float32))
    # float64 and Fortran order read the same
    p = _save(tmp_path, poses=np.asfortranarray(z["poses"].astype(np.float64)))
    np.testing.assert_array_equal(load_motion_npz(p)["poses"], z["poses"])


def test_an_unused_huge_key_is_never_decompressed(tmp_path):
    path = tmp_path / "m.npz"
    z = _take()
    np.savez_compressed(path, **z)
    n = 200_000_000  # 200 MB of zeros: ~0.2 MB compressed
    with zipfile.ZipFile(path, "a", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("extra.npy", "w", force_zip64=True) as f:
            f.write(_npy_header((n // 8,)))
            chunk = bytes(8 << 20)
            for _ in range(n // len(chunk)):
                f.write(chunk)
            f.write(bytes(n % len(chunk)))
    assert path.stat().st_size < 2_000_000
    tracemalloc.start()
    try:
        m = load_motion_npz(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert m["poses"].shape == (300, 165)
    assert peak < 5_000_000, peak  # the four needed keys are ~0.6 MB


def test_a_size_that_disagrees_with_the_header_is_refused_before_reading(tmp_path):
    path = tmp_path / "m.npz"
    z = _take()
    np.savez(path, **{k: v for k, v in z.items() if k != "poses"})
    with zipfile.ZipFile(path, "a", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("poses.npy", "w", force_zip64=True) as f:
            f.write(_npy_header((300, 165), "<f4"))
            f.write(bytes(300 * 165 * 4 + 100_000_000))  # 100 MB more than the header says
    tracemalloc.start()
    try:
        msg = _refused(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "key 'poses' is damaged: its header declares shape (300, 165) float32" in msg, msg
    assert peak < 5_000_000, peak


def test_too_many_frames_are_refused_from_the_header(tmp_path):
    path = tmp_path / "m.npz"
    z = _take()
    np.savez(path, **{k: v for k, v in z.items() if k != "poses"})
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr("poses.npy", _npy_header((MAX_MOTION_FRAMES + 1, 165)))
    msg = _refused(path)
    assert f"key 'poses' has {MAX_MOTION_FRAMES + 1} frames" in msg and "4 h at 30 fps" in msg, msg


@pytest.mark.parametrize(
    "override, words",
    [
        (
            {"mocap_frame_rate": np.array([30, 30, 30])},
            ["key 'mocap_frame_rate' has shape (3,), expected a scalar"],
        ),
        ({"mocap_frame_rate": np.array("30")}, ["key 'mocap_frame_rate' has dtype <U2", "positive number"]),
        ({"mocap_frame_rate": np.array(True)}, ["key 'mocap_frame_rate' has dtype bool"]),
        ({"mocap_frame_rate": np.array(29.97)}, ["mocap_frame_rate is 29.97, expected 30"]),
        ({"mocap_frame_rate": np.array(60)}, ["mocap_frame_rate is 60, expected 30"]),
        ({"mocap_frame_rate": np.array(0.0)}, ["key 'mocap_frame_rate' is 0.0, expected a positive number"]),
        ({"mocap_frame_rate": np.array(np.nan)}, ["key 'mocap_frame_rate' is nan"]),
        (
            {"poses": _take()["poses"].astype(np.complex128)},
            ["key 'poses' has dtype complex128", "real floats"],
        ),
        ({"poses": _take()["poses"].astype(np.int32)}, ["key 'poses' has dtype int32", "real floats"]),
        ({"trans": np.array(["a"] * 900).reshape(300, 3)}, ["key 'trans' has dtype <U1"]),
        ({"poses": np.array([None] * 3, dtype=object)}, ["key 'poses' holds Python objects (pickled data)"]),
        ({"betas": np.zeros((300, 300), np.float32)}, ["key 'betas' has shape (300, 300)"]),
        (
            {"expressions": np.zeros((300, 50), np.float32)},
            ["key 'expressions' has shape (300, 50), expected (300, 100)"],
        ),
        ({"trans": None}, ["missing key 'trans'"]),
    ],
)
def test_bad_keys_are_one_line_naming_the_key(tmp_path, override, words):
    msg = _refused(_save(tmp_path, **override))
    for w in words:
        assert w in msg, (w, msg)


def test_a_text_file_named_npz_is_not_called_pickled_data(tmp_path):
    p = tmp_path / "m.npz"
    p.write_text("poses: none\n")
    msg = _refused(p)
    assert "not an .npz archive" in msg and "pickle" not in msg and "b'poses: none" in msg, msg
    np.save(tmp_path / "a.npy", np.zeros(3))  # a plain .npy renamed
    (tmp_path / "a.npy").rename(p)
    assert "not an .npz archive" in _refused(p)
