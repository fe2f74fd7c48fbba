"""Training data: the takes of a run, the checks of the recipe against them, and the batch order.

``scan_data`` splits a BEAT2 folder into training and held-out takes; ``check_windows`` and
``check_batch`` test the recipe against the data before anything is built (the error names the
key); ``TakeWalkSampler`` orders batches so that the retention state can be carried across
windows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from speechact.errors import InputError
from speechact.model.data.beat2 import Beat2Take, Beat2Windows, scan_beat2, speaker_table
from speechact.model.train_config import Recipe

# Frames used at most to estimate normalisation statistics (strided over the training clips).
STATS_MAX_FRAMES = 100_000


def _take_frames(take: Beat2Take) -> int:
    with np.load(take.motion_path) as z:
        n = int(z["poses"].shape[0])
    stop = n if take.frame_stop is None else min(take.frame_stop, n)
    return max(0, stop - take.frame_start)


def _strided(clips: list[dict], key: str, max_frames: int = STATS_MAX_FRAMES) -> torch.Tensor:
    total = sum(c[key].shape[0] for c in clips)
    step = max(1, math.ceil(total / max_frames))
    return torch.from_numpy(np.concatenate([c[key][::step] for c in clips]).astype(np.float32))


def _crop(clip: dict, key: str, frames: int) -> torch.Tensor:
    return torch.from_numpy(np.array(clip[key][:frames]))[None]  # (1, frames, ...)


@dataclass
class StageData:
    """The takes of a run, split, with the speaker table."""

    data_dir: Path
    train_takes: list[Beat2Take]
    val_takes: list[Beat2Take]
    speakers: dict[int, str]

    @property
    def speaker_ids(self) -> list[int]:
        """Dataset speaker ids, in embedding-row order."""
        return list(self.speakers)

    @property
    def speaker_list(self) -> list[list]:
        """[id, name] per speaker, as a checkpoint records them."""
        return [[i, n] for i, n in self.speakers.items()]


def scan_data(data_dir: str | Path, recipe: Recipe) -> StageData:
    """The BEAT2 takes of ``data_dir`` split by the recipe's hold-out (validation falls back to the
    test split); ``InputError`` when there are no training takes."""
    takes = scan_beat2(data_dir, recipe.data.holdout_frac)
    train = [t for t in takes if t.split == "train"]
    val = [t for t in takes if t.split == "val"] or [t for t in takes if t.split == "test"]
    if not train:
        raise InputError(f"{data_dir}: no training takes (split 'train')")
    return StageData(Path(data_dir), train, val, speaker_table(takes))


def check_windows(
    recipe: Recipe,
    data: StageData,
    w_m: int,
    num_codes: int | None,
    stage: str,
    window: tuple[str, int] | None = None,
) -> None:
    """Config against data, before anything is built: names the key that does not fit.

    window: (key, frames) of the stage's own window when it has one (default data.window_frames).
    """
    d = recipe.data
    key, frames = window or ("data.window_frames", d.window_frames)
    if frames % w_m:
        raise InputError(f"{recipe.source}: {key} = {frames} is not a multiple of vqvae.w_m = {w_m}")
    lengths = [_take_frames(t) for t in data.train_takes]
    longest = max(lengths)
    if frames > longest:
        raise InputError(
            f"{recipe.source}: {key} = {frames} is longer than the longest training "
            f"take ({longest} frames in {data.data_dir})"
        )
    if num_codes is not None:
        positions = sum(n // w_m for n in lengths) * (2 if d.mirror else 1)
        if num_codes > positions:
            raise InputError(
                f"{recipe.source}: vqvae.num_codes = {num_codes} is more than the {positions} code positions "
                f"of the training data ({sum(lengths)} frames / w_m = {w_m}): most codes could never be used"
            )


def check_batch(recipe: Recipe, stage: str, num_windows: int, world: int) -> None:
    """``InputError`` naming ``<stage>.batch_size`` when the batch (times the processes) exceeds
    the training windows."""
    bs = recipe.stage(stage).batch_size
    if bs * world > num_windows:
        raise InputError(
            f"{recipe.source}: {stage}.batch_size = {bs}"
            + (f" x {world} processes" if world > 1 else "")
            + f" is more than the {num_windows} training windows of the data"
        )


class TakeWalkSampler:
    """Batches for training with the retention state carried across windows (``carry_state``).

    Each epoch (seeded by ``seed`` and the epoch) the clips are put in a random order, each cut
    into back-to-back windows on a grid with a random offset (multiple of the dataset's stride),
    and the resulting sequence of windows, rotated by a random amount, is split into
    ``batch_size * world`` equal lanes: batch row b of rank r walks lane ``r * batch_size + b``
    window after window, so consecutive steps see consecutive windows of the same take (except
    where a lane passes from one clip to the next). Every rank has the same number of batches.
    """

    def __init__(self, windows: Beat2Windows, batch_size: int, world: int, rank: int, seed: int) -> None:
        self.batch_size, self.world, self.rank, self.seed = int(batch_size), int(world), int(rank), int(seed)
        self.window, self.stride = windows.window_frames, windows.stride_frames
        self._item = {cs: i for i, cs in enumerate(windows.starts)}
        self._lengths = [c["poses"].shape[0] for c in windows.clips]
        self.epoch = 0
        if len(self) < 1:
            raise InputError(
                f"translator.carry_state: {len(self._sequence(0))} back-to-back windows of {self.window} "
                f"frames do not give each of the batch_size x processes = {self.batch_size * self.world} "
                "batch rows a window: use shorter windows or a smaller batch"
            )

    def set_epoch(self, epoch: int) -> None:
        """Choose this epoch's clip order, grid offset and rotation (as ``DistributedSampler.set_epoch``)."""
        self.epoch = int(epoch)

    def _sequence(self, epoch: int, rng: np.random.Generator | None = None) -> list[int]:
        rng = rng or np.random.default_rng([self.seed, epoch])
        offset = int(rng.integers(0, max(1, self.window // self.stride))) * self.stride
        seq = []
        for ci in rng.permutation(len(self._lengths)):
            starts = range(offset, self._lengths[ci] - self.window + 1, self.window)
            seq += [self._item[(int(ci), s)] for s in starts if (int(ci), s) in self._item]
        return seq

    def _lanes(self) -> list[list[int]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        seq = self._sequence(self.epoch, rng)
        shift = int(rng.integers(0, max(1, len(seq))))
        seq = seq[shift:] + seq[:shift]
        n = len(seq) // (self.batch_size * self.world)
        first = self.rank * self.batch_size
        return [seq[(first + b) * n : (first + b + 1) * n] for b in range(self.batch_size)]

    def __len__(self) -> int:
        return len(self._sequence(self.epoch)) // (self.batch_size * self.world)

    def __iter__(self):
        lanes = self._lanes()
        steps = min(len(lane) for lane in lanes)
        for t in range(steps):
            yield [lane[t] for lane in lanes]


def _to(batch: dict, device: torch.device) -> dict:
    return {
        k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()
    }
