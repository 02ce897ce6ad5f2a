"""Step 6: Path2Pose: the model (model.py), its trainer (trainer.py; the stage train.py), long
sequences (long_sequences.py; the stage synthesize.py), the comparison models (baselines.py,
train_baselines.py), the evaluation (metrics.py, classifier.py, paper.py; the stage
evaluate.py), and the report page of the dataset and the model (report.py)."""
