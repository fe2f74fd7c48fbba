"""Set-up shared by the streaming engine and whole-clip generation: the voice-activity detector
with its lag, the idle stage, and the silence that completes a stream's last code window."""

from __future__ import annotations

from speechact.errors import InputError
from speechact.model.body import layout
from speechact.model.features import SAMPLE_RATE_HZ, MfccConfig, num_frames
from speechact.model.idle import IdleLibrary, MotionShaper, check_expressiveness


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
