"""Training of SpeechAct's three stages, in the paper's order, on a CPU, one GPU or DDP.

1. ``vqvae``: VQ-VAE over hybrid points, with G_P trained beside it on the decoded points
   (detached), L = L_rec + vq_weight L_vq + gp_weight L_GP.
2. ``translator``: loads the trained VQ-VAE (``--vqvae`` or ``OUT/vqvae.pt``) and freezes it;
   ground-truth codes come from its encoder; L = CE + contrastive_weight * Eq. 5, with
   p = time-average of the softmax-weighted codebook features of the logits, p+ = time-average
   of the ground-truth code vectors, negatives from a ``FeatureQueue`` that never offers a row
   its own take (clip id = take). The queue is per process and starts empty on ``--resume``.
   Optionally (``translator.*`` keys, see ``TranslatorTrain``): previous-code inputs replaced
   by random codes, its own longer windows with cold warm-up codes out of the loss, and the
   retention state carried across consecutive windows (``TakeWalkSampler``). Validation is
   teacher-forced and free-running (``free_running_metrics``).
3. ``face``: the face generator, MFCC causal encoder or frozen wav2vec2.

Distributed: under ``torchrun`` (``WORLD_SIZE`` > 1) each process joins a process group (gloo on
CPU, nccl on CUDA), reads its share of the windows through a ``DistributedSampler`` and runs
DDP; ``batch_size`` is per process. The VQ codebook's EMA statistics are summed over ranks and
code restarts broadcast from rank 0, so every rank holds the same weights; each checkpoint
records a hash of every rank's full state and training stops if they differ. Rank 0 alone
shows progress, validates and writes checkpoints.

Every configuration value is checked against the data before the first step (window against
the takes and w_m, codebook size against the code positions, batch size against the windows,
point count against the body model); the error names the key.

``--resume`` continues from ``OUT/<stage>.pt`` (weights, Adam state, step, RNG) with the same
recipe (only the stage's ``max_steps`` may change); the data order restarts at an epoch start.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import signal
import threading
import time
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from speechact.model import checkpoint as ckpt
from speechact.model.body import layout
from speechact.model.body.models import load_body_model
from speechact.model.body.points import make_point_set
from speechact.model.data.beat2 import Beat2Take, Beat2Windows, scan_beat2, speaker_table
from speechact.model.data.motion import SAMPLES_PER_FRAME
from speechact.model.errors import InputError
from speechact.model.face import FaceGenerator
from speechact.model.features import mfcc_frames
from speechact.model.gp import PointsToSMPLX
from speechact.model.losses import (
    PART_NAMES,
    boundary_frames,
    excess_acceleration_loss,
    face_loss,
    gp_loss,
    part_point_weights,
    point_parts,
    reconstruction_loss,
)
from speechact.model.metrics import HEAD_ARM_JOINTS
from speechact.model.train_config import STAGES, Recipe, first_difference, load_recipe, recipe_from_dict
from speechact.model.translator import (
    FeatureQueue,
    Translator,
    contrastive_loss,
    replace_codes,
    shift_codes,
    soft_code_features,
)
from speechact.model.vqvae import VQVAE

# Frames used at most to estimate normalisation statistics (strided over the training clips).
STATS_MAX_FRAMES = 100_000
PROCESS_GROUP_TIMEOUT = timedelta(minutes=30)


# ---------------------------------------------------------------- distributed


@dataclass(frozen=True)
class Dist:
    """This process's place in the (possibly one-process) training job."""

    rank: int
    world: int
    device: torch.device
    owns_group: bool  # this call initialised the process group (and destroys it)

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()


def setup_distributed(device: str) -> Dist:
    """Join the ``torchrun`` process group when ``WORLD_SIZE`` > 1 (or use one already set up)."""
    if device not in ("cpu", "cuda"):
        raise InputError(f"--device must be cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is visible to torch")
    owns = False
    if dist.is_available() and not dist.is_initialized() and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        for key in ("RANK", "MASTER_ADDR", "MASTER_PORT"):
            if key not in os.environ:
                raise InputError(f"WORLD_SIZE > 1 but {key} is not set: start with torchrun")
        if device == "cuda":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group("nccl" if device == "cuda" else "gloo", timeout=PROCESS_GROUP_TIMEOUT)
        owns = True
    if dist.is_available() and dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
    else:
        rank, world = 0, 1
    if device == "cuda":
        dev = torch.device(
            "cuda", int(os.environ.get("LOCAL_RANK", "0")) if world > 1 else torch.cuda.current_device()
        )
    else:
        dev = torch.device("cpu")
    return Dist(rank, world, dev, owns)


