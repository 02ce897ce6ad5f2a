"""Stage `export-poses`: the estimated and the smoothed poses in the field's files, written through
sleap-io (stages/formats/label_files.py says what each file holds and how frames are named):

    exports/poses.slp, smoothed.slp          SLEAP: a track per larva (video), point scores
    exports/poses.csv, smoothed.csv          DeepLabCut's CSV (x and y)
    exports/poses.coco.json, smoothed...     COCO keypoints
    exports/labeled-data/<video>/img*.png    the frames the CSV and COCO files name
    exports/poses.<video>.nwb, smoothed...   NWB with ndx-pose (PoseEstimation), one per video

Each frame's pose is at its source frame of the source video, in the source video's pixels,
with the keypoint confidences as scores. The files hold the same content run to run, though not
the same bytes: sleap-io keeps a symmetry as a set of two nodes and writes each pair in the
set's order, and NWB files carry the time they were made.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.stage import Context, Stage
from stages.common.skeleton import N_KEYPOINTS
from stages.formats import label_files, posetable
from stages.formats.videos import videos_of

#: Each format's file name after the artifact's (poses.slp, poses.coco.json, ...).
SUFFIXES = {"slp": ".slp", "dlc": ".csv", "coco": ".coco.json", "nwb": ".nwb"}


def frame_poses(table: pd.DataFrame, video: str, kept: pd.DataFrame, frames_root) -> list:
    """The FramePoses of one video's pose table; `kept` its frames.csv by kept frame."""
    points = posetable.keypoints(table)
    scores = posetable.confidences(table)
    rows = kept.loc[table["frame"].to_numpy()]
    return [
        label_files.FramePose(
            video=video,
            source_frame=int(source_frame),
            keypoints=points[i],
            scores=scores[i] if scores is not None else np.ones(N_KEYPOINTS, np.float32),
            image=frames_root / video / str(file),
        )
        for i, (source_frame, file) in enumerate(
            zip(rows["source_frame"], rows["file"], strict=True)
        )
    ]


def run(ctx: Context) -> None:
    videos = videos_of(ctx.inputs["poses"])
    frames_root = ctx.inputs["frames"]
    sources = label_files.source_videos(ctx.inputs["sources"], frames_root, videos)
    kept = {v: pd.read_csv(frames_root / v / "frames.csv").set_index("frame") for v in videos}
    for artifact in ("poses", "smoothed"):
        poses = [
            pose
            for v in videos
            for pose in frame_poses(
                posetable.read(ctx.inputs[artifact] / v), v, kept[v], frames_root
            )
        ]
        for fmt, suffix in SUFFIXES.items():
            label_files.write(poses, sources, ctx.out / f"{artifact}{suffix}", fmt)
        ctx.log.info(
            "export-poses: %s: %d frames, as %s", artifact, len(poses), ", ".join(SUFFIXES)
        )


STAGE = Stage(
    name="export-poses",
    run=run,
    inputs=("poses", "smoothed", "frames", "sources"),
    outputs=("exports",),
    doc="the estimated and smoothed poses as SLEAP, DeepLabCut, COCO and NWB files (sleap-io)",
)
