"""The outlier detector: per-frame signals of a bad pose (PCA of the poses + PersistAD, motion,
confidence, shape, a head/tail flip) and the choice of the frames to queue."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd
from sklearn.decomposition import PCA

from stages.common.skeleton import HEAD, TAIL, body_length, segment_lengths
from stages.formats import posetable

SIGNALS = ("pca", "motion", "confidence", "shape", "flip", "segment")


#: What a queued frame no signal flagged is queued for: it is among the nearest to a bar.
NEAREST = "nearest"


# --- PersistAD -----------------------------------------------------------------------------
def _check_persist_ad(window: int, side: str, agg: str) -> None:
    if window < 1:
        raise ValueError(f"persist_ad: window must be at least 1, got {window}")
    if side not in ("both", "positive", "negative"):
        raise ValueError(f"persist_ad: side must be both, positive or negative, got {side!r}")
    if agg not in ("median", "mean"):
        raise ValueError(f"persist_ad: agg must be median or mean, got {agg!r}")


def _deviation(
    x: np.ndarray, window: int, c: float, agg: str, min_periods: int | None
) -> tuple[np.ndarray, float]:
    """PersistAD's d(t) (NaN where undefined) and its threshold Q3 + c (Q3 - Q1) of |d|."""
    series = pd.Series(np.asarray(x, dtype=np.float64))
    past = series.shift(1).rolling(
        window, min_periods=window if min_periods is None else min_periods
    )
    level = past.median() if agg == "median" else past.mean()
    d = (series - level).to_numpy()
    if np.isnan(d).all():
        return d, np.nan
    q1, q3 = np.nanquantile(np.abs(d), [0.25, 0.75])
    return d, float(q3 + c * (q3 - q1))


def _counted(d: np.ndarray, side: str) -> np.ndarray:
    """Where d(t)'s sign counts for `side`: everywhere for "both", d > 0 for "positive", d < 0
    for "negative" (False where d is NaN, except for "both")."""
    if side == "positive":
        return d > 0
    if side == "negative":
        return d < 0
    return np.ones(len(d), bool)


def persist_ad(
    x: np.ndarray,
    window: int = 1,
    c: float = 3.0,
    side: Literal["both", "positive", "negative"] = "both",
    agg: Literal["median", "mean"] = "median",
    min_periods: int | None = None,
) -> np.ndarray:
    """ADTK's PersistAD on a 1-D series: 1.0 (anomaly), 0.0, or NaN where undefined.

    ADTK 0.6.2 does not run on pandas 3, so it is written out here with its semantics (its
    Pipenet of DoubleRollingAggregate, InterQuartileRangeAD and a sign check):
    d(t) = x(t) minus the median (or mean) of the `window` values before t, NaN until those
    hold `min_periods` valid values (all `window` of them by default) or where x(t) is NaN;
    Q1, Q3 = quartiles of |d| over the series (NaN skipped, linear interpolation, as pandas and
    numpy compute them); anomaly where |d(t)| > Q3 + c (Q3 - Q1), and for side "positive" only
    where d(t) > 0, for "negative" only where d(t) < 0.
    """
    _check_persist_ad(window, side, agg)
    d, threshold = _deviation(x, window, c, agg, min_periods)
    undefined = np.isnan(d)
    out = np.full(len(d), np.nan)
    if undefined.all():
        return out
    flag = (np.abs(d) > threshold) & _counted(d, side)
    out[~undefined] = flag[~undefined].astype(np.float64)
    return out


def persist_ad_ratio(
    x: np.ndarray,
    window: int = 1,
    c: float = 3.0,
    side: Literal["both", "positive", "negative"] = "both",
    agg: Literal["median", "mean"] = "median",
    min_periods: int | None = None,
) -> np.ndarray:
    """|d(t)| over PersistAD's threshold (0 where `side` excludes d(t), NaN where undefined):
    above 1 exactly where persist_ad flags, up to rounding; below 1 it still ranks the frames
    PersistAD lets pass (the queue is filled from them when fewer are flagged)."""
    _check_persist_ad(window, side, agg)
    d, threshold = _deviation(x, window, c, agg, min_periods)
    size = np.where(_counted(d, side) | np.isnan(d), np.abs(d), 0.0)
    return over(size, threshold)


