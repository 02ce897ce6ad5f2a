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

# Annotation rounds: round 0 is the paper's 1 frame in 30 (about 50 frames); the test larva
# (larva_03) is never annotated, so every pose figure on it is on frames no label came from.
sample:
  holdout_videos: &test [larva_03]

# bfloat16 on the CPU (`cpu_precision: bf16`, training.cpu_autocast) for the vision models:
# training and inference: on this machine's AMX 1.5-2.8x faster, the figures unchanged (the
# same trained models scored both ways: mask IoU 0.9333 / 0.9331, NMPJPE 0.00747 / 0.00747).
# A CPU without native bfloat16 runs them in float32, with a warning.

# Mask R-CNN at demo size: a ResNet-18 FPN that sees frames reduced to 192 px (the larva is
# then ~48 px long) and trains on 128 px crops; 300 steps reach a mask IoU of ~0.90 on the
# test larva. A later round retrains it (150 steps from the round before) only when the round's
# corrections show it was wrong (`retrain_below`: its mask IoU below 0.65 on one of the round's
# frames; on frames it gets right it scores 0.72 or more): re-segmenting every kept frame after
# each round costs minutes, for masks that are mostly right already; the corrected frames
# retrain the keypoint model, whose errors they mostly are.
# The feature pyramid 128 wide (torchvision's 256): its 3 x 3 convolutions and the RPN head's,
# at 256, were most of the detector's work at this size; at 128 a training step here took
# 0.85 -> 0.52 s and inference 115 -> 55 ms a frame (one thread), and the masks on the
# annotated larvae's frames no label came from were as good (seed 1: mask IoU 0.61 both, box
# recall 0.65 / 0.66, a food clump followed in both; seed 2 at 128: 0.94, 1.0; the closing note
# of issue 34).
train-segmenter:
  backbone: resnet18
  input_size: 192
  fpn_channels: 128
  crop: 128
  batch_size: 4
  steps: 300
  refine_steps: 150
  retrain_below: 0.65
  epoch_steps: 100
  cpu_precision: bf16

# A 300-step detector's scores sit lower than a fully trained one's: at 0.5, 2 of the test
# larva's 416 frames (in view and sharp) went missing; one larva per dish, so the best
# detection near where the larva was is taken down to 0.3.
segment:
  score_threshold: 0.3
  cpu_precision: bf16

# 2:1 crops at half the paper's size: the larva is ~96 px long in the frame, ~98 px in the crop
crop:
  size: [128, 64]

# HRNet-W18-small (timm) at 128 x 64, heatmaps at stride 2. Round 0 trains 600 steps: 400
# gave nearly the same round-0 model (test-larva NMPJPE 0.00869 against 0.00863, same seed),
# but in the demo round 1 then came out worse than round 0 (0.00840 against 0.00822): the
# refinement rounds fine-tune from round 0 and need it converged.
# Batches of 16 (the paper's 32): half the work of every step, in train-keypoints, refine-baseline
# and score-real's first-frames fine-tunes. Round 0 trained both ways on the same labels, 3 seeds,
# NMPJPE on the annotated larvae's frames no label came from: 0.0071 against 0.0068 (medians
# 0.0064 / 0.0063); on the real frames' tuning half (0-19), 2 seeds: 0.032 / 0.033 against
# 0.038 / 0.026, no swaps (the closing note of issue 34).
train-keypoints:
  backbone: hrnet_w18_small
  crop_size: [128, 64]
  batch_size: 16
  steps: 600
  refine_steps: 200
  epoch_steps: 200
  cpu_precision: bf16

estimate:
  cpu_precision: bf16

# Two refinement rounds of 15 frames each: at most 5 % of kept frames ever annotated
outliers:
  queue_size: 15
  holdout_videos: *test
export-queue:
  max_rounds: 2
refine-baseline:
  holdout_videos: *test

windows:
  step: 5            # twice the paper's overlap: more windows from the demo's 10 minutes of video
  test_videos: *test

# A 147k-parameter Path2Pose (the paper's: 2.0 M) that trains in minutes on 2 CPU cores.
# Learning rates are raised from the paper's 1e-4 / 5e-4: at those, a few epochs learn
# almost nothing.
train-path2pose:
  batch_size: 64
  epochs: 60         # about 3 minutes here; path CC on the test larva about 0.96 by epoch 50
  lr_g: 1.0e-3
  lr_d: 1.0e-3
  # Annealed over the demo's 60 epochs (lr x 0.1 + 0.9 e^-0.05 epoch, down to 0.14 of its start):
  # at the paper's decay (e^-0.0005 epoch: constant over 60) the last epoch is a draw from a
  # GAN still swinging, and the checkpoint is the last epoch's: one demo run's validation path
  # CC went 0.990 at epoch 56 -> 0.959 at 59 -> 0.970 at 60, its long sequence's body 0.82.
  lr_decay: 0.05
  lr_floor: 0.1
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
  # ... and in its own heading, for the generator and the critic alike (issue 15): over the
  # same 60 epochs the generator's bodies came out 9 % too long for their initial poses in
  # the global frame, 0-2 % in the body's, and a drawn meander's smallest piece went from
  # 0.62 to 0.90 of the real length once the critic judged windows in body units too.
  body_frame: true
  # The output is placed about the guide, the head's given path: at demo length the head
  # otherwise stays 9 % of a body length off the path it was given (path CC 0.96).
  path_anchor: true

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
