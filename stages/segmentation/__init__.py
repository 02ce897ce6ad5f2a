"""Segmentation: Mask R-CNN (torchvision) and the classical threshold baseline, and the crops
around the larva the keypoint model reads."""
