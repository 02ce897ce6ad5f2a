"""The paper's measures of synthesized motion (2.3, 2.4): how well the head follows its guiding
path (path NMPJPE, Pearson CC), the tail's and head's travel, the eigenwaves and eigenbodies,
and the Fréchet distance of two feature sets (FDD, on the classifier's features)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import sqrtm
from scipy.stats import pearsonr
from sklearn.decomposition import PCA

from stages.common.skeleton import HEAD, N_KEYPOINTS, body_length, joint_angles, segment_lengths


def path_nmpjpe(synth_head: np.ndarray, real_poses: np.ndarray) -> np.ndarray:
    """Head-only NMPJPE per sequence (...): mean over frames of ||head_synth - head_real|| / L.

    synth_head (..., T, 2); real_poses (..., T, 22, 2), whose head is the guiding path and
    whose body length L (per frame, stages.common.skeleton.body_length) normalizes the error.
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


# ------------------------------------------------------------ morphology and dynamics (2.4)


def pearson(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pearson CC and its two-sided p-value per series along the last axis (scipy.stats.pearsonr,
    vectorized). A series that does not vary has no correlation: NaN for both."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    constant = (np.ptp(a, axis=-1) == 0) | (np.ptp(b, axis=-1) == 0)
    # Constant series are replaced by a varying dummy (then masked), so scipy does not warn.
    dummy = np.arange(a.shape[-1], dtype=np.float64)
    a = np.where(constant[..., None], dummy, a)
    b = np.where(constant[..., None], dummy, b)
    result = pearsonr(a, b, axis=-1)
    r = np.where(constant, np.nan, result.statistic)
    return r, np.where(constant, np.nan, result.pvalue)


def travel_distance(poses: np.ndarray, keypoint: int) -> np.ndarray:
    """s(t) = ||p(t) - p(0)|| / L for one keypoint of sequences (..., T, 22, 2) -> (..., T);
    L is the sequence's mean body length (paper Fig. 4d: tail travel in body lengths)."""
    poses = np.asarray(poses, np.float64)
    travel = np.linalg.norm(poses[..., :, keypoint, :] - poses[..., :1, keypoint, :], axis=-1)
    return travel / body_length(poses).mean(axis=-1, keepdims=True)


def wave_vectors(poses: np.ndarray) -> np.ndarray:
    """The eigenwaves' input: the 11 segment lengths (tail to head) over their sum, (..., 11)."""
    lengths = segment_lengths(poses)
    return lengths / lengths.sum(axis=-1, keepdims=True)


class ShapeSpace:
    """Eigenwaves and eigenbodies (paper 2.4): PCA of the normalized segment-length vectors and
    of the 10 angles between adjacent segments, fitted on real frames (scikit-learn's PCA)."""

    def __init__(self, real_frames: np.ndarray, n_components: int = 4):
        frames = np.asarray(real_frames, np.float64).reshape(-1, N_KEYPOINTS, 2)
        if len(frames) <= n_components:
            raise ValueError(f"{len(frames)} frames cannot fit {n_components} components")
        self.waves_pca = PCA(n_components).fit(wave_vectors(frames))
        self.bodies_pca = PCA(n_components).fit(joint_angles(frames))

    def waves(self, poses: np.ndarray) -> np.ndarray:
        """Eigenwave scores (..., n_components) of poses (..., 22, 2)."""
        return self._project(self.waves_pca, wave_vectors(poses))

    def bodies(self, poses: np.ndarray) -> np.ndarray:
        """Eigenbody scores (..., n_components) of poses (..., 22, 2)."""
        return self._project(self.bodies_pca, joint_angles(poses))

    @staticmethod
    def _project(pca: PCA, vectors: np.ndarray) -> np.ndarray:
        flat = vectors.reshape(-1, vectors.shape[-1])
        return pca.transform(flat).reshape(*vectors.shape[:-1], pca.n_components_)


def frechet_distance(mu1: np.ndarray, cov1: np.ndarray, mu2: np.ndarray, cov2: np.ndarray) -> float:
    """||mu1 - mu2||^2 + Tr(S1 + S2 - 2 (S1 S2)^(1/2)) (FID's form, as the public FDD code; the
    paper's equation prints the norm unsquared). sqrtm of a product of two covariances may come
    back complex from rounding; the imaginary part is discarded as FID implementations do."""
    mu1, mu2 = np.atleast_1d(mu1), np.atleast_1d(mu2)
    cov1, cov2 = np.atleast_2d(cov1), np.atleast_2d(cov2)
    root = sqrtm(cov1 @ cov2)
    if not np.isfinite(root).all():
        # Singular products (fewer samples than features): FID's fix, a small ridge.
        ridge = np.eye(len(cov1)) * 1e-6
        root = sqrtm((cov1 + ridge) @ (cov2 + ridge))
    diff = mu1 - mu2
    return float(diff @ diff + np.trace(cov1) + np.trace(cov2) - 2 * np.trace(np.real(root)))


def feature_frechet(real: np.ndarray, synth: np.ndarray) -> float:
    """The Fréchet distance between two feature sets (n, d), from their means and covariances."""
    return frechet_distance(real.mean(0), np.cov(real, rowvar=False),
                            synth.mean(0), np.cov(synth, rowvar=False))  # fmt: skip