# ---------------------------------------------------------------- data helpers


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
        return list(self.speakers)

    @property
    def speaker_list(self) -> list[list]:
        return [[i, n] for i, n in self.speakers.items()]


def scan_data(data_dir: str | Path, recipe: Recipe) -> StageData:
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


# ---------------------------------------------------------------- stages


class _Stage:
    """What the shared loop needs from a stage."""

    name: str
    net: nn.Module  # what DDP wraps and the optimiser trains
    train_set: Beat2Windows
    val_clips: list[dict]

    def modules(self) -> dict[str, nn.Module]:
        raise NotImplementedError

    def loss(self, net: nn.Module, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raise NotImplementedError

    def after_step(self, metrics: dict[str, float]) -> None:
        pass

    def batch_sampler(self, world: Dist, seed: int):
        """A batch sampler with ``set_epoch`` replacing the default shuffling, or None."""
        return None

    def validate(self) -> dict[str, float]:
        raise NotImplementedError

    def config(self) -> dict:
        raise NotImplementedError

    def fmt(self, m: dict[str, float]) -> str:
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


def _mean_dicts(ds: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.mean([d[k] for d in ds])) for k in ds[0]} if ds else {}


class VQVAEStage(_Stage):
    name = "vqvae"

    class Net(nn.Module):
        def __init__(self, vq: VQVAE, gp: PointsToSMPLX, t) -> None:
            super().__init__()
            self.vq, self.gp, self.t = vq, gp, t

        # point_weights: (P,) per-point loss weights from the parts, or None (plain mean).
        point_weights: torch.Tensor | None = None

        def forward(self, points, poses, trans):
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
        self.train_set = Beat2Windows(
            data.train_takes, d.window_frames, d.stride_frames, mirror=d.mirror, **kw
        )
        check_batch(recipe, self.name, len(self.train_set), world.world)
        vt = _val_takes(data, self.t)
        val = Beat2Windows(vt, mc.vqvae.w_m, 1 << 30, **kw) if vt else None
        self.val_clips = val.clips if val else []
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
        return {"vqvae": self.vq, "gp": self.gp}

    def loss(self, net, batch):
        return net(batch["points"], batch["poses"], batch["trans"])

    def after_step(self, metrics):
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


def _repeat_stats(codes: torch.Tensor, w_m: int) -> tuple[float, float]:
    """codes (N,): (fraction of windows whose code repeats the previous one, longest run in s)."""
    c = codes.cpu().numpy()
    same = c[1:] == c[:-1]
    longest = run = 1
    for s in same:
        run = run + 1 if s else 1
        longest = max(longest, run)
    return float(same.mean()) if same.size else 0.0, longest * w_m / layout.MOTION_FPS


@torch.no_grad()
def free_running_metrics(
    tr: Translator, vq: VQVAE, mfcc: torch.Tensor, speaker: torch.Tensor, codes: torch.Tensor, points
) -> dict[str, float]:
    """The translator run on its own output (argmax, recurrent, from BOS, as the engine does) on
    one clip: mfcc (1, T, F), speaker (1,), ground-truth codes (1, N), points (1, T, P, 3).

    val_free_acc: its codes against the ground truth; val_free_repeat / val_gt_repeat: fraction
    of windows whose code repeats the previous one (looping, freezing), free-running and in the
    ground truth; val_free_hold_s: its longest run of one code; val_free_speed_ratio: mean point
    speed of its decoded motion over that of the ground-truth motion (1 = as lively; << 1 frozen).
    """
    free = tr.generate(mfcc, speaker)
    w_m = vq.cfg.w_m
    rep_free, hold = _repeat_stats(free[0], w_m)
    rep_gt, _ = _repeat_stats(codes[0], w_m)

    def speed(p: torch.Tensor) -> float:
        return float((p[:, 1:] - p[:, :-1]).norm(dim=-1).mean())

    decoded = vq.decode_codes(free)
    return {
        "val_free_acc": float((free == codes).float().mean()),
        "val_free_repeat": rep_free,
        "val_gt_repeat": rep_gt,
        "val_free_hold_s": hold,
        "val_free_speed_ratio": speed(decoded) / max(speed(points[:, : decoded.shape[1]]), 1e-9),
    }


