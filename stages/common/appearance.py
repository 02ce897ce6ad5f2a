"""How a larva looks in a frame, measured against its 22 keypoints: the image statistics the
simulator's renders are held to against real frames (score-real's `real.look.*`, simulate's
`simulate.look.*`).

Each pixel near the body gets body coordinates from the keypoints: `s`, the position along the
centerline (0 the tail, 1 the head) of its nearest point, and `d`, its signed distance from the
centerline in local half widths (0 the midline, +-1 the body edge). The frame is first brought
to a common scale (the body `length_px` long; the keypoint model sees crops at about that size),
so that a real larva 470 px long and a simulated one 96 px long are compared as the models see
them. Of the mid-body (s 0.2-0.8), with the background level (the median beyond 2.5 half
widths) taken away and divided by the profile's peak:
- core: brightness on the midline (|d| < 0.2): the gut core a real larva shows darker;
- glow: brightness just past the edge (1.15 < |d| < 1.45): the halo of out-of-focus signal;
- band_contrast: the segment bands, the spread of brightness along the body (|d| 0.3-0.8,
  trend over a segment's length removed) over its mean;
- noise: the spread of the background's pixel-to-pixel noise;
and along the body, over the pixels within 0.9 half widths of the midline:
- tail_end: the brightness of the body's second tenth from the tail tip (s 0.1-0.2) over the
  mid-body's (s 0.3-0.7): the real DLPose larva's terminal segments and posterior spiracles
  make its tail end its brightest part (1.48 on frames 0-19 of shared/reference), where the
  simulator's larva is about evenly bright (1.1). A keypoint model needs some such cue to tell
  a larva's head from its tail.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

from stages.common.skeleton import body_length, centerline, widths

LOOK_FIGURES = ("core", "glow", "band_contrast", "noise", "tail_end")
#: |d| bins of the cross profile, in half widths
PROFILE_EDGES = np.round(np.arange(0.0, 2.01, 0.1), 2)


def body_coordinates(
    shape: tuple[int, int], keypoints: np.ndarray, reach: float = 3.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pixel indices (n,) into the flattened frame, s (n,), d (n,)) of the pixels within
    `reach` half widths of the centerline of `keypoints` (22, 2)."""
    nodes = centerline(keypoints)  # (12, 2)
    half = np.r_[0.0, widths(keypoints) / 2, 0.0]  # at the nodes: 0 at the tail and head tips
    reach_px = reach * half.max()
    lo = np.floor(np.nanmin(nodes, 0) - reach_px).astype(int)
    hi = np.ceil(np.nanmax(nodes, 0) + reach_px).astype(int)
    height, width = shape
    x0, y0 = max(lo[0], 0), max(lo[1], 0)
    x1, y1 = min(hi[0], width - 1), min(hi[1], height - 1)
    ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
    pixels = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    a, b = nodes[:-1], nodes[1:]
    ab = b - a
    t = np.clip(((pixels[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-9), 0, 1)
    nearest = a + t[..., None] * ab  # (n, 11, 2)
    dist = np.linalg.norm(pixels[:, None] - nearest, axis=-1)
    k = dist.argmin(1)
    rows = np.arange(len(pixels))
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(ab, axis=1))]
    s = (cum[k] + t[rows, k] * np.linalg.norm(ab[k], axis=1)) / cum[-1]
    local = half[k] + t[rows, k] * (half[k + 1] - half[k])
    # mid-body only in the figures: the tips' half width goes to 0, so floor it at a quarter
    local = np.maximum(local, 0.25 * half.max())
    rel = pixels - nearest[rows, k]
    side = np.sign(ab[k, 0] * rel[:, 1] - ab[k, 1] * rel[:, 0])
    d = side * dist[rows, k] / local
    keep = np.abs(d) <= reach
    index = (pixels[keep, 1] * width + pixels[keep, 0]).astype(np.int64)
    return index, s[keep], d[keep]


def look(frames: list[np.ndarray], keypoints: np.ndarray, length_px: float = 96.0) -> dict:
    """The look figures (LOOK_FIGURES, means over the frames) and the mean cross profile
    (`profile`, per PROFILE_EDGES bin) of frames (h, w) with their keypoints (n, 22, 2)."""
    per_frame, profiles = [], []
    for frame, points in zip(frames, keypoints, strict=True):
        if not np.isfinite(points).all():
            continue
        factor = length_px / float(body_length(points))
        image = frame.astype(np.float32)
        if factor < 1:
            image = cv2.resize(image, None, fx=factor, fy=factor, interpolation=cv2.INTER_AREA)
            points = (points + 0.5) * factor - 0.5
        figures, profile = _frame_look(image, points)
        if figures is not None:
            per_frame.append(figures)
            profiles.append(profile)
    if not per_frame:
        return {}
    out = {name: float(np.nanmean([f[name] for f in per_frame])) for name in LOOK_FIGURES}
    out["profile"] = np.nanmean(profiles, axis=0).round(4).tolist()
    return out


def _frame_look(image: np.ndarray, points: np.ndarray):
    index, s, d = body_coordinates(image.shape, points)
    values = image.ravel()[index]
    background = float(np.median(values[np.abs(d) > 2.5])) if (np.abs(d) > 2.5).any() else 0.0
    mid = (s > 0.2) & (s < 0.8)
    bins = np.digitize(np.abs(d[mid]), PROFILE_EDGES) - 1
    profile = np.array(
        [values[mid][bins == i].mean() if (bins == i).any() else np.nan for i in range(20)]
    )
    profile = profile - background
    peak = np.nanmax(profile)
    if not peak > 0:
        return None, None
    profile = profile / peak
    centres = PROFILE_EDGES[:-1] + 0.05
    core = float(np.nanmean(profile[centres < 0.2]))
    glow = float(np.nanmean(profile[(centres > 1.15) & (centres < 1.45)]))
    band = mid & (np.abs(d) > 0.3) & (np.abs(d) < 0.8)
    along = np.histogram(s[band], bins=120, range=(0.2, 0.8), weights=values[band])[0]
    counts = np.histogram(s[band], bins=120, range=(0.2, 0.8))[0]
    ok = counts > 0
    along = np.where(ok, along / np.maximum(counts, 1), np.nan)
    trend = gaussian_filter1d(np.nan_to_num(along, nan=np.nanmean(along)), sigma=120 / (0.6 * 11))
    detrended = (along - trend)[ok]
    band_contrast = float(np.std(detrended) / max(np.nanmean(along) - background, 1e-9))
    outside = mid & (np.abs(d) > 2.5)  # beside the mid-body: far from the tips and the edge
    high = image - cv2.GaussianBlur(image, (0, 0), 2.0)
    noise = float(np.std(high.ravel()[index[outside]]) / peak) if outside.any() else np.nan
    body = np.abs(d) < 0.9
    end, middle = body & (s >= 0.1) & (s < 0.2), body & (s >= 0.3) & (s < 0.7)
    tail_end = np.nan
    if end.any() and middle.any():
        tail_end = float((values[end].mean() - background) / (values[middle].mean() - background))
    figures = {
        "core": core,
        "glow": glow,
        "band_contrast": band_contrast,
        "noise": noise,
        "tail_end": tail_end,
    }
    return figures, profile
