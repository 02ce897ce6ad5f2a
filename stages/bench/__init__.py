"""`make bench`: speed and memory figures as ratios against baselines run in the same process."""
