"""`dlpose annotate import-labels FILE`: a lab's labels from another tool (a SLEAP `.slp`, a
DeepLabCut CollectedData CSV or whole project folder, a COCO keypoint JSON such as CVAT's), read
through sleap-io (stages/formats/label_files.py), mapped to the 22 keypoints
(stages/formats/skeleton_map.py) and written as the next annotation round: labelme files over
the kept frames, which a person can review in labelme like any round and which
`import-annotations` checks as it checks every file.

A labelled frame must be a kept frame of an ingested video (named by video and source frame,
the rule of label_files.py); one that is not is refused by name and not written. The round's
round.json records the file, its format and sha256 and the node map (`source`), and every row
the import makes of it carries that provenance.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.errors import InputError
from stages.common.skeleton import KEYPOINT_NAMES
from stages.formats import label_files, rounds, skeleton_map
from stages.formats.videos import videos_of


def check_labels(label_file: Path, fmt: str | None, map_file: Path | None) -> None:
    """The checks of the file and its map that need no video: before any work is done."""
    fmt = label_files.format_of(label_file, fmt)
    mapping = skeleton_map.read(map_file) if map_file is not None else None
    nodes, _, _ = label_files.read(label_file, fmt, videos=())
    skeleton_map.indices(nodes, mapping, label_file)


def import_labels(
    label_file: Path,
    fmt: str | None,
    map_file: Path | None,
    root: Path,
    frames_root: Path,
) -> tuple[rounds.Round, list[str]]:
    """Write the labels of `label_file` as the next round of the annotations folder `root`;
    returns the round and one line per labelled frame refused (not written)."""
    label_file = Path(label_file)
    fmt = label_files.format_of(label_file, fmt)
    videos = videos_of(frames_root) if Path(frames_root).is_dir() else []
    if not videos:
        raise InputError(frames_root, "no kept frames yet: the videos must be ingested first")
    mapping = skeleton_map.read(map_file) if map_file is not None else None
    nodes, frames, predicted_only = label_files.read(label_file, fmt, videos)
    index = skeleton_map.indices(nodes, mapping, label_file)
    # each video's kept frames by source frame, once (a project holds thousands of labels)
    kept = {
        v: pd.read_csv(frames_root / v / "frames.csv").set_index("source_frame") for v in videos
    }
    stored = {v: json.loads((frames_root / v / "frames.json").read_text()) for v in videos}
    refused: list[str] = []
    if predicted_only:
        refused.append(f"{predicted_only} frame(s) hold only a model's predictions: not labels")
    exports, seen = [], set()
    for lf in frames:
        problem = _problem(lf, kept, seen, videos)
        if problem:
            refused.append(f"{lf.name}: {problem}")
            continue
        seen.add((lf.video, lf.source_frame))
        row = kept[lf.video].loc[lf.source_frame]
        info = stored[lf.video]
        size = (int(info["width"]), int(info["height"]))
        factor = _factor(lf, size, float(info["scale"]))
        if isinstance(factor, str):
            refused.append(f"{lf.name}: {factor}")
            continue
        keypoints = np.full((len(KEYPOINT_NAMES), 2), np.nan)
        mapped = index >= 0
        keypoints[mapped] = lf.points[index[mapped]] * factor
        if not np.isfinite(keypoints).all(axis=1).any():
            refused.append(f"{lf.name}: none of its labelled points is a mapped keypoint")
            continue
        exports.append(
            rounds.ExportFrame(
                video=lf.video,
                source_frame=int(lf.source_frame),
                frame=int(row["frame"]),
                image_path=frames_root / lf.video / str(row["file"]),
                reason=f"imported: {lf.name}",
                prefill=keypoints,
            )
        )
    if not exports:
        raise InputError(
            label_file,
            f"none of its {len(frames)} labelled frame(s) can be imported: "
            + "; ".join(refused[:3]),
        )
    used = {k: nodes[i] for k, i in zip(KEYPOINT_NAMES, index, strict=True) if i >= 0}
    source = {
        "file": str(label_file.resolve()),
        "format": fmt,
        "sha256": label_files.digest(label_file),
        "skeleton_map": str(Path(map_file).resolve()) if map_file is not None else None,
        "nodes": used,
    }
    existing = rounds.round_folders(root)
    number = existing[-1][0] + 1 if existing else 0
    sizes = {
        e.image_path: (int(stored[e.video]["width"]), int(stored[e.video]["height"]))
        for e in exports
    }
    round_ = rounds.export_round(
        root, number, exports, f"imported ({fmt})", None, sizes.__getitem__, source=source
    )
    return round_, refused


def _problem(lf: label_files.LabelledFrame, kept: dict, seen: set, videos: list[str]) -> str:
    """Why a labelled frame cannot be a frame of the round, or ""."""
    if lf.video is None:
        return f"it names no video dlpose has ingested (ingested: {', '.join(videos)})"
    if lf.instances > 1:
        return f"{lf.instances} labelled larvae in one frame: dlpose's videos hold one larva each"
    if lf.source_frame not in kept[lf.video].index:
        sources = kept[lf.video].index.to_numpy()
        before = sources[sources < lf.source_frame]
        after = sources[sources > lf.source_frame]
        near = [str(int(x)) for x in (before[-1:].tolist() + after[:1].tolist())]
        return (
            f"source frame {lf.source_frame} of {lf.video} is not a kept frame (the kept frames "
            f"nearest it: {', '.join(near) or 'none'}); dlpose labels only the kept frames "
            "(downsample.target_fps)"
        )
    if (lf.video, lf.source_frame) in seen:
        return f"source frame {lf.source_frame} of {lf.video} is labelled twice in the file"
    return ""


def _factor(lf: label_files.LabelledFrame, size: tuple[int, int], scale: float) -> float | str:
    """Stored-frame pixels per pixel of the labelled image, or why the two do not fit."""
    if lf.image_size is None:  # the file's pixels are the source video's
        return scale
    (width, height), (label_w, label_h) = size, lf.image_size
    fx, fy = width / label_w, height / label_h
    if abs(fx - fy) > 0.01 * max(fx, fy):
        return (
            f"its image is {label_w} x {label_h} pixels, the kept frame {width} x {height}: not "
            "the same frame"
        )
    return fx
