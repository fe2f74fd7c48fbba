"""Stage 2, ``translator``: the retention translator on the frozen VQ-VAE's codes.

Ground-truth codes come from the trained VQ-VAE's encoder; L = CE + contrastive_weight * Eq. 5,
with p = time-average of the softmax-weighted codebook features of the logits, p+ =
time-average of the ground-truth code vectors, negatives from a ``FeatureQueue`` that never
offers a row its own take (clip id = take). Optionally (``translator.*`` keys, see
``TranslatorTrain``): previous-code inputs replaced by random codes, its own longer windows with
cold warm-up codes out of the loss, and the retention state carried across consecutive windows
(``TakeWalkSampler``). Validation is teacher-forced and free-running (``free_running_metrics``).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import torch
import torch.nn.functional as F

from speechact.errors import InputError
from speechact.model import checkpoint as ckpt
from speechact.model.body import layout
from speechact.model.features import mfcc_frames
from speechact.model.train.data import StageData, TakeWalkSampler, _crop, _strided, check_windows
from speechact.model.train.distributed import Dist
from speechact.model.train.stage import Stage, _common_config, _mean_dicts, stage_windows
from speechact.model.train_config import Recipe
from speechact.model.translator import (
    FeatureQueue,
    Translator,
    contrastive_loss,
    replace_codes,
    shift_codes,
    soft_code_features,
)
from speechact.model.vqvae import VQVAE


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
    return torch.where(rows.view(-1, *[1] * (a.dim() - 1)), a, b)  # rows (B,) -> (B, 1, ..., 1)


def _detached(state):
    """A stream state (tensor or tuple of tensors) cut from the graph (truncated backprop)."""
    return tuple(_detached(x) for x in state) if isinstance(state, tuple | list) else state.detach()


class TranslatorStage(Stage):
    """Stage 2: the retention translator on codes of the frozen VQ-VAE (cross-entropy + contrastive loss)."""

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
        self.train_set, self.val_clips = stage_windows(
            recipe, data, world, self.name, frames, stride, vq.cfg.w_m, **kw
        )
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
        """The translator."""
        return {"translator": self.tr}

    def batch_sampler(self, world, seed):
        """With ``translator.carry_state``: a ``TakeWalkSampler`` (consecutive windows per batch
        row), else None."""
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
        """Cross-entropy over the codes plus the contrastive term; with carry_state the retention
        state carried on from the rows' previous windows."""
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
        """Commit what this step queued: contrastive features into the queue, the carried state."""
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
            logits = self.tr(mfcc, spk, shift_codes(codes, self.tr.cfg.bos))  # (1, N, K); CE over (N, K)
            out.append(
                {
                    "val_ce": float(F.cross_entropy(logits.reshape(-1, logits.shape[-1]), codes.reshape(-1))),
                    "val_acc": float((logits.argmax(-1) == codes).float().mean()),
                    **free_running_metrics(self.tr, self.vq, mfcc, spk, codes, points),
                }
            )
        return _mean_dicts(out)

    def config(self):
        """The stage's checkpoint config: translator sizes, the VQ-VAE checkpoint and its codebook hash."""
        return {
            **_common_config(self.recipe, self.data, self.name),
            "w_m": self.vq.cfg.w_m,
            "points": self.point_set.to_dict(),
            "body_model": self.point_set.body_model,
            "translator": self.tr.cfg.to_dict(),
            "vqvae_checkpoint": self.vqvae_path,
            "vqvae_codebook_sha256": ckpt.tensor_sha256(self.vq.codebook),
        }
