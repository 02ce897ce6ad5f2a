"""Smoothing of the pose table: removes the frame-to-frame jitter of per-frame estimates.

Two steps. (1) Shape projection, per frame: each pose is moved to its centroid and turned so
that its tail-to-head axis lies along x, projected onto the first `shape_components` principal
components of all the video's poses (fitted on them, sklearn PCA), and moved back. A larva's
shape has few degrees of freedom (the paper's eigenwaves and eigenbodies: 4 components each
explain most of the variance) while per-frame estimate error is independent over all 44
coordinates, so the projection removes most of the error without touching time. (2) A temporal
filter, per clip and per keypoint coordinate, on the clip's regular frame grid: gaps of at most
`max_gap` missing frames are filled by linear interpolation, longer gaps split the sequence,
and each gap-free stretch is filtered on its own (Savitzky-Golay by default, or Gaussian or
median), so a filter never reaches across a clip boundary or a long gap. The output table has
one row per frame of each clip's range (frames that stayed missing are NaN rows), so every
window cut from it downstream is made of consecutive frames.

The jitter measure is the mean norm of the second difference of every keypoint, divided by the
body length: per-frame estimate error adds about sqrt(6) sigma to it, smooth motion little.
"""

from __future__ import annotations

import json

import pandas as pd

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.dataset.filters import Params, smooth_table
from stages.formats import posetable

SUMMARY_FILE = "smooth.json"


def run(ctx: Context) -> None:
    poses_path = ctx.inputs["poses"] / posetable.FILE_NAME
    poses = posetable.read(poses_path)
    clips_path = ctx.inputs["clips"] / "clips.csv"
    if not clips_path.is_file():
        raise InputError(clips_path, "file not found")
    clips = pd.read_csv(clips_path, dtype={"clip": str})
    for column in ("clip", "first_frame", "last_frame"):
        if column not in clips.columns:
            raise InputError(clips_path, f"lacks column {column!r}")
    ranges = {
        str(r.clip): (int(r.first_frame), int(r.last_frame)) for r in clips.itertuples(index=False)
    }
    without_poses = sorted(set(ranges) - set(poses["clip"]))
    if without_poses:
        ctx.warn(f"{len(without_poses)} clip(s) have no poses and are left out: {without_poses}")
    table, summary = smooth_table(poses, ctx.params, ranges, str(poses_path))
    posetable.write(table, ctx.out / posetable.FILE_NAME)
    (ctx.out / SUMMARY_FILE).write_text(json.dumps(summary, indent=1))
    ctx.log.info(
        "%s: jitter %.4g -> %.4g over %d clips",
        ctx.item,
        summary["jitter_before"],
        summary["jitter_after"],
        summary["clips"],
    )


STAGE = Stage(
    name="smooth",
    run=run,
    inputs=("poses", "clips"),
    outputs=("smoothed",),
    params=Params,
    scope="per_video",
    doc="per-frame shape projection, then per-clip temporal smoothing; short gaps interpolated",
)
