"""How good the estimated poses are: `evaluate-poses` against held-out annotations (any lab) and
`score-poses` against the simulator's truth (the demo).

NMPJPE is the paper's: per frame, the mean distance of the 22 estimated keypoints to the
reference ones divided by the reference's body length (the sum of its 11 centerline segments).
PCK@0.05: the share of keypoints within 5 % of the body length. The head/tail swap rate: frames
whose estimated head is nearer the reference tail than the reference head. The side swap rate:
frames whose side-A points are nearer the reference's side B than its side A. The gross-error
rate: frames whose NMPJPE is above 0.05, or with either swap, or with no pose (accuracy.
GROSS_NMPJPE), beside the 95th percentile of the NMPJPE. Each stage writes
scores.json, a per-keypoint table (keypoints.csv), the per-frame errors (frames.csv) and a plot of
the error over time (error_over_time.png); the figures carry the keypoint model's round.

`evaluate-poses` scores the annotated frames the keypoint model did not train on: its held-out
frames (train-keypoints.val_fraction, by frame identity) and the frames of any video it saw no
annotation of. `score-poses` scores every kept frame of the larvae no annotation came from (the
demo's test larva; all larvae when every one was annotated), and all frames as a second figure.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from pipeline.stage import Context, Stage
from stages.formats import labels as label_table
from stages.formats import model_record, posetable
from stages.formats.videos import videos_of
from stages.keypoints.accuracy import pose_errors, read_poses, write_results
from stages.keypoints.model import is_validation


def run(ctx: Context) -> None:
    info = model_record.read(ctx.inputs["keypoint_model"])
    fraction = info["params"]["val_fraction"]
    table = label_table.current(label_table.read(ctx.inputs["labels"]))
    trained_videos = {
        v
        for v, s in zip(table["video"], table["source_frame"], strict=True)
        if not is_validation(v, s, fraction)
    }
    held = table[
        [
            is_validation(v, s, fraction) or v not in trained_videos
            for v, s in zip(table["video"], table["source_frame"], strict=True)
        ]
    ]
    videos = [v for v in videos_of(ctx.inputs["poses"]) if v in set(held["video"])]
    poses = read_poses(ctx.inputs["poses"], videos) if videos else None
    estimate, rows = [], []
    for row in held.itertuples(index=False):
        if poses is None:
            break
        match = poses[(poses["video"] == row.video) & (poses["source_frame"] == row.source_frame)]
        estimate.append(
            posetable.keypoints(match)[0] if len(match) else np.full((22, 2), np.nan, np.float32)
        )
        rows.append(
            {
                "video": row.video,
                "frame": row.frame,
                "time_s": float(match["time_s"].iloc[0]) if len(match) else np.nan,
            }
        )
    round_ = info["round"]
    if not estimate:
        ctx.warn("no held-out annotated frame to evaluate the poses on")
        (ctx.out / "scores.json").write_text(json.dumps({"frames": 0}))
        return
    result = pose_errors(np.stack(estimate), label_table.keypoints(held))
    scores = write_results(
        ctx.out,
        result,
        pd.DataFrame(rows),
        f"held-out annotated frames, keypoint model of round {round_}",
    )
    ctx.metric(f"pose.val_nmpjpe.round{round_}", scores["nmpjpe"])


STAGE = Stage(
    name="evaluate-poses",
    run=run,
    inputs=("poses", "labels", "keypoint_model"),
    outputs=("pose_evaluation",),
    doc="pose NMPJPE, PCK and swap rates on held-out annotated frames",
)
