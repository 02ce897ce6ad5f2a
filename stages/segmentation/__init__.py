"""Step 3: Mask R-CNN (torchvision) and the classical threshold baseline segment the larva; the
crops around it that the keypoint model reads."""
