# SpeechAct at the size the authors trained (Zhang et al., §4.1, and the released trainer,
# trainer/smplx_body_retnet.py): codebook 2048 x 512, w_m = 4, a causal conv audio encoder on
# 64 MFCC coefficients plus an onset channel, RetNet 16 layers x 256 wide x 16 heads (the
# RetNet class's defaults, 2 layers x 8 heads, are not what the trainer builds). The FFN width
# is not in the paper: 512 = 2 x dim with the doubled value width (RetNet's convention).
# Needs a GPU to train in reasonable time; see config/train/paper.yaml.
# Live cost (benchmarks/engine_bench.py, README "Performance"): at 16 layers the engine's
# real-time factor on one CPU core is about 0.11, over the 0.1 budget, so this is an offline
# (or multi-thread) size; with `layers: 8` it is about 0.074 and streams live on one core.
points:
  num_surface: 256          # + 52 keypoints = 308 hybrid points per frame
  body_model: mannequin-x   # or a path to SMPLX_NEUTRAL.npz
features: {}                # MfccConfig defaults (speechact.model.features): centred, as SpeechAct's
                            # torchaudio MFCC; `framing: causal` saves 47 ms of latency (see the README)
vqvae:
  num_codes: 2048
  code_dim: 512
  width: 512
  w_m: 4
  enc_blocks: 2
  dec_blocks: 2
  kernel: 3
  dilation_growth: 3
  quantizer: ema
  beta: 0.25
  ema_decay: 0.99
  dead_code_threshold: 0.01
gp:
  width: 512
  blocks: 4
translator:
  prev_code_dropout: 0.0
  audio_encoder: conv       # dilated causal convs over the frames, one vector per code window
  encoder_width: 256
  encoder_blocks: 4         # dilations 1, 2, 4, 8: 32 frames (1.07 s) of context
  encoder_kernel: 3
  encoder_dilation_growth: 2
  onset: true               # a 65th input per frame: the onset strength (model/features.py)
  lookahead_windows: 0      # 0..3 windows of future audio (133 ms each, added latency)
  retention:
    dim: 256
    heads: 16
    layers: 16
    ffn_dim: 512
    value_factor: 2
    dropout: 0.1
face:
  encoder: mfcc             # the live default; `speechact train face --wav2vec2 DIR` for the paper's
  width: 256
  blocks: 6
  kernel: 3
  dilation_growth: 2
  adapt_blocks: 2
  attn_heads: 4
