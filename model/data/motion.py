"""Reading and checking BEAT2-layout motion (.npz) and its audio (.wav)."""

from __future__ import annotations

import math
import zipfile
import zlib
from pathlib import Path

import numpy as np

from speechact.errors import InputError
from speechact.model.body import layout

SAMPLE_RATE_HZ = 16000
SAMPLES_PER_FRAME = SAMPLE_RATE_HZ / layout.MOTION_FPS  # 533.33..., fractional on purpose


# A motion file is read only up to this length (4 h at 30 fps: poses float64 are 570 MB).
MAX_MOTION_FRAMES = 4 * 3600 * layout.MOTION_FPS
MAX_BETAS = 300  # SMPL-X shape coefficients (BEAT2 stores 300)
# (key, required, expected shape given T); poses sets T. All three are real floats.
_MOTION_KEYS = (
    ("poses", True, lambda t: (t, layout.POSE_DIM)),
    ("trans", True, lambda t: (t, 3)),
    ("expressions", False, lambda t: (t, layout.EXPRESSION_DIM)),
)
_FLOAT_TYPES = "real floats (float16, float32 or float64)"
# The live face and voice activity a stream records beside the body (``--record``): key -> values
# per frame. Each in [0, 1]; NaN marks a frame that had none (``load_motion_npz(with_face=True)``).
FACE_TRACKS = {"visemes": 5, "blink": 2, "mouth_open": 1, "speech_prob": 1}


