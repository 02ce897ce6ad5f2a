"""Path2Pose: the model (model.py), its trainer (train.py), long sequences (synthesize.py), the
comparison models (baselines.py, train_baselines.py) and the evaluation (classifier.py,
evaluate.py)."""

from stages.path2pose import bench, evaluate, gpu_check, synthesize, train, train_baselines

__all__ = ["bench", "evaluate", "gpu_check", "synthesize", "train", "train_baselines"]
