# The quality preset: a Path2Pose close to the paper's size trained for the better part of an
# hour on this project's 2-core CPU, on the demo's data. It is layered over the demo preset
# (the data, the annotation rounds and the pose models are the demo's; a test keeps this file
# to the Path2Pose sections), so run it as `make quality` does:
#   dlpose refine --annotator simulated --preset demo --config stages/presets/quality.yaml ...
#   dlpose run --preset demo --config stages/presets/quality.yaml --workdir work/quality
# (niced: the machine is shared).

# 609k generator and 429k discriminator parameters (the paper: 2.0 M and 1.7 M): the paper's
# topology with about half its widths, which trains about twice as fast per step on the CPU.
train-path2pose:
  batch_size: 64     # 8 updates per epoch of the demo's 532 windows (256 would give 2)
  epochs: 200        # 37 minutes on the AVX2 machine's two cores (11 s an epoch; the Xeon: 23, 7 s)
  lr_g: 5.0e-4
  lr_d: 5.0e-4
  # Annealed over the 200 epochs as the demo's over its 60 (x 0.1 + 0.9 e^-0.015 epoch: 0.15
  # of the start at the end); the demo's own decay (0.05) would reach its floor by epoch 60.
  lr_decay: 0.015
  # alpha, the path loss's weight (the paper: 0.1). The loss is an MSE in the dataset's units,
  # where a body is 0.25 long: the demo at alpha 0.1 ends with its heads 4 % of a body off
  # their guides, a path MSE of 7e-5, which alpha makes 7e-6 beside an adversarial loss of
  # 0.18: the head's path is left to thousands of epochs of adversarial training (the paper
  # trains 20,000). On the demo's dataset (AVX2 machine, issue 15): alpha 1 reached path
  # NMPJPE / CC 0.028 / 0.989, alpha 10 0.019 / 0.995 with the classifier's accuracy / FDD
  # 0.68 / 5.1 (alpha 1: 0.61 / 3.5, within the folds' spread); the discriminator still
  # shapes the body. (The demo at alpha 10: path 0.012 / 0.997, FDD 11.9 against 14.8, but
  # its drawn meander's body grew to 1.12 of its length, against 1.08 at 0.1; at 100:
  # 0.007 / 0.999 and FDD 16.2.)
  path_weight: 10.0
  body_units: true
  pose_hidden: 64
  pose_out: 64
  mix_hidden: 128
  mix_out: 64
  enc_d_model: 128
  enc_d_k: 32
  enc_d_v: 32
  enc_d_inner: 256
  enc_heads: 4
  enc_layers: 2
  dec_embed: 128
  dec_widths: [64, 32]
  dec_d_model: 64
  dec_d_k: 32
  dec_d_v: 32
  dec_d_inner: 128
  dec_heads: 4
  dec_t_hidden: 64
  head_hidden: 64
  disc_channels: [64, 128, 128, 128, 256]

# Path2Pose alone: the comparison models are the demo's business.
train-baselines:
  models: []

evaluate:
  folds: 5
  classifier_epochs: 20
  classifier_channels: [16, 32, 32, 32, 32]
  classifier_lr: 2.0e-3
  classifier_min_steps: 80  # the pieces of the long sequences: one batch per epoch
  rotations: [0, 90, 180, 270]
  long_stride: 10