# --- the signals ---------------------------------------------------------------------------
def over(value: np.ndarray, bar: float) -> np.ndarray:
    """value / bar for values >= 0: a signal's size against the bar it must pass (1 = on it);
    NaN stays NaN; a zero bar makes any positive value infinitely far past it."""
    value = np.asarray(value, np.float64)
    if not np.isfinite(bar) or bar <= 0:
        return np.where(value > 0, np.inf, np.where(np.isnan(value), np.nan, 0.0))
    return value / bar


def both_ways(forward: np.ndarray, backward: np.ndarray) -> np.ndarray:
    """A signal's ratio against the frame before and the frame after (NaN where undefined) as
    one ratio per frame: the smaller of the two, or the one defined at a clip's ends. Above 1,
    the frame departs from both neighbours; a single wrong frame then stands out alone, not
    the right frame after it too (which PersistAD, comparing with the frame before, flags)."""
    return np.fmin(forward, backward)


def aligned(kp: np.ndarray) -> np.ndarray:
    """Poses (n, 22, 2) moved to their centroid and turned so tail -> head points along +x."""
    centred = kp - kp.mean(axis=1, keepdims=True)
    axis = kp[:, HEAD] - kp[:, TAIL]
    angle = np.arctan2(axis[:, 1], axis[:, 0])
    cos, sin = np.cos(-angle)[:, None], np.sin(-angle)[:, None]
    x, y = centred[..., 0], centred[..., 1]
    return np.stack([x * cos - y * sin, x * sin + y * cos], axis=-1)


def self_intersecting(kp: np.ndarray) -> np.ndarray:
    """(n,) whether each closed 22-point contour crosses itself (non-adjacent edges meet)."""
    a = kp
    b = np.roll(kp, -1, axis=1)
    n = kp.shape[1]
    i, j = np.triu_indices(n, k=2)
    keep = ~((i == 0) & (j == n - 1))  # the first and last edges share a point
    i, j = i[keep], j[keep]
    p, r = a[:, i], b[:, i] - a[:, i]
    q, s = a[:, j], b[:, j] - a[:, j]
    cross = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / cross
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / cross
    hit = (np.abs(cross) > 1e-12) & (t > 0) & (t < 1) & (u > 0) & (u < 1)
    return hit.any(axis=1)


@dataclass(frozen=True)
class Params:
    components: int = 5  # the paper: top 5 PCs
    window: int = 1  # PersistAD's
    c: float = 3.0
    side: Literal["both", "positive", "negative"] = "both"
    agg: Literal["median", "mean"] = "median"
    queue_size: int = 100  # frames queued for the next round
    min_gap: int = 3  # kept frames around a chosen one that are not queued too
    strategy: Literal["detector", "random"] = "detector"
    holdout_videos: tuple[str, ...] = ()  # never queued (the demo's test larva)
    # A larva's outline keeps its area as it crawls, bends and turns: the demo's segmenter's
    # masks of the annotated larvae lie within 0.81-1.17 of each video's median area (1,172
    # frames, default world); with rare bouts, C-bends, rears and rolls within 0.91-1.10 and 6
    # of 1,240 frames below 0.8 (runs, 0.74 at least). Where the larva crossed a food clump
    # the detection took the clump in, 1.35x the median area (1.61x at most): not the larva
    # alone. Such a frame is flagged `segment` (its area this share above its video's median,
    # or below it by the same factor).
    area_change: float = 0.25

    def __post_init__(self):
        if not 1 <= self.components <= 44:
            raise ValueError(f"outliers.components must be in 1..44, got {self.components}")
        if self.queue_size < 1:
            raise ValueError(f"outliers.queue_size must be at least 1, got {self.queue_size}")
        if self.min_gap < 0:
            raise ValueError(f"outliers.min_gap must be >= 0, got {self.min_gap}")
        if not self.area_change > 0:
            raise ValueError(f"outliers.area_change must be above 0, got {self.area_change}")


