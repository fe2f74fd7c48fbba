# Small sizes for CPU training and live CPU inference (the bundled demo model).
points:
  num_surface: 64           # + 52 keypoints = 116 hybrid points per frame
  body_model: mannequin-x
features: {}                # centred MFCC (64 ms lookahead); `framing: causal` (17 ms) made the
                            # bundled recipe's wrists jerkier in 3 seeds: model/assets/MODEL_CARD.md
vqvae:
  num_codes: 256
  code_dim: 64
  width: 128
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
  width: 256
  blocks: 3
translator:
  prev_code_dropout: 0.1
  retention:
    dim: 128
    heads: 4
    layers: 2
    ffn_dim: 256
    value_factor: 2
    dropout: 0.1
face:
  encoder: mfcc
  width: 96
  blocks: 4
  kernel: 3
  dilation_growth: 2
  adapt_blocks: 1
  attn_heads: 4