def _pick_rows(rows: torch.Tensor, a, b):
    """Row i of stream state ``a`` where ``rows[i]``, else of ``b`` (a state is a tensor or a
    tuple of tensors, batch first: the conv audio encoder adds its cache)."""
    if isinstance(a, tuple | list):
        return tuple(_pick_rows(rows, x, y) for x, y in zip(a, b))
    return torch.where(rows.view(-1, *[1] * (a.dim() - 1)), a, b)


def _detached(state):
    """A stream state (tensor or tuple of tensors) cut from the graph (truncated backprop)."""
    return tuple(_detached(x) for x in state) if isinstance(state, tuple | list) else state.detach()


class TranslatorStage(_Stage):
    name = "translator"

    def __init__(self, recipe: Recipe, data: StageData, world: Dist, out_dir: Path, vqvae_path: Path) -> None:
        self.recipe, self.data, self.t = recipe, data, recipe.translator
        blob = ckpt.load_checkpoint(ckpt.stage_path(vqvae_path, "vqvae"), "vqvae")
        self.vqvae_path = blob["path"]
        vq, _, point_set = ckpt.build_vqvae(blob)
        mc = recipe.model
        for key in ("num_codes", "code_dim", "w_m"):
            mine, theirs = getattr(mc.vqvae, key), getattr(vq.cfg, key)
            if mine != theirs:
                raise InputError(
                    f"{recipe.source}: vqvae.{key} = {mine}, but the VQ-VAE checkpoint {self.vqvae_path} "
                    f"has {theirs}: the translator must use the codebook it will drive"
                )
        d, t = recipe.data, self.t
        window = ("translator.window_frames", t.window_frames) if t.window_frames else None
        check_windows(recipe, data, vq.cfg.w_m, None, self.name, window)
        frames = t.window_frames or d.window_frames
        if t.warmup_codes >= frames // vq.cfg.w_m:
            raise InputError(
                f"{recipe.source}: translator.warmup_codes = {t.warmup_codes} leaves no code of a "
                f"{frames}-frame window ({frames // vq.cfg.w_m} codes) in the loss"
            )
        stride = vq.cfg.w_m if t.carry_state else (t.stride_frames or d.stride_frames)
        for p in vq.parameters():
            p.requires_grad_(False)
        self.vq = vq.eval().to(world.device)
        self.point_set = point_set
        # the translator's own input features: the MFCC, plus the onset channel with translator.onset
        feat = functools.partial(mfcc_frames, cfg=dataclasses.replace(mc.features, onset=mc.translator.onset))
        if t.carry_state and mc.translator.lookahead_windows:
            raise InputError(
                f"{recipe.source}: translator.carry_state does not support translator.lookahead_windows > 0"
            )
        kw = dict(
            point_set=point_set,
            cache_dir=out_dir / "cache",
            feature_fn=feat,
            speakers=data.speaker_ids,
        )
        self.train_set = Beat2Windows(data.train_takes, frames, stride, mirror=d.mirror, **kw)
        check_batch(recipe, self.name, len(self.train_set), world.world)
        vt = _val_takes(data, self.t)
        val = Beat2Windows(vt, vq.cfg.w_m, 1 << 30, **kw) if vt else None
        self.val_clips = val.clips if val else []
        self._carry: dict | None = None  # carry_state: the last step's state, rows' next start, codes
        self._carry_next: dict | None = None
        self._position = 0  # carry_state: window index of the current chunk (all rows in step)
        cfg = dataclasses.replace(mc.translator, num_speakers=len(data.speakers))
        tr = Translator(cfg)
        mf = _strided(self.train_set.clips, "mfcc")
        tr.set_mfcc_stats(mf.mean(0), mf.std(0).clamp(min=1e-3))
        self.tr = tr.to(world.device)
        self.net = self.tr
        self.device = world.device
        self.queue = FeatureQueue(self.t.queue_size, vq.cfg.code_dim, device=world.device)
        names = sorted({t.name for t in data.train_takes})
        self.clip_index = {n: i for i, n in enumerate(names)}
        self._pending: tuple | None = None

    def modules(self):
        return {"translator": self.tr}

    def batch_sampler(self, world, seed):
        if not self.t.carry_state:
            return None
        return TakeWalkSampler(self.train_set, self.t.batch_size, world.world, world.rank, seed)

    def _rows_continuing(self, batch: dict) -> torch.Tensor:
        """carry_state: (B,) bool, True where row b's window directly follows its last one."""
        b = len(batch["take"])
        if self._carry is None:
            return torch.zeros(b, dtype=torch.bool, device=self.device)
        here = zip(batch["take"], batch["mirrored"].tolist(), batch["start_frame"].tolist())
        return torch.tensor([k == n for k, n in zip(here, self._carry["next"])], device=self.device)

    def loss(self, net, batch):
        with torch.no_grad():
            codes, q = self.vq.quantize(batch["points"])  # (B, N), (B, N, D)
        cfg, t = self.tr.cfg, self.t
        if cfg.lookahead_windows:  # code n sees audio window n + d: the last d windows have no code
            keep_n = codes.shape[1] - cfg.lookahead_windows
            codes, q = codes[:, :keep_n], q[:, :keep_n]
        b, n = codes.shape
        prev = shift_codes(codes, cfg.bos)
        if t.carry_state:
            cont = self._rows_continuing(batch)
            state = self.tr.init_state(b, device=self.device)
            if cont.any():
                state = _pick_rows(cont, self._carry["state"], state)
                prev[:, 0] = torch.where(cont, self._carry["last"], prev[:, 0])
        prev = replace_codes(prev, t.prev_code_replace, cfg.num_codes)
        if t.carry_state:
            logits, new_state = net(batch["mfcc"], batch["speaker"], prev, state, self._position)
            starts = batch["start_frame"].tolist()
            self._carry_next = {
                "state": _detached(new_state),
                "last": codes[:, -1],
                "next": [
                    (k, m, s + self.train_set.window_frames)
                    for k, m, s in zip(batch["take"], batch["mirrored"].tolist(), starts)
                ],
            }
        else:
            cont = torch.zeros(b, dtype=torch.bool, device=self.device)
            logits = net(batch["mfcc"], batch["speaker"], prev)  # (B, N, K)
        # the warm-up codes of rows that started from a zero state are left out of the loss
        keep = torch.ones(b, n, dtype=torch.bool, device=self.device)
        keep[~cont, : t.warmup_codes] = False
        ce = F.cross_entropy(logits[keep], codes[keep])
        w = (keep.to(logits.dtype) / keep.sum(1, keepdim=True)).unsqueeze(-1)  # (B, N, 1)
        p = (soft_code_features(logits, self.vq.codebook) * w).sum(1)  # (B, D)
        p_pos = (q * w).sum(1)  # (B, D)
        clips = torch.tensor([self.clip_index[n] for n in batch["take"]], device=self.device)
        speakers = batch["speaker"]
        if len(self.queue):
            negs, mask = self.queue.negatives(clips, speakers, self.t.exclude_same_speaker)
            con = contrastive_loss(p, p_pos, negs, self.t.tau, mask)
        else:
            con = torch.zeros((), device=self.device)
        self._pending = (p.detach(), clips, speakers)
        acc = (logits.argmax(-1) == codes)[keep].float().mean()
        return ce + self.t.contrastive_weight * con, {"ce": ce, "con": con, "acc": acc}

    def after_step(self, metrics):
        if self._pending is not None:
            self.queue.push(*self._pending)  # after the loss: a batch never sees itself
            self._pending = None
        if self._carry_next is not None:
            self._carry, self._carry_next = self._carry_next, None
            self._position += self.train_set.window_frames // self.vq.cfg.w_m

    @torch.no_grad()
    def validate(self):
        """Teacher-forced (``val_ce``, ``val_acc``) and free-running, as the engine runs: the
        translator's own argmax codes fed back in recurrent mode from BOS (``val_free_*``, see
        ``free_running_metrics``)."""
        out = []
        w_m = self.vq.cfg.w_m
        for clip in self.val_clips:
            n = min(clip["points"].shape[0], clip["mfcc"].shape[0], self.t.val_max_frames) // w_m * w_m
            points = _crop(clip, "points", n).to(self.device)
            codes, _ = self.vq.quantize(points)
            codes = codes[:, : codes.shape[1] - self.tr.cfg.lookahead_windows]  # lookahead: N - d codes
            spk = torch.tensor([clip["speaker"]], device=self.device)
            mfcc = _crop(clip, "mfcc", n).to(self.device)
            logits = self.tr(mfcc, spk, shift_codes(codes, self.tr.cfg.bos))
            out.append(
                {
                    "val_ce": float(F.cross_entropy(logits.reshape(-1, logits.shape[-1]), codes.reshape(-1))),
                    "val_acc": float((logits.argmax(-1) == codes).float().mean()),
                    **free_running_metrics(self.tr, self.vq, mfcc, spk, codes, points),
                }
            )
        return _mean_dicts(out)

    def config(self):
        return {
            **_common_config(self.recipe, self.data, self.name),
            "w_m": self.vq.cfg.w_m,
            "points": self.point_set.to_dict(),
            "body_model": self.point_set.body_model,
            "translator": self.tr.cfg.to_dict(),
            "vqvae_checkpoint": self.vqvae_path,
            "vqvae_codebook_sha256": ckpt.tensor_sha256(self.vq.codebook),
        }


