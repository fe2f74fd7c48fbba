# The CPU recipe (the default of `speechact train`): small model sizes, real BEAT2 takes.
#   speechact train vqvae      --data takes/ --out runs/small
#   speechact train translator --data takes/ --out runs/small
#   speechact train face       --data takes/ --out runs/small
model: small
seed: 0
data:
  window_frames: 64
  stride_frames: 8
  holdout_frac: 0.2         # the last 20 % of each take is held out
  mirror: true
vqvae:
  lr: 1.0e-4
  batch_size: 16
  max_steps: 6000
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
translator:
  lr: 1.0e-4
  batch_size: 16
  max_steps: 6000
  val_every: 500
  checkpoint_every: 500
  grad_clip: 1.0
  val_clips: 4
  val_max_frames: 1800
  contrastive_weight: 0.1
  queue_size: 1024
  tau: 0.7
  exclude_same_speaker: false   # one speaker in the shipped data
  prev_code_replace: 0.5    # half the previous-code inputs random (exposure bias; the authors' 0.5)
  window_frames: 256        # 64 codes, longer than the decoder's 76-frame receptive field
  warmup_codes: 16          # the first 16 codes (2.1 s) of a cold window are not in the loss
face:
  lr: 1.0e-4
  batch_size: 16
  max_steps: 4000
  val_every: 500
  checkpoint_every: 500
  grad_clip: 1.0
  val_clips: 4
  val_max_frames: 1800
  jaw_weight: 1.0
  expr_weight: 1.0
