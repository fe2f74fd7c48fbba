"""BEAT2 data: takes, splits and fixed-length training windows (NumPy; no torch).

Two folder layouts are read:

- the public BEAT2 layout: ``ROOT/smplxflame_30/<id>.npz``, ``ROOT/wave16k/<id>.wav`` and
  ``ROOT/train_test_split.csv`` (columns ``id,type``; type is train / val / test / additional);
- a flat folder of ``<id>.npz`` + ``<id>.wav`` pairs with no split file (like the two takes
  shipped for tests): each take is split in time, the last ``holdout_frac`` of its frames
  being ``test`` and the rest ``train``.

File names are ``<speaker-id>_<speaker-name>_<...>`` (e.g. ``2_scott_0_1_1``).
"""

from __future__ import annotations

import csv
import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.data.motion import SAMPLES_PER_FRAME, check_alignment, load_motion_npz, load_wav_16k
from speechact.model.fileio import atomic_write

SPLITS = ("train", "val", "test", "additional")


@dataclass(frozen=True)
class Beat2Take:
    """One recorded take, or a time range of it (``frame_start``..``frame_stop``)."""

    name: str
    speaker_id: int
    speaker: str
    split: str
    motion_path: Path
    wav_path: Path
    frame_start: int = 0
    frame_stop: int | None = None  # None: to the end

    def load(self, max_audio_tail_s: float = 1.0) -> dict[str, np.ndarray]:
        """Motion and its aligned 16 kHz audio, trimmed to this take's frame range.

        audio covers exactly the frames' time: samples round(f0 * 16000/30) .. round(f1 * 16000/30).
        """
        m = load_motion_npz(self.motion_path)
        audio = load_wav_16k(self.wav_path)
        frames = check_alignment(
            self.motion_path, self.wav_path, m["poses"].shape[0], audio.shape[0], max_audio_tail_s
        )
        f0 = self.frame_start
        f1 = frames if self.frame_stop is None else min(self.frame_stop, frames)
        if not 0 <= f0 < f1:
            raise InputError(f"{self.motion_path}: empty frame range {f0}..{f1} of {frames} frames")
        out = {k: m[k][f0:f1] for k in ("poses", "trans", "expressions")}
        out["betas"] = m["betas"]
        s0, s1 = round(f0 * SAMPLES_PER_FRAME), round(f1 * SAMPLES_PER_FRAME)
        a = audio[s0:s1]
        if a.shape[0] < s1 - s0:  # audio shorter by under a frame: pad the last fraction with silence
            a = np.pad(a, (0, s1 - s0 - a.shape[0]))
        out["audio"] = a
        return out


def parse_take_name(path: Path) -> tuple[int, str]:
    """(speaker id, speaker name) from a BEAT2 take's file name, ``2_scott_0_1_1.npz`` -> (2,
    "scott"). Raises ``InputError`` naming the file when it does not start that way."""
    parts = path.stem.split("_")
    if len(parts) < 2 or not parts[0].isdigit():
        raise InputError(
            f"{path}: file name must start with <speaker-id>_<speaker-name>_ (e.g. 2_scott_0_1_1)"
        )
    return int(parts[0]), parts[1]


def _read_split_csv(path: Path) -> dict[str, str]:
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise InputError(f"{path}: cannot read split file ({e})") from e
    if not rows or not {"id", "type"} <= set(rows[0]):
        raise InputError(f"{path}: split file needs the columns id,type")
    out = {}
    for i, row in enumerate(rows, start=2):
        kind = row["type"].strip()
        if kind not in SPLITS:
            raise InputError(f"{path}: line {i}: type {kind!r} is not one of {', '.join(SPLITS)}")
        out[row["id"].strip()] = kind
    return out


