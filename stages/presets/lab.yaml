# A lab's videos (`make refine` / `make reproduce` apply this file over the preset, before the
# lab's own CONFIG): no video of the simulator's is among them, so the names the demo preset
# holds out (its test larva, larva_03) mean nothing here. Nothing is held out of annotation,
# and the dataset's test larvae are drawn by windows.test_fraction; to name your own, set
# `windows.test_videos` (and `sample.holdout_videos`) in your CONFIG file.
sample:
  holdout_videos: []
outliers:
  holdout_videos: []
refine-baseline:
  holdout_videos: []
windows:
  test_videos: []