class FaceStage(_Stage):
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
        self.train_set = Beat2Windows(
            data.train_takes, d.window_frames, d.stride_frames, mirror=d.mirror, **kw
        )
        check_batch(recipe, self.name, len(self.train_set), world.world)
        vt = _val_takes(data, self.t)
        val = Beat2Windows(vt, mc.vqvae.w_m, 1 << 30, **kw) if vt else None
        self.val_clips = val.clips if val else []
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
        return {"face": self.face}

    def loss(self, net, batch):
        w = batch["poses"].shape[1]
        out = net(batch["speaker"], mfcc=batch.get("mfcc"), audio=batch["audio"], num_frames=w)
        f = face_loss(
            out, batch["poses"][..., layout.JAW], batch["expressions"], self.t.jaw_weight, self.t.expr_weight
        )
        return f["face"], {"expr": f["expr"], "jaw": f["jaw"]}

    @torch.no_grad()
    def validate(self):
        out = []
        for clip in self.val_clips:
            n = min(clip["poses"].shape[0], self.t.val_max_frames)
            if "mfcc" in clip:
                n = min(n, clip["mfcc"].shape[0])
            mfcc = _crop(clip, "mfcc", n).to(self.device) if "mfcc" in clip else None
            samples = round(n * SAMPLES_PER_FRAME)
            audio = torch.from_numpy(np.ascontiguousarray(clip["audio"][:samples]))[None].to(self.device)
            spk = torch.tensor([clip["speaker"]], device=self.device)
            pred = self.face(spk, mfcc=mfcc, audio=audio, num_frames=n)
            poses = _crop(clip, "poses", n).to(self.device)
            f = face_loss(pred, poses[..., layout.JAW], _crop(clip, "expressions", n).to(self.device))
            out.append({"val_expr_mse": float(f["expr"]), "val_jaw_l1_rad": float(f["jaw"])})
        return _mean_dicts(out)

    def config(self):
        return {
            **_common_config(self.recipe, self.data, self.name),
            "w_m": self.recipe.model.vqvae.w_m,
            "face": self.face.cfg.to_dict(),
            "face_cache_size": self.face.cache_size,
        }


