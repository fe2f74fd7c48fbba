"""Evaluation reports: the metrics of ``speechact.model.metrics`` for generated motion, next to the
ground truth (the floor) and two baselines, as a JSON-able dict, a printed table and plots.

Two modes:

- **clip** (:func:`evaluate_clip`): one generated clip with its audio and, optionally, its ground
  truth. Metrics that need a distribution use fixed windows of the clip: FID_k on windows of
  ``window_s`` every ``hop_s`` (default 2 s every 0.5 s), Div-out on non-overlapping windows of
  ``window_s``, Div-in on non-overlapping ``DIV_IN_CLIP_S`` (10 s) pieces (the whole clip when
  shorter). BeatAlign, LD and LVD use the whole clip.
- **dataset** (:func:`evaluate_dataset`): the test split of a BEAT2 folder cut into 10 s clips;
  the motion for each clip's audio comes from ``speechact.model.runtime.generate_offline``
  (see :func:`runtime_generate`). FID_k and Div-out are over the clips; the other metrics are
  means over clips.

Rows of every report:

- ``generated``: the motion under test;
- ``ground_truth``: the real motion scored like generated motion: FID_k, LD and LVD are 0 by
  construction (the floor), its BeatAlign and Div show what real motion reaches;
- ``mean_pose``: one pose held still (the mean of the reference motion's parameters; axis-angle
  vectors averaged component-wise, fine for the small spread of one speaker's poses);
- ``random_codes``: random codebook codes decoded by the model when a model is given and its
  runtime offers ``decode_random_codes``; otherwise the substitute ``gt_segments_shuffled``:
  1 s pieces of the ground truth drawn uniformly with replacement (seeded) and joined with the
  jump at each join faded out over 4 frames (one code): real motion, in an order unrelated to
  the audio (:func:`shuffled_segments_motion`). The row's ``source`` says which one was used.

One job per module: ``motion`` (the clip container), ``baselines`` (mean pose, shuffled ground
truth), ``generator`` (the runtime's motion for a model), ``room_noise`` (the non-speech test
clip), ``believable`` (speech vs non-speech measures), ``clip`` (clip mode and the per-row
scoring), ``dataset`` (dataset mode), ``report`` (table, JSON, plots). Every name is re-exported
here: ``from speechact.model import evaluate; evaluate.evaluate_clip(...)``.
"""

from __future__ import annotations

from speechact.model.evaluate.baselines import (
    SHUFFLE_BLEND_FRAMES,
    SHUFFLE_SEGMENT_FRAMES,
    mean_pose_motion,
    shuffled_segments_motion,
)
from speechact.model.evaluate.believable import (
    MOTION_KEYS,
    RealReference,
    load_real_reference,
    motion_measures,
    noise_test_speeds,
    speech_mask,
    vad_info,
)
from speechact.model.evaluate.clip import (
    CLIP_HOP_S,
    CLIP_WINDOW_S,
    DIV_IN_CLIP_S,
    HAND_KEYS,
    METRIC_KEYS,
    REPORT_FORMAT,
    ROWS,
    _hand_row,
    evaluate_clip,
)
from speechact.model.evaluate.dataset import (
    DATASET_CLIP_S,
    dataset_clips,
    evaluate_dataset,
)
from speechact.model.evaluate.generator import (
    GENERATE_CALL,
    RUNTIME_MODULE,
    runtime_generate,
    runtime_random_codes,
)
from speechact.model.evaluate.motion import (
    Motion,
    generated_motion,
    joints_of,
)
from speechact.model.evaluate.report import (
    format_table,
    to_jsonable,
    write_plots,
)
from speechact.model.evaluate.room_noise import (
    CLICK_DECAY_MS,
    CLICK_PEAK_DBFS,
    CLICK_RATE_HZ,
    HUM_DBFS,
    MAINS_HARMONICS,
    MAINS_HZ,
    NOISE_STRETCH_S,
    NOISE_STRETCHES,
    PINK_LOW_HZ,
    keyboard_clicks,
    mains_hum,
    noise_stretch,
    pink_noise,
    room_noise_clip,
)

__all__ = [
    "CLICK_DECAY_MS",
    "CLICK_PEAK_DBFS",
    "CLICK_RATE_HZ",
    "CLIP_HOP_S",
    "CLIP_WINDOW_S",
    "DATASET_CLIP_S",
    "DIV_IN_CLIP_S",
    "GENERATE_CALL",
    "HAND_KEYS",
    "HUM_DBFS",
    "MAINS_HARMONICS",
    "MAINS_HZ",
    "METRIC_KEYS",
    "MOTION_KEYS",
    "Motion",
    "NOISE_STRETCHES",
    "NOISE_STRETCH_S",
    "PINK_LOW_HZ",
    "REPORT_FORMAT",
    "ROWS",
    "RUNTIME_MODULE",
    "RealReference",
    "SHUFFLE_BLEND_FRAMES",
    "SHUFFLE_SEGMENT_FRAMES",
    "_hand_row",
    "dataset_clips",
    "evaluate_clip",
    "evaluate_dataset",
    "format_table",
    "generated_motion",
    "joints_of",
    "keyboard_clicks",
    "load_real_reference",
    "mains_hum",
    "mean_pose_motion",
    "motion_measures",
    "noise_stretch",
    "noise_test_speeds",
    "pink_noise",
    "room_noise_clip",
    "runtime_generate",
    "runtime_random_codes",
    "shuffled_segments_motion",
    "speech_mask",
    "to_jsonable",
    "vad_info",
    "write_plots",
]
