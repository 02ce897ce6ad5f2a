"""Path2Pose: the model (model.py), its trainer (train.py), long sequences (synthesize.py)."""

from stages.path2pose import bench, synthesize, train

__all__ = ["bench", "synthesize", "train"]