# ---------------------------------------------------------------- the loop


def _resolve_recipe(
    stage: str, out_dir: Path, config: str | Path | None, resume: bool
) -> tuple[Recipe, dict | None]:
    blob = None
    if resume:
        path = out_dir / f"{stage}.pt"
        if not path.is_file():
            raise InputError(f"--resume: no checkpoint {path} to resume from")
        blob = ckpt.load_checkpoint(path, stage)
    if config is None and blob is not None:
        recipe = recipe_from_dict(blob["config"]["recipe"], source=blob["path"])
        recipe = dataclasses.replace(recipe, source=blob["config"].get("recipe_source", blob["path"]))
    else:
        recipe = load_recipe(config if config is not None else "small")
    return recipe, blob


def _check_resume(recipe: Recipe, blob: dict, stage: str) -> None:
    # through the recipe builder, so keys added since the checkpoint was written take their
    # defaults (the behaviour it was trained with) instead of counting as changed
    old = recipe_from_dict(blob["config"]["recipe"], source=blob["path"]).to_dict()
    new = recipe.to_dict()
    old[stage] = {k: v for k, v in old[stage].items() if k != "max_steps"}
    new[stage] = {k: v for k, v in new[stage].items() if k != "max_steps"}
    diff = first_difference(old, new)
    if diff:
        key, a, b = diff
        raise InputError(
            f"--resume: {blob['path']} was trained with {key} = {a!r}, the config says {b!r} "
            "(only max_steps may change on resume)"
        )


