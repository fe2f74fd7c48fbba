"""The training loop shared by the three stages: recipe and resume checks, the optimiser, DDP,
validation, checkpoints (``train_stage``).
"""

from __future__ import annotations

import dataclasses
import signal
import threading
import time
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from speechact.errors import InputError
from speechact.model import checkpoint as ckpt
from speechact.model.body.models import load_body_model
from speechact.model.train.data import _to, scan_data
from speechact.model.train.distributed import Dist, setup_distributed
from speechact.model.train.face_stage import FaceStage
from speechact.model.train.stage import Stage
from speechact.model.train.translator_stage import TranslatorStage
from speechact.model.train.vqvae_stage import VQVAEStage
from speechact.model.train_config import STAGES, Recipe, first_difference, load_recipe, recipe_from_dict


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


def _rank_hashes(world: Dist, stage: Stage) -> list[str]:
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
        st: Stage = VQVAEStage(recipe, data, world, out_dir)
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
