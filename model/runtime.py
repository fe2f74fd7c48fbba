"""The streaming runtime: exported SpeechAct graphs on live audio, NumPy + onnxruntime only.

Pieces, from the bottom up:

- ``ModelMeta``: the validated ``model.json`` of an exported model directory (written by
  ``speechact export``, see ``speechact.model.export``): sizes, ``w_m``, MFCC settings,
  speakers, the hybrid point set, the body model, the retention state and cache shapes, the
  rotary phase settings, the export format version and each graph's file, size and SHA-256.
- Runners, one interface (``Runner``), batch 1, NumPy in and out:
  ``OnnxRunner(model_dir, threads=1)`` runs the four ONNX graphs in onnxruntime;
  ``TorchRunner(checkpoint_dir)`` runs the same steps on the torch modules of a training run
  (for parity checks and GPU use; it lives in ``speechact.model.torch_runner``, loaded only on
  request, so this module never imports torch).
  ``open_runner(path)`` picks one from what the folder holds.
- ``MotionEngine(runner)``: ``push(samples) -> list[MotionFrame]``, ``flush()``, ``reset(seed)``.
  Incremental MFCC (``speechact.model.features``), then per window of ``w_m`` MFCC frames
  (133 ms): translator step (retention state in/out) -> logits -> code (argmax, or seeded
  sampling in NumPy) -> causal decoder step (cache in/out) -> ``w_m`` frames of hybrid points
  -> G_P -> poses + trans; face step (cache in/out) on the same MFCC frames -> jaw (written to
  ``poses[66:69]``) + 100 expressions. Beside the MFCC, on the same samples: the voice-activity
  detector (``speechact.model.vad``: a speaking probability per frame, ``MotionFrame.speech_prob``)
  and each frame's level (dBFS); both are ready before the frame's MFCC, so they add no latency
  (with the causal MFCC the detector reads its windows up to 32 ms earlier: ``vad`` "Framing").
  Between code windows ``push`` only keeps the samples: these analyses run once per window, on
  all its samples at once, so a live stream of 20 ms blocks pays one cold-cache pass per 133 ms
  instead of one per block (the same values: every analysis is chunking-invariant).
  Last, the idle stage (``speechact.model.idle``): in non-speech the body settles into an idle
  played from real quiet motion; in speech the gestures are the model's, sized by the voice's
  loudness and by ``expressiveness``. Constant work per window, whatever the stream's length.
  Then the face stage (``speechact.model.face_live``): visemes, blinks, gaze, mouth openness.
- ``generate_offline(model, samples)``: a whole clip. Features over the whole clip at once, the
  translator window by window (it is autoregressive: each window's input holds the code just
  decoded), then the decoder, G_P and the face over all windows in a few long calls (their
  parallel form). Equal to streaming the same samples through ``MotionEngine`` in any blocks.
- ``decode_random_codes(model_dir, frames, seed=...)``: uniform random codes through the decoder
  and G_P (the evaluation's random-codes baseline).

Sampling (``sample_code``) reproduces ``speechact.model.translator.sample_codes``: softmax of
``logits / temperature`` over the ``top_k`` largest, then inverse CDF with one uniform draw
``u`` per window, scaled by the total probability; the draws come from NumPy's PCG64 seeded
with ``seed``, so the same seed gives the same motion on every runner.

Rotary phases of window ``n`` are ``n * base**(-2j / head_dim)`` computed in float64 on the
host and only then cast to float32 (``rotary_cos_sin``), so hour 1 is as exact as second 1.

Ends of a stream: ``flush()`` completes the last, partial window as if the audio were followed
by silence (zeros: the same convention as the features' own flush) and returns only the frames
covered by the audio, floor(samples * 30 / 16000) in all, as ``generate_offline`` does.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from speechact.model.body import layout
from speechact.model.body.models import KEYPOINT_JOINTS
from speechact.model.errors import InputError
from speechact.model.face_live import FaceLive, face_arrays
from speechact.model.features import (
    SAMPLE_RATE_HZ,
    MfccConfig,
    MfccStream,
    frame_last_sample,
    lookahead_samples,
    mfcc_frames,
    num_frames,
)
from speechact.model.frame import MotionFrame
from speechact.model.idle import (
    LEVEL_FLOOR_DB,
    FrameLevelStream,
    IdleLibrary,
    MotionShaper,
    check_expressiveness,
    frame_levels_db,
)

__all__ = [
    "DEFAULT_MODEL_DIR",
    "EXPORT_FORMAT",
    "EXPORT_FORMAT_VERSION",
    "GRAPHS",
    "METADATA_FILE",
    "ModelMeta",
    "MotionEngine",
    "OnnxRunner",
    "Runner",
    "TimeSeries",
    "decode_random_codes",
    "default_model_dir",
    "generate_offline",
    "open_runner",
    "resolve_speaker",
    "rotary_cos_sin",
    "sample_code",
]

EXPORT_FORMAT = "speechact-onnx"
EXPORT_FORMAT_VERSION = 1
METADATA_FILE = "model.json"
# Graph name -> file name inside a model directory; the input and output names of each graph.
GRAPHS: dict[str, str] = {
    "translator_step": "translator_step.onnx",
    "decoder_step": "decoder_step.onnx",
    "gp": "gp.onnx",
    "face_step": "face_step.onnx",
}
GRAPH_INPUTS: dict[str, tuple[str, ...]] = {
    "translator_step": ("mfcc_window", "speaker", "prev_code", "state", "cos", "sin"),
    "decoder_step": ("codes", "cache"),
    "gp": ("points",),
    "face_step": ("mfcc", "speaker", "cache"),
}
GRAPH_OUTPUTS: dict[str, tuple[str, ...]] = {
    "translator_step": ("logits", "new_state"),
    "decoder_step": ("points", "new_cache"),
    "gp": ("poses", "trans"),
    "face_step": ("jaw", "expressions", "new_cache"),
}
# The translator step of a conv audio encoder carries the encoder's cache as well.
CONV_TRANSLATOR_INPUTS = ("mfcc_window", "speaker", "prev_code", "state", "enc_cache", "cos", "sin")
CONV_TRANSLATOR_OUTPUTS = ("logits", "new_state", "new_enc_cache")
AUDIO_ENCODERS = ("linear", "conv")
MAX_LOOKAHEAD_WINDOWS = 3
# Where the bundled model lives inside the installed package (issue #8 puts it there).
DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "assets" / "default"
# Offline calls of the decoder / G_P / face are split into pieces of this many windows, so a
# one-hour file needs a few MB of activations, not gigabytes (the caches carry across pieces).
OFFLINE_PIECE_WINDOWS = 256


def default_model_dir() -> Path:
    """The bundled model directory; ``InputError`` telling the user to pass --model if absent."""
    if not (DEFAULT_MODEL_DIR / METADATA_FILE).is_file():
        raise InputError(
            f"no bundled model in {DEFAULT_MODEL_DIR} (this install has none yet): pass --model DIR, "
            "a directory written by `speechact export --checkpoint RUN --out DIR`"
        )
    return DEFAULT_MODEL_DIR


# ---------------------------------------------------------------------------------------------
# metadata


def _get(d: dict, key: str, kind, where: str):
    if not isinstance(d, dict):
        raise InputError(f"{where}: expected a mapping, got {type(d).__name__}")
    if key not in d:
        raise InputError(f"{where}: missing key {key!r}")
    value = d[key]
    if kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    else:
        ok = isinstance(value, kind)
    if not ok:
        name = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise InputError(f"{where}: key {key!r} must be {name}, got {value!r:.80}")
    return value


def _positive(value: int, where: str, key: str) -> int:
    if value < 1:
        raise InputError(f"{where}: key {key!r} must be >= 1, got {value}")
    return value


@dataclass(frozen=True)
class ModelMeta:
    """What a runner needs to know about a model (the validated ``model.json``).

    Sizes: ``w_m`` motion frames per code window; ``num_codes`` codebook size (``bos`` =
    num_codes is the 'previous code' of window 0); ``num_points`` hybrid points per frame.
    ``speakers``: (id, name) per speaker-embedding row. ``state_shape``: the translator's
    retention state, (1, layers, heads, head_dim + 1, value_head_dim + 1). ``decoder_cache_size``
    and ``face_cache_size``: values in the decoder's and the face encoder's flat caches (1, S).
    ``rotary_base``/``head_dim``: the rotary phase settings. ``graphs``: name -> {file, bytes,
    sha256}. ``source``: the file the metadata came from (for error messages).
    ``audio_encoder``: "linear" or "conv" (then ``encoder_cache_size`` values in the translator
    step's extra cache, and the translator state is the pair (retention state, encoder cache));
    ``lookahead_windows``: code n sees audio up to window n + d (d windows of added latency).
    All three are absent in metadata written before them: linear, 0, 0.
    """

    format_version: int
    w_m: int
    features: MfccConfig
    speakers: tuple[tuple[int, str], ...]
    num_codes: int
    bos: int
    num_points: int
    points: dict
    body_model: str
    state_shape: tuple[int, ...]
    rotary_base: float
    head_dim: int
    decoder_cache_size: int
    face_cache_size: int
    graphs: dict
    weights_dtype: str
    raw: dict
    source: str
    audio_encoder: str = "linear"
    encoder_cache_size: int = 0
    lookahead_windows: int = 0

    @property
    def translator_inputs(self) -> tuple[str, ...]:
        """Input names of this model's translator step graph."""
        return CONV_TRANSLATOR_INPUTS if self.audio_encoder == "conv" else GRAPH_INPUTS["translator_step"]

    @property
    def translator_outputs(self) -> tuple[str, ...]:
        """Output names of this model's translator step graph."""
        return CONV_TRANSLATOR_OUTPUTS if self.audio_encoder == "conv" else GRAPH_OUTPUTS["translator_step"]

    @property
    def lookahead_s(self) -> float:
        """Latency the lookahead adds: lookahead_windows code windows (s)."""
        return self.lookahead_windows * self.window_s

    @property
    def speaker_names(self) -> list[str]:
        return [name for _, name in self.speakers]

    @property
    def window_s(self) -> float:
        """Audio time covered by one code window (s)."""
        return self.w_m / layout.MOTION_FPS

    @classmethod
    def from_dict(
        cls,
        d: Any,
        source: str = METADATA_FILE,
        check_graph_files: Path | None = None,
        require_graphs: bool = True,
    ) -> ModelMeta:
        """Validate a metadata dict; every problem raises ``InputError`` naming ``source`` and the key.

        check_graph_files: the model directory whose graph files must exist with the recorded size.
        require_graphs: False for metadata built from checkpoints (``TorchRunner``: no graph files).
        """
        where = str(source)
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a JSON object, got {type(d).__name__}")
        fmt = d.get("format")
        if fmt != EXPORT_FORMAT:
            raise InputError(
                f"{where}: key 'format' is {fmt!r}, expected {EXPORT_FORMAT!r} (not a speechact model)"
            )
        version = _get(d, "format_version", int, where)
        if version != EXPORT_FORMAT_VERSION:
            raise InputError(
                f"{where}: key 'format_version' is {version}, this speechact reads {EXPORT_FORMAT_VERSION}: "
                "export the checkpoint again with this version (`speechact export`)"
            )
        fps = _get(d, "fps", int, where)
        if fps != layout.MOTION_FPS:
            raise InputError(f"{where}: key 'fps' is {fps}, expected {layout.MOTION_FPS}")
        rate = _get(d, "sample_rate_hz", int, where)
        if rate != SAMPLE_RATE_HZ:
            raise InputError(f"{where}: key 'sample_rate_hz' is {rate}, expected {SAMPLE_RATE_HZ}")
        w_m = _positive(_get(d, "w_m", int, where), where, "w_m")
        features = MfccConfig.from_dict(_get(d, "features", dict, where), source=f"{where}: key 'features'")
        spk = _get(d, "speakers", list, where)
        if not spk:
            raise InputError(f"{where}: key 'speakers' is empty (need at least one speaker)")
        speakers = []
        for i, item in enumerate(spk):
            if (
                not isinstance(item, list | tuple)
                or len(item) != 2
                or not isinstance(item[0], int)
                or not isinstance(item[1], str)
            ):
                raise InputError(f"{where}: key 'speakers'[{i}] must be [id, name], got {item!r}")
            speakers.append((int(item[0]), str(item[1])))
        num_codes = _positive(_get(d, "num_codes", int, where), where, "num_codes")
        points = _get(d, "points", dict, where)
        indices = _get(points, "indices", list, f"{where}: key 'points'")
        keypoints = _get(points, "keypoints", list, f"{where}: key 'points'")
        unknown = [k for k in keypoints if k not in KEYPOINT_JOINTS]
        if unknown:
            raise InputError(f"{where}: key 'points.keypoints' names unknown joint {unknown[0]!r}")
        num_points = _get(d, "num_points", int, where)
        if num_points != len(indices) + len(keypoints):
            raise InputError(
                f"{where}: key 'num_points' is {num_points}, but 'points' lists {len(indices)} surface "
                f"points + {len(keypoints)} keypoints = {len(indices) + len(keypoints)}"
            )
        body_model = _get(d, "body_model", str, where)
        points_body = _get(points, "body_model", str, f"{where}: key 'points'")
        if points_body != body_model:
            raise InputError(
                f"{where}: key 'body_model' is {body_model!r} but 'points.body_model' is {points_body!r}: "
                "the point set was made for another body model"
            )
        tr = _get(d, "translator", dict, where)
        twhere = f"{where}: key 'translator'"
        bos = _get(tr, "bos", int, twhere)
        if bos != num_codes:
            raise InputError(f"{twhere}: key 'bos' is {bos}, expected num_codes = {num_codes}")
        state_shape = tuple(_get(tr, "state_shape", list, twhere))
        if (
            len(state_shape) != 5
            or state_shape[0] != 1
            or not all(isinstance(s, int) and s > 0 for s in state_shape)
        ):
            raise InputError(
                f"{twhere}: key 'state_shape' must be [1, layers, heads, d + 1, dv + 1], got {state_shape}"
            )
        head_dim = _get(tr, "head_dim", int, twhere)
        if head_dim % 2 or head_dim + 1 != state_shape[3]:
            raise InputError(
                f"{twhere}: key 'head_dim' is {head_dim}, the state shape says {state_shape[3] - 1}"
            )
        rotary_base = float(_get(tr, "rotary_base", float, twhere))
        if not rotary_base > 1:
            raise InputError(f"{twhere}: key 'rotary_base' must be > 1, got {rotary_base}")
        num_spk = _get(tr, "num_speakers", int, twhere)
        if num_spk != len(speakers):
            raise InputError(
                f"{twhere}: key 'num_speakers' is {num_spk} but 'speakers' lists {len(speakers)}"
            )
        encoder = _get(tr, "audio_encoder", str, twhere) if "audio_encoder" in tr else "linear"
        if encoder not in AUDIO_ENCODERS:
            raise InputError(
                f"{twhere}: key 'audio_encoder' must be one of {AUDIO_ENCODERS}, got {encoder!r}"
            )
        enc_cache = 0
        if encoder == "conv":
            enc_cache = _positive(_get(tr, "encoder_cache_size", int, twhere), twhere, "encoder_cache_size")
        lookahead = _get(tr, "lookahead_windows", int, twhere) if "lookahead_windows" in tr else 0
        if not 0 <= lookahead <= MAX_LOOKAHEAD_WINDOWS:
            raise InputError(
                f"{twhere}: key 'lookahead_windows' must be 0..{MAX_LOOKAHEAD_WINDOWS}, got {lookahead}"
            )
        dec = _get(d, "decoder", dict, where)
        dec_cache = _get(dec, "cache_size", int, f"{where}: key 'decoder'")
        face = _get(d, "face", dict, where)
        face_cache = _get(face, "cache_size", int, f"{where}: key 'face'")
        weights_dtype = _get(d, "weights_dtype", str, where)
        if weights_dtype not in ("float32", "float16"):
            raise InputError(
                f"{where}: key 'weights_dtype' must be float32 or float16, got {weights_dtype!r}"
            )
        graphs = _get(d, "graphs", dict, where) if require_graphs else {}
        for name, file_name in GRAPHS.items() if require_graphs else ():
            g = _get(graphs, name, dict, f"{where}: key 'graphs'")
            gwhere = f"{where}: key 'graphs.{name}'"
            if _get(g, "file", str, gwhere) != file_name:
                raise InputError(f"{gwhere}: key 'file' must be {file_name!r}, got {g['file']!r}")
            _get(g, "bytes", int, gwhere)
            _get(g, "sha256", str, gwhere)
            if check_graph_files is not None:
                path = Path(check_graph_files) / file_name
                if not path.is_file():
                    raise InputError(f"{path}: graph file missing (listed in {where} under 'graphs.{name}')")
                size = path.stat().st_size
                if size != g["bytes"]:
                    raise InputError(
                        f"{path}: {size} bytes, but {where} key 'graphs.{name}.bytes' says {g['bytes']} "
                        "(truncated or replaced: export again)"
                    )
        return cls(
            format_version=version,
            w_m=w_m,
            features=features,
            speakers=tuple(speakers),
            num_codes=num_codes,
            bos=bos,
            num_points=num_points,
            points=points,
            body_model=body_model,
            state_shape=state_shape,
            rotary_base=rotary_base,
            head_dim=head_dim,
            decoder_cache_size=dec_cache,
            face_cache_size=face_cache,
            graphs=graphs,
            weights_dtype=weights_dtype,
            raw=d,
            source=where,
            audio_encoder=encoder,
            encoder_cache_size=enc_cache,
            lookahead_windows=lookahead,
        )

    @classmethod
    def load(cls, model_dir: str | Path) -> ModelMeta:
        """Read and validate ``model_dir/model.json`` (graph files must exist with their sizes)."""
        model_dir = Path(model_dir)
        if not model_dir.is_dir():
            raise InputError(f"{model_dir}: model directory not found")
        path = model_dir / METADATA_FILE
        if not path.is_file():
            raise InputError(
                f"{path}: missing: {model_dir} is not an exported model (write one with "
                "`speechact export --checkpoint RUN --out DIR`)"
            )
        try:
            d = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(f"{path}: not readable JSON ({' '.join(str(e).split())})") from e
        return cls.from_dict(d, source=str(path), check_graph_files=model_dir)


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def resolve_speaker(meta: ModelMeta, speaker: str | int | None) -> int:
    """Speaker-embedding row for a name (or the dataset id as a string); None -> row 0."""
    if speaker is None:
        return 0
    s = str(speaker)
    for row, (sid, name) in enumerate(meta.speakers):
        if s == name or s == str(sid):
            return row
    names = ", ".join(meta.speaker_names)
    raise InputError(f"--speaker {s!r}: not a speaker of this model ({meta.source}); speakers: {names}")


def rotary_cos_sin(window: int, head_dim: int, base: float) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin (1, head_dim/2) float32 of window ``window``'s rotary phases.

    Angles ``window * base**(-2j / head_dim)`` in float64 (exact at hour-long positions), then
    cast; the same numbers as ``speechact.model.retention.rotary_cos_sin_np``.
    """
    inv_freq = np.power(float(base), -2.0 * np.arange(head_dim // 2, dtype=np.float64) / head_dim)
    angles_rad = float(int(window)) * inv_freq  # (head_dim/2,)
    return np.cos(angles_rad).astype(np.float32)[None], np.sin(angles_rad).astype(np.float32)[None]


def sample_code(logits: np.ndarray, temperature: float, top_k: int | None, rng: np.random.Generator) -> int:
    """One code from logits (K,): argmax at temperature 0, else inverse-CDF sampling (see module doc).

    Exactly one draw from ``rng`` when temperature > 0, none otherwise.
    """
    if temperature == 0:
        return int(np.argmax(logits))
    scaled = np.asarray(logits, np.float64) / float(temperature)
    if top_k is not None:
        kth = np.partition(scaled, scaled.shape[0] - int(top_k))[scaled.shape[0] - int(top_k)]
        scaled = np.where(scaled < kth, -np.inf, scaled)
    p = np.exp(scaled - scaled.max())
    cdf = np.cumsum(p)
    u = rng.random() * cdf[-1]
    return int(min(np.searchsorted(cdf, u, side="right"), logits.shape[0] - 1))


def _check_decoding(meta: ModelMeta, temperature: float, top_k: int | None) -> tuple[float, int | None]:
    try:
        t = float(temperature)
    except (TypeError, ValueError):
        raise InputError(f"--temperature must be a number >= 0, got {temperature!r}") from None
    if not (math.isfinite(t) and t >= 0):
        raise InputError(f"--temperature must be a finite number >= 0, got {temperature!r}")
    if top_k is not None:
        if (
            isinstance(top_k, bool)
            or not isinstance(top_k, int | np.integer)
            or not 1 <= top_k <= meta.num_codes
        ):
            raise InputError(f"--top-k must be an integer in 1..{meta.num_codes}, got {top_k!r}")
        top_k = int(top_k)
    return t, top_k


# ---------------------------------------------------------------------------------------------
# runners


class Runner(Protocol):
    """One model behind NumPy calls (batch 1). Every array is float32 unless said otherwise."""

    meta: ModelMeta

    def translator_step(
        self,
        mfcc_window: np.ndarray,
        speaker: int,
        prev_code: int,
        state,
        cos: np.ndarray,
        sin: np.ndarray,
    ) -> tuple[np.ndarray, Any]:
        """mfcc_window (w_m, F) raw features (``meta.features.num_features`` values per frame),
        speaker row, previous code (bos at window 0), state (from ``_zeros_state``: an array of
        ``meta.state_shape``, or with the conv encoder the pair (that, encoder cache (1,
        encoder_cache_size)); pass it on opaquely), cos/sin (1, head_dim/2) -> (logits
        (num_codes,), new state). With lookahead d: audio window m >= d gives code m - d."""
        ...

    def translator_warmup(self, mfcc_window: np.ndarray, state):
        """Lookahead warm-up (audio windows 0..d-1, which no code uses): the state with only the
        conv encoder's cache advanced (unchanged for the linear encoder)."""
        ...

    def decode(self, codes: np.ndarray, cache: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """codes (n,) int64, cache (1, decoder_cache_size) -> (points (n * w_m, P, 3) m, new cache)."""
        ...

    def points_to_smplx(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (T, P, 3) -> (poses (T, 165) axis-angle rad, trans (T, 3) m) (G_P)."""
        ...

    def face(
        self, mfcc: np.ndarray, speaker: int, cache: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """mfcc (T, F) raw MFCC (the first ``n_mfcc`` columns are used: an onset column after them
        is ignored), speaker row, cache (1, face_cache_size) -> (jaw (T, 3), expressions (T, 100),
        new cache)."""
        ...


def _zeros_state(meta: ModelMeta) -> tuple[Any, np.ndarray, np.ndarray]:
    """Zero (translator state, decoder cache, face cache) of a new stream. The translator state
    is the retention state, or (retention state, encoder cache) with the conv audio encoder."""
    state = np.zeros(meta.state_shape, np.float32)
    if meta.audio_encoder == "conv":
        state = (state, np.zeros((1, meta.encoder_cache_size), np.float32))
    return (
        state,
        np.zeros((1, meta.decoder_cache_size), np.float32),
        np.zeros((1, meta.face_cache_size), np.float32),
    )


class OnnxRunner:
    """The exported graphs in onnxruntime (CPU by default, ``threads`` intra-op threads).

    The model directory is validated first (``ModelMeta.load``: every key, the format version,
    body model vs point set, point count; each graph file's size and SHA-256), then each graph's
    inputs and outputs are checked against the metadata: a mismatch raises ``InputError``
    naming the file and the key.
    """

    def __init__(self, model_dir: str | Path, threads: int = 1, providers: list[str] | None = None) -> None:
        import onnxruntime as ort

        self.model_dir = Path(model_dir)
        self.meta = meta = ModelMeta.load(self.model_dir)
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise InputError(f"threads must be an integer >= 1, got {threads!r}")
        self.threads = threads
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        # Worker threads that spin after each call burn a core between windows: with 2 threads,
        # paced, the process used 0.63-0.68 of a core (wall RTF 0.24-0.30) with spinning and
        # 0.06-0.07 (0.10-0.12) without (benchmark notes in README); no effect at 1 thread.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        self._sessions = {}
        for name, file_name in GRAPHS.items():
            path = self.model_dir / file_name
            want = meta.graphs[name]["sha256"]
            if file_sha256(path) != want:
                raise InputError(
                    f"{path}: SHA-256 differs from {meta.source} key 'graphs.{name}.sha256' "
                    "(corrupt or replaced: export again)"
                )
            try:
                sess = ort.InferenceSession(str(path), opts, providers=providers or ["CPUExecutionProvider"])
            except Exception as e:
                raise InputError(
                    f"{path}: onnxruntime cannot load it ({' '.join(str(e).split())[:200]})"
                ) from e
            self._check_io(name, path, sess)
            self._sessions[name] = sess
        self._tr = self._sessions["translator_step"]
        self._dec = self._sessions["decoder_step"]
        self._gp = self._sessions["gp"]
        self._face = self._sessions["face_step"]
        self._speaker = np.zeros(1, np.int64)
        self._prev = np.zeros(1, np.int64)

    def _check_io(self, name: str, path: Path, sess) -> None:
        meta = self.meta
        ins = {i.name: i.shape for i in sess.get_inputs()}
        outs = {o.name: o.shape for o in sess.get_outputs()}
        want_in, want_out = GRAPH_INPUTS[name], GRAPH_OUTPUTS[name]
        if name == "translator_step":
            want_in, want_out = meta.translator_inputs, meta.translator_outputs
        if tuple(ins) != want_in or tuple(outs) != want_out:
            raise InputError(
                f"{path}: graph inputs {list(ins)} / outputs {list(outs)}, expected "
                f"{list(want_in)} / {list(want_out)} (translator.audio_encoder: {meta.audio_encoder})"
            )
        expect: dict[str, tuple[str, Any]] = {}
        f = meta.features.n_mfcc
        if name == "translator_step":
            expect = {
                "state": ("translator.state_shape", list(meta.state_shape)),
                "mfcc_window": ("w_m", [1, meta.w_m, meta.features.num_features]),
                "cos": ("translator.head_dim", [1, meta.head_dim // 2]),
                "logits": ("num_codes", [1, meta.num_codes]),
            }
            if meta.audio_encoder == "conv":
                expect["enc_cache"] = ("translator.encoder_cache_size", [1, meta.encoder_cache_size])
        elif name == "decoder_step":
            expect = {"cache": ("decoder.cache_size", [1, meta.decoder_cache_size])}
            pts = outs["points"]
            if pts[2:] != [meta.num_points, 3]:
                raise InputError(
                    f"{path}: output 'points' has {pts[2]} points per frame, but {meta.source} key "
                    f"'num_points' says {meta.num_points}"
                )
        elif name == "gp":
            pts = ins["points"]
            if pts[2:] != [meta.num_points, 3]:
                raise InputError(
                    f"{path}: input 'points' takes {pts[2]} points per frame, but {meta.source} key "
                    f"'num_points' says {meta.num_points}"
                )
        elif name == "face_step":
            expect = {
                "cache": ("face.cache_size", [1, meta.face_cache_size]),
                "mfcc": ("features.n_mfcc", [1, ins["mfcc"][1], f]),
            }
        shapes = {**ins, **outs}
        for tensor, (key, want) in expect.items():
            if shapes[tensor] != want:
                raise InputError(
                    f"{path}: '{tensor}' has shape {shapes[tensor]}, but {meta.source} key '{key}' "
                    f"implies {want}"
                )

    def translator_step(self, mfcc_window, speaker, prev_code, state, cos, sin):
        self._speaker[0] = speaker
        self._prev[0] = prev_code
        feeds = {
            "mfcc_window": np.ascontiguousarray(mfcc_window, np.float32)[None],
            "speaker": self._speaker,
            "prev_code": self._prev,
            "state": state,
            "cos": cos,
            "sin": sin,
        }
        if self.meta.audio_encoder == "conv":
            feeds["state"], feeds["enc_cache"] = state
            logits, ret, cache = self._tr.run(None, feeds)
            return logits[0], (ret, cache)
        logits, state = self._tr.run(None, feeds)
        return logits[0], state

    def translator_warmup(self, mfcc_window, state):
        if self.meta.audio_encoder != "conv":
            return state
        # the same graph with placeholder code inputs: only the encoder cache is kept
        cos = np.ones((1, self.meta.head_dim // 2), np.float32)
        _, (_, cache) = self.translator_step(mfcc_window, 0, self.meta.bos, state, cos, np.zeros_like(cos))
        return state[0], cache

    def decode(self, codes, cache):
        points, cache = self._dec.run(
            None, {"codes": np.asarray(codes, np.int64).reshape(1, -1), "cache": cache}
        )
        return points[0], cache

    def points_to_smplx(self, points):
        poses, trans = self._gp.run(None, {"points": np.ascontiguousarray(points, np.float32)[None]})
        return poses[0], trans[0]

    def face(self, mfcc, speaker, cache):
        self._speaker[0] = speaker
        mfcc = np.ascontiguousarray(np.asarray(mfcc)[:, : self.meta.features.n_mfcc], np.float32)
        jaw, expressions, cache = self._face.run(
            None, {"mfcc": mfcc[None], "speaker": self._speaker, "cache": cache}
        )
        return jaw[0], expressions[0], cache


def open_runner(path: str | Path | None = None, threads: int = 1) -> Runner:
    """A runner for ``path``: an exported model directory (model.json) -> ``OnnxRunner``; a
    training run folder (translator.pt) -> ``TorchRunner``; None -> the bundled model."""
    if path is None:
        return OnnxRunner(default_model_dir(), threads=threads)
    p = Path(path)
    if p.is_dir() and not (p / METADATA_FILE).exists() and (p / "translator.pt").is_file():
        from speechact.model.torch_runner import TorchRunner

        return TorchRunner(p)
    return OnnxRunner(p, threads=threads)


# ---------------------------------------------------------------------------------------------
# the streaming engine


class TimeSeries:
    """Append-only float64 series (compact for day-long streams)."""

    def __init__(self) -> None:
        self.values = array("d")

    def add(self, v: float) -> None:
        self.values.append(v)

    def percentiles_ms(self) -> dict:
        if not self.values:
            return {"p50": None, "p99": None, "max": None}
        a = np.frombuffer(self.values, np.float64) * 1e3
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


# Per-stage compute: features (MFCC), vad, the model's four graphs, shaping (the idle stage and
# the frame levels it reads) and face_live (visemes, blinks, gaze).
STAGES = ("features", "vad", "translator", "decoder", "gp", "face", "shaping", "face_live")
# MotionEngine(analysis=...): when the audio analyses run (its docstring).
ANALYSIS_MODES = ("window", "early")


def _vad_lag(cfg: MfccConfig, window_samples: int) -> int:
    """The VAD's lag for this model's features (``speechact.model.vad.lag_for_features``): the
    speaking probability of a frame is ready when its MFCC frame is, so the VAD adds no latency.
    0 for the centred MFCC; < 512 samples (32 ms of speaking probability behind the audio) for
    the causal MFCC, whose frames complete at their motion frame's end."""
    from speechact.model import vad

    return vad.lag_for_features(cfg, window_samples)


def _open_vad(vad_backend, cfg: MfccConfig):
    from speechact.model import vad

    backend = vad.SileroOnnxBackend() if vad_backend is None else vad_backend
    return vad.VadStream(backend, lag_samples=_vad_lag(cfg, int(backend.window_samples)))


def _open_shaper(idle, expressiveness: float, seed: int) -> MotionShaper | None:
    """idle: True (the bundled library), an ``IdleLibrary``, a library path, or False (none)."""
    expressiveness = check_expressiveness(expressiveness, "expressiveness (--expressiveness)")
    if idle is False:
        if expressiveness != 1.0:
            raise InputError("expressiveness scales gestures around the idle pose: it needs idle on")
        return None
    library = idle if isinstance(idle, IdleLibrary) else IdleLibrary.load(None if idle is True else idle)
    return MotionShaper(library, expressiveness=expressiveness, seed=seed)


class MotionEngine:
    """Live audio -> MotionFrames, one code window at a time, constant cost per window.

    runner: an ``OnnxRunner`` / ``TorchRunner`` (anything with the ``Runner`` interface).
    speaker: a speaker name of the model (or its dataset id); None = the first speaker.
    temperature: 0 = argmax decoding; > 0 samples from softmax(logits / temperature), over the
    ``top_k`` largest logits when given; ``seed`` seeds the sampler (PCG64).
    clock: the monotonic clock used for ``origin_s`` when ``push`` gets no ``arrival_s``.
    analysis: when the audio analyses (MFCC, VAD, levels, the face's audio) run. "window" (the
    default): once per code window, at the push that completes it (the least CPU: one warm pass
    per 133 ms, but that push runs the window's analyses before the model);
    "early": also at the push before that one, so that the push completing the window analyses
    only its own block before the model runs (its frames leave sooner, for one more pass per
    window). The frames are the same either way. README, "Performance", has the numbers.
    timer: the clock of the per-stage compute times (``stage_s``, ``window_s``, ``stats()``);
    ``time.perf_counter`` (wall) by default, ``time.thread_time`` to leave out the time other
    processes take from this thread on a busy machine (benchmarks/engine_bench.py).

    vad: True = Silero VAD (``speechact.model.vad``) on the same samples, or a ``VadBackend``;
    each frame then carries ``speech_prob``. False: no detector (``speech_prob`` None, no idle).
    idle: True = the bundled idle library (``speechact.model.idle``), an ``IdleLibrary`` or a
    library path: in non-speech the body settles into the idle, and gesture size follows the
    voice's loudness; False = the model's raw motion. expressiveness: gesture amplitude around
    the idle pose, 0 (idle only) .. 2 (default 1; 0.5 = half-size gestures), timing unchanged.

    ``push(samples, arrival_s=None)``: 16 kHz mono samples (any block size); returns the frames
    that became complete, each with ``origin_s`` = the arrival time of the block that completed
    its window (the last audio it depends on). ``flush()`` ends the stream (see the module
    docstring); ``reset(seed=None)`` starts a new one (new seed, or the constructor's).
    ``stats()``: windows, frames, speech frames, compute time per stage.
    """

    def __init__(
        self,
        runner: Runner,
        speaker: str | int | None = None,
        temperature: float = 0.0,
        top_k: int | None = None,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
        *,
        timer: Callable[[], float] = time.perf_counter,
        vad=True,
        idle=True,
        expressiveness: float = 1.0,
        analysis: str = "window",
    ) -> None:
        if analysis not in ANALYSIS_MODES:
            raise InputError(f"analysis must be one of {ANALYSIS_MODES}, got {analysis!r}")
        self.analysis = analysis
        self.runner = runner
        self.meta = meta = runner.meta
        self.speaker = resolve_speaker(meta, speaker)
        self.speaker_name = meta.speakers[self.speaker][1]
        self.temperature, self.top_k = _check_decoding(meta, temperature, top_k)
        self.seed = int(seed)
        self._clock = clock
        self._timer = timer
        self._mfcc = MfccStream(meta.features)
        w_m, f = meta.w_m, meta.features.num_features  # num_features: + the onset channel (T1a)
        self._window = np.zeros((w_m, f), np.float32)  # MFCC frames of the window being filled
        self._poses = np.zeros((w_m, layout.POSE_DIM), np.float32)
        self._vad = None
        if vad is not False:
            self._vad = _open_vad(None if vad is True else vad, meta.features)
        elif idle is not False:
            raise InputError("the idle needs the voice-activity detector: pass vad=True or idle=False")
        self.expressiveness = check_expressiveness(expressiveness, "expressiveness (--expressiveness)")
        self._shaper = _open_shaper(idle, expressiveness, self.seed)
        self._level_stream = FrameLevelStream()  # per-frame dBFS for the loudness gain
        # Samples not yet analysed (less than a window's worth plus a block): the features, the
        # VAD, the levels and the face's audio analysis run once per code window, not per block
        self._pending = np.zeros(4 * round(meta.window_s * SAMPLE_RATE_HZ) + 4096, np.float32)
        self.stage_s = {name: TimeSeries() for name in STAGES}
        self.window_s = TimeSeries()  # model compute per window (all stages but features)
        self.reset(self.seed)

    @property
    def lookahead_samples(self) -> int:
        """Audio after a frame's centre that its features need (latency budget: + window + block)."""
        return lookahead_samples(self.meta.features)

    def reset(self, seed: int | None = None) -> None:
        """Forget the stream: zero state and caches, MFCC from sample 0, sampler reseeded."""
        if seed is not None:
            self.seed = int(seed)
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self._state, self._dec_cache, self._face_cache = _zeros_state(self.meta)
        self._mfcc.reset()
        self._received = 0  # samples pushed
        self._pending_len = 0  # of them, not yet analysed (at the end of the stream so far)
        self._shaping_feed_s = self._face_feed_s = 0.0  # audio analysis time, per-window stages
        self._filled = 0  # MFCC frames in self._window
        self._window_due = self._next_window_due()
        self._windows = 0  # windows decoded
        self._ahead: list[np.ndarray] = []  # lookahead: feature windows not yet decoded (T1a)
        # sampling starts from a seeded random code (as the authors sample), argmax from BOS
        self._prev = self.meta.bos if self.temperature == 0 else int(self._rng.integers(self.meta.num_codes))
        self._frames_out = 0
        self._finished = False
        self.codes = array("q")  # the decoded code of every window (compact for day-long streams)
        self._probs = array("f")  # speaking probabilities of frames not yet emitted
        self._levels = array("d")  # frame levels (dBFS) of frames not yet emitted
        self._level_stream.reset()
        self._speech_frames = 0
        if self._vad is not None:
            self._vad.reset()
        if self._shaper is not None:
            self._shaper.reset(self.seed)
        self._face_live = FaceLive(self.seed)

    @property
    def frames_emitted(self) -> int:
        return self._frames_out

    def push(self, samples: np.ndarray, arrival_s: float | None = None) -> list[MotionFrame]:
        """Feed 16 kHz mono float32 samples; return the frames completed by them (maybe none).

        The samples are kept (copied); the analyses (MFCC, VAD, levels, the face's audio) run
        when they complete a code window, on all the samples kept so far at once: the same
        samples in the same order as block by block, so the same values (each analysis is
        chunking-invariant), in one pass with warm caches instead of one cold pass per block.
        Between windows a push is a copy and a comparison. A NaN/inf sample is reported
        (``InputError`` naming the stream sample) by the push that completes its window.
        """
        if self._finished:
            raise RuntimeError("MotionEngine.push after flush(): call reset() to start a new stream")
        origin = self._clock() if arrival_s is None else float(arrival_s)
        x = samples if isinstance(samples, np.ndarray) else np.asarray(samples, np.float32)
        if x.ndim != 1:
            raise ValueError(f"MfccStream.push expects 1-D mono samples, got shape {x.shape}")
        k = x.shape[0]
        n = self._pending_len + k
        if n > self._pending.shape[0]:
            grown = np.zeros(max(2 * self._pending.shape[0], n), np.float32)
            grown[: self._pending_len] = self._pending[: self._pending_len]
            self._pending = grown
        self._pending[self._pending_len : n] = x  # a float32 copy: the caller may reuse its buffer
        self._pending_len = n
        self._received += k
        # The VAD's frames are never fewer than the MFCC's (its lag), so the window is complete
        # when its last MFCC frame is: until then nothing else is computed.
        if self._received < self._window_due:
            if self.analysis == "early" and self._received + k >= self._window_due:
                # the next block of this size completes the window: analyse what is here now,
                # so that that push has only its own samples to analyse before the model
                self._consume(self._analyse_pending(), origin, limit=None)  # fills, never steps
            return []
        out = self._consume(self._analyse_pending(), origin, limit=None)
        self._window_due = self._next_window_due()
        return out

    def _next_window_due(self) -> int:
        """Samples in all after which the window being filled has its last MFCC frame
        (``features.frames_complete`` reaches it: frame n is complete at c_n + lookahead)."""
        last = self._mfcc.frames_emitted + self.meta.w_m - self._filled - 1
        return frame_last_sample(last, self.meta.features) + 1

    def _analyse_pending(self, end: bool = False) -> np.ndarray:
        """Run the audio analyses on the kept samples; the MFCC frames that became complete.
        end: the stream ends here (the VAD's flush)."""
        times = self.stage_s
        x = self._pending[: self._pending_len]
        self._pending_len = 0
        t0 = self._timer()
        feats = self._mfcc.push(x)  # (k, F)
        t1 = self._timer()
        times["features"].add(t1 - t0)
        if self._vad is not None:
            self._probs.extend(self._vad.feed(x))  # never fewer frames than the MFCC (the lag)
            if end:
                self._probs.extend(self._vad.flush())  # frames up to num_frames(samples)
            t2 = self._timer()
            times["vad"].add(t2 - t1)
            t1 = t2
        if self._shaper is not None:
            self._levels.extend(self._level_stream.feed(x))  # complete at each frame's end
            t2 = self._timer()
            self._shaping_feed_s += t2 - t1
            t1 = t2
        self._face_live.feed(x)
        self._face_feed_s += self._timer() - t1
        return feats

    def flush(self, arrival_s: float | None = None) -> list[MotionFrame]:
        """End of stream: complete the last window with silence; return the remaining frames, up to
        floor(samples * 30 / 16000) frames in all. The engine then needs ``reset()``."""
        if self._finished:
            raise RuntimeError("MotionEngine.flush called twice: call reset() to start a new stream")
        origin = self._clock() if arrival_s is None else float(arrival_s)
        total = num_frames(self._received)
        feats = [self._analyse_pending(end=True)]
        t0 = self._timer()
        n, d = self._received, self.meta.lookahead_windows  # + d windows of silence
        pad = padding_samples(n, self.meta.w_m, self.meta.features, extra_windows=d)
        if pad:
            feats.append(self._mfcc.push(np.zeros(pad, np.float32)))
        feats.append(self._mfcc.flush())
        self.stage_s["features"].add(self._timer() - t0)
        self._finished = True
        return self._consume(np.concatenate(feats), origin, limit=total)

    def _consume(self, feats: np.ndarray, origin: float, limit: int | None) -> list[MotionFrame]:
        out: list[MotionFrame] = []
        w_m = self.meta.w_m
        i = 0
        while i < feats.shape[0]:
            take = min(w_m - self._filled, feats.shape[0] - i)
            self._window[self._filled : self._filled + take] = feats[i : i + take]
            self._filled += take
            i += take
            if self._filled == w_m:
                out.extend(self._step(origin, limit))
                self._filled = 0
        return out

    def _step(self, origin: float, limit: int | None) -> list[MotionFrame]:
        """One code window: translator -> code -> decoder -> G_P; face; frames."""
        meta, r, times = self.meta, self.runner, self.stage_s
        t0 = self._timer()
        audio = self._window
        if meta.lookahead_windows:  # lookahead d (T1a, issue 16.5): code n sees audio window n + d
            self._ahead.append(self._window.copy())
            if len(self._ahead) <= meta.lookahead_windows:  # audio windows 0..d-1: no code yet
                self._state = r.translator_warmup(self._window, self._state)
                return []
            self._window, audio = self._ahead.pop(0), self._ahead[-1]  # window n for the face
        cos, sin = rotary_cos_sin(self._windows, meta.head_dim, meta.rotary_base)
        logits, self._state = r.translator_step(audio, self.speaker, self._prev, self._state, cos, sin)
        code = sample_code(logits, self.temperature, self.top_k, self._rng)
        t1 = self._timer()
        points, self._dec_cache = r.decode(np.array([code], np.int64), self._dec_cache)
        t2 = self._timer()
        poses, trans = r.points_to_smplx(points)
        t3 = self._timer()
        jaw, expressions, self._face_cache = r.face(self._window, self.speaker, self._face_cache)
        t4 = self._timer()
        times["translator"].add(t1 - t0)
        times["decoder"].add(t2 - t1)
        times["gp"].add(t3 - t2)
        times["face"].add(t4 - t3)
        self.window_s.add(t4 - t0)
        self._prev = code
        self._windows += 1
        self.codes.append(code)
        self._poses[:] = poses
        self._poses[:, layout.JAW] = jaw
        probs = None
        if self._vad is not None:
            probs = _window_probs(self._probs, meta.w_m)
            del self._probs[: min(meta.w_m, len(self._probs))]
        out_poses, out_trans = self._poses, np.asarray(trans, np.float32)
        if self._shaper is not None:
            t5 = self._timer()
            levels = np.full(meta.w_m, LEVEL_FLOOR_DB)  # past the audio: silence
            k = min(meta.w_m, len(self._levels))
            levels[:k] = self._levels[:k]
            del self._levels[:k]
            out_poses, out_trans, _ = self._shaper.process(self._poses, out_trans, probs, levels)
            times["shaping"].add(self._timer() - t5 + self._shaping_feed_s)
            self._shaping_feed_s = 0.0
        frames = []
        for j in range(meta.w_m):
            n = self._frames_out
            if limit is not None and n >= limit:
                break
            prob = None if probs is None else float(probs[j])
            if prob is not None and prob >= _SPEECH_THRESHOLD:
                self._speech_frames += 1
            frames.append(
                MotionFrame(
                    t_s=n / layout.MOTION_FPS,
                    poses=out_poses[j].copy(),
                    trans=np.array(out_trans[j], np.float32),
                    expressions=np.array(expressions[j], np.float32),
                    index=n,
                    origin_s=origin,
                    speech_prob=prob,
                )
            )
            self._frames_out += 1
        t6 = self._timer()
        frames = self._face_live.apply(frames)
        times["face_live"].add(self._timer() - t6 + self._face_feed_s)
        self._face_feed_s = 0.0
        return frames

    def stats(self) -> dict:
        """Windows and frames so far, and per-stage compute times (ms percentiles, totals in s)."""
        return {
            "windows": self._windows,
            "frames": self._frames_out,
            "samples": self._received,
            "speaker": self.speaker_name,
            "temperature": self.temperature,
            "seed": self.seed,
            "lookahead_ms": 1e3 * self.meta.lookahead_s,  # latency the model's lookahead adds
            "vad": self._vad is not None,
            # how far the speaking probability trails the audio (the VAD's lag: causal MFCC)
            "vad_lag_ms": None if self._vad is None else 1e3 * self._vad.lag_samples / SAMPLE_RATE_HZ,
            "idle": self._shaper is not None,
            "expressiveness": self.expressiveness,
            "speech_frames": self._speech_frames,
            "window_ms": self.window_s.percentiles_ms(),
            "stage_ms": {k: v.percentiles_ms() for k, v in self.stage_s.items()},
            "stage_total_s": {k: float(sum(v.values)) for k, v in self.stage_s.items()},
        }


_SPEECH_THRESHOLD = 0.5  # speechact.model.vad.SPEECH_THRESHOLD (stats: speech frames)


def _window_probs(buf, w_m: int) -> np.ndarray:
    """The first w_m probabilities of ``buf``, clipped to [0, 1]; zeros (non-speech) for frames
    past the end of the audio (the padding of the last window, never emitted)."""
    out = np.zeros(w_m, np.float32)
    k = min(w_m, len(buf))
    out[:k] = np.frombuffer(buf, np.float32, count=k) if k else out[:0]
    return np.clip(out, 0.0, 1.0)


def padding_samples(n_samples: int, w_m: int, cfg: MfccConfig, extra_windows: int = 0) -> int:
    """Zeros to append to ``n_samples`` of audio so that its last, partial code window completes
    (0 when floor(n * 30 / 16000) is a multiple of w_m), plus ``extra_windows`` whole windows
    (a model's lookahead). The MFCC frames of the real audio are unchanged: their windows see
    zeros past the end either way."""
    frames = num_frames(n_samples)
    want = (-(-frames // w_m) + extra_windows) * w_m  # frames up to the end of the last window
    if want == frames:
        return 0
    # The smallest total length with num_frames(total) >= want: frame want-1 must exist.
    need = -(-(want * SAMPLE_RATE_HZ) // layout.MOTION_FPS)
    return need - n_samples


# ---------------------------------------------------------------------------------------------
# whole clips

_RUNNER_CACHE: dict[tuple, Runner] = {}


def _runner_for(model: Runner | str | Path | None, threads: int = 1) -> Runner:
    """A runner object as is; a path -> a cached ``open_runner`` (one per folder and mtime)."""
    if model is not None and hasattr(model, "translator_step"):
        return model  # type: ignore[return-value]
    path = None if model is None else Path(model)
    key_path = (path or DEFAULT_MODEL_DIR).resolve()
    meta_file = key_path / METADATA_FILE
    mtime = meta_file.stat().st_mtime_ns if meta_file.is_file() else None
    key = (str(key_path), mtime, threads)
    runner = _RUNNER_CACHE.get(key)
    if runner is None:
        runner = open_runner(path, threads=threads)
        _RUNNER_CACHE.clear()  # keep one model in memory
        _RUNNER_CACHE[key] = runner
    return runner


def _check_samples(samples: np.ndarray, name: str = "audio") -> np.ndarray:
    x = np.asarray(samples)
    if x.ndim != 1:
        raise InputError(f"{name}: expected 1-D 16 kHz mono samples, got shape {x.shape}")
    if not np.issubdtype(x.dtype, np.floating):
        raise InputError(f"{name}: expected float samples in [-1, 1], got dtype {x.dtype}")
    x = x.astype(np.float32, copy=False)
    bad = ~np.isfinite(x)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{name}: NaN/inf sample at {i / SAMPLE_RATE_HZ:.3f} s (sample {i})")
    if num_frames(x.shape[0]) == 0:
        raise InputError(
            f"{name}: {x.shape[0]} samples is shorter than one motion frame "
            f"({SAMPLE_RATE_HZ // layout.MOTION_FPS + 1} samples at {SAMPLE_RATE_HZ} Hz)"
        )
    return x


def generate_offline(
    model: Runner | str | Path | None,
    samples_16k: np.ndarray,
    speaker: str | int | None = None,
    seed: int = 0,
    temperature: float = 0.0,
    top_k: int | None = None,
    progress: bool = False,
    threads: int = 1,
    *,
    vad=True,
    idle=True,
    expressiveness: float = 1.0,
) -> dict[str, np.ndarray]:
    """Motion for a whole clip: dict(poses (T, 165), trans (T, 3), expressions (T, 100)) float32,
    T = floor(len * 30 / 16000), plus ``codes`` (windows,) int64 and, with the VAD on,
    ``speech_prob`` (T,) float32 and ``gesture_weight`` (T,) float32 (the idle stage's blend
    weight w: 0 = idle pose, 1 = the model's pose; None-free only when idle is on), and the face
    stage's ``visemes`` (T, 5), ``blink`` (T, 2), ``mouth_open`` (T,) (gaze in the eye joints).

    model: a runner, an exported model directory, a training run folder, or None (the bundled
    model). vad, idle, expressiveness: as ``MotionEngine``'s. Equal (to float rounding) to
    streaming the same samples through ``MotionEngine`` with the same speaker, seed,
    temperature, top_k, vad, idle and expressiveness.
    """
    runner = _runner_for(model, threads)
    meta = runner.meta
    spk = resolve_speaker(meta, speaker)
    temperature, top_k = _check_decoding(meta, temperature, top_k)
    x = _check_samples(samples_16k)
    if vad is False and idle is not False:
        raise InputError("the idle needs the voice-activity detector: pass vad=True or idle=False")
    shaper = _open_shaper(idle, expressiveness, int(seed))
    probs = None
    if vad is not False:
        from speechact.model import vad as vad_mod

        backend = _default_vad_backend() if vad is True else vad
        lag = _vad_lag(meta.features, int(backend.window_samples))
        with _VAD_LOCK:  # one shared detector session: one clip at a time
            probs = vad_mod.speech_probabilities(x, backend, lag_samples=lag)
        probs = np.clip(probs, 0.0, 1.0).astype(np.float32)
    total = num_frames(x.shape[0])
    d = meta.lookahead_windows  # code n sees audio window n + d: d more windows of silence
    pad = padding_samples(x.shape[0], meta.w_m, meta.features, extra_windows=d)
    feats = mfcc_frames(np.concatenate([x, np.zeros(pad, np.float32)]) if pad else x, meta.features)
    w_m = meta.w_m
    windows = -(-total // w_m)
    audio = feats[: (windows + d) * w_m]  # the translator's input, d windows ahead
    feats = feats[: windows * w_m]  # (windows * w_m, F)
    rng = np.random.Generator(np.random.PCG64(int(seed)))
    state, dec_cache, face_cache = _zeros_state(meta)
    codes = np.empty(windows, np.int64)
    prev = meta.bos if temperature == 0 else int(rng.integers(meta.num_codes))  # as MotionEngine.reset
    steps = range(windows)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=windows, desc="generate", unit="window", leave=False)
    for m in range(d):  # lookahead warm-up: the audio windows no code uses
        state = runner.translator_warmup(audio[m * w_m : (m + 1) * w_m], state)
    for i in steps:
        cos, sin = rotary_cos_sin(i, meta.head_dim, meta.rotary_base)
        window = audio[(i + d) * w_m : (i + d + 1) * w_m]
        logits, state = runner.translator_step(window, spk, prev, state, cos, sin)
        prev = sample_code(logits, temperature, top_k, rng)
        codes[i] = prev
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    poses, trans, expressions, weights = [], [], [], []
    if probs is not None:
        probs_padded = np.zeros(windows * w_m, np.float32)  # past the audio: non-speech
        probs_padded[:total] = probs
    if shaper is not None:
        levels_padded = np.full(windows * w_m, LEVEL_FLOOR_DB)  # past the audio: silence
        levels_padded[:total] = frame_levels_db(x)[:total]
    for a in range(0, windows, OFFLINE_PIECE_WINDOWS):
        b = min(windows, a + OFFLINE_PIECE_WINDOWS)
        points, dec_cache = runner.decode(codes[a:b], dec_cache)
        p, t = runner.points_to_smplx(points)
        jaw, e, face_cache = runner.face(feats[a * w_m : b * w_m], spk, face_cache)
        p = np.array(p, np.float32)
        p[:, layout.JAW] = jaw
        t = np.asarray(t, np.float32)
        if shaper is not None:
            # the engine's per-window call, over many windows at once: elementwise, same bits
            sl = slice(a * w_m, b * w_m)
            p, t, w = shaper.process(p, t, probs_padded[sl], levels_padded[sl])
            weights.append(w.astype(np.float32))
        poses.append(p)
        trans.append(t)
        expressions.append(np.asarray(e, np.float32))
    out = {
        "poses": np.concatenate(poses)[:total],
        "trans": np.concatenate(trans)[:total],
        "expressions": np.concatenate(expressions)[:total],
        "codes": codes,
    }
    if probs is not None:
        out["speech_prob"] = probs
    if weights:
        out["gesture_weight"] = np.concatenate(weights)[:total]
    out.update(face_arrays(x, out["poses"], probs, int(seed)))  # gaze into poses; visemes, blink, mouth
    return out


_VAD_BACKENDS: list = []
_VAD_LOCK = threading.Lock()


def _default_vad_backend():
    """One Silero session for the offline calls of this process (``speech_probabilities``
    resets its state before each clip)."""
    if not _VAD_BACKENDS:
        from speechact.model import vad

        _VAD_BACKENDS.append(vad.SileroOnnxBackend())
    return _VAD_BACKENDS[0]


def decode_random_codes(
    model: Runner | str | Path | None, frames: int, *, seed: int = 0
) -> dict[str, np.ndarray]:
    """Uniform random codebook codes through the causal decoder and G_P: dict(poses (frames, 165),
    trans (frames, 3), expressions (frames, 100) zeros). The jaw is G_P's (the training mean):
    no audio, no face. The evaluation's random-codes baseline."""
    if isinstance(frames, bool) or not isinstance(frames, int | np.integer) or frames < 1:
        raise InputError(f"frames must be an integer >= 1, got {frames!r}")
    runner = _runner_for(model)
    meta = runner.meta
    windows = -(-int(frames) // meta.w_m)
    codes = np.random.Generator(np.random.PCG64(int(seed))).integers(0, meta.num_codes, windows)
    _, cache, _ = _zeros_state(meta)
    poses, trans = [], []
    for a in range(0, windows, OFFLINE_PIECE_WINDOWS):
        points, cache = runner.decode(codes[a : a + OFFLINE_PIECE_WINDOWS], cache)
        p, t = runner.points_to_smplx(points)
        poses.append(np.asarray(p, np.float32))
        trans.append(np.asarray(t, np.float32))
    return {
        "poses": np.concatenate(poses)[:frames],
        "trans": np.concatenate(trans)[:frames],
        "expressions": np.zeros((int(frames), layout.EXPRESSION_DIM), np.float32),
    }


def __getattr__(name: str):
    """``speechact.model.runtime.TorchRunner`` resolves lazily to ``speechact.model.torch_runner``,
    so that importing the runtime never imports torch."""
    if name == "TorchRunner":
        from speechact.model.torch_runner import TorchRunner

        return TorchRunner
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
