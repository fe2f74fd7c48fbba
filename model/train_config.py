"""Training recipes: model sizes (``config/model/*.yaml``) + training settings (``config/train/*.yaml``).

A recipe file (``config/train/<name>.yaml``) has the top-level keys

- ``model``: the name of a model-size file (``config/model/<name>.yaml`` shipped with the
  package), a path to one (relative to the recipe), or the mapping itself;
- ``data``: ``DataConfig`` (window and stride in frames, hold-out fraction, mirroring);
- ``seed``;
- ``vqvae``, ``translator``, ``face``: the stage settings (``VQVAETrain``, ``TranslatorTrain``,
  ``FaceTrain``: learning rate, batch size, steps, validation and checkpoint intervals, loss
  weights).

A model-size file has ``points`` (``PointsConfig``), ``features`` (``MfccConfig`` overrides),
``vqvae``, ``gp``, ``translator`` (with a nested ``retention``) and ``face``. Sizes that follow
from other keys or from the data are not written there: ``vqvae.num_points`` / ``gp.num_points``
(= ``points.num_surface`` + 52 keypoints), the translator's ``num_codes`` / ``w_m`` /
``mfcc_dim`` and both ``num_speakers`` (from the data's speakers).

YAML is read with ``speechact.model.strict_yaml`` (no key twice, no octal numbers, bounded
aliases and size); unknown keys and values of the wrong type raise ``InputError``
naming the file, the key and the allowed names.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from speechact.errors import InputError
from speechact.model.body.models import KEYPOINT_JOINTS
from speechact.model.face import FaceConfig
from speechact.model.features import MfccConfig
from speechact.model.gp import GPConfig
from speechact.model.strict_yaml import load_yaml_file
from speechact.model.translator import TranslatorConfig
from speechact.model.vqvae import VQVAEConfig

STAGES = ("vqvae", "translator", "face")


def _config_dir() -> Path:
    import speechact.config

    return Path(speechact.config.__file__).resolve().parent


# ---------------------------------------------------------------- typed mapping -> dataclass


def _check_value(value: Any, type_name: str, where: str) -> Any:
    t = type_name.replace(" ", "")
    if t in ("str|None", "None|str"):
        if value is None:
            return None
        t = "str"
    if t == "bool":
        if not isinstance(value, bool):
            raise InputError(f"{where}: expected true or false, got {value!r}")
        return value
    if t == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: expected an integer, got {value!r}")
        return value
    if t == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            hint = " (YAML needs a dot in exponent notation: 1.0e-4)" if isinstance(value, str) else ""
            raise InputError(f"{where}: expected a number, got {value!r}{hint}")
        return float(value)
    if t == "str":
        if not isinstance(value, str):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def build(cls, data: Any, source: str, prefix: str, fixed: dict | None = None):
    """``cls(**data, **fixed)`` with unknown keys, derived keys and value types checked.

    source: the file (for messages); prefix: the key path of ``data`` (e.g. ``vqvae``);
    fixed: fields that are derived elsewhere and may not appear in ``data``.
    """
    fixed = fixed or {}
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(f"{source}: {prefix} must be a mapping, got {type(data).__name__}")
    types = {f.name: f.type for f in fields(cls)}
    allowed = [n for n in types if n not in fixed]
    kwargs = {}
    for key, value in data.items():
        if key in fixed:
            raise InputError(
                f"{source}: {prefix}.{key} is derived (from the other settings or the data); remove it"
            )
        if key not in types:
            raise InputError(f"{source}: unknown key {prefix}.{key} (allowed: {', '.join(allowed)})")
        kwargs[key] = _check_value(value, str(types[key]), f"{source}: {prefix}.{key}")
    try:
        return cls(**kwargs, **fixed)
    except InputError as e:
        raise InputError(f"{source}: {e}") from e


# ---------------------------------------------------------------- model sizes


@dataclass(frozen=True)
class PointsConfig:
    """Hybrid points: ``num_surface`` surface vertices by farthest point sampling + 52 keypoints,
    on ``body_model`` (``mannequin-x``, or a path to an SMPL-X model file)."""

    num_surface: int = 256
    body_model: str = "mannequin-x"

    def __post_init__(self) -> None:
        if self.num_surface < 1:
            raise InputError(f"points.num_surface must be >= 1, got {self.num_surface}")

    @property
    def num_points(self) -> int:
        """P: surface points + keypoint joints."""
        return self.num_surface + len(KEYPOINT_JOINTS)


@dataclass(frozen=True)
class ModelConfig:
    """All model sizes. ``translator`` and ``face`` hold ``num_speakers = 1`` until the trainer
    sets it from the data (``with_speakers``)."""

    points: PointsConfig
    features: MfccConfig
    vqvae: VQVAEConfig
    gp: GPConfig
    translator: TranslatorConfig
    face: FaceConfig
    source: str = ""

    def with_speakers(self, n: int) -> ModelConfig:
        """A copy whose translator and face have ``n`` speaker embeddings."""
        return dataclasses.replace(
            self,
            translator=dataclasses.replace(self.translator, num_speakers=n),
            face=dataclasses.replace(self.face, num_speakers=n),
        )

    def to_dict(self) -> dict:
        """The sizes as plain dicts, one per part (``model_config_from_dict`` reads them back)."""
        return {
            "points": dataclasses.asdict(self.points),
            "features": self.features.to_dict(),
            "vqvae": self.vqvae.to_dict(),
            "gp": self.gp.to_dict(),
            "translator": self.translator.to_dict(),
            "face": self.face.to_dict(),
        }


MODEL_KEYS = ("points", "features", "vqvae", "gp", "translator", "face")


def model_config_from_dict(d: Any, source: str) -> ModelConfig:
    """Build a ``ModelConfig`` from a model-size mapping (see the module docstring)."""
    if not isinstance(d, dict):
        raise InputError(f"{source}: a model config must be a mapping, got {type(d).__name__}")
    for key in d:
        if key not in MODEL_KEYS:
            raise InputError(f"{source}: unknown key {key!r} (allowed: {', '.join(MODEL_KEYS)})")
    points = build(PointsConfig, d.get("points"), source, "points")
    features = MfccConfig.from_dict(d.get("features") or {}, source=f"{source}: features")
    if features.onset:
        raise InputError(
            f"{source}: features.onset is set by translator.onset (the face takes the MFCC alone); "
            "remove it from features"
        )
    vq = build(VQVAEConfig, d.get("vqvae"), source, "vqvae", {"num_points": points.num_points})
    gp = build(GPConfig, d.get("gp"), source, "gp", {"num_points": points.num_points})
    tr = d.get("translator") or {}
    if not isinstance(tr, dict):
        raise InputError(f"{source}: translator must be a mapping")
    derived = {"num_codes": vq.num_codes, "w_m": vq.w_m, "mfcc_dim": features.n_mfcc, "num_speakers": 1}
    for key in derived:
        if key in tr:
            raise InputError(
                f"{source}: translator.{key} is derived (from the other settings or the data); remove it"
            )
    translator = TranslatorConfig.from_dict({**tr, **derived}, source=f"{source}: translator")
    face = build(FaceConfig, d.get("face"), source, "face", {"num_speakers": 1, "mfcc_dim": features.n_mfcc})
    return ModelConfig(points, features, vq, gp, translator, face, source)


# ---------------------------------------------------------------- training settings


@dataclass(frozen=True)
class DataConfig:
    """Windows: ``window_frames`` frames every ``stride_frames``; held-out tail of flat folders;
    mirrored copies (left/right) of the training takes."""

    window_frames: int = 64
    stride_frames: int = 32
    holdout_frac: float = 0.2
    mirror: bool = False

    def __post_init__(self) -> None:
        if self.window_frames < 1 or self.stride_frames < 1:
            raise InputError("data.window_frames and data.stride_frames must be >= 1")
        if not 0.0 < self.holdout_frac < 1.0:
            raise InputError(f"data.holdout_frac must be in (0, 1), got {self.holdout_frac}")


@dataclass(frozen=True)
class StageTrain:
    """Settings every stage has. Adam(0.9, 0.999) at ``lr``; ``grad_clip`` 0 = off.
    Validation every ``val_every`` steps (0 = only at the end) on up to ``val_clips`` held-out
    clips, each cut to its first ``val_max_frames`` frames."""

    lr: float = 1e-4
    batch_size: int = 32
    max_steps: int = 10000
    val_every: int = 500
    checkpoint_every: int = 1000
    grad_clip: float = 1.0
    val_clips: int = 8
    val_max_frames: int = 1800

    def __post_init__(self) -> None:
        name = type(self).STAGE
        if not self.lr > 0:
            raise InputError(f"{name}.lr must be > 0, got {self.lr}")
        for key in ("batch_size", "max_steps", "checkpoint_every", "val_clips", "val_max_frames"):
            if getattr(self, key) < 1:
                raise InputError(f"{name}.{key} must be >= 1, got {getattr(self, key)}")
        if self.val_every < 0 or self.grad_clip < 0:
            raise InputError(f"{name}.val_every and {name}.grad_clip must be >= 0")

    STAGE = "stage"


@dataclass(frozen=True)
class VQVAETrain(StageTrain):
    """L = L_rec(alpha_vel, alpha_acc) + vq_weight L_vq + gp_weight L_GP (G_P on decoded points,
    detached from the VQ-VAE; ``gp_trans_weight`` weighs its root-height term).

    Smoothness and parts (``speechact.model.losses``; the defaults are the original recipe):
    ``alpha_vel`` / ``alpha_acc`` weigh L1 on point velocities / accelerations in m/frame and
    m/frame^2; ``boundary_acc_weight`` adds L1 on the accelerations that straddle code-window
    boundaries, ``boundary_excess_weight`` the excess-acceleration term there; with
    ``random_code_prob`` > 0 each step also decodes the batch's codes with that fraction replaced
    by uniform random codes and adds ``random_code_weight`` times the excess-acceleration term
    (accelerating harder than the real motion there); the
    ``points_*_weight`` keys weigh the L_rec terms of body, hand and face-region points;
    ``gp_acc_weight`` weighs L1 on the second frame differences of G_P's 6D rotations.
    """

    STAGE = "vqvae"
    alpha_vel: float = 1.0
    alpha_acc: float = 1.0
    vq_weight: float = 1.0
    gp_weight: float = 1.0
    gp_trans_weight: float = 1.0
    gp_acc_weight: float = 0.0
    boundary_acc_weight: float = 0.0
    boundary_excess_weight: float = 0.0
    random_code_prob: float = 0.0
    random_code_weight: float = 1.0
    points_body_weight: float = 1.0
    points_hands_weight: float = 1.0
    points_face_weight: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        for key in (
            "alpha_vel", "alpha_acc", "vq_weight", "gp_weight", "gp_trans_weight",
            "gp_acc_weight", "boundary_acc_weight", "boundary_excess_weight", "random_code_weight",
        ):  # fmt: skip
            if getattr(self, key) < 0:
                raise InputError(f"vqvae.{key} must be >= 0, got {getattr(self, key)}")
        if not 0.0 <= self.random_code_prob <= 1.0:
            raise InputError(f"vqvae.random_code_prob must be in [0, 1], got {self.random_code_prob}")
        parts = (self.points_body_weight, self.points_hands_weight, self.points_face_weight)
        if min(parts) < 0 or max(parts) <= 0:
            raise InputError(
                f"vqvae.points_body_weight, points_hands_weight, points_face_weight must be >= 0 "
                f"and not all 0, got {parts}"
            )


@dataclass(frozen=True)
class TranslatorTrain(StageTrain):
    """L = cross-entropy + contrastive_weight * Eq. 5 (queue of ``queue_size`` features,
    temperature ``tau``; ``exclude_same_speaker`` also drops the row's speaker from its negatives).

    Exposure bias: ``prev_code_replace`` is the fraction of previous-code inputs replaced by
    uniformly random codes in training (0 = teacher forcing, plus the model's own
    ``prev_code_dropout`` to BOS).
    Warm-state training: ``window_frames`` / ``stride_frames`` replace ``data.window_frames`` /
    ``data.stride_frames`` for this stage (0 = the data's); the first ``warmup_codes`` codes of a
    window that starts from a zero retention state are left out of the loss; ``carry_state``
    walks each batch row through consecutive windows of one take (a random grid offset per
    epoch; the stride is then the window) and carries the retention state from one step to the
    next, detached, so only a row's first window of a take starts cold.
    """

    STAGE = "translator"
    contrastive_weight: float = 0.1
    queue_size: int = 1024
    tau: float = 0.7
    exclude_same_speaker: bool = False
    prev_code_replace: float = 0.0
    window_frames: int = 0
    stride_frames: int = 0
    warmup_codes: int = 0
    carry_state: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.queue_size < 1 or not self.tau > 0 or self.contrastive_weight < 0:
            raise InputError("translator.queue_size must be >= 1, tau > 0, contrastive_weight >= 0")
        if not 0.0 <= self.prev_code_replace < 1.0:
            raise InputError(
                f"translator.prev_code_replace must be in [0, 1) (a fraction), got {self.prev_code_replace}"
            )
        for key in ("window_frames", "stride_frames", "warmup_codes"):
            if getattr(self, key) < 0:
                raise InputError(f"translator.{key} must be >= 0 (0 = default), got {getattr(self, key)}")


@dataclass(frozen=True)
class FaceTrain(StageTrain):
    """L = expr_weight * MSE(expressions) + jaw_weight * L1(jaw)."""

    STAGE = "face"
    jaw_weight: float = 1.0
    expr_weight: float = 1.0


STAGE_TRAIN = {"vqvae": VQVAETrain, "translator": TranslatorTrain, "face": FaceTrain}
RECIPE_KEYS = ("model", "data", "seed", "vqvae", "translator", "face")


@dataclass(frozen=True)
class Recipe:
    """A whole training recipe: model sizes + data + the three stages' settings."""

    model: ModelConfig
    data: DataConfig
    seed: int
    vqvae: VQVAETrain
    translator: TranslatorTrain
    face: FaceTrain
    source: str = ""

    def stage(self, name: str) -> StageTrain:
        """The settings of stage ``name`` (one of ``STAGES``)."""
        return getattr(self, name)

    def to_dict(self) -> dict:
        """The whole recipe as plain dicts (stored in checkpoints; ``recipe_from_dict`` reads it back)."""
        return {
            "model": self.model.to_dict(),
            "data": dataclasses.asdict(self.data),
            "seed": self.seed,
            **{s: _train_dict(getattr(self, s)) for s in STAGES},
        }


def _train_dict(t: StageTrain) -> dict:
    return {f.name: getattr(t, f.name) for f in fields(t)}


def _read_yaml(path: Path) -> Any:
    # The strict loader: no key twice, no octal or base-60 numbers, aliases and size bounded.
    return load_yaml_file(path, what="config")


def resolve_config_path(spec: str | Path, kind: str, relative_to: Path | None = None) -> Path:
    """A config file from a name (``small`` -> the packaged ``config/<kind>/small.yaml``) or a path."""
    s = str(spec)
    if s.endswith((".yaml", ".yml")) or "/" in s:
        p = Path(s)
        if not p.is_absolute() and relative_to is not None and not p.is_file():
            p = relative_to / p
        if not p.is_file():
            raise InputError(f"{spec}: {kind} config file not found")
        return p
    p = _config_dir() / kind / f"{s}.yaml"
    if not p.is_file():
        names = sorted(q.stem for q in (_config_dir() / kind).glob("*.yaml"))
        raise InputError(f"{spec}: no {kind} config of that name (shipped: {', '.join(names)})")
    return p


def load_recipe(spec: str | Path = "small") -> Recipe:
    """Read a recipe from a name or a path (see the module docstring)."""
    path = resolve_config_path(spec, "train")
    d = _read_yaml(path)
    source = str(path)
    if not isinstance(d, dict):
        raise InputError(f"{source}: a training recipe must be a mapping with keys {', '.join(RECIPE_KEYS)}")
    for key in d:
        if key not in RECIPE_KEYS:
            raise InputError(f"{source}: unknown key {key!r} (allowed: {', '.join(RECIPE_KEYS)})")
    if "model" not in d:
        raise InputError(f"{source}: missing key 'model' (a config/model name, a path, or a mapping)")
    m = d["model"]
    if isinstance(m, dict):
        model = model_config_from_dict(m, f"{source}: model")
    elif isinstance(m, str):
        mpath = resolve_config_path(m, "model", relative_to=path.parent)
        model = model_config_from_dict(_read_yaml(mpath), str(mpath))
    else:
        raise InputError(f"{source}: model must be a name, a path or a mapping, got {m!r}")
    seed = _check_value(d.get("seed", 0), "int", f"{source}: seed")
    stages = {s: build(STAGE_TRAIN[s], d.get(s), source, s) for s in STAGES}
    return Recipe(model, build(DataConfig, d.get("data"), source, "data"), seed, **stages, source=source)


def recipe_from_dict(d: dict, source: str = "checkpoint") -> Recipe:
    """Rebuild a recipe from ``Recipe.to_dict()`` (as stored in checkpoints)."""
    model = d["model"]
    base = {k: v for k, v in model.items() if k not in ("translator", "face", "vqvae", "gp")}
    vq = {k: v for k, v in model["vqvae"].items() if k != "num_points"}
    gp = {k: v for k, v in model["gp"].items() if k != "num_points"}
    tr = {
        k: v
        for k, v in model["translator"].items()
        if k not in ("num_codes", "w_m", "mfcc_dim", "num_speakers")
    }
    face = {k: v for k, v in model["face"].items() if k not in ("num_speakers", "mfcc_dim")}
    mc = model_config_from_dict({**base, "vqvae": vq, "gp": gp, "translator": tr, "face": face}, source)
    stages = {s: build(STAGE_TRAIN[s], d[s], source, s) for s in STAGES}
    return Recipe(mc, build(DataConfig, d["data"], source, "data"), int(d["seed"]), **stages, source=source)


def first_difference(a: Any, b: Any, prefix: str = "") -> tuple[str, Any, Any] | None:
    """The first key path where two nested dicts differ, with both values (None if equal)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = first_difference(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
            if d:
                return d
        return None
    if isinstance(a, list | tuple) and isinstance(b, list | tuple) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            d = first_difference(x, y, f"{prefix}[{i}]")
            if d:
                return d
        return None
    return None if a == b else (prefix, a, b)


__all__ = [
    "DataConfig",
    "FaceTrain",
    "ModelConfig",
    "PointsConfig",
    "Recipe",
    "StageTrain",
    "TranslatorTrain",
    "VQVAETrain",
    "build",
    "first_difference",
    "load_recipe",
    "model_config_from_dict",
    "recipe_from_dict",
    "resolve_config_path",
]
