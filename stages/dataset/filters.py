"""The smoothing filters of pose sequences and the measures of what they remove (jitter) and keep
(the peristaltic wave)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd
from scipy.interpolate import interp1d
from scipy.ndimage import gaussian_filter1d, median_filter
from scipy.signal import savgol_filter
from sklearn.decomposition import PCA

from pipeline.errors import InputError
from stages.common.skeleton import HEAD, TAIL, body_length, segment_lengths
from stages.formats import posetable

#: Fewest complete poses to fit the shape model on: with fewer than two per coordinate the
#: components would follow the noise; the projection is then skipped (said in the summary).
MIN_SHAPE_FRAMES = 88


@dataclass(frozen=True)
class Params:
    # Measured on 3-FPS poses with 1%-of-body-length jitter (synthetic crawls with 0.3-0.8 Hz
    # strides, the simulator's procedural larva, larvaworld tracks): with the
    # Gaussian below, 12 shape components cut the NMPJPE by 25-45% and keep the segment-length
    # oscillation within 5% of the truth (10 to 14 do about as well; 4-6 flatten the wave,
    # 20+ keep more of the error).
    shape_components: int = 12
    # At 3 FPS a stride is only 4-7 frames and a segment's contraction 2-3: every
    # Savitzky-Golay window that removes jitter (5 frames quadratic: wave amplitude 0.76-0.80
    # of the truth at 0.5 Hz; 9 frames degree 6: 0.88) flattens the wave. A narrow Gaussian
    # (sigma 0.4 frames, weights about 0.04 / 0.92 / 0.04) takes the last frame-to-frame
    # jitter off and keeps the wave (0.94-1.00 of the truth), so it is the default here.
    method: Literal["savgol", "gaussian", "median"] = "gaussian"
    # Savitzky-Golay / median window in frames, and the Savitzky-Golay polynomial degree.
    window: int = 5
    polyorder: int = 2
    # Gaussian sigma in frames (method "gaussian").
    sigma: float = 0.4
    # Longest run of missing frames that is interpolated; longer gaps split the sequence.
    # Two frames at 3 FPS are 0.7 s, about a third of a stride: more would invent motion.
    max_gap: int = 2

    def __post_init__(self):
        if self.window < 1 or self.window % 2 == 0:
            raise ValueError(f"window must be a positive odd number of frames, got {self.window}")
        if not 0 <= self.polyorder < self.window:
            raise ValueError(
                f"polyorder must be in [0, window), got {self.polyorder} (window {self.window})"
            )
        if self.sigma <= 0:
            raise ValueError(f"sigma must be positive, got {self.sigma}")
        if self.max_gap < 0:
            raise ValueError(f"max_gap must be >= 0, got {self.max_gap}")
        if not 0 <= self.shape_components <= 44:
            raise ValueError(f"shape_components must be in [0, 44], got {self.shape_components}")


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of each run of True in a 1-D boolean mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def _filter(x: np.ndarray, p: Params) -> np.ndarray:
    """Filter one gap-free stretch."""
    if p.method == "gaussian":
        return gaussian_filter1d(x, p.sigma, mode="nearest")
    window = min(p.window, len(x) if len(x) % 2 else len(x) - 1)
    if p.method == "median":
        return median_filter(x, size=window, mode="nearest")
    if window <= p.polyorder:  # a stretch too short to fit the polynomial: left as it is
        return x.copy()
    # mode="interp" fits the polynomial to the first and last windows instead of padding, so
    # the ends of a clip are not pulled towards a made-up value.
    return savgol_filter(x, window, p.polyorder, mode="interp")


def smooth_series(x: np.ndarray, p: Params) -> np.ndarray:
    """Smooth one coordinate over the frames of one clip (NaN = missing)."""
    x = np.asarray(x, dtype=np.float64)
    filled = x.copy()
    for start, stop in true_runs(np.isnan(x)):
        if start > 0 and stop < len(x) and stop - start <= p.max_gap:
            filled[start:stop] = np.interp(
                np.arange(start, stop), [start - 1, stop], [x[start - 1], x[stop]]
            )
    out = np.full_like(x, np.nan)
    for start, stop in true_runs(~np.isnan(filled)):
        out[start:stop] = _filter(filled[start:stop], p)
    return out


def smooth_poses(kp: np.ndarray, p: Params) -> np.ndarray:
    """Smooth a clip's poses (T, 22, 2) on a regular frame grid, per keypoint coordinate."""
    kp = np.asarray(kp, dtype=np.float64)
    flat = kp.reshape(len(kp), -1)
    out = np.stack([smooth_series(flat[:, j], p) for j in range(flat.shape[1])], axis=1)
    return out.reshape(kp.shape).astype(np.float32)


def jitter_terms(kp: np.ndarray) -> tuple[float, int]:
    """(sum, count) of the per-frame jitter of one clip's consecutive poses (T, 22, 2).

    Per frame t: mean over keypoints of ||p(t+1) - 2 p(t) + p(t-1)||, over the body length at t.
    Frames touching a missing pose are left out. Sums, so clips pool with their own weights.
    """
    kp = np.asarray(kp, dtype=np.float64)
    if len(kp) < 3:
        return 0.0, 0
    second = np.linalg.norm(kp[2:] - 2 * kp[1:-1] + kp[:-2], axis=-1).mean(axis=-1)
    values = second / body_length(kp[1:-1])
    values = values[np.isfinite(values)]
    return float(values.sum()), len(values)


def jitter_measure(sequences: list[np.ndarray]) -> float:
    """Mean |second difference| / body length over the frames of several clips."""
    terms = [jitter_terms(kp) for kp in sequences]
    count = sum(n for _, n in terms)
    return sum(s for s, _ in terms) / count if count else float("nan")


