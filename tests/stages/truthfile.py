"""A complete truth file (as stages.simulation.simulate writes it) around given poses, for the
scoring tests that need the simulator's truth without rendering a video."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.formats.truth import TRUTH_FILE
from stages.simulation.behaviour import STATE_NAMES


def write_truth(folder: Path, keypoints: np.ndarray, fps: float = 100.0, size=(1000, 1000)):
    """truth.npz in `folder` with keypoints (T, 22, 2) at source frames 0..T-1."""
    kp = np.asarray(keypoints, np.float32)
    n = len(kp)
    folder.mkdir(parents=True, exist_ok=True)
    np.savez(
        folder / TRUTH_FILE,
        keypoints=kp,
        frame=np.arange(n, dtype=np.int64),
        time_s=np.arange(n) / fps,
        state=np.zeros(n, np.int8),
        state_names=np.array(STATE_NAMES),
        box=np.concatenate([kp.min(axis=1), kp.max(axis=1)], axis=1),
        shortening=np.zeros((n, 11), np.float32),
        calcium=np.zeros((n, 11), np.float32),
        fps=np.float64(fps),
        width=np.int64(size[0]),
        height=np.int64(size[1]),
        px_per_mm=np.float64(100.0),
        body_length_px=np.float64(200.0),
        seed=np.int64(0),
        video_file=np.array(f"{folder.name}.avi"),
        drive=np.array("test"),
        track=np.array("test"),
        nuisance=np.array("none"),
        blur_sigma_px=np.zeros(n, np.float32),
        visible_fraction=np.ones(n, np.float32),
        debris=np.zeros((0, 5), np.float32),
        debris_parts=np.zeros((0, 4), np.float32),
        debris_xy=np.zeros((n, 0, 2), np.float32),
        bubbles=np.zeros((0, 3), np.float32),
        rim=np.zeros(3, np.float32),
    )
