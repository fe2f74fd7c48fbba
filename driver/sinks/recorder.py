"""``--record OUT.npz|OUT.bvh`` (and ``generate -o``): frames to disk in blocks, the file at close.

Memory stays flat however long the stream: ``write`` copies each frame into a block of
``BLOCK_FRAMES`` rows, and every full block is appended to raw little-endian float32 files in a
hidden staging folder beside the target (``.NAME.XXXX.staging/poses.f32``, ``trans.f32``,
``expressions.f32``, and the optional face tracks ``OPTIONAL``). ``close`` builds the final
file from those, block by block (the .npz members are streamed into the zip; the BVH rows are
converted a block at a time), in a temporary file that is renamed over the target only when it
is complete.

A stream that did not end normally (the stream loop calls ``mark_incomplete(reason)`` on an
error, Ctrl-C or SIGTERM) never touches the target: what it got is kept as
``NAME.partial.npz`` (``NAME.partial.bvh``; ``NAME.partial.2.npz`` ... if that exists too),
and one line on stderr says so. A stream that produced no frame writes nothing (``written``
stays None). ``discard`` (``generate`` on an error) removes everything.
"""

from __future__ import annotations

import io
import shutil
import sys
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

import numpy as np

from speechact.errors import InputError
from speechact.frame import MotionFrame
from speechact.model.body import layout
from speechact.model.data.motion import FACE_TRACKS
from speechact.model.fileio import atomic_path, atomic_savez, write_new_file

# Frames held in memory before they go to the staging files: 512 frames (17 s at 30 fps) of
# 268 float32 values = 549 KB.
BLOCK_FRAMES = 512
# The staged arrays: name -> values per frame. Their rows are float32 little-endian on disk.
STAGED = {"poses": layout.POSE_DIM, "trans": 3, "expressions": layout.EXPRESSION_DIM}
# Staged too, and written to the .npz when any frame had them: the live face and voice activity
# (``MotionFrame.visemes``, ``blink``, ``mouth_open``, ``speech_prob``); NaN rows where a frame had none.
OPTIONAL = FACE_TRACKS
ROW_DTYPE = np.dtype("<f4")
COPY_BYTES = 1 << 20
# The ``mark_incomplete`` reason the stream loop gives when an exception ends the stream.
FAILED = "the stream failed"


def _beat2_extras(betas) -> dict[str, np.ndarray]:
    """The BEAT2 layout's per-file keys (after poses, trans, expressions)."""
    return {
        "betas": np.zeros(300, np.float32) if betas is None else np.asarray(betas, np.float32),
        "model": np.array("smplx2020"),
        "gender": np.array("neutral"),
        "mocap_frame_rate": np.array(layout.MOTION_FPS, np.int32),
    }


def save_beat2_npz(path: str | Path, poses, trans, expressions, betas=None) -> Path:
    """Write motion in the BEAT2 layout (``mocap_frame_rate`` = 30), atomically."""
    return atomic_savez(
        path,
        poses=np.asarray(poses, np.float32),
        trans=np.asarray(trans, np.float32),
        expressions=np.asarray(expressions, np.float32),
        **_beat2_extras(betas),
    )


