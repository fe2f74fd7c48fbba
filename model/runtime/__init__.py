"""The streaming runtime: exported SpeechAct graphs on live audio, NumPy + onnxruntime only.

One job per module, from the bottom up (every name is re-exported here, so
``from speechact.model.runtime import X`` is the import to use):

- ``metadata``: ``ModelMeta``, the validated ``model.json`` of an exported model directory
  (written by ``speechact export``), the graph names and files, the bundled model's folder.
- ``decoding``: code choice per window (``sample_code``: argmax or seeded sampling) and the
  rotary phases (``rotary_cos_sin``, float64 on the host).
- ``runner``: the ``Runner`` interface (batch 1, NumPy in and out), ``OnnxRunner`` (the four
  ONNX graphs in onnxruntime) and ``open_runner(path)``; ``TorchRunner`` (the same steps on a
  training run's torch modules) lives in ``speechact.model.torch_runner`` and is loaded only on
  request, so this package never imports torch.
- ``stages``: the set-up the two paths below share (voice-activity detector, idle stage, the
  silence that completes the last window).
- ``engine``: ``MotionEngine(runner)``, ``push(samples) -> list[MotionFrame]``, ``flush()``,
  ``reset(seed)``: constant work per 133 ms code window, whatever the stream's length.
- ``generate``: ``generate_offline(model, samples)``, a whole clip, equal to streaming it.
- ``baselines``: ``decode_random_codes(model_dir, frames, seed=...)``, uniform random codes
  through the decoder and G_P (the evaluation's random-codes baseline).
"""

from __future__ import annotations

from speechact.model.runtime.baselines import decode_random_codes
from speechact.model.runtime.decoding import CodeHold, check_hold, hold_override, rotary_cos_sin, sample_code
from speechact.model.runtime.engine import ANALYSIS_MODES, STAGES, MotionEngine, TimeSeries
from speechact.model.runtime.generate import OFFLINE_PIECE_WINDOWS, generate_offline
from speechact.model.runtime.metadata import (
    AUDIO_ENCODERS,
    CONV_TRANSLATOR_INPUTS,
    CONV_TRANSLATOR_OUTPUTS,
    DEFAULT_MODEL_DIR,
    EXPORT_FORMAT,
    EXPORT_FORMAT_VERSION,
    GRAPH_INPUTS,
    GRAPH_OUTPUTS,
    GRAPHS,
    MAX_LOOKAHEAD_WINDOWS,
    METADATA_FILE,
    ModelMeta,
    default_model_dir,
    file_sha256,
    resolve_speaker,
)
from speechact.model.runtime.runner import OnnxRunner, Runner, _zeros_state, open_runner
from speechact.model.runtime.stages import padding_samples

__all__ = [
    "ANALYSIS_MODES",
    "AUDIO_ENCODERS",
    "CONV_TRANSLATOR_INPUTS",
    "CONV_TRANSLATOR_OUTPUTS",
    "DEFAULT_MODEL_DIR",
    "EXPORT_FORMAT",
    "EXPORT_FORMAT_VERSION",
    "GRAPHS",
    "GRAPH_INPUTS",
    "GRAPH_OUTPUTS",
    "MAX_LOOKAHEAD_WINDOWS",
    "METADATA_FILE",
    "OFFLINE_PIECE_WINDOWS",
    "STAGES",
    "ModelMeta",
    "MotionEngine",
    "OnnxRunner",
    "Runner",
    "TimeSeries",
    "_zeros_state",
    "decode_random_codes",
    "default_model_dir",
    "file_sha256",
    "generate_offline",
    "open_runner",
    "padding_samples",
    "resolve_speaker",
    "rotary_cos_sin",
    "sample_code",
    "CodeHold",
    "check_hold",
    "hold_override",
]


def __getattr__(name: str):
    """``speechact.model.runtime.TorchRunner`` resolves lazily to ``speechact.model.torch_runner``,
    so that importing the runtime never imports torch."""
    if name == "TorchRunner":
        from speechact.model.torch_runner import TorchRunner

        return TorchRunner
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