def scan_beat2(root: str | Path, holdout_frac: float = 0.2) -> list[Beat2Take]:
    """Find the takes under ``root`` (either layout, see the module docstring)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: data folder not found")
    if not 0.0 < holdout_frac < 1.0:
        raise InputError(f"holdout_frac must be in (0, 1), got {holdout_frac}")
    if (root / "smplxflame_30").is_dir():
        motion_dir, wav_dir = root / "smplxflame_30", root / "wave16k"
        if not wav_dir.is_dir():
            raise InputError(f"{root}: has smplxflame_30/ but no wave16k/ folder")
        split_csv = root / "train_test_split.csv"
        splits = _read_split_csv(split_csv) if split_csv.is_file() else None
    else:
        motion_dir = wav_dir = root
        splits = None
    takes: list[Beat2Take] = []
    for npz in sorted(motion_dir.glob("*.npz")):
        wav = wav_dir / (npz.stem + ".wav")
        if not wav.is_file():
            raise InputError(f"{npz}: no matching audio {wav}")
        sid, name = parse_take_name(npz)
        if splits is not None:
            if npz.stem not in splits:
                continue  # takes not in the split file are not part of the dataset
            takes.append(Beat2Take(npz.stem, sid, name, splits[npz.stem], npz, wav))
        else:
            with np.load(npz) as z:
                if "poses" not in z.files:
                    raise InputError(f"{npz}: missing key 'poses'")
                frames = int(z["poses"].shape[0])
            cut = int(round(frames * (1.0 - holdout_frac)))
            takes.append(Beat2Take(npz.stem, sid, name, "train", npz, wav, 0, cut))
            takes.append(Beat2Take(npz.stem, sid, name, "test", npz, wav, cut, frames))
    if not takes:
        raise InputError(f"{root}: no BEAT2 takes found (expected <id>.npz with <id>.wav)")
    return takes


def speaker_table(takes: Sequence[Beat2Take]) -> dict[int, str]:
    """Speaker id -> name, for the speakers present (sorted by id)."""
    return dict(sorted({t.speaker_id: t.speaker for t in takes}.items()))


class Beat2Windows:
    """Fixed-length windows of motion + aligned audio (+ hybrid points, + features).

    Item ``i`` is a dict: ``poses`` (W,165), ``trans`` (W,3), ``expressions`` (W,100),
    ``audio`` (round(W * 16000/30),) float32, ``speaker`` (index into ``self.speakers``),
    ``take`` (name), ``start_frame``, ``mirrored``; plus ``points`` (W,P,3) when a point set
    is given and ``mfcc`` (W, F) when a feature function is given (computed once per take on
    its whole audio, then sliced, so windows see exactly the streaming features).

    mirror=True doubles the data with left/right-mirrored copies (``layout.mirror_poses``).
    With ``cache_dir``, hybrid points (one .npy per take, range, point set, mirroring) and the
    takes' audio are cached there and memory-mapped, so full BEAT2 need not fit in memory.
    """

    def __init__(
        self,
        takes: Sequence[Beat2Take],
        window_frames: int = 64,
        stride_frames: int = 32,
        *,
        point_set=None,
        body=None,
        mirror: bool = False,
        cache_dir: str | Path | None = None,
        feature_fn: Callable[[np.ndarray], np.ndarray] | None = None,
        speakers: Sequence[int] | None = None,
    ) -> None:
        if window_frames <= 0 or stride_frames <= 0:
            raise InputError(
                f"window_frames and stride_frames must be > 0, got {window_frames}, {stride_frames}"
            )
        self.window_frames = window_frames
        self.stride_frames = stride_frames
        self.point_set = point_set
        self.feature_fn = feature_fn
        self.speakers = list(speakers) if speakers is not None else list(speaker_table(takes))
        self._spk_index = {s: i for i, s in enumerate(self.speakers)}
        if point_set is not None and body is None:
            from speechact.model.body.models import load_body_model

            body = load_body_model(point_set.body_model)
        self.body = body
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self._clips: list[dict] = []
        self._index: list[tuple[int, int]] = []
        for take in takes:
            if take.speaker_id not in self._spk_index:
                raise InputError(f"{take.motion_path}: speaker {take.speaker_id} is not in {self.speakers}")
            base = take.load()
            for mirrored in (False, True) if mirror else (False,):
                clip = self._prepare(take, base, mirrored)
                n = clip["poses"].shape[0]
                if n < window_frames:
                    continue
                ci = len(self._clips)
                self._clips.append(clip)
                self._index += [(ci, s) for s in range(0, n - window_frames + 1, stride_frames)]
        if not self._index:
            raise InputError(f"no window of {window_frames} frames fits in the given takes")

    def _prepare(self, take: Beat2Take, base: dict, mirrored: bool) -> dict:
        clip = dict(base)
        if self.cache_dir is not None:
            audio = base["audio"]
            clip["audio"] = self._cached(self._cache_path(take, "audio", None), lambda: audio)
        if mirrored:
            clip["poses"] = layout.mirror_poses(base["poses"])
            clip["trans"] = layout.mirror_trans(base["trans"])
        n = clip["poses"].shape[0]
        if self.feature_fn is not None:
            feats = np.asarray(self.feature_fn(clip["audio"]), dtype=np.float32)
            n = min(n, feats.shape[0])
            clip["mfcc"] = feats[:n]
        if self.point_set is not None:
            clip["points"] = self._points(take, clip, mirrored)[:n]
        for k in ("poses", "trans", "expressions"):
            clip[k] = clip[k][:n]
        clip.update(take=take.name, speaker=self._spk_index[take.speaker_id], mirrored=mirrored)
        return clip

    def _cache_path(self, take: Beat2Take, what: str, extra) -> Path:
        """Cache file for one take's derived array: keyed by the source files' identity (path,
        size, mtime), the frame range and ``extra``, so an edited take is never served stale."""
        h = hashlib.sha256()
        for f in (take.motion_path, take.wav_path):
            st = f.stat()
            h.update(f"{f.resolve()}|{st.st_size}|{st.st_mtime_ns}".encode())
        h.update(json.dumps([take.frame_start, take.frame_stop, extra]).encode())
        return self.cache_dir / f"{what}-{take.name}-{h.hexdigest()[:16]}.npy"

    def _cached(self, path: Path | None, make: Callable[[], np.ndarray]) -> np.ndarray:
        """``make()``, stored as .npy in the cache and memory-mapped from there, so that full
        BEAT2 (tens of GB of points and audio) does not have to fit in memory."""
        if path is None:
            return make()
        if not path.is_file():
            arr = np.ascontiguousarray(make())
            atomic_write(path, lambda p: np.save(p, arr, allow_pickle=False))
        return np.load(path, mmap_mode="r", allow_pickle=False)

    def _points(self, take: Beat2Take, clip: dict, mirrored: bool) -> np.ndarray:
        from speechact.model.body.points import hybrid_points

        path = None
        if self.cache_dir is not None:
            path = self._cache_path(take, "points", [mirrored, self.point_set.to_dict()])
        p, t, b = clip["poses"], clip["trans"], clip["betas"]
        return self._cached(path, lambda: hybrid_points(self.body, self.point_set, p, t, b))

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i: int) -> dict:
        ci, s = self._index[i]
        clip = self._clips[ci]
        w = self.window_frames
        item = {k: clip[k][s : s + w] for k in ("poses", "trans", "expressions")}
        if "points" in clip:
            item["points"] = np.array(clip["points"][s : s + w])  # a copy: the cache is read-only
        if "mfcc" in clip:
            item["mfcc"] = clip["mfcc"][s : s + w]
        a0, a1 = round(s * SAMPLES_PER_FRAME), round(s * SAMPLES_PER_FRAME) + round(w * SAMPLES_PER_FRAME)
        audio = np.array(clip["audio"][a0:a1])
        item["audio"] = np.pad(audio, (0, max(0, a1 - a0 - audio.shape[0])))
        item.update(speaker=clip["speaker"], take=clip["take"], start_frame=s, mirrored=clip["mirrored"])
        return item

    @property
    def clips(self) -> list[dict]:
        """Whole prepared clips (for evaluation and validation)."""
        return self._clips

    @property
    def starts(self) -> list[tuple[int, int]]:
        """(clip index into ``clips``, start frame) of item i, for every item (a copy)."""
        return list(self._index)
