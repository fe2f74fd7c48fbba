"""Stage 3, ``face``: the face generator, on the MFCC causal encoder or the frozen wav2vec2."""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np
import torch

from speechact.model.body import layout
from speechact.model.data.motion import SAMPLES_PER_FRAME
from speechact.model.face import FaceGenerator
from speechact.model.features import mfcc_frames
from speechact.model.losses import (
    face_loss,
)
from speechact.model.train.data import StageData, _crop, _strided, check_windows
from speechact.model.train.distributed import Dist
from speechact.model.train.stage import Stage, _common_config, _mean_dicts, stage_windows
from speechact.model.train_config import Recipe


class FaceStage(Stage):
    """Stage 3: the face generator (jaw + expressions from audio) on the MFCC encoder or a frozen wav2vec2."""

    name = "face"

    def __init__(
        self, recipe: Recipe, data: StageData, world: Dist, out_dir: Path, wav2vec2_dir: str | None
    ) -> None:
        self.recipe, self.data, self.t = recipe, data, recipe.face
        mc = recipe.model
        cfg = dataclasses.replace(mc.face, num_speakers=len(data.speakers))
        if wav2vec2_dir is not None:
            cfg = dataclasses.replace(cfg, encoder="wav2vec2", wav2vec2_dir=str(wav2vec2_dir))
        check_windows(recipe, data, mc.vqvae.w_m, None, self.name)
        d = recipe.data
        feat = functools.partial(mfcc_frames, cfg=mc.features) if cfg.encoder == "mfcc" else None
        kw = dict(feature_fn=feat, speakers=data.speaker_ids)
        self.train_set, self.val_clips = stage_windows(
            recipe, data, world, self.name, d.window_frames, d.stride_frames, mc.vqvae.w_m, **kw
        )
        face = FaceGenerator(cfg)
        clips = self.train_set.clips
        face.set_normalization(
            _strided(clips, "mfcc") if feat else None,
            _strided(clips, "poses")[:, layout.JAW],
            _strided(clips, "expressions"),
        )
        self.face = face.to(world.device)
        self.net = self.face
        self.device = world.device

    def modules(self):
        """The face generator."""
        return {"face": self.face}

    def loss(self, net, batch):
        """Expression MSE and jaw L1, weighted by the recipe (``face_loss``)."""
        w = batch["poses"].shape[1]
        out = net(batch["speaker"], mfcc=batch.get("mfcc"), audio=batch["audio"], num_frames=w)
        f = face_loss(
            out, batch["poses"][..., layout.JAW], batch["expressions"], self.t.jaw_weight, self.t.expr_weight
        )
        return f["face"], {"expr": f["expr"], "jaw": f["jaw"]}

    @torch.no_grad()
    def validate(self):
        """Expression MSE and jaw L1 (rad) on the held-out clips."""
        out = []
        for clip in self.val_clips:
            n = min(clip["poses"].shape[0], self.t.val_max_frames)
            if "mfcc" in clip:
                n = min(n, clip["mfcc"].shape[0])
            mfcc = _crop(clip, "mfcc", n).to(self.device) if "mfcc" in clip else None
            samples = round(n * SAMPLES_PER_FRAME)
            # (S,) samples -> (1, S)
            audio = torch.from_numpy(np.ascontiguousarray(clip["audio"][:samples]))[None].to(self.device)
            spk = torch.tensor([clip["speaker"]], device=self.device)
            pred = self.face(spk, mfcc=mfcc, audio=audio, num_frames=n)
            poses = _crop(clip, "poses", n).to(self.device)
            f = face_loss(pred, poses[..., layout.JAW], _crop(clip, "expressions", n).to(self.device))
            out.append({"val_expr_mse": float(f["expr"]), "val_jaw_l1_rad": float(f["jaw"])})
        return _mean_dicts(out)

    def config(self):
        """The stage's checkpoint config: face sizes and the face cache size."""
        return {
            **_common_config(self.recipe, self.data, self.name),
            "w_m": self.recipe.model.vqvae.w_m,
            "face": self.face.cfg.to_dict(),
            "face_cache_size": self.face.cache_size,
        }
