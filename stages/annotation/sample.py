"""Stage `sample`: choose the frames a person annotates first (round 0).

The paper sampled 1 in 30 of the kept frames uniformly. `uniform` does that within the clips of
each video (every `rate`-th kept frame of the clips, in time order, starting half a step in),
so the frames spread over all videos and clips. `diverse` picks as many frames per video by
appearance instead, as DeepLabCut's k-means frame extraction does: each frame is reduced to a
small picture of the larva (found by the classical segmenter, turned along its main axis), the
pictures are clustered by k-means (scikit-learn), and the frame nearest each cluster's centre
is taken; unlike a whole-frame thumbnail, this clusters by the larva's shape rather than by
where in the dish it is. A frame already annotated is never chosen again.

Output `samples/samples.csv`: video, source_frame, frame (kept index), clip, reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pandas as pd

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.formats import labels as label_table
from stages.formats.clips import clip_frames
from stages.formats.samples import COLUMNS, FILE_NAME
from stages.formats.videos import videos_of
from stages.segmentation.classical import classical_mask

THUMBNAIL = (32, 16)  # width, height of the larva picture k-means clusters (along x)


@dataclass(frozen=True)
class Params:
    method: Literal["uniform", "diverse"] = "uniform"
    rate: int = 30  # one frame in `rate` of each video's kept frames in clips (the paper: 30)
    # Videos no frame is chosen from: the demo keeps one larva unseen by the vision models, so
    # their figures are measured on an animal they never learned from.
    holdout_videos: tuple[str, ...] = ()

    def __post_init__(self):
        if self.rate < 1:
            raise ValueError(f"sample.rate must be at least 1, got {self.rate}")


def uniform(candidates: pd.DataFrame, rate: int) -> tuple[np.ndarray, list[str]]:
    """Every `rate`-th candidate, starting half a step in; (positions, reasons)."""
    picks = np.arange(rate // 2, len(candidates), rate)
    if len(picks) == 0 and len(candidates):
        picks = np.array([len(candidates) // 2])
    return picks, [f"uniform, 1 in {rate} of the kept frames in clips"] * len(picks)


def larva_thumbnail(image: np.ndarray) -> np.ndarray:
    """A small picture of the larva turned along its main axis (THUMBNAIL, float32 in [0, 1])."""
    mask = classical_mask(image)
    if mask.sum() < 5:
        return np.zeros(THUMBNAIL[::-1], np.float32)
    ys, xs = np.nonzero(mask)
    centre = np.array([xs.mean(), ys.mean()])
    cov = np.cov(np.stack([xs, ys]))
    evals, evecs = np.linalg.eigh(cov)
    axis = evecs[:, -1]
    angle = np.degrees(np.arctan2(axis[1], axis[0]))
    length = 4.0 * np.sqrt(evals[-1]) + 4  # about the body length
    scale = THUMBNAIL[0] / max(length, 1.0)
    m = cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])), angle, scale)
    m[:, 2] += np.array(THUMBNAIL) / 2 - centre
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    thumb = cv2.warpAffine(gray.astype(np.float32), m, THUMBNAIL, flags=cv2.INTER_AREA)
    return thumb / max(float(thumb.max()), 1e-6)


def diverse(
    candidates: pd.DataFrame, frames_dir: Path, rate: int, seed: int
) -> tuple[np.ndarray, list[str]]:
    """One frame per k-means cluster of larva pictures, len(candidates) / rate clusters."""
    from sklearn.cluster import KMeans

    k = max(1, round(len(candidates) / rate))
    if len(candidates) <= k:
        return np.arange(len(candidates)), ["diverse: every candidate"] * len(candidates)
    features = []
    for file in candidates["file"]:
        image = cv2.imread(str(frames_dir / file), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InputError(frames_dir / file, "cannot read the stored frame")
        features.append(larva_thumbnail(image).ravel())
    features = np.asarray(features)
    km = KMeans(n_clusters=k, n_init=4, random_state=seed).fit(features)
    picks, reasons = [], []
    for c in range(k):
        members = np.flatnonzero(km.labels_ == c)
        distance = np.linalg.norm(features[members] - km.cluster_centers_[c], axis=1)
        picks.append(int(members[np.argmin(distance)]))
        reasons.append(f"diverse: nearest the centre of k-means cluster {c + 1} of {k}")
    order = np.argsort(picks)
    return np.asarray(picks)[order], [reasons[i] for i in order]


def choose(
    frames_root: Path, clips_root: Path, videos: list[str], annotated: set, params: Params, seed
) -> pd.DataFrame:
    """The sample of every video (see the module docstring)."""
    rows = []
    for video in videos:
        if video in params.holdout_videos:
            continue
        candidates = clip_frames(frames_root / video, clips_root / video)
        fresh = [(video, int(s)) not in annotated for s in candidates["source_frame"]]
        candidates = candidates[fresh].reset_index(drop=True)
        if candidates.empty:
            continue
        if params.method == "uniform":
            picks, reasons = uniform(candidates, params.rate)
        else:
            picks, reasons = diverse(candidates, frames_root / video, params.rate, seed)
        chosen = candidates.iloc[picks]
        for row, reason in zip(chosen.itertuples(index=False), reasons, strict=True):
            rows.append((video, int(row.source_frame), int(row.frame), row.clip, reason))
    return pd.DataFrame(rows, columns=COLUMNS)


def run(ctx: Context) -> None:
    params: Params = ctx.params
    table = label_table.read(ctx.inputs["labels"])
    annotated = set(zip(table["video"], table["source_frame"].astype(int), strict=True))
    videos = videos_of(ctx.inputs["clips"])
    chosen = choose(ctx.inputs["frames"], ctx.inputs["clips"], videos, annotated, params, ctx.seed)
    chosen.to_csv(ctx.out / FILE_NAME, index=False)
    ctx.metric("sample.frames", len(chosen))
    if chosen.empty:
        ctx.warn("no frame to sample: every kept frame in a clip is annotated already")


STAGE = Stage(
    name="sample",
    run=run,
    inputs=("frames", "clips", "labels"),
    outputs=("samples",),
    params=Params,
    doc="choose the frames of the first annotation round (1 in 30, or diverse by k-means)",
)
