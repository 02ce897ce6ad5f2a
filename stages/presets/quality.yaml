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
  epochs: 200        # 37 minutes on the AVX2 machine's two cores (11 s an epoch; the Xeon: 23, 7 s;
                     # the Zen 5 EPYC: 23, 7 s)
  lr_g: 5.0e-4
  lr_d: 5.0e-4
  # Annealed over the 200 epochs as the demo's over its 60 (x 0.1 + 0.9 e^-0.015 epoch: 0.15
  # of the start at the end); the demo's own decay (0.05) would reach its floor by epoch 60.
  lr_decay: 0.015
  # path_weight: the default, 1, chosen on the demo's validation clips at the demo's size
  # (trainer.Params). Before the path loss was in body lengths this preset weighed its MSE 10,
  # and reached path NMPJPE / CC 0.019 / 0.995; in body lengths at weight 1, three seeds (the
  # Zen 5 EPYC of 2026-12-24, 23-34 minutes of training each): 0.0013 / 0.99998, classifier
  # accuracy / FP rate / FDD 0.61 / 0.45 / 3.7, the drawn meander 0.95-1.07 (means over the
  # seeds; the README's table has each seed).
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
