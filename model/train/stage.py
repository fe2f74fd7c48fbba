"""What the shared training loop needs from a stage (``Stage``), and the helpers the stages share."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from speechact.model.body import layout
from speechact.model.data.beat2 import Beat2Take, Beat2Windows
from speechact.model.train.data import StageData, check_batch
from speechact.model.train.distributed import Dist
from speechact.model.train_config import Recipe


class Stage:
    """What the shared loop needs from a stage."""

    name: str
    net: nn.Module  # what DDP wraps and the optimiser trains
    train_set: Beat2Windows
    val_clips: list[dict]

    def modules(self) -> dict[str, nn.Module]:
        """The modules a checkpoint saves, by name (their state dicts are hashed across ranks)."""
        raise NotImplementedError

    def loss(self, net: nn.Module, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One step's loss on a batch (through ``net``, the DDP wrapper when there is one) and its
        named parts."""
        raise NotImplementedError

    def after_step(self, metrics: dict[str, float]) -> None:
        """Called after each optimiser step with the step's averaged metrics."""
        pass

    def batch_sampler(self, world: Dist, seed: int):
        """A batch sampler with ``set_epoch`` replacing the default shuffling, or None."""
        return None

    def validate(self) -> dict[str, float]:
        """Metrics on the held-out clips (rank 0 only; the loop puts the net in eval mode)."""
        raise NotImplementedError

    def config(self) -> dict:
        """What the checkpoint records about the stage: sizes, data, recipe (export reads it)."""
        raise NotImplementedError

    def fmt(self, m: dict[str, float]) -> str:
        """Metrics as one short line for the progress bar."""
        return " ".join(f"{k}={v:.4g}" for k, v in m.items())


def _common_config(recipe: Recipe, data: StageData, stage: str) -> dict:
    return {
        "stage": stage,
        "recipe": recipe.to_dict(),
        "recipe_source": recipe.source,
        "speakers": data.speaker_list,
        "fps": layout.MOTION_FPS,
        "features": recipe.model.features.to_dict(),
        "data_dir": str(data.data_dir),
    }


def _val_takes(data: StageData, stage_cfg) -> list[Beat2Take]:
    return data.val_takes[: stage_cfg.val_clips]


def stage_windows(
    recipe: Recipe, data: StageData, world: Dist, stage: str, frames: int, stride: int, w_m: int, **kw
) -> tuple[Beat2Windows, list[dict]]:
    """A stage's training windows (``frames`` long every ``stride``, mirrored per the recipe;
    checked against ``<stage>.batch_size``) and its held-out clips, each whole (one window cut to a
    multiple of ``w_m``). ``kw``: the ``Beat2Windows`` options (point set, features, speakers)."""
    train = Beat2Windows(data.train_takes, frames, stride, mirror=recipe.data.mirror, **kw)
    check_batch(recipe, stage, len(train), world.world)
    vt = _val_takes(data, recipe.stage(stage))
    val = Beat2Windows(vt, w_m, 1 << 30, **kw) if vt else None
    return train, (val.clips if val else [])


def _mean_dicts(ds: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.mean([d[k] for d in ds])) for k in ds[0]} if ds else {}
