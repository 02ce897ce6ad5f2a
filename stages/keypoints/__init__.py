"""Keypoints: HRNet heatmaps on the crops, their training, estimation and evaluation."""