def _with_max_steps(recipe: Recipe, stage: str, max_steps: int | None) -> Recipe:
    if max_steps is None:
        return recipe
    if max_steps < 1:
        raise InputError(f"--max-steps must be >= 1, got {max_steps}")
    return dataclasses.replace(
        recipe, **{stage: dataclasses.replace(recipe.stage(stage), max_steps=max_steps)}
    )


def _rank_hashes(world: Dist, stage: _Stage) -> list[str]:
    mine = ckpt.state_sha256({n: ckpt.state_of(m) for n, m in stage.modules().items()})
    if not world.enabled:
        return [mine]
    hashes: list = [None] * world.world
    dist.all_gather_object(hashes, mine)
    if len(set(hashes)) != 1:
        raise RuntimeError(f"DDP ranks hold different weights: {hashes}")
    return hashes


def train_stage(
    stage: str,
    data_dir: str | Path,
    out_dir: str | Path,
    *,
    config: str | Path | None = None,
    max_steps: int | None = None,
    device: str = "cpu",
    resume: bool = False,
    vqvae: str | Path | None = None,
    wav2vec2: str | Path | None = None,
    progress: bool = True,
    body_model: str | Path | None = None,
) -> Path:
    """Train one stage; returns the checkpoint path (``out_dir/<stage>.pt``).

    config: a recipe name or path (default ``small``; on ``resume`` the checkpoint's own);
    vqvae: the VQ-VAE checkpoint (file or run folder) for the translator (default ``out_dir``);
    wav2vec2: a local wav2vec2 directory: train the face generator on the frozen wav2vec2.
    body_model: an SMPL-X model file (``SMPLX_NEUTRAL*.npz``) replacing the recipe's
    ``points.body_model`` (checked here, before any data is read).
    """
    if stage not in STAGES:
        raise InputError(f"unknown stage {stage!r} (one of {', '.join(STAGES)})")
    out_dir = Path(out_dir)
    recipe, blob = _resolve_recipe(stage, out_dir, config, resume)
    recipe = _with_max_steps(recipe, stage, max_steps)
    if body_model is not None:
        load_body_model(body_model)  # a missing or unusable file fails here, naming the file
        points = dataclasses.replace(recipe.model.points, body_model=str(body_model))
        recipe = dataclasses.replace(recipe, model=dataclasses.replace(recipe.model, points=points))
    if blob is not None:
        _check_resume(recipe, blob, stage)
    world = setup_distributed(device)
    previous = _sigterm_as_interrupt()
    try:
        return _train(stage, recipe, data_dir, out_dir, world, blob, vqvae, wav2vec2, progress)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if world.owns_group:
            dist.destroy_process_group()


