"""Checkpoints: one file per training stage, carrying everything needed to rebuild the model.

A training run's folder (``--out``) holds, per stage ``vqvae`` | ``translator`` | ``face``:

- ``<stage>.pt``: ``torch.save`` of a plain dict (tensors, dicts, lists, str, int, float, bool
  only), so it loads with ``torch.load(weights_only=True)``: nothing is unpickled;
- ``<stage>.json``: the same ``config``, ``step`` and ``metrics`` as readable JSON.

Both are written atomically (temporary name, then rename). The ``.pt`` dict:

==================  ===========================================================================
``format``          ``"speechact-checkpoint"``
``format_version``  ``1``
``stage``           ``"vqvae"`` | ``"translator"`` | ``"face"``
``config``          see below (JSON-able)
``model``           {module name: state dict}: ``vqvae`` and ``gp`` (vqvae stage),
                    ``translator``, or ``face`` (without the frozen wav2vec2 weights)
``optimizer``       Adam state dict (for ``--resume``)
``step``            optimiser steps done
``metrics``         last training losses and validation metrics (floats)
``rng``             {"torch": CPU RNG state} (for ``--resume``)
``ddp``             {"world_size": K, "param_sha256": [one hash of the full state per rank]}
==================  ===========================================================================

``config`` keys: ``recipe`` (the whole ``Recipe.to_dict()``: model sizes, data windows, every
stage's settings, seed), ``recipe_source`` (its file), ``speakers`` ([[id, name], ...] in
speaker-index order: index i of a speaker embedding is ``speakers[i]``), ``fps`` (30),
``w_m``, ``features`` (``MfccConfig.to_dict()``), ``points`` (``PointSet.to_dict()``: body
model, surface vertex indices, keypoint names), ``body_model``, the stage's own network config
(``vqvae`` + ``gp``, ``translator``, or ``face``: the exact dataclass fields), ``data_dir``;
the translator's also ``vqvae_checkpoint`` (path) and ``vqvae_codebook_sha256``, so a runner can
check that the translator and decoder belong together.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from speechact.errors import InputError
from speechact.model.fileio import atomic_path, atomic_write_json

FORMAT = "speechact-checkpoint"
FORMAT_VERSION = 1
STAGES = ("vqvae", "translator", "face")


def state_of(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The state to save of a module (``persistent_state_dict`` when it has one), on the CPU."""
    get = getattr(module, "persistent_state_dict", None)
    sd = get() if callable(get) else module.state_dict()
    return {k: v.detach().cpu().clone() for k, v in sd.items()}


