"""Which frames a round annotates, by the strategies the refinement queue is measured against.

The question a lab asks first of an active-learning queue is whether it beats choosing frames
without a model at all; the DeepLabCut team found on Horse-10 that uncertainty- and
influence-based choices did not beat uniform sampling. So the queue (the outliers stage's
PCA + PersistAD ranking) is compared, at the same annotation budget, with:

- `random`: frames drawn uniformly without replacement;
- `uniform`: frames evenly spaced in time over the candidates (every video's kept frames in
  order, one after the other), from a random phase: DeepLabCut's `uniform` extraction;
- `kmeans`: DeepLabCut's `kmeans` extraction: each frame shrunk to 30 px wide in grayscale, the
  mean frame subtracted, k-means (scikit-learn's MiniBatchKMeans, DeepLabCut's own settings) into
  as many clusters as frames are wanted, one frame drawn from each cluster; per video, the budget
  shared out in proportion to each video's candidates.

The queue's own frames are the round's (what the detector queued and the person annotated), so
they are not drawn here. Every function returns positions into the candidates table, sorted.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

#: The strategies a comparison may name; `queue` is the detector's round.
STRATEGIES = ("queue", "random", "uniform", "kmeans")

#: DeepLabCut's frame width for k-means (its `resizewidth`), and its MiniBatchKMeans settings.
KMEANS_WIDTH = 30
KMEANS_BATCH, KMEANS_ITERATIONS, KMEANS_TOL = 100, 50, 1e-3


def check_strategies(names: tuple[str, ...], setting: str) -> None:
    """Refuse an unknown or repeated strategy name, naming the setting."""
    unknown = [n for n in names if n not in STRATEGIES]
    if unknown:
        raise ValueError(
            f"{setting}: unknown strategy {unknown[0]!r}; expected some of {', '.join(STRATEGIES)}"
        )
    if len(set(names)) != len(names) or not names:
        raise ValueError(f"{setting}: give each strategy once, at least one, got {list(names)}")


def random_frames(count: int, n: int, rng: np.random.Generator) -> np.ndarray:
    return np.sort(rng.choice(n, size=count, replace=False))


def uniform_frames(count: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """`count` positions evenly spaced over 0..n-1 from a random phase (distinct: count <= n)."""
    step = n / count
    return np.floor((rng.random() + np.arange(count)) * step).astype(int)


def shares(count: int, sizes: list[int]) -> list[int]:
    """`count` shared out over groups in proportion to their sizes (largest remainders), no
    group given more than it holds."""
    sizes_arr = np.asarray(sizes, float)
    exact = count * sizes_arr / sizes_arr.sum()
    given = np.minimum(np.floor(exact).astype(int), sizes_arr.astype(int))
    for i in np.argsort(-(exact - given), kind="stable"):
        if given.sum() == count:
            break
        if given[i] < sizes[i]:
            given[i] += 1
    return given.tolist()


def appearance(files: list[Path]) -> np.ndarray:
    """DeepLabCut's k-means features: each frame in grayscale at KMEANS_WIDTH px wide, flattened,
    minus the mean frame (n, pixels)."""
    rows = []
    for path in files:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise ValueError(f"{path}: not a readable image")
        height = max(1, round(image.shape[0] * KMEANS_WIDTH / image.shape[1]))
        small = cv2.resize(image, (KMEANS_WIDTH, height), interpolation=cv2.INTER_AREA)
        rows.append(small.astype(np.float32).ravel() / 255.0)
    data = np.stack(rows)
    return data - data.mean(axis=0)


def kmeans_frames(features: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """One frame drawn from each of `count` k-means clusters of the features; a cluster left
    empty is made up by a frame drawn from those not yet chosen."""
    from sklearn.cluster import MiniBatchKMeans

    n = len(features)
    if count >= n:
        return np.arange(n)
    labels = MiniBatchKMeans(
        n_clusters=count,
        batch_size=KMEANS_BATCH,
        max_iter=KMEANS_ITERATIONS,
        tol=KMEANS_TOL,
        n_init=3,
        random_state=int(rng.integers(2**31)),
    ).fit_predict(features)
    chosen = [int(rng.choice(np.flatnonzero(labels == c))) for c in np.unique(labels)]
    rest = np.setdiff1d(np.arange(n), chosen)
    chosen += rng.choice(rest, size=count - len(chosen), replace=False).tolist()
    return np.sort(np.asarray(chosen))


def choose_frames(
    strategy: str,
    candidates: pd.DataFrame,
    count: int,
    rng: np.random.Generator,
    frames_root: Path | None = None,
) -> np.ndarray:
    """Positions of `count` frames in candidates (columns video, file; in time order within each
    video) chosen by `strategy` (random, uniform, kmeans: the frames' images under
    frames_root/<video>/<file>)."""
    n = len(candidates)
    if count > n:
        raise ValueError(
            f"strategy {strategy}: {count} frames are to be chosen, but only {n} kept frames "
            "are not annotated yet"
        )
    if strategy == "random":
        return random_frames(count, n, rng)
    if strategy == "uniform":
        return uniform_frames(count, n, rng)
    if strategy == "kmeans":
        if frames_root is None:
            raise ValueError("strategy kmeans needs the frames' images")
        videos = list(dict.fromkeys(candidates["video"]))
        positions = [np.flatnonzero(candidates["video"].to_numpy() == v) for v in videos]
        wanted = shares(count, [len(p) for p in positions])
        picks = []
        for where, k in zip(positions, wanted, strict=True):
            if k == 0:
                continue
            video = candidates["video"].iloc[where[0]]
            files = [Path(frames_root) / video / name for name in candidates["file"].iloc[where]]
            picks.append(where[kmeans_frames(appearance(files), k, rng)])
        return np.sort(np.concatenate(picks))
    raise ValueError(f"unknown strategy {strategy!r}; expected one of {', '.join(STRATEGIES[1:])}")
