# The demo: synthetic videos, small models, CPU, minutes. Each section overrides only what
# differs from the paper's settings (the Params defaults).
run:
  seed: 0
  device: auto

simulate:
  larvae: 4          # one video per larva; one of them becomes the test split
  seconds: 150       # 450 frames at 3 FPS per larva, before still periods are cut
  size: [384, 384]   # 96 px/mm: the larva is about 96 px long (the paper: 2000 px, 500 px/mm)
  nuisance: mild     # a real dish: uneven light, agar, the rim, debris, a food clump, a bubble

windows:
  step: 5            # twice the paper's overlap: more windows from the demo's 10 minutes of video

# A 147k-parameter Path2Pose (the paper's: 2.0 M) that trains in minutes on 2 CPU cores.
# Learning rates are raised from the paper's 1e-4 / 5e-4: at those, a few epochs learn
# almost nothing.
train-path2pose:
  batch_size: 64
  epochs: 60         # about 3 minutes here; path CC on the test larva about 0.96 by epoch 50
  lr_g: 1.0e-3
  lr_d: 1.0e-3
  pose_hidden: 32
  pose_out: 32
  mix_hidden: 64
  mix_out: 32
  enc_d_model: 64
  enc_d_k: 16
  enc_d_v: 16
  enc_d_inner: 128
  enc_heads: 4
  enc_layers: 2
  dec_embed: 64
  dec_widths: [32, 16]
  dec_d_model: 32
  dec_d_k: 16
  dec_d_v: 16
  dec_d_inner: 64
  dec_heads: 2
  dec_t_hidden: 32
  head_hidden: 32
  disc_channels: [32, 64, 64, 64, 128]
  # Windows in units of the larva's own body length (issue 15): without it, long sequences
  # drift in size (0.81 of the real length by piece 4 on this data).
  body_units: true

# The comparison models at demo length: the baselines (MSE, cheap) get the epochs the demo's
# Path2Pose gets; the two GAN variants (an epoch costs one or two of Path2Pose's) start from
# the trained Path2Pose's encoders and discriminator and train only 6 epochs.
train-baselines:
  hidden: 64
  epochs: 60
  variant_epochs: 6
  variant_warm_start: true
  lr: 1.0e-3

# A small classifier trained 20 epochs (about 100 steps: at 10 it had not converged and every
# model looked nearly real); the test larva's windows in all four quarter turns.
evaluate:
  folds: 5
  classifier_epochs: 20
  classifier_channels: [16, 32, 32, 32, 32]
  classifier_lr: 2.0e-3
  classifier_min_steps: 80  # the pieces of the long sequences: one batch per epoch
  rotations: [0, 90, 180, 270]
  long_stride: 10