def state_sha256(states: dict[str, dict[str, torch.Tensor]]) -> str:
    """A hash of every tensor's name, dtype, shape and bytes, in sorted order."""
    h = hashlib.sha256()
    for name in sorted(states):
        for key in sorted(states[name]):
            t = states[name][key].detach().cpu().contiguous()
            h.update(f"{name}.{key}:{t.dtype}:{tuple(t.shape)};".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def tensor_sha256(t: torch.Tensor) -> str:
    """SHA-256 (hex) of ``t``'s values as contiguous float32 (dtype and device do not matter)."""
    return hashlib.sha256(t.detach().cpu().contiguous().to(torch.float32).numpy().tobytes()).hexdigest()


def stage_path(path: str | Path, stage: str) -> Path:
    """``path`` itself if it is a file, else ``path/<stage>.pt``."""
    p = Path(path)
    return p if p.is_file() or p.suffix == ".pt" else p / f"{stage}.pt"


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return x


def save_checkpoint(
    path: str | Path,
    *,
    stage: str,
    config: dict,
    models: dict[str, torch.nn.Module],
    optimizer: torch.optim.Optimizer | None,
    step: int,
    metrics: dict[str, float],
    ddp: dict | None = None,
) -> Path:
    """Write ``path`` (``<stage>.pt``) and its ``.json`` sidecar atomically; see the module docstring."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}")
    path = Path(path)
    config = _jsonable(config)
    metrics = {k: float(v) for k, v in metrics.items()}
    blob = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "stage": stage,
        "config": config,
        "model": {name: state_of(m) for name, m in models.items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else {},
        "step": int(step),
        "metrics": metrics,
        "rng": {"torch": torch.get_rng_state()},
        "ddp": _jsonable(ddp or {"world_size": 1, "param_sha256": []}),
    }
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)  # atomic_path gives it the umask's mode (mkstemp made it 0600)
    side = {k: blob[k] for k in ("format", "format_version", "stage", "config", "step", "metrics", "ddp")}
    atomic_write_json(path.with_suffix(".json"), side)
    return path


def load_checkpoint(
    path: str | Path, stage: str | None = None, map_location: str | torch.device = "cpu"
) -> dict:
    """Load and check a checkpoint (a ``.pt`` file, or a run folder + ``stage``), ``weights_only``."""
    if stage is not None:
        path = stage_path(path, stage)
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint not found")
    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise InputError(
            f"{path}: not a readable checkpoint ({type(e).__name__}: {str(e).splitlines()[0]})"
        ) from e
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise InputError(f"{path}: not a speechact checkpoint (key 'format' is not {FORMAT!r})")
    if blob.get("format_version") != FORMAT_VERSION:
        raise InputError(
            f"{path}: checkpoint format_version {blob.get('format_version')!r}, "
            f"this speechact reads {FORMAT_VERSION}"
        )
    if stage is not None and blob.get("stage") != stage:
        raise InputError(f"{path}: a {blob.get('stage')!r} checkpoint, expected {stage!r}")
    for key in ("config", "model", "step"):
        if key not in blob:
            raise InputError(f"{path}: checkpoint has no {key!r}")
    blob["path"] = str(path)
    return blob


def _load_state(module: torch.nn.Module, state: dict, path: str, name: str) -> None:
    load = getattr(module, "load_persistent_state_dict", None)
    try:
        if callable(load):
            load(state)
        else:
            module.load_state_dict(state)
    except (RuntimeError, InputError) as e:
        raise InputError(
            f"{path}: weights of {name!r} do not fit its config ({str(e).splitlines()[0]})"
        ) from e


def build_vqvae(blob: dict):
    """(VQVAE, PointsToSMPLX, PointSet) from a vqvae checkpoint, in eval mode."""
    from speechact.model.body.points import PointSet
    from speechact.model.gp import GPConfig, PointsToSMPLX
    from speechact.model.vqvae import VQVAE, VQVAEConfig

    cfg = blob["config"]
    vq = VQVAE(VQVAEConfig(**cfg["vqvae"]))
    gp = PointsToSMPLX(GPConfig(**cfg["gp"]))
    _load_state(vq, blob["model"]["vqvae"], blob["path"], "vqvae")
    _load_state(gp, blob["model"]["gp"], blob["path"], "gp")
    return vq.eval(), gp.eval(), PointSet.from_dict(cfg["points"])


def build_translator(blob: dict):
    """Translator from a translator checkpoint, in eval mode."""
    from speechact.model.translator import Translator, TranslatorConfig

    t = Translator(TranslatorConfig.from_dict(blob["config"]["translator"], source=blob["path"]))
    _load_state(t, blob["model"]["translator"], blob["path"], "translator")
    return t.eval()


def build_face(blob: dict, wav2vec2_dir: str | Path | None = None):
    """FaceGenerator from a face checkpoint, in eval mode. A wav2vec2 face model reloads the frozen
    encoder from ``wav2vec2_dir`` (default: the directory recorded at training time)."""
    import dataclasses

    from speechact.model.face import FaceConfig, FaceGenerator

    cfg = FaceConfig(**blob["config"]["face"])
    if wav2vec2_dir is not None and cfg.encoder == "wav2vec2":
        cfg = dataclasses.replace(cfg, wav2vec2_dir=str(wav2vec2_dir))
    f = FaceGenerator(cfg)
    _load_state(f, blob["model"]["face"], blob["path"], "face")
    return f.eval()


def read_sidecar(path: str | Path) -> dict:
    """The ``.json`` sidecar of a checkpoint (config, step, metrics) without loading weights."""
    p = Path(path).with_suffix(".json")
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"{p}: cannot read checkpoint sidecar ({e})") from e
