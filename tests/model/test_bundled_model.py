"""The bundled default model on speech it never heard: it moves with the speech.

Unseen audio: a LibriVox reader (another speaker, gender and recording chain) and ten seconds of
BEAT2 take 2_scott_0_3_3, which has no motion and was never used in training. Decoding is argmax
(temperature 0) and the random-code baseline uses fixed seeds, so these checks are deterministic.
"""

from __future__ import annotations

import numpy as np
import pytest

from speechact.driver.audio import load_audio_16k
from speechact.model import metrics
from speechact.model.body import layout
from speechact.model.body.models import load_body_model
from speechact.model.runtime import DEFAULT_MODEL_DIR, generate_offline
from tests.conftest import DATA, LIBRIVOX

UNSEEN = [LIBRIVOX, DATA / "2_scott_0_3_3_s10-20.wav"]
UPPER = [layout.JOINT_INDEX[n] for n in ("Head", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist")]
FROZEN_SPEED_M_S = 0.02  # upper-body joints moving slower than 2 cm/s on average: standing still
FROZEN_MAX_S = 1.0  # longest stretch of speech the body may stand still through
SPEECH_RMS = 0.02  # frame RMS above this (full scale 1.0) counts as speech
# With its code hold the bundled model measures wrist 1.30x / 1.34x and log-kinetic FID 11.7 / 12.3
# on these clips (without the hold: 1.48x / 1.58x and 14.1 / 14.8; real vs real FID 5.5-10.3).
WRIST_ACC_MAX_RATIO = 1.5  # issue #11's goal
FID_LK_MAX = 14.5


@pytest.fixture(scope="module")
def body():
    return load_body_model()


def _joints(body, motion):
    return body.joints(motion["poses"], np.zeros_like(motion["trans"]), np.zeros(10))


@pytest.fixture(scope="module")
def generated(body):
    out = {}
    for wav in UNSEEN:
        audio = load_audio_16k(wav)
        motion = generate_offline(DEFAULT_MODEL_DIR, audio, speaker=None, seed=0, temperature=0.0)
        out[wav.name] = (audio, motion, _joints(body, motion))
    return out


@pytest.fixture(scope="module")
def real_features(body):
    """Log-kinetic window features of real motion: the training parts (first 80 %) of the two
    whole shipped takes, translation removed, as ``speechact eval --real DIR`` uses them."""
    feats = []
    for name in ("2_scott_0_1_1", "2_scott_0_2_2"):
        z = np.load(DATA / f"{name}_body.npz")
        poses = np.zeros((z["poses"].shape[0], layout.POSE_DIM))
        poses[:, :66] = z["poses"]
        j = np.asarray(body.joints(poses, np.zeros((poses.shape[0], 3)), z["betas"]), np.float64)
        cut = int(round(j.shape[0] * 0.8))
        feats.append((metrics.log_kinetic_window_features(j[:cut]), metrics.wrist_acceleration_m_s2(j[:cut])))
    return np.concatenate([f for f, _ in feats]), float(np.mean([a for _, a in feats]))


@pytest.mark.parametrize("wav", UNSEEN, ids=lambda p: p.stem)
def test_motion_has_real_motions_kinetics_on_unseen_speech(generated, real_features, wav):
    """Issue #11's measures on speech it never heard: log-kinetic FID against real motion and the
    wrist acceleration ratio (the retrained model with its code hold: FID 11.7 / 12.3, wrist 1.30x /
    1.34x; without the hold 14.1 / 14.8 and 1.48x / 1.58x, and the model before the retrain 22.8 /
    25.8 and 2.5x / 3.0x, which these bounds refuse on LibriVox). Random codes through the
    same decoder score 13-36 on these 10 s clips: the kinetics come from the decoder, and two
    minutes of one speaker do not make the translator beat chance here (the model card)."""
    _, _, joints = generated[wav.name]
    real, real_acc = real_features
    fid = metrics.log_kinetic_fid(real, metrics.log_kinetic_window_features(joints))
    assert fid < FID_LK_MAX, f"log-kinetic FID {fid:.1f}"
    ratio = metrics.wrist_acceleration_m_s2(joints) / real_acc
    assert ratio < WRIST_ACC_MAX_RATIO, f"wrist acceleration {ratio:.2f}x the real motion's"


def test_div_out_is_positive(generated):
    clips = [j[:150] for _, _, j in generated.values()]
    assert metrics.div_out(clips) > 0.05


@pytest.mark.parametrize("wav", UNSEEN, ids=lambda p: p.stem)
def test_no_frozen_stretch_while_speaking(generated, wav):
    audio, _, joints = generated[wav.name]
    rel = joints[:, UPPER] - joints[:, :1]  # root-relative, (T, 5, 3)
    speed = np.linalg.norm(np.diff(rel, axis=0), axis=-1).mean(axis=-1) * layout.MOTION_FPS  # (T-1,)
    spf = 16000 / layout.MOTION_FPS
    rms = np.array(
        [np.sqrt(np.mean(audio[int(i * spf) : int((i + 1) * spf)] ** 2)) for i in range(speed.shape[0])]
    )
    frozen_speaking = (speed < FROZEN_SPEED_M_S) & (rms > SPEECH_RMS)
    longest = run = 0
    for f in frozen_speaking:
        run = run + 1 if f else 0
        longest = max(longest, run)
    assert longest / layout.MOTION_FPS < FROZEN_MAX_S, f"frozen for {longest} frames while speaking"
    assert (rms > SPEECH_RMS).mean() > 0.3, "the clip should be mostly speech"


def test_face_follows_the_audio(generated):
    _, motion, _ = generated[LIBRIVOX.name]
    jaw = motion["poses"][:, layout.JAW]
    assert jaw.std(axis=0).max() > 1e-3, "the jaw moves"
    assert np.isfinite(motion["expressions"]).all() and motion["expressions"].std() > 0
