# The recipe of the bundled demo model (speechact/model/assets/default): the small CPU
# sizes on the two real BEAT2 takes (speaker 2 "scott", 124 s; the last 20 % of each take held
# out), shorter than `small` so that it trains in under an hour on a 2-core CPU, with a higher
# learning rate to make up for the fewer steps. Reproduce with: bash scripts/train_bundled.sh DATA_DIR
# Centred MFCC features (config/model/small.yaml). The same recipe with `framing: causal` (47 ms
# less latency) was trained with three seeds and not shipped: wrist acceleration 1.70-1.96x real
# against 1.48-1.58x (model/assets/MODEL_CARD.md, "Causal-MFCC retrain").
model: small
seed: 0
data:
  window_frames: 64
  stride_frames: 8
  holdout_frac: 0.2         # the last 20 % of each take is held out
  mirror: true
vqvae:
  lr: 3.0e-4
  batch_size: 16
  max_steps: 3000
  val_every: 500
  checkpoint_every: 500
  grad_clip: 1.0
  val_clips: 4
  val_max_frames: 1800
  alpha_vel: 1.0
  alpha_acc: 1.0
  vq_weight: 1.0
  gp_weight: 1.0
  gp_trans_weight: 1.0
  boundary_acc_weight: 5.0    # no jumps where one code window meets the next (issue #11)
  points_hands_weight: 4.0    # the ~10 hand points count for something (issue #16)
translator:
  lr: 3.0e-4
  batch_size: 16
  max_steps: 3000
  val_every: 500
  checkpoint_every: 500
  grad_clip: 1.0
  val_clips: 4
  val_max_frames: 1800
  contrastive_weight: 0.1
  queue_size: 1024
  tau: 0.7
  exclude_same_speaker: false   # one speaker in the shipped data
  prev_code_replace: 0.5      # half the previous-code inputs random: no leaning on teacher forcing
  window_frames: 256          # longer than the decoder's 76-frame receptive field
  warmup_codes: 16            # the first 16 codes (2.1 s) of a cold window are not in the loss
face:
  lr: 3.0e-4
  batch_size: 16
  max_steps: 2000
  val_every: 500
  checkpoint_every: 500
  grad_clip: 1.0
  val_clips: 4
  val_max_frames: 1800
  jaw_weight: 1.0
  expr_weight: 1.0
