"""Step 5: temporal smoothing of the poses (smooth) and the 40-frame windows of the dataset
(windows)."""
