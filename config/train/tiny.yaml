# Smoke-test recipe: tiny model, a few steps (tests and CI; seconds on a CPU).
model: tiny
seed: 0
data:
  window_frames: 32
  stride_frames: 16
  holdout_frac: 0.2
  mirror: false
vqvae:
  lr: 2.0e-3
  batch_size: 8
  max_steps: 20
  val_every: 10
  checkpoint_every: 10
  val_clips: 2
  val_max_frames: 120
translator:
  lr: 2.0e-3
  batch_size: 8
  max_steps: 20
  val_every: 10
  checkpoint_every: 10
  val_clips: 2
  val_max_frames: 120
  queue_size: 64
  prev_code_replace: 0.5    # exercise the exposure-bias and warm-up paths
  warmup_codes: 2
face:
  lr: 2.0e-3
  batch_size: 8
  max_steps: 20
  val_every: 10
  checkpoint_every: 10
  val_clips: 2
  val_max_frames: 120