class _Member:
    """One ``KEY.npy`` of an .npz archive, known from its zip entry and .npy header only."""

    def __init__(self, path: Path, zf: zipfile.ZipFile, key: str, info: zipfile.ZipInfo) -> None:
        self.path, self.zf, self.key, self.info = path, zf, key, info
        try:
            with zf.open(info) as f:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
                elif version == (2, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
                else:
                    raise ValueError(f".npy format version {version} is not supported (1.0, 2.0 are)")
                self.header_bytes = f.tell()
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
            raise self.error(f"is not a readable .npy array ({_one_line(e)})") from None
        self.shape, self.fortran, self.dtype = tuple(int(n) for n in shape), bool(fortran), np.dtype(dtype)

    def error(self, what: str) -> InputError:
        return InputError(f"{self.path}: key {self.key!r} {what}")

    def check_kind(self, kinds: str, expected: str) -> None:
        """Refuse before reading: Python objects (pickles), and dtypes outside ``kinds``."""
        if self.dtype.hasobject:
            raise self.error("holds Python objects (pickled data), which are never loaded; " + expected)
        if self.dtype.kind not in kinds or self.dtype.names is not None:
            raise self.error(f"has dtype {self.dtype}, expected {expected}")

    def read(self) -> np.ndarray:
        """The array, after checking that the zip entry holds exactly what the header declares."""
        nbytes = int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize
        if self.info.file_size != self.header_bytes + nbytes:
            raise self.error(
                f"is damaged: its header declares shape {self.shape} {self.dtype} ({nbytes} bytes) but the "
                f"archive entry holds {self.info.file_size - self.header_bytes} bytes of data"
            )
        try:
            with self.zf.open(self.info) as f:
                f.seek(self.header_bytes)
                data = f.read(nbytes)
                f.read(1)  # reach the end of the entry, where zipfile checks its CRC
        except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
            raise self.error(f"is damaged ({_one_line(e)})") from None
        if len(data) != nbytes:
            raise self.error(f"is truncated: {len(data)} of {nbytes} bytes")
        order = "F" if self.fortran else "C"
        return np.frombuffer(data, dtype=self.dtype).reshape(self.shape, order=order)


def load_motion_npz(path: str | Path, *, with_face: bool = False) -> dict[str, np.ndarray]:
    """Load and check a BEAT2-layout .npz: ``poses`` (T,165), ``trans`` (T,3), ``expressions`` (T,100).

    with_face: also return the ``FACE_TRACKS`` the file has (a stream's ``--record``: ``visemes``
    (T,5), ``blink`` (T,2), ``mouth_open`` (T,), ``speech_prob`` (T,)), each in [0, 1] or NaN
    for a frame without one; absent keys are left out.

    ``expressions`` may be absent (zeros are used); ``betas`` defaults to zeros (300,);
    ``mocap_frame_rate``, when present, must be the scalar 30. Only these keys are read (others,
    such as ``model`` and ``gender``, are never decompressed), each only after its zip entry's
    size and its .npy header (shape, dtype) have been checked, and never as a pickle. T is at
    most ``MAX_MOTION_FRAMES``. Any problem raises ``InputError`` naming the file, the key and
    what was expected.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: motion file not found")
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        with open(path, "rb") as f:
            head = f.read(16)
        raise InputError(
            f"{path}: not an .npz archive (expected a zip of .npy arrays as numpy.savez writes; "
            f"the file starts with {head!r})"
        ) from None
    except OSError as e:
        raise InputError(f"{path}: cannot read the motion file ({e.strerror or e})") from None
    with zf:
        entries = {i.filename[: -len(".npy")]: i for i in zf.infolist() if i.filename.endswith(".npy")}
        arrays = _load_members(path, zf, entries)
        if with_face:
            arrays.update(_load_face_tracks(path, zf, entries, arrays["poses"].shape[0]))
        return arrays


def _load_members(path: Path, zf: zipfile.ZipFile, entries: dict[str, zipfile.ZipInfo]) -> dict:
    members: dict[str, _Member] = {}
    t = 0
    for key, required, shape_of in _MOTION_KEYS:
        if key not in entries:
            if required:
                raise InputError(
                    f"{path}: missing key {key!r} (BEAT2 layout needs poses, trans, expressions)"
                )
            continue
        m = _Member(path, zf, key, entries[key])
        m.check_kind("f", _FLOAT_TYPES)
        if key == "poses":
            if len(m.shape) != 2 or m.shape[1] != layout.POSE_DIM:
                raise m.error(f"has shape {m.shape}, expected (T, {layout.POSE_DIM})")
            t = m.shape[0]
            if t == 0:
                raise m.error("has no frames")
            if t > MAX_MOTION_FRAMES:
                hours = MAX_MOTION_FRAMES / layout.MOTION_FPS / 3600
                raise m.error(
                    f"has {t} frames ({t / layout.MOTION_FPS / 3600:.1f} h); at most {MAX_MOTION_FRAMES} "
                    f"({hours:g} h at {layout.MOTION_FPS} fps) are read"
                )
        elif m.shape != shape_of(t):
            raise m.error(f"has shape {m.shape}, expected {shape_of(t)}")
        members[key] = m
    if "betas" in entries:
        m = _Member(path, zf, "betas", entries["betas"])
        m.check_kind("f", _FLOAT_TYPES)
        size = int(np.prod(m.shape, dtype=np.int64))
        if not 1 <= size <= MAX_BETAS or sum(n > 1 for n in m.shape) > 1:
            raise m.error(f"has shape {m.shape}, expected (N,) shape coefficients with 1 <= N <= {MAX_BETAS}")
        members["betas"] = m
    if "mocap_frame_rate" in entries:
        _check_frame_rate(_Member(path, zf, "mocap_frame_rate", entries["mocap_frame_rate"]))

    arrays = {key: m.read() for key, m in members.items()}
    arrays.setdefault("expressions", np.zeros((t, layout.EXPRESSION_DIM), np.float32))
    arrays["betas"] = arrays.get("betas", np.zeros(MAX_BETAS, np.float32)).reshape(-1)
    for key in ("poses", "trans", "expressions", "betas"):
        bad = ~np.isfinite(arrays[key])
        if bad.any():
            where = np.argwhere(bad)[0]
            raise InputError(
                f"{path}: key {key!r} has NaN/inf (first at index {tuple(int(i) for i in where)})"
            )
    return {key: arrays[key].astype(np.float32) for key in ("poses", "trans", "expressions", "betas")}


def _load_face_tracks(path: Path, zf: zipfile.ZipFile, entries: dict, t: int) -> dict[str, np.ndarray]:
    tracks = {}
    for key, dim in FACE_TRACKS.items():
        if key not in entries:
            continue
        m = _Member(path, zf, key, entries[key])
        m.check_kind("f", _FLOAT_TYPES)
        want = (t,) if dim == 1 else (t, dim)
        if m.shape != want:
            raise m.error(f"has shape {m.shape}, expected {want} (one row per frame of poses)")
        a = m.read().astype(np.float32)
        bad = ~np.isnan(a) & ~((a >= 0.0) & (a <= 1.0))
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise m.error(f"has {float(a[where]):g} at index {where}, expected values in [0, 1] (or NaN)")
        tracks[key] = a
    return tracks


def _check_frame_rate(m: _Member) -> None:
    expected = f"a positive number ({layout.MOTION_FPS})"
    m.check_kind("iuf", expected)
    if m.shape not in ((), (1,)):
        raise m.error(f"has shape {m.shape}, expected a scalar ({layout.MOTION_FPS})")
    fps = float(m.read().reshape(-1)[0])
    if not (math.isfinite(fps) and fps > 0):
        raise m.error(f"is {fps}, expected {expected}")
    if abs(fps - layout.MOTION_FPS) > 1e-6:
        raise InputError(
            f"{m.path}: mocap_frame_rate is {fps:g}, expected {layout.MOTION_FPS} "
            f"(motion is read at {layout.MOTION_FPS} fps and never resampled: convert it first)"
        )


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def load_wav_16k(path: str | Path) -> np.ndarray:
    """Read a wav as 16 kHz mono float32 (stereo is averaged; other rates resampled with soxr)."""
    import soundfile as sf

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: audio file not found")
    try:
        x, sr = sf.read(str(path), dtype="float32", always_2d=True)
    except Exception as e:
        raise InputError(f"{path}: audio does not decode ({e})") from e
    if x.shape[0] == 0:
        raise InputError(f"{path}: audio file is empty")
    x = x.mean(axis=1)
    if not np.isfinite(x).all():
        raise InputError(f"{path}: audio has NaN/inf samples")
    if sr != SAMPLE_RATE_HZ:
        import soxr

        try:
            x = soxr.resample(x, sr, SAMPLE_RATE_HZ).astype(np.float32)
        except Exception as e:
            raise InputError(f"{path}: cannot resample from {sr} Hz ({e})") from e
    return x


def check_alignment(
    motion_path: Path, wav_path: Path, frames: int, samples: int, max_audio_tail_s: float = 1.0
) -> int:
    """Check that audio and motion cover the same time; return the number of usable frames.

    The audio may run past the motion by up to ``max_audio_tail_s`` (BEAT2's mocap often stops
    a fraction of a second before the recording does; take 2_scott_0_1_1 has 0.6 s): the motion
    length is then used. Audio shorter than the motion by more than one frame, or a longer tail,
    is an error naming both files.
    """
    audio_frames = samples / SAMPLES_PER_FRAME
    diff = audio_frames - frames
    if diff < -1:
        raise InputError(
            f"{wav_path}: audio is {samples / SAMPLE_RATE_HZ:.3f} s but {motion_path.name} has "
            f"{frames} frames ({frames / layout.MOTION_FPS:.3f} s): audio shorter by more than a frame"
        )
    if diff > max_audio_tail_s * layout.MOTION_FPS:
        raise InputError(
            f"{wav_path}: audio is {samples / SAMPLE_RATE_HZ:.3f} s but {motion_path.name} has "
            f"{frames} frames ({frames / layout.MOTION_FPS:.3f} s): lengths disagree by more than "
            f"{max_audio_tail_s} s"
        )
    return min(frames, int(np.floor(audio_frames + 1e-6)))


def load_body_poses(path: str | Path) -> np.ndarray:
    """(T, 165) float64 poses of a body-only take (``poses`` of the first P <= 165 values per
    frame, e.g. tests/data/*_body.npz: the 22 body joints), the rest of the layout at rest (zeros:
    jaw, eyes, hands at their mean pose)."""
    with np.load(path) as z:
        body = np.asarray(z["poses"], dtype=np.float64)
    if body.ndim != 2 or body.shape[1] > layout.POSE_DIM:
        raise InputError(f"{path}: key 'poses' must be (T, <= {layout.POSE_DIM}), got {body.shape}")
    poses = np.zeros((body.shape[0], layout.POSE_DIM))
    poses[:, : body.shape[1]] = body
    return poses
