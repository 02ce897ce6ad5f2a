"""Step 3: keypoints: HRNet heatmaps on the crops, their training, estimation and evaluation."""
