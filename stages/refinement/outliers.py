"""Stage `outliers`: the frames the models most likely got wrong, queued for the next round.

The paper: the top 5 principal components of the estimated poses, and the frames where
PersistAD (ADTK) finds an anomaly in those series, are annotated next. Here:

- Poses are body-aligned before PCA: each pose is moved to the centroid of its 22 points and
  turned so that its tail-to-head vector points along +x. A pose with head and tail swapped
  then lies reversed and scores far from its neighbours, which is what the detector should see.
  PCA (scikit-learn, `components`) is fitted on all videos' complete aligned poses; each clip's
  scores are a time series per component, and PersistAD runs on each (`persist_ad` in detector.py),
  and on one more series: the pose's distance from the components' subspace (the reconstruction
  error), since a single keypoint thrown off barely moves the top 5 scores. PersistAD with
  window 1 compares a frame with the one before, so a single wrong frame is flagged twice:
  itself, and the right frame after it, which departs from it as much. A frame is flagged
  when PersistAD flags it on the series read forwards and backwards (it departs from both
  neighbours; at a clip's ends, from the one it has). On the demo's injected errors this took
  the precision from 0.40 to 0.90 at the same recall of the other kinds.
- Motion: the keypoints' mean step between kept frames, in the larva's body lengths. The pose
  of a frame some seconds away (a tracker that picked up an older estimate, a frame mismatch)
  has a plausible shape, so the aligned PCA cannot see it; the larva simply jumps there and
  back. A frame is flagged when both its steps (in and out) exceed Q3 + c IQR of the video's
  steps, PersistAD's rule, for the same reason as above.
- Further signals: the keypoint model's confidence (its mean over the 22 points below
  Q1 - c IQR of all frames'), body-shape plausibility (a segment's log length ratio to the
  larva's own median beyond Q3 + c IQR of that larva's, or a self-intersecting contour) and a
  head/tail flip against both neighbouring frames (the head nearer each neighbour's tail than
  its head).
- The detection itself (`segment`): its mask area against the median of its video's, beyond
  `area_change` above or below it (a food clump taken in with the larva, a tail end lost). The
  pose read from such a crop may even look right; the person who corrects the frame draws the
  larva, and the segmenter learns from it (train-segmenter's `retrain_below`).
- Each continuous signal is measured as a ratio to its bar (1 = on it), so frames are ranked
  by how many signals flag them, then by their largest ratio; frames within `min_gap` kept
  frames of an already chosen one in the same clip are dropped (near duplicates), and the top
  `queue_size` are queued, with the signals that flagged each. When fewer frames are flagged
  than the queue holds (a good model), the rest of the queue is the frames nearest to being
  flagged, queued as `nearest`: a round's annotation budget is the person's, and the
  frames the model finds hardest are the most useful of the rest.
  Frames already annotated, and videos held out (`holdout_videos`), are never queued.
- `strategy: random` queues as many frames chosen uniformly at random instead: the baseline
  the detector must beat.

Output `queue/queue.csv`: video, source_frame, frame, clip, score, signals, and the predicted
keypoints x00..y21 (the next round is pre-filled with them); queue.json: counts per signal.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.formats import labels as label_table
from stages.formats import posetable, segments
from stages.formats.queue import QUEUE_FILE
from stages.formats.videos import videos_of
from stages.refinement.detector import (
    NEAREST,
    SIGNALS,
    Params,
    choose,
    signals,
)


def detection_areas(poses: pd.DataFrame, segments_root) -> np.ndarray:
    """The mask area (px) of the detection each pose was read from (NaN where none)."""
    areas = np.full(len(poses), np.nan)
    for video, rows in poses.groupby("video", sort=False):
        table = segments.read_table(segments_root / video)
        found = table[table["status"] == "ok"]
        area = pd.Series(found["area"].to_numpy(float), index=found["source_frame"].astype(int))
        index = poses.index.get_indexer(rows.index)
        areas[index] = area.reindex(rows[posetable.SOURCE_COLUMN].astype(int)).to_numpy()
    return areas


def run(ctx: Context) -> None:
    p: Params = ctx.params
    videos = videos_of(ctx.inputs["poses"])
    poses = pd.concat([posetable.read(ctx.inputs["poses"] / v) for v in videos], ignore_index=True)
    if posetable.SOURCE_COLUMN not in poses.columns:
        raise InputError(ctx.inputs["poses"], "the poses name no source frame")
    if not np.isfinite(posetable.keypoints(poses)).all(axis=(1, 2)).any():
        raise InputError(ctx.inputs["poses"], "every pose is missing: nothing to rank")
    table = label_table.read(ctx.inputs["labels"])
    annotated = set(zip(table["video"], table["source_frame"].astype(int), strict=True))
    flags = signals(poses, p, detection_areas(poses, ctx.inputs["segments"]))
    queue = choose(poses, flags, p, annotated, np.random.default_rng([ctx.seed, 23]))
    queue.to_csv(ctx.out / QUEUE_FILE, index=False)
    counts = {name: int(flags[name].sum()) for name in SIGNALS}
    info = {
        "strategy": p.strategy,
        "frames": len(poses),
        "queued": len(queue),
        "flagged": int((flags["count"] > 0).sum()),
        "queued_flagged": int((~queue["signals"].isin([NEAREST, "random"])).sum()),
        "flagged_by": counts,
        # frames of the held-out videos flagged (never queued): their poses are suspect too
        "held_out_flagged": int(
            (flags["count"] > 0)[poses["video"].isin(p.holdout_videos).to_numpy()].sum()
        ),
        "model": json.loads((ctx.inputs["keypoint_model"] / "model.json").read_text())["model"],
    }
    (ctx.out / "queue.json").write_text(json.dumps(info, indent=1))
    if len(queue) < p.queue_size:
        ctx.warn(f"outliers.queue_size is {p.queue_size}; {len(queue)} frames could be queued")
    ctx.metric("outliers.flagged", info["flagged"])


STAGE = Stage(
    name="outliers",
    run=run,
    inputs=("poses", "segments", "labels", "keypoint_model"),
    outputs=("queue",),
    params=Params,
    doc="PCA(5) + PersistAD, confidence, shape, flips and detections' areas: the frames to "
    "annotate next",
)