def partial_path(path: str | Path) -> Path:
    """Where an incomplete recording of ``path`` goes: ``NAME.partial.npz`` for ``NAME.npz``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.partial{path.suffix}")


class Staging:
    """Frames on disk: one raw float32 file per array of ``STAGED``, appended a block at a time.

    folder: where the hidden staging folder is made (the target's folder: same file system,
    and a tmpfs /tmp would hold the frames in memory). ``add`` copies one frame into the block;
    ``rows(name)`` reads an array back in blocks of ``block_frames`` rows; ``remove`` deletes it all.
    """

    def __init__(self, folder: Path, prefix: str, block_frames: int = BLOCK_FRAMES) -> None:
        if block_frames < 1:
            raise ValueError(f"block_frames must be >= 1, got {block_frames}")
        folder.mkdir(parents=True, exist_ok=True)
        self.dir = Path(tempfile.mkdtemp(prefix=f".{prefix}.", suffix=".staging", dir=folder))
        self.block_frames = block_frames
        self.dims = {**STAGED, **OPTIONAL}
        self._block = {k: np.zeros((block_frames, d), ROW_DTYPE) for k, d in self.dims.items()}
        self._files = {}
        self.present = dict.fromkeys(OPTIONAL, False)  # did any frame have this optional track
        try:
            for k in self.dims:
                self._files[k] = open(self.dir / f"{k}.f32", "wb")  # noqa: SIM115 (closed in close_files)
        except BaseException:
            self.remove()
            raise
        self.filled = 0  # rows of the block in use
        self.frames = 0  # frames added in all (on disk + in the block)
        self.blocks_written = 0

    def add(self, frame: MotionFrame) -> None:
        """Copy ``frame``'s arrays into the block (a missing optional track as NaN rows); a full
        block is appended to the files. Raises ``OSError`` when the disk write fails."""
        i = self.filled
        self._block["poses"][i] = frame.poses
        self._block["trans"][i] = frame.trans
        self._block["expressions"][i] = frame.expressions
        for k in OPTIONAL:
            value = getattr(frame, k)
            if value is None:
                self._block[k][i] = np.nan
            else:
                self._block[k][i] = value
                self.present[k] = True
        self.filled += 1
        self.frames += 1
        if self.filled == self.block_frames:
            self.flush()

    def flush(self) -> None:
        """Append the block's rows to the files."""
        if self.filled:
            for k, f in self._files.items():
                f.write(self._block[k][: self.filled].tobytes())
            self.filled = 0
            self.blocks_written += 1

    def close_files(self) -> None:
        """Close the raw files (after ``flush``), so that ``rows`` reads everything added."""
        for f in self._files.values():
            f.close()

    def file(self, name: str) -> Path:
        """The raw float32 file of array ``name`` (a key of ``dims``)."""
        return self.dir / f"{name}.f32"

    def rows(self, name: str) -> Iterator[np.ndarray]:
        """The staged rows of ``name`` as (k, dim) float32 arrays, k <= block_frames."""
        dim = self.dims[name]
        with open(self.file(name), "rb") as f:
            while True:
                data = f.read(self.block_frames * dim * ROW_DTYPE.itemsize)
                if not data:
                    return
                yield np.frombuffer(data, ROW_DTYPE).reshape(-1, dim)

    def remove(self) -> None:
        """Close and delete the staging folder (idempotent)."""
        for f in self._files.values():
            f.close()
        shutil.rmtree(self.dir, ignore_errors=True)