def _sigterm_as_interrupt():
    """SIGTERM (a scheduler's stop, ``kill``) ends training like Ctrl-C: the steps done so far are
    saved for ``--resume``. Returns the previous handler (None off the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


def _train(stage, recipe, data_dir, out_dir, world, blob, vqvae, wav2vec2, progress) -> Path:
    t_cfg = recipe.stage(stage)
    torch.manual_seed(recipe.seed)  # identical initial weights on every rank
    data = scan_data(data_dir, recipe)
    out_dir.mkdir(parents=True, exist_ok=True)
    if stage == "vqvae":
        st: _Stage = VQVAEStage(recipe, data, world, out_dir)
    elif stage == "translator":
        st = TranslatorStage(recipe, data, world, out_dir, Path(vqvae) if vqvae else out_dir)
    else:
        st = FaceStage(recipe, data, world, out_dir, str(wav2vec2) if wav2vec2 else None)
    params = [p for p in st.net.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=t_cfg.lr, betas=(0.9, 0.999))
    step = 0
    if blob is not None:
        for name, m in st.modules().items():
            ckpt._load_state(m, blob["model"][name], blob["path"], name)
        opt.load_state_dict(blob["optimizer"])
        step = int(blob["step"])
        torch.set_rng_state(blob["rng"]["torch"])
    torch.manual_seed(recipe.seed * 1000 + world.rank + step)  # per-rank randomness from here on
    net = st.net
    if world.enabled:
        dev_ids = [world.device.index] if world.device.type == "cuda" else None
        net = DistributedDataParallel(st.net, device_ids=dev_ids, forward_sync_buffers=False)
    sampler = (
        DistributedSampler(st.train_set, world.world, world.rank, shuffle=True, seed=recipe.seed)
        if world.enabled
        else None
    )
    gen = torch.Generator().manual_seed(recipe.seed)
    walk = st.batch_sampler(world, recipe.seed)
    if walk is not None:
        sampler = walk
        loader = DataLoader(st.train_set, batch_sampler=walk, num_workers=0)
    else:
        loader = DataLoader(
            st.train_set,
            t_cfg.batch_size,
            shuffle=sampler is None,
            sampler=sampler,
            generator=gen,
            num_workers=0,
        )
    path = out_dir / f"{stage}.pt"
    config = st.config()
    if world.main:
        n_train = sum(p.numel() for p in params)
        print(
            f"[{stage}] {len(st.train_set)} windows of {st.train_set.window_frames} frames from "
            f"{len(data.train_takes)} takes ({len(data.speakers)} speaker(s)), {len(st.val_clips)} held-out "
            f"clips; {n_train / 1e6:.2f} M trained parameters; {world.world} process(es) on {world.device}; "
            f"recipe {recipe.source}; steps {step} -> {t_cfg.max_steps}; checkpoint {path}",
            flush=True,
        )
    metrics: dict[str, float] = dict(blob.get("metrics", {})) if blob else {}
    bar = tqdm(
        total=t_cfg.max_steps,
        initial=step,
        desc=stage,
        disable=not (progress and world.main),
        dynamic_ncols=True,
    )
    if step >= t_cfg.max_steps and world.main:
        print(f"[{stage}] {path} is already at step {step} >= max_steps {t_cfg.max_steps}", flush=True)
    t0 = time.monotonic()
    time_before = float(blob["metrics"].get("train_time_s", 0.0)) if blob else 0.0
    saved_step = step

    def save(hashes: list[str]) -> None:
        metrics["train_time_s"] = time_before + (time.monotonic() - t0)
        ckpt.save_checkpoint(
            path,
            stage=stage,
            config=config,
            models=st.modules(),
            optimizer=opt,
            step=step,
            metrics=metrics,
            ddp={"world_size": world.world, "param_sha256": hashes},
        )

    epoch = step // max(1, len(loader))
    try:
        while step < t_cfg.max_steps:
            if sampler is not None:
                sampler.set_epoch(epoch)
            for batch in loader:
                st.net.train()
                loss, parts = st.loss(net, _to(batch, world.device))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if t_cfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(params, t_cfg.grad_clip)
                opt.step()
                vals = torch.stack([loss.detach()] + [v.detach().float().reshape(()) for v in parts.values()])
                if world.enabled:
                    dist.all_reduce(vals)
                    vals /= world.world
                if not torch.isfinite(vals).all():
                    raise RuntimeError(f"{stage}: non-finite loss at step {step + 1}: {vals.tolist()}")
                step_metrics = dict(zip(["loss", *parts], vals.tolist()))
                st.after_step(step_metrics)
                step += 1
                metrics.update({f"train_{k}": v for k, v in step_metrics.items()})
                bar.set_postfix_str(st.fmt(step_metrics), refresh=False)
                bar.update(1)
                last = step >= t_cfg.max_steps
                if (t_cfg.val_every and step % t_cfg.val_every == 0) or last:
                    if world.main and st.val_clips:
                        st.net.eval()
                        val = st.validate()
                        metrics.update(val)
                        bar.write(f"[{stage}] step {step}: {st.fmt(val)}")
                    world.barrier()
                if step % t_cfg.checkpoint_every == 0 or last:
                    hashes = _rank_hashes(world, st)
                    if world.main:
                        save(hashes)
                    saved_step = step
                    world.barrier()
                if last:
                    break
            epoch += 1
    except KeyboardInterrupt:
        # One process: keep the steps done so far for --resume (DDP peers may be gone: no collectives).
        if not world.enabled and step > saved_step:
            save(_rank_hashes(world, st))
            bar.write(f"[{stage}] interrupted at step {step}; saved {path} (continue with --resume)")
        raise
    finally:
        bar.close()
    if world.main:
        print(f"[{stage}] {step} steps; checkpoint {path}", flush=True)
    return path
