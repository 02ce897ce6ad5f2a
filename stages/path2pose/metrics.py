"""How well a synthesized head follows its guiding path (paper 2.3): path NMPJPE and Pearson CC."""

from __future__ import annotations

import numpy as np

from stages.skeleton import HEAD, body_length


def path_nmpjpe(synth_head: np.ndarray, real_poses: np.ndarray) -> np.ndarray:
    """Head-only NMPJPE per sequence (...): mean over frames of ||head_synth - head_real|| / L.

    synth_head (..., T, 2); real_poses (..., T, 22, 2), whose head is the guiding path and
    whose body length L (per frame, stages.skeleton.body_length) normalizes the error.
    """
    synth_head, real_poses = np.asarray(synth_head), np.asarray(real_poses)
    if synth_head.shape != (*real_poses.shape[:-2], 2):
        raise ValueError(
            f"synthesized head path {synth_head.shape} does not match poses {real_poses.shape}"
        )
    error = np.linalg.norm(synth_head - real_poses[..., HEAD, :], axis=-1)
    return (error / body_length(real_poses)).mean(axis=-1)


def path_cc(guide: np.ndarray, synth_head: np.ndarray) -> np.ndarray:
    """Pearson CC between guiding and synthesized head path per sequence (...).

    Computed per coordinate over time and averaged over x and y (paper 2.3); a coordinate
    that does not vary in either path has no correlation (NaN) and is left out of the mean.
    Vectorized over sequences, which scipy.stats.pearsonr is not for paired 2-D series.
    """
    guide, synth_head = np.asarray(guide, np.float64), np.asarray(synth_head, np.float64)
    if guide.shape != synth_head.shape or guide.shape[-1] != 2:
        raise ValueError(
            f"paths must both be (..., T, 2), got {guide.shape} and {synth_head.shape}"
        )
    a = guide - guide.mean(axis=-2, keepdims=True)
    b = synth_head - synth_head.mean(axis=-2, keepdims=True)
    denominator = np.sqrt((a * a).sum(axis=-2) * (b * b).sum(axis=-2))
    with np.errstate(invalid="ignore", divide="ignore"):
        per_coordinate = np.where(denominator > 0, (a * b).sum(axis=-2) / denominator, np.nan)
    valid = np.isfinite(per_coordinate)
    total = np.where(valid, per_coordinate, 0.0).sum(axis=-1)
    count = valid.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)
