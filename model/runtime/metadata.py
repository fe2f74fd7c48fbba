"""The validated ``model.json`` of an exported model directory, and where the bundled model lives.

``ModelMeta`` holds what a runner needs to know (written by ``speechact export``, see
``speechact.model.export``): sizes, ``w_m``, MFCC settings, speakers, the hybrid point set, the
body model, the retention state and cache shapes, the rotary phase settings, the export format
version and each graph's file, size and SHA-256. Every problem raises ``InputError`` naming the
file and the key.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.body.models import KEYPOINT_JOINTS
from speechact.model.features import SAMPLE_RATE_HZ, MfccConfig
from speechact.model.runtime.decoding import CodeHold, check_hold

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
DEFAULT_MODEL_DIR = Path(__file__).resolve().parents[1] / "assets" / "default"


def default_model_dir() -> Path:
    """The bundled model directory; ``InputError`` telling the user to pass --model if absent."""
    if not (DEFAULT_MODEL_DIR / METADATA_FILE).is_file():
        raise InputError(
            f"no bundled model in {DEFAULT_MODEL_DIR} (this install has none yet): pass --model DIR, "
            "a directory written by `speechact export --checkpoint RUN --out DIR`"
        )
    return DEFAULT_MODEL_DIR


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
    ``hold``: the model's default code hold (``decoding: {hold_bias, hold_repeats}`` in the file;
    absent = no hold), which the engine and ``generate_offline`` use unless told otherwise.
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
    hold: CodeHold = CodeHold()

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
        """Speaker names in embedding-row order."""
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
        hold = CodeHold()
        if "decoding" in d:
            dwhere = f"{where}: key 'decoding'"
            dd = _get(d, "decoding", dict, where)
            unknown = sorted(set(dd) - {"hold_bias", "hold_repeats"})
            if unknown:
                raise InputError(f"{dwhere}: unknown key {unknown[0]!r} (expected hold_bias, hold_repeats)")
            hold = check_hold(
                _get(dd, "hold_bias", float, dwhere), _get(dd, "hold_repeats", int, dwhere), dwhere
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
            hold=hold,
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
