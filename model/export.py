"""``speechact export``: a training run's checkpoints -> the streaming ONNX graphs + ``model.json``.

Input: a run folder with ``vqvae.pt`` (VQ-VAE + G_P), ``translator.pt`` and ``face.pt``
(``speechact.model.checkpoint``; they are checked to belong together: codebook hash, code
count, w_m, MFCC settings, point set, speakers). Output, a model directory:

==========================  ====================================================================
``translator_step.onnx``    mfcc_window (1, w_m, F) raw MFCC, speaker (1,) int64, prev_code (1,)
                            int64, state (1, layers, heads, d + 1, dv + 1), cos, sin
                            (1, d / 2) -> logits (1, K), new_state. The MFCC normalisation is
                            inside. All shapes static.
``decoder_step.onnx``       codes (1, n) int64, cache (1, S) -> points (1, n * w_m, P, 3) m,
                            new_cache. n = 1 when streaming; any n from a zero cache is the
                            parallel decoder (offline generation calls it with long pieces).
``gp.onnx``                 points (1, T, P, 3) -> poses (1, T, 165) axis-angle, trans (1, T, 3).
``face_step.onnx``          mfcc (1, T, F) raw MFCC, speaker (1,), cache (1, S_f) -> jaw (1, T, 3),
                            expressions (1, T, 100), new_cache.
``model.json``              ``speechact.model.runtime.ModelMeta``: sizes, w_m, MFCC settings,
                            speakers, point set, body model, state/cache shapes, rotary settings,
                            export format version, each graph's file, size and SHA-256.
==========================  ====================================================================

Only the time axis (n, T) of the last three graphs is symbolic; everything else, state and
caches included, has a fixed shape. ONNX opset 18 (torch's dynamo exporter), real-valued rotary
phases as inputs (onnxruntime has no complex numbers), weights inside the files (no external data).

``fp16=True`` stores the weight matrices as float16 (half the size) with a Cast to float32 in
front: onnxruntime folds the casts when it loads the graph, so the arithmetic stays float32 and
only the weights are rounded.

The directory is written atomically: into a temporary folder beside ``out``, checked (every
graph loads in onnxruntime, and a short synthetic clip through ``OnnxRunner`` matches
``TorchRunner``), then renamed into place; an existing model directory there is replaced.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import math
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from speechact import __version__
from speechact.errors import InputError
from speechact.model import checkpoint as ckpt
from speechact.model.body import layout
from speechact.model.body.points import PointSet
from speechact.model.features import SAMPLE_RATE_HZ, MfccConfig
from speechact.model.fileio import atomic_write_json
from speechact.model.runtime import (
    EXPORT_FORMAT,
    EXPORT_FORMAT_VERSION,
    GRAPH_INPUTS,
    GRAPH_OUTPUTS,
    GRAPHS,
    METADATA_FILE,
    OnnxRunner,
    TorchRunner,
    file_sha256,
    generate_offline,
)
from speechact.model.translator import Translator, TranslatorStep

__all__ = [
    "DecoderStepGraph",
    "FaceStepGraph",
    "GPGraph",
    "ModelBundle",
    "OPSET",
    "export_model",
    "load_bundle",
    "metadata",
]

OPSET = 18
# fp32 export: OnnxRunner must match TorchRunner on the check clip to this (max abs difference).
VERIFY_TOLERANCE = 1e-3
VERIFY_SECONDS = 3.0
# fp16 export: tensors with fewer elements (biases, norms, statistics) stay float32.
FP16_MIN_ELEMENTS = 256
FP16_MAX_ABS = 60000.0  # float16 tops out at 65504


@dataclass
class ModelBundle:
    """The trained modules of a run folder (eval mode) and what they were trained with."""

    checkpoint_dir: Path
    translator: Translator
    vqvae: nn.Module
    gp: nn.Module
    face: nn.Module
    point_set: PointSet
    features: MfccConfig
    speakers: list[list]
    w_m: int
    blobs: dict[str, dict]


def _mismatch(path: str, key: str, mine, other_path: str, other_key: str, theirs) -> InputError:
    return InputError(
        f"{path}: {key} = {mine!r}, but {other_path} has {other_key} = {theirs!r}: "
        "these checkpoints were not trained together"
    )


def load_bundle(checkpoint_dir: str | Path) -> ModelBundle:
    """Load ``vqvae.pt``, ``translator.pt`` and ``face.pt`` of a run folder and check they fit."""
    run = Path(checkpoint_dir)
    if not run.is_dir():
        raise InputError(f"{run}: checkpoint folder not found (the --out folder of `speechact train`)")
    blobs = {}
    for stage in ckpt.STAGES:
        path = run / f"{stage}.pt"
        if not path.is_file():
            raise InputError(
                f"{path}: missing: export needs all three stages (speechact train {stage} --out {run})"
            )
        blobs[stage] = ckpt.load_checkpoint(path, stage)
    bv, bt, bf = blobs["vqvae"], blobs["translator"], blobs["face"]
    for b in (bv, bt, bf):
        for key in ("features", "speakers", "w_m"):
            if key not in b["config"]:
                raise InputError(f"{b['path']}: checkpoint config has no key {key!r}")
    vq, gp, point_set = ckpt.build_vqvae(bv)
    translator = ckpt.build_translator(bt)
    face = ckpt.build_face(bf)
    pv, pt, pf = bv["path"], bt["path"], bf["path"]
    tc, vc = translator.cfg, vq.cfg
    if tc.num_codes != vc.num_codes:
        raise _mismatch(pt, "translator.num_codes", tc.num_codes, pv, "vqvae.num_codes", vc.num_codes)
    want_sha = bt["config"].get("vqvae_codebook_sha256")
    if want_sha is not None and want_sha != ckpt.tensor_sha256(vq.codebook):
        raise InputError(
            f"{pt}: key 'vqvae_codebook_sha256' does not match the codebook in {pv}: the translator was "
            "trained on another VQ-VAE (train it again with this one)"
        )
    for b in (bt, bf):
        if b["config"]["w_m"] != vc.w_m:
            raise _mismatch(b["path"], "w_m", b["config"]["w_m"], pv, "vqvae.w_m", vc.w_m)
    if tc.w_m != vc.w_m:
        raise _mismatch(pt, "translator.w_m", tc.w_m, pv, "vqvae.w_m", vc.w_m)
    if bt["config"]["features"] != bf["config"]["features"]:
        raise _mismatch(pt, "features", bt["config"]["features"], pf, "features", bf["config"]["features"])
    features = MfccConfig.from_dict(bt["config"]["features"], source=f"{pt}: features")
    if tc.mfcc_dim != features.n_mfcc:
        raise InputError(f"{pt}: translator.mfcc_dim = {tc.mfcc_dim} but features.n_mfcc = {features.n_mfcc}")
    # the runtime's feature stream: the MFCC, plus the onset channel when the translator takes it
    # (the face uses the first n_mfcc values of each frame)
    features = dataclasses.replace(features, onset=tc.onset)
    if face.cfg.encoder != "mfcc":
        raise InputError(
            f"{pf}: face.encoder is {face.cfg.encoder!r}, which runs offline only; the streaming export "
            "needs the causal MFCC face (speechact train face without --wav2vec2)"
        )
    if face.cfg.mfcc_dim != features.n_mfcc:
        raise InputError(f"{pf}: face.mfcc_dim = {face.cfg.mfcc_dim} but features.n_mfcc = {features.n_mfcc}")
    speakers = [list(s) for s in bt["config"]["speakers"]]
    if [list(s) for s in bf["config"]["speakers"]] != speakers:
        raise _mismatch(pt, "speakers", speakers, pf, "speakers", bf["config"]["speakers"])
    if len(speakers) != tc.num_speakers:
        raise InputError(
            f"{pt}: 'speakers' lists {len(speakers)} but translator.num_speakers = {tc.num_speakers}"
        )
    if face.cfg.num_speakers != tc.num_speakers:
        raise _mismatch(
            pf, "face.num_speakers", face.cfg.num_speakers, pt, "translator.num_speakers", tc.num_speakers
        )
    if "points" in bt["config"] and bt["config"]["points"] != point_set.to_dict():
        raise InputError(f"{pt}: key 'points' differs from the point set of {pv}")
    if gp.cfg.num_points != vc.num_points or point_set.num_points != vc.num_points:
        raise InputError(
            f"{pv}: vqvae.num_points = {vc.num_points}, gp.num_points = {gp.cfg.num_points}, the point "
            f"set has {point_set.num_points}: they must agree"
        )
    return ModelBundle(run, translator, vq, gp, face, point_set, features, speakers, vc.w_m, blobs)


def metadata(bundle: ModelBundle, graphs: dict | None = None, weights_dtype: str = "float32") -> dict:
    """The ``model.json`` dict of a bundle (``graphs``: name -> {file, bytes, sha256})."""
    ret = bundle.translator.cfg.retention
    tc = bundle.translator.cfg
    return {
        "format": EXPORT_FORMAT,
        "format_version": EXPORT_FORMAT_VERSION,
        "created_by": f"speechact {__version__}",
        "fps": layout.MOTION_FPS,
        "sample_rate_hz": SAMPLE_RATE_HZ,
        "w_m": bundle.w_m,
        "features": bundle.features.to_dict(),
        "speakers": bundle.speakers,
        "num_codes": tc.num_codes,
        "code_dim": bundle.vqvae.cfg.code_dim,
        "num_points": bundle.point_set.num_points,
        "points": bundle.point_set.to_dict(),
        "body_model": bundle.point_set.body_model,
        "translator": {
            "bos": tc.bos,
            "num_speakers": tc.num_speakers,
            "state_shape": list(ret.state_shape(1)),
            "rotary_base": float(ret.rotary_base),
            "head_dim": ret.head_dim,
            "audio_encoder": tc.audio_encoder,
            "encoder_cache_size": int(bundle.translator.encoder_cache_size),
            "lookahead_windows": tc.lookahead_windows,
            "config": tc.to_dict(),
        },
        "decoder": {
            "cache_size": int(bundle.vqvae.cache_size),
            "receptive_field_codes": int(bundle.vqvae.receptive_field_codes),
            "vqvae": bundle.vqvae.cfg.to_dict(),
            "gp": bundle.gp.cfg.to_dict(),
        },
        "face": {"cache_size": int(bundle.face.cache_size), "config": bundle.face.cfg.to_dict()},
        "weights_dtype": weights_dtype,
        "opset": OPSET,
        "graphs": graphs or {},
        "source": {
            "checkpoint_dir": str(bundle.checkpoint_dir),
            **{f"{s}_step": int(b["step"]) for s, b in bundle.blobs.items()},
            "vqvae_codebook_sha256": ckpt.tensor_sha256(bundle.vqvae.codebook),
        },
    }


# ---------------------------------------------------------------------------------------------
# export wrappers: one module per graph, plain tensors in and out


class DecoderStepGraph(nn.Module):
    """codes (1, n) int64, cache (1, S) -> points (1, n * w_m, P, 3), new cache (``VQVAE.decode_step``)."""

    def __init__(self, vqvae: nn.Module) -> None:
        super().__init__()
        self.vqvae = vqvae

    def forward(self, codes: torch.Tensor, cache: torch.Tensor):
        """See the class docstring."""
        return self.vqvae.decode_step(self.vqvae.embed(codes), cache)


class GPGraph(nn.Module):
    """points (1, T, P, 3) -> poses (1, T, 165), trans (1, T, 3)."""

    def __init__(self, gp: nn.Module) -> None:
        super().__init__()
        self.gp = gp

    def forward(self, points: torch.Tensor):
        """See the class docstring."""
        out = self.gp(points)
        return out["poses"], out["trans"]


class FaceStepGraph(nn.Module):
    """mfcc (1, T, F), speaker (1,), cache (1, S_f) -> jaw (1, T, 3), expressions (1, T, 100), new cache."""

    def __init__(self, face: nn.Module) -> None:
        super().__init__()
        self.face = face

    def forward(self, mfcc: torch.Tensor, speaker: torch.Tensor, cache: torch.Tensor):
        """See the class docstring."""
        return self.face.step(mfcc, speaker, cache)


def _graphs(bundle: ModelBundle) -> dict[str, tuple[nn.Module, tuple, dict | None]]:
    """name -> (module, example inputs, dynamic shapes)."""
    w_m, p, f = bundle.w_m, bundle.point_set.num_points, bundle.features.n_mfcc
    # Examples with 2 windows: torch.export would specialise a size-1 axis to the constant 1.
    n = torch.export.Dim("codes", min=1, max=1 << 20)
    t = torch.export.Dim("frames", min=1, max=1 << 22)
    tr = TranslatorStep(bundle.translator)
    return {
        "translator_step": (tr, tr.example_inputs(batch=1), None),
        "decoder_step": (
            DecoderStepGraph(bundle.vqvae),
            (torch.zeros(1, 2, dtype=torch.long), bundle.vqvae.init_cache(1)),
            {"codes": {1: n}, "cache": None},
        ),
        "gp": (GPGraph(bundle.gp), (torch.zeros(1, 2 * w_m, p, 3),), {"points": {1: t}}),
        "face_step": (
            FaceStepGraph(bundle.face),
            (torch.zeros(1, 2 * w_m, f), torch.zeros(1, dtype=torch.long), bundle.face.init_cache(1)),
            {"mfcc": {1: t}, "speaker": None, "cache": None},
        ),
    }


def _export_graph(name: str, module: nn.Module, args: tuple, dynamic: dict | None, path: Path) -> None:
    module.eval()
    sink = io.StringIO()
    # The exporter logs a warning per optional op library it does not find (torchvision).
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(sink), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module,
                args,
                str(path),
                # the translator step names its own (with the conv encoder's cache)
                input_names=list(getattr(module, "input_names", GRAPH_INPUTS[name])),
                output_names=list(getattr(module, "output_names", GRAPH_OUTPUTS[name])),
                opset_version=OPSET,
                dynamo=True,
                dynamic_shapes=dynamic,
                external_data=False,
                verbose=False,
            )
    except Exception as e:
        log = " ".join(sink.getvalue().split())[-300:]
        raise RuntimeError(f"ONNX export of {name} failed: {type(e).__name__}: {e} {log}") from e
    finally:
        logger.setLevel(level)


def _fp16_weights(path: Path) -> None:
    """Store the large float32 initializers of an ONNX file as float16 behind a Cast (in place)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model = onnx.load(str(path))
    g = model.graph
    casts = []
    for init in list(g.initializer):
        if init.data_type != TensorProto.FLOAT:
            continue
        arr = numpy_helper.to_array(init)
        if arr.size < FP16_MIN_ELEMENTS or not np.all(np.abs(arr) <= FP16_MAX_ABS):
            continue
        half = numpy_helper.from_array(arr.astype(np.float16), f"{init.name}__fp16")
        g.initializer.remove(init)
        g.initializer.append(half)
        casts.append(
            helper.make_node(
                "Cast", [half.name], [init.name], to=TensorProto.FLOAT, name=f"{init.name}__cast"
            )
        )
    for node in reversed(casts):
        g.node.insert(0, node)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def _check_clip(seconds: float = VERIFY_SECONDS) -> np.ndarray:
    """Deterministic speech-like test audio: a gliding harmonic tone with a syllable envelope + noise."""
    t = np.arange(int(seconds * SAMPLE_RATE_HZ)) / SAMPLE_RATE_HZ
    f0 = 120.0 + 40.0 * np.sin(2 * np.pi * 0.7 * t)
    phase = 2 * np.pi * np.cumsum(f0) / SAMPLE_RATE_HZ
    voice = sum(np.sin(k * phase) / k for k in range(1, 8))
    envelope = 0.5 + 0.5 * np.sin(2 * np.pi * 4.0 * t)
    noise = np.random.default_rng(0).standard_normal(t.shape[0])
    return (0.1 * envelope * voice + 0.01 * noise).astype(np.float32)


