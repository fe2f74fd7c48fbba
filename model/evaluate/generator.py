"""Motion from a model: the runtime's ``generate_offline`` and ``decode_random_codes``, looked up
by name in ``RUNTIME_MODULE`` when a model is used (so this package imports the runtime, and
its onnxruntime sessions, only then).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from speechact.errors import NotBuiltError

RUNTIME_MODULE = "speechact.model.runtime"
GENERATE_CALL = f"{RUNTIME_MODULE}.generate_offline(model_dir, audio, *, speaker, seed, temperature)"


def _runtime_function(name: str, purpose: str):
    """``RUNTIME_MODULE.name``; ``NotBuiltError`` (one line, naming what to do instead) when this
    install lacks the module or the function."""
    try:
        module = importlib.import_module(RUNTIME_MODULE)
    except ModuleNotFoundError as e:
        if e.name != RUNTIME_MODULE:
            raise
        raise NotBuiltError(
            f"{purpose} needs {RUNTIME_MODULE}, which is not built yet in this install (cannot import it); "
            "evaluate a recording instead: speechact eval --pred X.npz --audio X.wav --gt Y.npz"
        ) from e
    fn = getattr(module, name, None)
    if fn is None:
        raise NotBuiltError(
            f"{purpose} needs {RUNTIME_MODULE}.{name}(), which is not built yet in this install"
        )
    return fn


def runtime_generate(
    model_dir: Path,
    audio: np.ndarray,
    *,
    speaker: str | None,
    seed: int,
    temperature: float,
    idle: bool = True,
    hold=None,
) -> dict:
    """Generate motion for 16 kHz audio through the runtime. The call made is

    ``speechact.model.runtime.generate_offline(model_dir: Path, audio: np.ndarray float32 (N,)
    16 kHz mono, *, speaker: str | None, seed: int, temperature: float) -> dict`` with
    ``poses`` (T, 165), ``trans`` (T, 3), ``expressions`` (T, 100) at 30 fps; with
    ``idle=False`` also ``idle=False``: the model's own motion, without the runtime's idle stage;
    with ``hold`` (a ``CodeHold``) also ``hold=hold`` (None: the model's own code hold).
    """
    fn = _runtime_function("generate_offline", "speechact eval --model")
    extra = {} if idle else {"idle": False}
    if hold is not None:
        extra["hold"] = hold
    return fn(
        Path(model_dir),
        np.asarray(audio, dtype=np.float32),
        speaker=speaker,
        seed=seed,
        temperature=temperature,
        **extra,
    )


def runtime_random_codes(model_dir: Path) -> Callable[[int, int], dict] | None:
    """``decode_random_codes(model_dir: Path, frames: int, *, seed: int) -> dict`` (poses, trans,
    expressions: uniform random codebook codes through the causal decoder and G_P) if the runtime
    has it, else ``None`` (the report then uses the ``gt_segments_shuffled`` substitute)."""
    try:
        fn = _runtime_function("decode_random_codes", "random codes")
    except NotBuiltError:
        return None
    return lambda frames, seed: fn(Path(model_dir), frames, seed=seed)