def area_ratios(poses: pd.DataFrame, areas: np.ndarray, change: float) -> np.ndarray:
    """Per frame, how far its detection's mask area (px, NaN where none) lies from the median
    of its video's, as a ratio to the bar `change` (1 = `change` above the median, or below it
    by the same factor: |log(area / median)| / log(1 + change)); 0 where there is no area."""
    ratio = np.zeros(len(poses))
    for _, rows in poses.groupby("video", sort=False):
        index = poses.index.get_indexer(rows.index)
        own = areas[index]
        if not (np.isfinite(own) & (own > 0)).any():
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            off = np.abs(np.log(own / np.nanmedian(own[own > 0])))
        ratio[index] = np.nan_to_num(off / np.log1p(change), nan=0.0, posinf=0.0)
    return ratio


def signals(poses: pd.DataFrame, p: Params, areas: np.ndarray | None = None) -> pd.DataFrame:
    """Per frame of a pose table (all videos): each signal's flag, and `strength`: the largest
    of the continuous signals' ratios to their bars (above 1 where one flags the frame; below
    1 it ranks the frames no signal flags). `areas`: the mask area (px) of the detection each
    pose was read from, aligned with `poses` (the `segment` signal; without it, it flags
    nothing)."""
    kp = posetable.keypoints(poses).astype(np.float64)
    complete = np.isfinite(kp).all(axis=(1, 2))
    out = pd.DataFrame(index=poses.index)
    for name in SIGNALS:
        out[name] = False
    ratios = {name: np.zeros(len(poses)) for name in ("pca", "motion", "confidence", "shape")}
    if areas is not None:
        ratios["segment"] = area_ratios(poses, np.asarray(areas, np.float64), p.area_change)
    if complete.sum() > p.components:
        shape = aligned(kp[complete]).reshape(int(complete.sum()), -1)
        # the top components' scores, and what they leave out: the distance of the pose from
        # their subspace (a single keypoint thrown off barely moves the top 5 scores)
        scores = np.full((len(kp), p.components + 1), np.nan)
        pca = PCA(p.components, random_state=0).fit(shape)
        scores[complete, :-1] = pca.transform(shape)
        residual = shape - pca.inverse_transform(scores[complete, :-1])
        scores[complete, -1] = np.linalg.norm(residual, axis=1)
        for _, rows in poses.groupby(["video", "clip"], sort=False):
            position = poses.index.get_indexer(rows.sort_values("frame").index)
            for k in range(p.components + 1):
                x = scores[position, k]
                forward = persist_ad_ratio(x, p.window, p.c, p.side, p.agg)
                backward = persist_ad_ratio(x[::-1], p.window, p.c, p.side, p.agg)[::-1]
                ratio = np.nan_to_num(both_ways(forward, backward))
                ratios["pca"][position] = np.maximum(ratios["pca"][position], ratio)
    steps_in = np.full(len(kp), np.nan)  # the keypoints' mean step from the frame before, BL
    steps_out = np.full(len(kp), np.nan)  # to the frame after
    for _, rows in poses.groupby(["video", "clip"], sort=False):
        index = poses.index.get_indexer(rows.sort_values("frame").index)
        step = np.linalg.norm(np.diff(kp[index], axis=0), axis=2).mean(axis=1)
        step /= np.nanmedian(body_length(kp[index]))
        steps_in[index[1:]], steps_out[index[:-1]] = step, step
    for _, rows in poses.groupby("video", sort=False):
        index = poses.index.get_indexer(rows.index)
        if np.isfinite(steps_in[index]).any():
            q1, q3 = np.nanquantile(steps_in[index], [0.25, 0.75])
            bar = q3 + p.c * (q3 - q1)
            ratio = both_ways(over(steps_in[index], bar), over(steps_out[index], bar))
            ratios["motion"][index] = np.nan_to_num(ratio)
    conf = posetable.confidences(poses)
    if conf is not None and np.isfinite(conf).any():
        # A heatmap's confidence depends on the model and its heatmap size (the demo's HRNet
        # gives 0.29-0.45 for poses that are all right), so no fixed bar fits: a frame is
        # flagged when its mean confidence lies below Q1 - c IQR of all frames', PersistAD's
        # rule; the ratio is its shortfall below Q1 over c IQR.
        mean_conf = np.nanmean(conf, axis=1)
        q1, q3 = np.nanquantile(mean_conf, [0.25, 0.75])
        shortfall = np.clip(q1 - mean_conf, 0.0, None)
        ratios["confidence"] = np.nan_to_num(over(shortfall, p.c * (q3 - q1)))
    lengths = segment_lengths(kp)
    crossing = np.zeros(len(poses), bool)
    for _, rows in poses.groupby("video", sort=False):
        index = poses.index.get_indexer(rows.index)
        own = np.nanmedian(lengths[index], axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            off = np.nanmax(np.abs(np.log(lengths[index] / own)), axis=1)
        # a crawling larva's segments shorten to about half their length and 1 % jitter moves
        # one by about 13 %, so no fixed tolerance fits: the larva's own spread decides, with
        # PersistAD's rule (beyond Q3 + c IQR)
        q1, q3 = np.nanquantile(off, [0.25, 0.75]) if np.isfinite(off).any() else (0.0, 0.0)
        ratios["shape"][index] = np.nan_to_num(over(off, q3 + p.c * (q3 - q1))) * complete[index]
        crossing[index] = self_intersecting(np.nan_to_num(kp[index])) & complete[index]
    for name, ratio in ratios.items():
        out[name] = ratio > 1
    out["shape"] |= crossing
    out["strength"] = np.max(np.stack(list(ratios.values())), axis=0)
    for _, rows in poses.groupby(["video", "clip"], sort=False):
        ordered = rows.sort_values("frame").index
        index = poses.index.get_indexer(ordered)
        head, tail = kp[index, HEAD], kp[index, TAIL]
        flipped = []  # against the frame before, then the frame after (False at the clip's end)
        for shift in (1, -1):
            other_head, other_tail = np.roll(head, shift, axis=0), np.roll(tail, shift, axis=0)
            away = np.linalg.norm(head - other_tail, axis=1) < np.linalg.norm(
                head - other_head, axis=1
            )
            away[0 if shift == 1 else -1] = False
            flipped.append(away)
        # a frame flipped against both neighbours (or the one it has): the frame after a
        # wrong one looks flipped against it too, but not against its own next frame
        ends = np.zeros(len(index), bool)
        ends[[0, -1]] = True
        out.loc[ordered, "flip"] = np.where(ends, flipped[0] | flipped[1], flipped[0] & flipped[1])
    out["count"] = out[list(SIGNALS)].sum(axis=1)
    return out


def choose(
    poses: pd.DataFrame, flags: pd.DataFrame, p: Params, exclude: set, rng: np.random.Generator
) -> pd.DataFrame:
    """The queue: the top frames by (signals, strength), near-duplicates in time dropped; or, for
    strategy random, as many frames drawn uniformly."""
    eligible = [
        (v, int(s)) not in exclude and v not in p.holdout_videos
        for v, s in zip(poses["video"], poses[posetable.SOURCE_COLUMN], strict=True)
    ]
    eligible &= np.isfinite(posetable.keypoints(poses)).all(axis=(1, 2))
    candidates = poses[eligible].join(flags)
    if p.strategy == "random":
        picks = rng.choice(len(candidates), size=min(p.queue_size, len(candidates)), replace=False)
        chosen = candidates.iloc[np.sort(picks)]
    else:
        # the flagged frames first (by how many signals, then how far past their bars), then,
        # while the queue has room, the frames nearest to being flagged
        ranked = candidates.sort_values(["count", "strength"], ascending=False, kind="stable")
        taken: dict[tuple, list[int]] = {}
        keep = []
        for index, row in ranked.iterrows():
            near = taken.setdefault((row["video"], row["clip"]), [])
            if any(abs(row["frame"] - f) <= p.min_gap for f in near):
                continue
            near.append(row["frame"])
            keep.append(index)
            if len(keep) == p.queue_size:
                break
        chosen = ranked.loc[keep]
    unflagged = NEAREST if p.strategy == "detector" else "random"
    names = chosen[list(SIGNALS)].apply(
        lambda r: ",".join(s for s in SIGNALS if r[s]) or unflagged, axis=1
    )
    out = chosen[["video", posetable.SOURCE_COLUMN, "frame", "clip"]].copy()
    out["score"] = chosen["count"] + np.tanh(chosen["strength"])
    out["signals"] = names if len(chosen) else pd.Series(dtype=str)
    coords = chosen[list(posetable.COORD_COLUMNS)]
    return pd.concat([out.reset_index(drop=True), coords.reset_index(drop=True)], axis=1)
