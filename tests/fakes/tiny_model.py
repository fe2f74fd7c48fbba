"""A tiny, randomly initialised SpeechAct run folder and its exported model directory, built once
per test session (``speechact export`` through the CLI) and shared by the runtime, export,
generate and stream tests. Random weights are enough for parity and plumbing tests."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

SPEAKERS = ((2, "scott"), (4, "lawrence"))


@dataclass(frozen=True)
class TinyModel:
    run_dir: Path  # vqvae.pt, translator.pt, face.pt
    model_dir: Path  # exported: four .onnx graphs + model.json


def tiny_model(tmp_path_factory) -> TinyModel:
    """The session's tiny model (built on first use, then reused from the session's temp dir)."""
    base = tmp_path_factory.getbasetemp() / "speechact-tiny-model"
    run_dir, model_dir = base / "run", base / "model"
    if not (model_dir / "model.json").is_file():
        from speechact.driver.cli import main
        from speechact.model.export import write_random_checkpoints

        write_random_checkpoints(run_dir, "tiny", speakers=SPEAKERS, seed=0)
        rc = main(["export", "--checkpoint", str(run_dir), "--out", str(model_dir), "--quiet"])
        assert rc == 0, "speechact export of the tiny model failed"
    return TinyModel(run_dir, model_dir)


def tiny_conv_model(tmp_path_factory, lookahead_windows: int = 0) -> TinyModel:
    """The tiny model with the conv audio encoder and the onset channel (issue 16.1), optionally
    with a lookahead (16.5): built once per session and setting, like ``tiny_model``."""
    base = tmp_path_factory.getbasetemp() / f"speechact-tiny-conv-model-{lookahead_windows}"
    run_dir, model_dir = base / "run", base / "model"
    if not (model_dir / "model.json").is_file():
        import yaml

        from speechact.model.export import export_model, write_random_checkpoints
        from speechact.model.train_config import resolve_config_path

        cfg = yaml.safe_load(resolve_config_path("tiny", "model").read_text())
        cfg["translator"].update(
            audio_encoder="conv",
            encoder_width=24,
            encoder_blocks=2,
            onset=True,
            lookahead_windows=lookahead_windows,
        )
        base.mkdir(parents=True, exist_ok=True)
        (base / "model.yaml").write_text(yaml.safe_dump(cfg))
        write_random_checkpoints(run_dir, base / "model.yaml", speakers=SPEAKERS, seed=0)
        # the export's own torch = onnxruntime check once (the runtime tests compare them too)
        export_model(run_dir, model_dir, progress=False, verify=lookahead_windows == 0)
    return TinyModel(run_dir, model_dir)
