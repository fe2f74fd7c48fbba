"""Stage 1, ``vqvae``: the VQ-VAE over hybrid points, with G_P trained beside it on the decoded
points (detached), L = L_rec + vq_weight L_vq + gp_weight L_GP.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from speechact.errors import InputError
from speechact.model.body.models import load_body_model
from speechact.model.body.points import make_point_set
from speechact.model.gp import PointsToSMPLX
from speechact.model.losses import (
    PART_NAMES,
    boundary_frames,
    excess_acceleration_loss,
    gp_loss,
    part_point_weights,
    point_parts,
    reconstruction_loss,
)
from speechact.model.metrics import HEAD_ARM_JOINTS
from speechact.model.train.data import StageData, _crop, _strided, check_windows
from speechact.model.train.distributed import Dist
from speechact.model.train.stage import Stage, _common_config, _mean_dicts, stage_windows
from speechact.model.train_config import Recipe
from speechact.model.vqvae import VQVAE


class VQVAEStage(Stage):
    """Stage 1: the VQ-VAE over hybrid points with G_P trained beside it on the decoded points."""

    name = "vqvae"

    class Net(nn.Module):
        """VQ-VAE and G_P in one module, so DDP wraps one forward that returns the total loss."""

        def __init__(self, vq: VQVAE, gp: PointsToSMPLX, t) -> None:
            super().__init__()
            self.vq, self.gp, self.t = vq, gp, t

        # point_weights: (P,) per-point loss weights from the parts, or None (plain mean).
        point_weights: torch.Tensor | None = None

        def forward(self, points, poses, trans):
            """points (B, T, P, 3), poses (B, T, 165), trans (B, T, 3) -> (total loss, named parts)."""
            t, w = self.t, self.point_weights
            out = self.vq(points)
            rec = reconstruction_loss(
                out["recon"],
                points,
                t.alpha_vel,
                t.alpha_acc,
                point_weights=w,
                boundary_acc_weight=t.boundary_acc_weight,
                boundary_excess_weight=t.boundary_excess_weight,
                w_m=self.vq.cfg.w_m,
            )
            g = gp_loss(self.gp(out["recon"].detach()), poses, trans, t.gp_trans_weight, t.gp_acc_weight)
            total = rec["rec"] + t.vq_weight * out["vq_loss"] + t.gp_weight * g["gp"]
            parts = {"rec": rec["rec"], "pts": rec["points"]}
            if t.random_code_prob > 0:
                # The transitions the translator makes at run time: some codes replaced by random
                # ones; the decoder must not accelerate harder than the real motion there.
                codes = out["codes"]
                swap = torch.rand(codes.shape, device=codes.device) < t.random_code_prob
                rnd = torch.randint(0, self.vq.cfg.num_codes, codes.shape, device=codes.device)
                pert = self.vq.decode(self.vq.embed(torch.where(swap, rnd, codes)).detach())
                smooth = excess_acceleration_loss(pert, points, w)
                total = total + t.random_code_weight * smooth
                parts["smooth"] = smooth
            return total, {
                **parts,
                "vq": out["vq_loss"],
                "gp": g["gp"],
                "ppl": torch.tensor(out["perplexity"], device=points.device),
                "dead": torch.tensor(out["dead_codes"], device=points.device),
            }

    def __init__(self, recipe: Recipe, data: StageData, world: Dist, out_dir: Path) -> None:
        self.recipe, self.data, self.t = recipe, data, recipe.vqvae
        mc = recipe.model
        check_windows(recipe, data, mc.vqvae.w_m, mc.vqvae.num_codes, self.name)
        body = load_body_model(mc.points.body_model)
        if mc.points.num_surface > body.num_vertices:
            raise InputError(
                f"{recipe.source}: points.num_surface = {mc.points.num_surface} is more than the "
                f"{body.num_vertices} vertices of body model {body.name!r}"
            )
        self.point_set = make_point_set(body, mc.points.num_surface)
        d = recipe.data
        cache = out_dir / "cache"
        kw = dict(point_set=self.point_set, body=body, cache_dir=cache, speakers=data.speaker_ids)
        self.train_set, self.val_clips = stage_windows(
            recipe, data, world, self.name, d.window_frames, d.stride_frames, mc.vqvae.w_m, **kw
        )
        vq, gp = VQVAE(mc.vqvae), PointsToSMPLX(mc.gp)
        pts = _strided(self.train_set.clips, "points")  # (M, P, 3)
        vq.set_normalization(pts)
        trans_y = float(_strided(self.train_set.clips, "trans")[:, 1].mean())
        gp.set_normalization(vq.point_mean, vq.point_std, trans_y)
        self.vq, self.gp = vq.to(world.device), gp.to(world.device)
        self.net = self.Net(self.vq, self.gp, self.t)
        self.device = world.device
        self.parts = torch.from_numpy(point_parts(body, self.point_set)).to(world.device)  # (P,)
        weights = part_point_weights(
            self.parts.cpu().numpy(),
            self.t.points_body_weight,
            self.t.points_hands_weight,
            self.t.points_face_weight,
        )
        if weights is not None:
            self.net.point_weights = torch.from_numpy(weights).to(world.device)
        k = len(self.point_set.indices)
        self.watch = torch.tensor(  # the head, elbow and wrist keypoints (metrics.HEAD_ARM_JOINTS)
            [k + self.point_set.keypoints.index(n) for n in HEAD_ARM_JOINTS], device=world.device
        )

    def modules(self):
        """The VQ-VAE and G_P."""
        return {"vqvae": self.vq, "gp": self.gp}

    def loss(self, net, batch):
        """The combined loss of ``Net.forward``."""
        return net(batch["points"], batch["poses"], batch["trans"])

    def after_step(self, metrics):
        """Restart dead codes (from rank 0, broadcast)."""
        self.vq.quantizer.restart_dead_codes()

    def _smoothness(self, recon: torch.Tensor, real: torch.Tensor, random: torch.Tensor) -> dict[str, float]:
        """Head / elbow / wrist keypoints: mean |acceleration| of the reconstruction and of random
        codes over the real motion's, and the reconstruction's boundary / inside ratio."""

        def acc(x):  # (1, T, P, 3) -> (T-2, 5) |second difference|
            x = x[0, :, self.watch]
            return (x[2:] - 2.0 * x[1:-1] + x[:-2]).norm(dim=-1)

        a_real, a_rec, a_rnd = acc(real), acc(recon), acc(random)
        at = boundary_frames(recon.shape[1], self.vq.cfg.w_m, recon.device)
        base = float(a_real.mean()) or 1.0
        return {
            "val_acc_ratio": float(a_rec.mean()) / base,
            "val_boundary_acc_ratio": float(a_rec[at].mean() / a_rec[~at].mean().clamp(min=1e-12)),
            "val_random_acc_ratio": float(a_rnd.mean()) / base,
            "val_random_boundary_acc_ratio": float(a_rnd[at].mean() / a_rnd[~at].mean().clamp(min=1e-12)),
        }

    @torch.no_grad()
    def validate(self):
        """Point L1 (whole body and per part), smoothness, G_P errors, code use on the held-out clips."""
        out = []
        w_m = self.vq.cfg.w_m
        gen = torch.Generator().manual_seed(self.recipe.seed)  # the same random codes every time
        for clip in self.val_clips:
            n = min(clip["points"].shape[0], self.t.val_max_frames) // w_m * w_m
            pts = _crop(clip, "points", n).to(self.device)
            codes, emb = self.vq.quantize(pts)
            recon = self.vq.decode(emb)
            g = gp_loss(
                self.gp(recon),
                _crop(clip, "poses", n).to(self.device),
                _crop(clip, "trans", n).to(self.device),
            )
            counts = torch.bincount(codes.reshape(-1), minlength=self.vq.cfg.num_codes).float()
            p = counts / counts.sum()
            rnd = torch.randint(0, self.vq.cfg.num_codes, codes.shape, generator=gen).to(self.device)
            out.append(
                {
                    "val_points_l1_m": float(F.l1_loss(recon, pts)),
                    **{
                        f"val_{name}_l1_m": float((recon - pts)[:, :, self.parts == i].abs().mean())
                        for i, name in enumerate(PART_NAMES)
                        if bool((self.parts == i).any())
                    },
                    **self._smoothness(recon, pts, self.vq.decode_codes(rnd)),
                    "val_gp_rot6d_l1": float(g["rot"]),
                    "val_gp_height_l1_m": float(g["height"]),
                    "val_codes_used": float((counts > 0).sum()),
                    "val_perplexity": float(torch.exp(-(p * torch.log(p.clamp(min=1e-12))).sum())),
                }
            )
        return _mean_dicts(out)

    def config(self):
        """The stage's checkpoint config: sizes, point set, body model, receptive field, decoder cache."""
        return {
            **_common_config(self.recipe, self.data, self.name),
            "w_m": self.vq.cfg.w_m,
            "points": self.point_set.to_dict(),
            "body_model": self.point_set.body_model,
            "vqvae": self.vq.cfg.to_dict(),
            "gp": self.gp.cfg.to_dict(),
            "receptive_field_codes": self.vq.receptive_field_codes,
            "decoder_cache_size": self.vq.cache_size,
        }