def wave_amplitude(sequences: list[np.ndarray]) -> float:
    """Segment-length oscillation amplitude: the std over time of each of the 11 segment
    lengths within a clip, averaged over segments and over clips (weighted by frames)."""
    total, weight = 0.0, 0
    for kp in sequences:
        lengths = segment_lengths(kp)
        lengths = lengths[np.isfinite(lengths).all(axis=-1)]
        if len(lengths) < 2:
            continue
        total += lengths.std(axis=0).mean() * len(lengths)
        weight += len(lengths)
    return total / weight if weight else float("nan")


def _body_frames(kp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses (N, 22, 2) in body coordinates: (aligned poses, centroids (N, 1, 2), rotations
    (N, 2, 2) that turn the tail-to-head axis onto +x)."""
    centroid = kp.mean(axis=1, keepdims=True)
    axis = kp[:, HEAD] - kp[:, TAIL]
    angle = np.arctan2(axis[:, 1], axis[:, 0])
    cos, sin = np.cos(angle), np.sin(angle)
    rotation = np.stack([np.stack([cos, sin], -1), np.stack([-sin, cos], -1)], -2)
    return np.einsum("nij,nkj->nki", rotation, kp - centroid), centroid, rotation


def project_shapes(kp: np.ndarray, n_components: int) -> np.ndarray | None:
    """Every complete pose of kp (N, 22, 2) projected onto the first n_components principal
    components of the aligned shapes (incomplete poses returned as they are). None when there
    are fewer than MIN_SHAPE_FRAMES complete poses to fit the components on."""
    kp = np.asarray(kp, dtype=np.float64)
    complete = np.isfinite(kp).all(axis=(1, 2))
    if n_components == 0 or complete.sum() < max(MIN_SHAPE_FRAMES, n_components + 1):
        return None
    aligned, centroid, rotation = _body_frames(kp[complete])
    flat = aligned.reshape(len(aligned), -1)
    pca = PCA(n_components).fit(flat)
    shapes = pca.inverse_transform(pca.transform(flat)).reshape(aligned.shape)
    out = kp.copy()
    # The rotations are orthogonal: their transpose turns the shapes back.
    out[complete] = np.einsum("nji,nkj->nki", rotation, shapes) + centroid
    return out


def _regular_grid(rows: pd.DataFrame, first: int, last: int) -> pd.DataFrame:
    """The clip's rows on every frame first..last (absent frames as NaN rows, time filled).
    The source frame column is left out: frames.csv traces every kept frame to its source."""
    rows = rows.drop(columns=[posetable.SOURCE_COLUMN], errors="ignore")
    frames = np.arange(first, last + 1)
    grid = rows.set_index("frame").reindex(frames)
    grid.index.name = "frame"
    grid["video"] = rows["video"].iloc[0]
    grid["clip"] = rows["clip"].iloc[0]
    known = rows["frame"].to_numpy()
    if len(known) >= 2:
        time = interp1d(known, rows["time_s"].to_numpy(), fill_value="extrapolate")
        grid["time_s"] = time(frames)
    else:
        grid["time_s"] = rows["time_s"].iloc[0]
    return grid.reset_index()[rows.columns]


def smooth_table(
    poses: pd.DataFrame,
    p: Params,
    clip_ranges: dict[str, tuple[int, int]] | None = None,
    path: str = "poses.csv",
) -> tuple[pd.DataFrame, dict]:
    """Smooth every clip of a pose table; returns (smoothed table, summary).

    clip_ranges: clip id -> (first_frame, last_frame) from clips.csv; each clip is put on that
    frame range. None: each clip's own first to last frame.
    """
    grids = []
    for clip_id, rows in posetable.clips(poses):
        first, last = int(rows["frame"].iloc[0]), int(rows["frame"].iloc[-1])
        if clip_ranges is not None:
            if clip_id not in clip_ranges:
                raise InputError(path, f"clip {clip_id!r} is not in clips.csv")
            lo, hi = clip_ranges[clip_id]
            if first < lo or last > hi:
                raise InputError(path, f"clip {clip_id!r} has frames outside {lo}..{hi}")
            first, last = lo, hi
        grids.append(_regular_grid(rows, first, last))
    before = [posetable.keypoints(grid) for grid in grids]
    # The shape model is fitted on all the clips together (one larva's shapes), then each
    # clip is filtered in time on its own.
    sizes = np.cumsum([len(kp) for kp in before])[:-1]
    projected = project_shapes(np.concatenate(before), p.shape_components) if before else None
    shaped = np.split(projected, sizes) if projected is not None else before
    parts, after = [], []
    filled = unfilled = 0
    for grid, kp, kp_shaped in zip(grids, before, shaped, strict=True):
        smoothed = smooth_poses(kp_shaped, p)
        missing_before = np.isnan(kp).any(axis=(1, 2))
        missing_after = np.isnan(smoothed).any(axis=(1, 2))
        filled += int((missing_before & ~missing_after).sum())
        unfilled += int(missing_after.sum())
        after.append(smoothed)
        parts.append(posetable.with_keypoints(grid, smoothed))
    table = pd.concat(parts, ignore_index=True) if parts else poses.iloc[:0].copy()
    summary = {
        "shape_components": p.shape_components if projected is not None else 0,
        "method": p.method,
        "window": p.window,
        "polyorder": p.polyorder,
        "sigma": p.sigma,
        "max_gap": p.max_gap,
        "clips": len(parts),
        "frames_in": len(poses),
        "frames_out": len(table),
        "frames_interpolated": filled,
        "frames_missing": unfilled,
        "jitter_before": jitter_measure(before),
        "jitter_after": jitter_measure(after),
    }
    return table, summary