def _max_diff(a: dict, b: dict) -> float:
    return float(max(np.abs(a[k] - b[k]).max() for k in ("poses", "trans", "expressions")))


def _prepare_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not (out / METADATA_FILE).is_file():
        raise InputError(
            f"{out}: exists, is not empty and is not a model directory (no {METADATA_FILE}); not replacing it"
        )


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _install(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``, replacing an existing model directory there."""
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp made it 0700
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.rmdir(old)
        os.rename(out, old)
        try:
            os.rename(tmp, out)
        except BaseException:
            os.rename(old, out)
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, out)


def export_model(
    checkpoint_dir: str | Path,
    out_dir: str | Path,
    *,
    fp16: bool = False,
    verify: bool = True,
    progress: bool = True,
    hold=None,
) -> dict:
    """Export a run folder to a model directory (see the module docstring). Returns a summary:
    ``out``, ``bytes`` per graph and in all, ``weights_dtype``, ``verify_max_abs_diff`` (None
    when not verified). ``hold``: a ``CodeHold`` written as the model's default decoding
    (``decoding`` in model.json); the check compares the graphs without it."""
    from tqdm import tqdm

    from speechact.model.runtime import CodeHold

    out = Path(out_dir)
    _prepare_out(out)
    bundle = load_bundle(checkpoint_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        graphs = {}
        items = _graphs(bundle)
        for name, (module, args, dynamic) in tqdm(
            items.items(), desc="export", unit="graph", disable=not progress
        ):
            path = tmp / GRAPHS[name]
            _export_graph(name, module, args, dynamic, path)
            if fp16:
                _fp16_weights(path)
            graphs[name] = {"file": path.name, "bytes": path.stat().st_size, "sha256": file_sha256(path)}
        meta = metadata(bundle, graphs, "float16" if fp16 else "float32")
        if hold is not None and hold.active:
            meta["decoding"] = {"hold_bias": float(hold.bias), "hold_repeats": int(hold.repeats)}
        atomic_write_json(tmp / METADATA_FILE, meta)
        os.chmod(tmp / METADATA_FILE, 0o666 & ~_umask())
        diff = None
        if verify:
            clip = _check_clip()
            ref = generate_offline(TorchRunner(None, bundle=bundle), clip, hold=CodeHold())
            got = generate_offline(OnnxRunner(tmp), clip, hold=CodeHold())
            diff = _max_diff(ref, got)
            codes_agree = bool(np.array_equal(ref["codes"], got["codes"]))
            if not fp16 and (diff > VERIFY_TOLERANCE or not codes_agree):
                raise RuntimeError(
                    f"export check failed: onnxruntime differs from torch by {diff:.3g} (tolerance "
                    f"{VERIFY_TOLERANCE:g}; codes agree: {codes_agree}); nothing was written"
                )
        _install(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    sizes = {name: g["bytes"] for name, g in graphs.items()}
    return {
        "out": str(out),
        "bytes": sizes,
        "total_bytes": int(sum(sizes.values())),
        "weights_dtype": meta["weights_dtype"],
        "verify_max_abs_diff": diff,
    }


# ---------------------------------------------------------------------------------------------
# randomly initialised run folders, for tests and speed benchmarks


def write_random_checkpoints(
    run_dir: str | Path,
    model: str | Path = "tiny",
    speakers: tuple[tuple[int, str], ...] = ((2, "scott"), (4, "lawrence")),
    seed: int = 0,
) -> Path:
    """Write ``vqvae.pt``, ``translator.pt`` and ``face.pt`` of randomly initialised models.

    model: a model-size config (``config/model/<name>.yaml``: tiny, small, paper) or a path.
    The checkpoints have the format ``speechact train`` writes, with plausible normalisation
    statistics (MFCC of a synthetic clip, the body's rest-pose points) and output heads scaled
    up so that the motion varies with the audio. Not a trained model: for parity tests and speed
    benchmarks only.
    """
    import yaml

    from speechact.model.body.models import load_body_model
    from speechact.model.body.points import hybrid_points, make_point_set
    from speechact.model.face import FaceGenerator
    from speechact.model.features import mfcc_frames
    from speechact.model.gp import PointsToSMPLX
    from speechact.model.train_config import model_config_from_dict, resolve_config_path
    from speechact.model.vqvae import VQVAE

    path = resolve_config_path(model, "model")
    mc = model_config_from_dict(yaml.safe_load(path.read_text()), str(path)).with_speakers(len(speakers))
    torch.manual_seed(seed)
    body = load_body_model(mc.points.body_model)
    point_set = make_point_set(body, mc.points.num_surface)
    vq, gp = VQVAE(mc.vqvae), PointsToSMPLX(mc.gp)
    translator, face = Translator(mc.translator), FaceGenerator(mc.face)
    rest = hybrid_points(body, point_set, np.zeros((1, layout.POSE_DIM)), np.zeros((1, 3)), np.zeros(10))
    with torch.no_grad():
        vq.point_mean.copy_(torch.from_numpy(rest.reshape(-1)))
        vq.point_std.fill_(0.05)
        gp.set_normalization(vq.point_mean, vq.point_std, 0.0)
        # Default inits shrink the signal through the decoder's ~10 convolutions (the points
        # would barely move with the codes): a slightly expanding init makes them move by
        # ~0.2 std, and larger output heads turn that into ~0.04 rad of pose variation.
        for conv in vq.decoder.modules():
            if isinstance(conv, nn.Conv1d):
                nn.init.normal_(conv.weight, std=1.5 / math.sqrt(conv.in_channels * conv.kernel_size[0]))
        nn.init.normal_(gp.out.weight, std=0.2)
        nn.init.normal_(face.head2.weight, std=0.02)
    feats = mfcc_frames(_check_clip(), dataclasses.replace(mc.features, onset=mc.translator.onset))
    feats_t = torch.from_numpy(feats)
    translator.set_mfcc_stats(feats_t.mean(0), feats_t.std(0).clamp(min=1e-3))
    mfcc = feats_t[:, : mc.features.n_mfcc]
    face.set_normalization(mfcc, torch.zeros(1, layout.JAW_DIM), torch.zeros(1, layout.EXPRESSION_DIM))
    common = {
        "speakers": [list(s) for s in speakers],
        "fps": layout.MOTION_FPS,
        "w_m": mc.vqvae.w_m,
        "features": mc.features.to_dict(),
        "random_init": True,
        "model_config": str(path),
    }
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    shared = {"points": point_set.to_dict(), "body_model": point_set.body_model}
    ckpt.save_checkpoint(
        run / "vqvae.pt",
        stage="vqvae",
        config={**common, **shared, "vqvae": mc.vqvae.to_dict(), "gp": mc.gp.to_dict()},
        models={"vqvae": vq, "gp": gp},
        optimizer=None,
        step=0,
        metrics={},
    )
    ckpt.save_checkpoint(
        run / "translator.pt",
        stage="translator",
        config={
            **common,
            **shared,
            "translator": mc.translator.to_dict(),
            "vqvae_checkpoint": str(run / "vqvae.pt"),
            "vqvae_codebook_sha256": ckpt.tensor_sha256(vq.codebook),
        },
        models={"translator": translator},
        optimizer=None,
        step=0,
        metrics={},
    )
    ckpt.save_checkpoint(
        run / "face.pt",
        stage="face",
        config={**common, "face": mc.face.to_dict()},
        models={"face": face},
        optimizer=None,
        step=0,
        metrics={},
    )
    return run
