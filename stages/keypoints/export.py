"""Stage `export-poses`: the poses as SLEAP files (sleap-io), to open in SLEAP's GUI and the tools
that read it (`sleap-io` converts .slp to NWB, DeepLabCut, COCO and more).

One skeleton of the 22 keypoints, named as in annotations/labels.txt, with edges along the
contour and across the body (pairs (i, 22 - i)) and the pairs as left/right symmetries; one
track per larva (video); each frame's pose a predicted instance at its source frame of the
source video, with the keypoint confidences as point scores. `poses.slp` holds the estimated
poses of every kept frame, `smoothed.slp` the smoothed ones (the dataset's). The files hold
the same content run to run, though not the same bytes: sleap-io keeps a symmetry as a set of
two nodes and writes each pair in the set's order.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from pipeline.stage import Context, Stage
from stages.common.skeleton import KEYPOINT_NAMES, N_KEYPOINTS, PAIRS
from stages.formats import posetable
from stages.formats.videos import videos_of


def skeleton():
    import sleap_io as sio

    nodes = [sio.Node(name) for name in KEYPOINT_NAMES]
    contour = [(i, (i + 1) % N_KEYPOINTS) for i in range(N_KEYPOINTS)]
    across = [(int(a), int(b)) for a, b in PAIRS]
    edges = [sio.Edge(nodes[a], nodes[b]) for a, b in contour + across]
    symmetries = [sio.Symmetry([nodes[a], nodes[b]]) for a, b in across]
    return sio.Skeleton(nodes=nodes, edges=edges, symmetries=symmetries, name="larva22")


def to_labels(tables: dict[str, pd.DataFrame], video_files: dict[str, str], frame_of) -> object:
    """A sleap_io.Labels of pose tables (video -> table); `frame_of(video, table)` gives each
    row's frame index in the source video."""
    import sleap_io as sio

    skel = skeleton()
    frames, videos, tracks = [], [], []
    for video, table in tables.items():
        clip = sio.Video(filename=video_files[video], open_backend=False)
        track = sio.Track(name=video)
        videos.append(clip)
        tracks.append(track)
        points = posetable.keypoints(table)
        conf = posetable.confidences(table)
        for i, index in enumerate(frame_of(video, table)):
            if not np.isfinite(points[i]).any():
                continue
            scores = conf[i] if conf is not None else np.ones(N_KEYPOINTS, np.float32)
            instance = sio.PredictedInstance.from_numpy(
                points[i].astype(np.float64),
                skel,
                point_scores=scores,
                score=float(np.nanmean(scores)),
                track=track,
            )
            frames.append(sio.LabeledFrame(video=clip, frame_idx=int(index), instances=[instance]))
    return sio.Labels(labeled_frames=frames, videos=videos, skeletons=[skel], tracks=tracks)


def run(ctx: Context) -> None:
    import sleap_io as sio

    videos = videos_of(ctx.inputs["poses"])
    sources = {
        v: json.loads((ctx.inputs["sources"] / v / "source.json").read_text()) for v in videos
    }
    files = {v: sources[v]["path"] for v in videos}
    kept = {
        v: pd.read_csv(ctx.inputs["frames"] / v / "frames.csv").set_index("frame") for v in videos
    }

    def source_frames(video, table):
        return kept[video].loc[table["frame"].to_numpy(), "source_frame"].to_numpy()

    for name, artifact in (("poses.slp", "poses"), ("smoothed.slp", "smoothed")):
        tables = {v: posetable.read(ctx.inputs[artifact] / v) for v in videos}
        labels = to_labels(tables, files, source_frames)
        sio.save_file(labels, str(ctx.out / name), format="slp", verbose=False)
        ctx.log.info("export-poses: %s: %d frames", name, len(labels.labeled_frames))


STAGE = Stage(
    name="export-poses",
    run=run,
    inputs=("poses", "smoothed", "frames", "sources"),
    outputs=("exports",),
    doc="the estimated and smoothed poses as SLEAP files (sleap-io)",
)
