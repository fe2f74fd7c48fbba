"""Runners: one model behind NumPy calls (batch 1), and ``OnnxRunner``, the exported graphs in
onnxruntime.

``OnnxRunner(model_dir, threads=1)`` runs the four ONNX graphs; ``TorchRunner(checkpoint_dir)``
runs the same steps on the torch modules of a training run (for parity checks and GPU use; it
lives in ``speechact.model.torch_runner``, loaded only on request, so the runtime never imports
torch). ``open_runner(path)`` picks one from what the folder holds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np

from speechact.errors import InputError
from speechact.model.runtime.metadata import (
    GRAPH_INPUTS,
    GRAPH_OUTPUTS,
    GRAPHS,
    METADATA_FILE,
    ModelMeta,
    default_model_dir,
    file_sha256,
)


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
        """One translator window: (logits (num_codes,), new state); see ``Runner.translator_step``."""
        self._speaker[0] = speaker
        self._prev[0] = prev_code
        feeds = {
            "mfcc_window": np.ascontiguousarray(mfcc_window, np.float32)[None],  # (1, w_m, F)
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
        """The state with only the conv encoder's cache advanced; see ``Runner.translator_warmup``."""
        if self.meta.audio_encoder != "conv":
            return state
        # the same graph with placeholder code inputs: only the encoder cache is kept
        cos = np.ones((1, self.meta.head_dim // 2), np.float32)
        _, (_, cache) = self.translator_step(mfcc_window, 0, self.meta.bos, state, cos, np.zeros_like(cos))
        return state[0], cache

    def decode(self, codes, cache):
        """codes (n,) -> (points (n * w_m, P, 3), new cache); see ``Runner.decode``."""
        # codes (n,) -> (1, n); points out (1, n * w_m, P, 3)
        points, cache = self._dec.run(
            None, {"codes": np.asarray(codes, np.int64).reshape(1, -1), "cache": cache}
        )
        return points[0], cache

    def points_to_smplx(self, points):
        """points (T, P, 3) -> (poses (T, 165), trans (T, 3)); see ``Runner.points_to_smplx``."""
        # points (T, P, 3) -> (1, T, P, 3); poses (1, T, 165), trans (1, T, 3) out
        poses, trans = self._gp.run(None, {"points": np.ascontiguousarray(points, np.float32)[None]})
        return poses[0], trans[0]

    def face(self, mfcc, speaker, cache):
        """mfcc (T, F) -> (jaw (T, 3), expressions (T, 100), new cache); see ``Runner.face``."""
        self._speaker[0] = speaker
        mfcc = np.ascontiguousarray(np.asarray(mfcc)[:, : self.meta.features.n_mfcc], np.float32)
        jaw, expressions, cache = self._face.run(  # mfcc (1, T, n_mfcc) in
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
