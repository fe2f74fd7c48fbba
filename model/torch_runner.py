"""``TorchRunner``: the runtime's steps on the torch modules of a training run folder.

Kept out of ``speechact.model.runtime`` so that the live path's module never imports torch;
``open_runner`` and ``runtime.TorchRunner`` load this module only when asked for it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from speechact.model.runtime import ModelMeta


class TorchRunner:
    """The same steps on the torch modules of a training run folder (vqvae.pt, translator.pt, face.pt).

    For parity checks against ``OnnxRunner`` and for GPU use (``device="cuda"``). Imports torch
    (and ``speechact.model.export``, which reads the checkpoints) when constructed, never before.
    ``bundle``: an already loaded ``speechact.model.export.ModelBundle`` instead of a folder.
    """

    def __init__(self, checkpoint_dir: str | Path | None, device: str = "cpu", *, bundle=None) -> None:
        from speechact.model.export import load_bundle, metadata

        self._torch = torch
        self.device = torch.device(device)
        self.bundle = bundle = load_bundle(checkpoint_dir) if bundle is None else bundle
        self.meta = ModelMeta.from_dict(
            metadata(bundle), source=f"{bundle.checkpoint_dir} (checkpoints)", require_graphs=False
        )
        self.translator = bundle.translator.to(self.device)
        self.vqvae = bundle.vqvae.to(self.device)
        self.gp = bundle.gp.to(self.device)
        self.face_model = bundle.face.to(self.device)

    def _t(self, a, dtype=None):
        return self._torch.as_tensor(np.asarray(a), device=self.device, dtype=dtype)

    def _np(self, t) -> np.ndarray:
        return t.detach().to("cpu", self._torch.float32).numpy()

    def _state(self, state):
        """A runtime state (array, or the conv encoder's pair of arrays) as tensors."""
        if isinstance(state, tuple | list):
            return tuple(self._t(s, self._torch.float32) for s in state)
        return self._t(state, self._torch.float32)

    def _state_np(self, state):
        return tuple(self._np(s) for s in state) if isinstance(state, tuple) else self._np(state)

    def translator_step(self, mfcc_window, speaker, prev_code, state, cos, sin):
        """One translator window: (logits (num_codes,), new state); see ``Runner.translator_step``."""
        torch = self._torch
        with torch.no_grad():
            logits, state = self.translator.step(
                self._t(mfcc_window, torch.float32)[None],
                self._t([speaker], torch.long),
                self._t([prev_code], torch.long),
                self._state(state),
                self._t(cos, torch.float32),
                self._t(sin, torch.float32),
            )
        return self._np(logits)[0], self._state_np(state)

    def translator_warmup(self, mfcc_window, state):
        """The state with only the conv encoder's cache advanced; see ``Runner.translator_warmup``."""
        torch = self._torch
        with torch.no_grad():
            state = self.translator.warmup_step(self._t(mfcc_window, torch.float32)[None], self._state(state))
        return self._state_np(state)

    def decode(self, codes, cache):
        """codes (n,) -> (points (n * w_m, P, 3) m, new cache); see ``Runner.decode``."""
        torch = self._torch
        with torch.no_grad():
            emb = self.vqvae.embed(self._t(np.asarray(codes, np.int64).reshape(1, -1), torch.long))
            points, cache = self.vqvae.decode_step(emb, self._t(cache, torch.float32))
        return self._np(points)[0], self._np(cache)

    def points_to_smplx(self, points):
        """points (T, P, 3) -> (poses (T, 165) rad, trans (T, 3) m); see ``Runner.points_to_smplx``."""
        torch = self._torch
        with torch.no_grad():
            out = self.gp(self._t(points, torch.float32)[None])
        return self._np(out["poses"])[0], self._np(out["trans"])[0]

    def face(self, mfcc, speaker, cache):
        """MFCC frames (T, F) -> (jaw (T, 3), expressions (T, 100), new cache); see ``Runner.face``."""
        torch = self._torch
        with torch.no_grad():
            jaw, expressions, cache = self.face_model.step(
                self._t(np.asarray(mfcc)[:, : self.meta.features.n_mfcc], torch.float32)[None],
                self._t([speaker], torch.long),
                self._t(cache, torch.float32),
            )
        return self._np(jaw)[0], self._np(expressions)[0], self._np(cache)
