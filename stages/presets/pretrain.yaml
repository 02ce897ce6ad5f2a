# Pretraining on simulated larvae (issue 19), layered over the demo preset:
#   dlpose run pretrain-curve --preset demo --config stages/presets/pretrain.yaml ...
# (`make pretrain-curve` runs it on a finished demo's work folder; niced, one thread).
# With this file `train-keypoints` starts round 0 from the pretrained weights, so a
# `dlpose refine` with it trains the pipeline's own model that way too. Not in the demo itself:
# the demo already takes ~30 minutes on 2 cores, and this adds ~30 more.

# The keypoint model must be the one train-keypoints trains (the demo's: HRNet-W18-small on
# 128 x 64 crops): weights of another crop size are refused. Budget for 2 CPU cores: 3,000
# rendered frames of 100 procedural larvae (rendering takes seconds), 1,500 steps of 16.
pretrain:
  enabled: true
  backbone: hrnet_w18_small
  crop_size: [128, 64]
  frames: 3000
  sequences: 100
  val_frames: 200
  steps: 1500
  batch_size: 16
  epoch_steps: 500

# Every point of the curve trains the same steps (200 of 8 crops: the 8 trainings fit in about
# half an hour of one shared core) with and without pretraining; the test larva is never
# annotated. The demo's own round 0 trains 400 steps of 32 from random weights.
pretrain-curve:
  annotated: [0, 15, 30, 60, 120]
  steps: 200
  batch_size: 8
  holdout_videos: [larva_03]
