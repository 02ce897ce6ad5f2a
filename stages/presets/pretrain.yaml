# Pretraining on simulated larvae (issue 19), layered over the demo preset:
#   dlpose run pretrain-curve --preset demo --config stages/presets/pretrain.yaml ...
# (`make pretrain-curve` runs it on a finished demo's work folder; niced, one thread).
# With this file `train-keypoints` and `train-segmenter` start round 0 from the pretrained
# weights, so a `dlpose refine` with it trains the pipeline's own models that way too. Not in
# the demo itself: walls measured on the shared 2-core machine under other sessions' load: the
# keypoint pretraining 1,396 s and its curve 2,128 s (float32), the segmenter's pretraining
# 2,023 s and its curve ~1,100 s (bfloat16).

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
  # The segmenter must be the one train-segmenter trains (the demo's: ResNet-18 Mask R-CNN at
  # 192 px, a 128-wide pyramid): another backbone, input size or width is refused. 1,000 of the
  # rendered frames (10 of each larva), 300 steps of 4 crops of 128 px: as many as the demo's
  # own round 0.
  segmenter_backbone: resnet18
  segmenter_input_size: 192
  segmenter_fpn_channels: 128
  segmenter_crop: 128
  segmenter_frames: 1000
  segmenter_steps: 300
  segmenter_batch_size: 4
  # bfloat16 on the CPU, as the demo's vision stages (both models; the keypoint curve's figures
  # in the README were measured with a float32 pretraining, before the demo took bfloat16)
  cpu_precision: bf16

# Every point of the curve trains the same steps (200 of 8 crops: the 8 trainings fit in about
# half an hour of one shared core) with and without pretraining; the test larva is never
# annotated. The demo's own round 0 trains 600 steps of 16 from random weights.
pretrain-curve:
  annotated: [0, 15, 30, 60, 120]
  steps: 200
  batch_size: 8
  holdout_videos: [larva_03]

# The segmenter's curve: the same annotated frames (the keypoint curve's draw), each point
# trained 150 steps of 4 crops from the pretrained weights and from random ones (half the
# demo's round 0, 300 steps of 4 on 32 frames; each training ~10 minutes of one shared core,
# so 15 frames only: `--set 'pretrain-segmenter-curve.annotated=[0, 15, 30]'` adds a point),
# its masks found as the demo's segment stage finds them.
pretrain-segmenter-curve:
  annotated: [0, 15]
  steps: 150
  batch_size: 4
  crop: 128
  score_threshold: 0.3
  cpu_precision: bf16
  holdout_videos: [larva_03]
