"""Training of SpeechAct's three stages, in the paper's order, on a CPU, one GPU or DDP.

1. ``vqvae``: VQ-VAE over hybrid points, with G_P trained beside it on the decoded points
   (detached), L = L_rec + vq_weight L_vq + gp_weight L_GP.
2. ``translator``: loads the trained VQ-VAE (``--vqvae`` or ``OUT/vqvae.pt``) and freezes it;
   ground-truth codes come from its encoder; L = CE + contrastive_weight * Eq. 5, with
   p = time-average of the softmax-weighted codebook features of the logits, p+ = time-average
   of the ground-truth code vectors, negatives from a ``FeatureQueue`` that never offers a row
   its own take (clip id = take). The queue is per process and starts empty on ``--resume``.
   Optionally (``translator.*`` keys, see ``TranslatorTrain``): previous-code inputs replaced
   by random codes, its own longer windows with cold warm-up codes out of the loss, and the
   retention state carried across consecutive windows (``TakeWalkSampler``). Validation is
   teacher-forced and free-running (``free_running_metrics``).
3. ``face``: the face generator, MFCC causal encoder or frozen wav2vec2.

Distributed: under ``torchrun`` (``WORLD_SIZE`` > 1) each process joins a process group (gloo on
CPU, nccl on CUDA), reads its share of the windows through a ``DistributedSampler`` and runs
DDP; ``batch_size`` is per process. The VQ codebook's EMA statistics are summed over ranks and
code restarts broadcast from rank 0, so every rank holds the same weights; each checkpoint
records a hash of every rank's full state and training stops if they differ. Rank 0 alone
shows progress, validates and writes checkpoints.

Every configuration value is checked against the data before the first step (window against
the takes and w_m, codebook size against the code positions, batch size against the windows,
point count against the body model); the error names the key.

``--resume`` continues from ``OUT/<stage>.pt`` (weights, Adam state, step, RNG) with the same
recipe (only the stage's ``max_steps`` may change); the data order restarts at an epoch start.

One job per module: ``distributed`` (the process group), ``data`` (takes, checks, batch order),
``stage`` (what the loop needs from a stage), ``vqvae_stage``, ``translator_stage``,
``face_stage`` (one per stage), ``loop`` (``train_stage``). Every name is re-exported here.
"""

from __future__ import annotations

from speechact.model.train.data import (
    STATS_MAX_FRAMES,
    StageData,
    TakeWalkSampler,
    _to,
    check_batch,
    check_windows,
    scan_data,
)
from speechact.model.train.distributed import PROCESS_GROUP_TIMEOUT, Dist, setup_distributed
from speechact.model.train.face_stage import FaceStage
from speechact.model.train.loop import train_stage
from speechact.model.train.stage import Stage
from speechact.model.train.translator_stage import TranslatorStage, free_running_metrics
from speechact.model.train.vqvae_stage import VQVAEStage

__all__ = [
    "PROCESS_GROUP_TIMEOUT",
    "STATS_MAX_FRAMES",
    "Dist",
    "FaceStage",
    "Stage",
    "StageData",
    "TakeWalkSampler",
    "TranslatorStage",
    "VQVAEStage",
    "_to",
    "check_batch",
    "check_windows",
    "free_running_metrics",
    "scan_data",
    "setup_distributed",
    "train_stage",
]