class FrameRecorder:
    """A sink that records every frame (see the module docstring); subclasses write one format.

    path: the target file. betas: body shape for the file (default zeros). block_frames: frames
    per block held in memory. out: where the incomplete-recording notice goes (stderr).
    After ``close``: ``written`` is the file written (the target, or the partial file when
    ``partial``), or None when no frame arrived.
    """

    name = "recorder"
    kind = "npz"

    def __init__(
        self,
        path: str | Path,
        *,
        betas=None,
        block_frames: int = BLOCK_FRAMES,
        out: TextIO | None = None,
    ):
        self.path = Path(path)
        self.betas = betas
        self.block_frames = block_frames
        self._out = out
        self._staging: Staging | None = None
        self._frames = 0
        self.incomplete: str | None = None
        self.written: Path | None = None
        self.partial = False

    def open(self) -> None:
        """Start a new recording: a fresh staging folder beside the target."""
        if self.path.is_dir():
            raise InputError(f"{self.path}: is a directory (a recording needs a file name)")
        self.discard()
        self._frames = 0
        self.incomplete = None
        self.written = None
        self.partial = False
        self._staging = Staging(self.path.parent, self.path.name, self.block_frames)

    def write(self, frame: MotionFrame) -> None:
        """Stage ``frame`` (in memory; to disk a block at a time). Called after ``open`` only."""
        self._staging.add(frame)
        self._frames += 1

    def mark_incomplete(self, reason: str) -> None:
        """The stream did not end normally (``reason``: "error", "interrupted", ...): ``close``
        keeps the frames as ``NAME.partial.EXT`` and leaves the target alone."""
        self.incomplete = str(reason) or "stopped"

    @property
    def frames(self) -> int:
        """Frames recorded so far."""
        return self._frames

    def assemble(self, tmp: Path, staging: Staging) -> None:
        """Write the final file at ``tmp`` from the staged frames (``staging.frames`` of them)."""
        raise NotImplementedError

    def close(self) -> None:
        """Write the file (see the module docstring) and remove the staging folder (idempotent)."""
        staging, self._staging = self._staging, None
        if staging is None:
            return
        try:
            staging.flush()
            staging.close_files()
            if self.incomplete is None:
                if staging.frames:
                    with atomic_path(self.path) as tmp:
                        self.assemble(tmp, staging)
                    self.written = self.path
                return
            self.partial = staging.frames > 0
            if self.partial:
                self.written = write_new_file(
                    partial_path(self.path), lambda tmp: self.assemble(tmp, staging)
                )
                self._notice(staging.frames)
            elif self.incomplete != FAILED:  # a failure before any frame: its error says enough
                self._notice(0)
        finally:
            staging.remove()

    def discard(self) -> None:
        """Drop the recording: nothing is written, the staging folder is removed (idempotent)."""
        staging, self._staging = self._staging, None
        if staging is not None:
            staging.remove()

    def _notice(self, frames: int) -> None:
        target = f"{self.path} left as it was" if self.path.exists() else f"{self.path} not written"
        if frames:
            what = f"kept {frames} frames ({frames / layout.MOTION_FPS:.1f} s) in {self.written}"
        else:
            what = "no frame arrived, nothing recorded"
        print(f"recording incomplete ({self.incomplete}): {what}; {target}", file=self._out or sys.stderr)

    def stats(self) -> dict:
        """The target path, frames recorded, the file written (None before ``close`` or without
        frames) and whether it is the partial file."""
        n = self._frames
        return {
            "path": str(self.path),
            "frames": n,
            "written": None if self.written is None else str(self.written),
            "partial": self.partial,
            "status": f"{self.kind} {n} frames",
        }


def _npy_header(shape: tuple[int, ...]) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": np.lib.format.dtype_to_descr(ROW_DTYPE), "fortran_order": False, "shape": shape}
    )
    return buf.getvalue()


def write_beat2_npz_from_staging(tmp: Path, staging: Staging, betas=None) -> None:
    """The BEAT2-layout .npz (the members ``np.savez`` writes) at ``tmp``, each staged array
    streamed from its raw file into its zip member in ``COPY_BYTES`` pieces; the optional face
    tracks that any frame had follow (``mouth_open`` and ``speech_prob`` as (T,) arrays)."""
    n = staging.frames
    arrays = {**STAGED, **{k: d for k, d in OPTIONAL.items() if staging.present[k]}}
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, dim in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                member.write(_npy_header((n,) if name in OPTIONAL and dim == 1 else (n, dim)))
                with open(staging.file(name), "rb") as raw:
                    shutil.copyfileobj(raw, member, COPY_BYTES)
        for name, value in _beat2_extras(betas).items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, value, allow_pickle=False)


class NpzRecorder(FrameRecorder):
    """``--record OUT.npz``: the BEAT2 layout (the keys and dtypes of ``save_beat2_npz``)."""

    def assemble(self, tmp: Path, staging: Staging) -> None:
        """Write the .npz at ``tmp`` (see ``write_beat2_npz_from_staging``)."""
        write_beat2_npz_from_staging(tmp, staging, self.betas)
