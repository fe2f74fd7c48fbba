"""``MotionFrame``: the contract between the motion engine and every sink (NumPy only).

``speechact.frame``, in the root package: the engine, the sinks and the bus layer all use it
(``speechact.frame`` re-exports it)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from speechact.model.body import layout

# VRM's vowel mouth presets, in the order of ``MotionFrame.visemes``.
VISEME_NAMES: tuple[str, ...] = ("A", "I", "U", "E", "O")


@dataclass(frozen=True)
class MotionFrame:
    """One 30 fps frame of SMPL-X motion in the BEAT2 layout.

    t_s: time stamp on the audio clock (s) of the frame's start: frame n is at n / 30.
    poses: (165,) axis-angle, 55 joints (see ``speechact.model.body.layout``).
    trans: (3,) root translation (m).
    expressions: (100,) FLAME expression coefficients.
    joints: optional (55, 3) joint positions (m), when the producer computed them.
    index: frame number since the stream started.
    origin_s: ``time.monotonic()`` when the last audio sample this frame depends on reached
        the process (None for replayed recordings); latency = sink time - origin_s.
    speech_prob: the voice-activity detector's speaking probability for this frame's audio, in
        [0, 1] (``speechact.model.vad.VadStream``); None when no detector ran.
    due_s: ``time.monotonic()`` at which sinks present this frame: the wall time of its audio
        (frame n's start, ``t_s``) plus the session's fixed playback delay L, set by the stream
        when it runs with a constant latency (issue #12); None = present on arrival.
    visemes: (5,) float32 weights in [0, 1] of VRM's mouth presets A, I, U, E, O
        (``VISEME_NAMES``), from a causal formant analysis of the frame's audio
        (``speechact.model.face_live``); zeros in silence; None when no face stage ran.
    blink: (2,) float32 eyelid closure (left, right) in [0, 1], 1 = closed; None = no face stage.
    mouth_open: mouth openness in [0, 1] normalised to the speaker's running level (speech uses
        most of the range, silence closes it): what robot mouth servos follow; None = no face
        stage. The face stage also writes the gaze into ``poses`` (the L_Eye, R_Eye joints).
    """

    t_s: float
    poses: np.ndarray
    trans: np.ndarray
    expressions: np.ndarray
    joints: np.ndarray | None = None
    index: int = 0
    origin_s: float | None = None
    speech_prob: float | None = None
    due_s: float | None = None
    visemes: np.ndarray | None = None
    blink: np.ndarray | None = None
    mouth_open: float | None = None

    def __post_init__(self) -> None:
        if np.shape(self.poses) != (layout.POSE_DIM,):
            raise ValueError(f"MotionFrame.poses must be ({layout.POSE_DIM},), got {np.shape(self.poses)}")
        if np.shape(self.trans) != (3,):
            raise ValueError(f"MotionFrame.trans must be (3,), got {np.shape(self.trans)}")
        if np.shape(self.expressions) != (layout.EXPRESSION_DIM,):
            raise ValueError(
                f"MotionFrame.expressions must be ({layout.EXPRESSION_DIM},), got {np.shape(self.expressions)}"  # noqa: E501
            )
        if self.joints is not None and np.shape(self.joints) != (layout.NUM_JOINTS, 3):
            raise ValueError(
                f"MotionFrame.joints must be ({layout.NUM_JOINTS}, 3), got {np.shape(self.joints)}"
            )
        if self.speech_prob is not None and not 0.0 <= self.speech_prob <= 1.0:
            raise ValueError(f"MotionFrame.speech_prob must be in [0, 1] or None, got {self.speech_prob!r}")
        if self.visemes is not None and np.shape(self.visemes) != (len(VISEME_NAMES),):
            raise ValueError(
                f"MotionFrame.visemes must be ({len(VISEME_NAMES)},), got {np.shape(self.visemes)}"
            )
        if self.blink is not None and np.shape(self.blink) != (2,):
            raise ValueError(f"MotionFrame.blink must be (2,) (left, right), got {np.shape(self.blink)}")
        if self.mouth_open is not None and not 0.0 <= self.mouth_open <= 1.0:
            raise ValueError(f"MotionFrame.mouth_open must be in [0, 1] or None, got {self.mouth_open!r}")

    @property
    def jaw(self) -> np.ndarray:
        """The jaw joint's (3,) axis-angle, a view into ``poses``."""
        return self.poses[layout.JAW]
