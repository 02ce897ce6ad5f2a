"""Stage `import-annotations`: reads every saved labelme file of every round, checks it, and
writes the annotation table (stages/formats/labels.py), with a report per round (exported,
saved, imported, rejected and why, pending). A bad file is named with its problem and left out;
the others are imported. It goes stale only when a round.json or a saved file changes.

The annotations folder is the source artifact `annotations` (the registry's SOURCES): by
default <workdir>/annotations, or the folder `inputs.annotations` names. Nothing here deletes
or overwrites a file a person saved.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.common.skeleton import KEYPOINT_NAMES
from stages.formats import labels as label_table
from stages.formats import rounds
from stages.formats.labelme import read_annotation
from stages.formats.labels import REPORT_FILE, SWAPPED
from stages.formats.posetable import COORD_COLUMNS
from stages.formats.videos import videos_of


# --- import -------------------------------------------------------------------------------
def contour_orientation(kp: np.ndarray) -> float:
    """Signed area of the contour through the clicked keypoints in skeleton order, in image
    coordinates (x right, y down): positive when side A follows the tail clockwise on screen,
    as annotations/README.md asks; 0 when fewer than three points were clicked."""
    points = kp[np.isfinite(kp).all(axis=1)]
    if len(points) < 3:
        return 0.0
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def check_annotation(
    path: Path, frame: rounds.RoundFrame, folder: Path
) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """Read one saved labelme file of a round and check it against its frame; returns
    (keypoints, polygon, simulated) or raises InputError naming the file and the problem."""
    ann = read_annotation(path)
    image_path = Path(ann.image_path.replace("\\", "/"))
    target = (folder / image_path).resolve()
    if image_path.is_absolute() or folder.resolve() not in target.parents:
        raise InputError(
            path,
            f"imagePath {ann.image_path!r} points outside the round folder (not followed); "
            f"this file belongs to {frame.image}",
        )
    if target.name != frame.image:
        raise InputError(
            path, f"imagePath {ann.image_path!r} is not this file's frame {frame.image!r}"
        )
    if (ann.width, ann.height) != (frame.width, frame.height):
        raise InputError(
            path,
            f"imageWidth x imageHeight {ann.width} x {ann.height} do not match the image "
            f"({frame.width} x {frame.height})",
        )
    kp = ann.keypoints
    outside = np.isfinite(kp).all(axis=1) & (
        (kp[:, 0] < 0) | (kp[:, 0] > frame.width) | (kp[:, 1] < 0) | (kp[:, 1] > frame.height)
    )
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise InputError(
            path,
            f"point {KEYPOINT_NAMES[i]!r} at ({kp[i, 0]:.1f}, {kp[i, 1]:.1f}) lies outside "
            f"the {frame.width} x {frame.height} image",
        )
    if contour_orientation(kp) < 0:
        raise InputError(
            path,
            f"{SWAPPED}: side_a_01..side_a_10 must follow the tail clockwise on screen "
            "(annotations/README.md); swap the side_a and side_b labels and save again",
        )
    return kp, ann.polygon, ann.simulated


@dataclass
class RoundReport:
    round: str
    state: str  # not exported by dlpose | not started | in progress | done
    exported: int = 0
    saved: int = 0
    imported: int = 0
    rejected: int = 0
    pending: int = 0
    missing: int = 0
    problems: list[dict] | None = None  # {"file": round_NN/x.json, "problem": why it was left out}

    def reject(self, path: Path, problem: str) -> None:
        self.problems.append({"file": f"{path.parent.name}/{path.name}", "problem": problem})
        self.rejected += 1


def import_rounds(
    root: Path, frames_root: Path, earlier: pd.DataFrame | None
) -> tuple[pd.DataFrame, list[RoundReport]]:
    """The annotation table of every saved file of every round, and a report per round.
    `earlier`: the table of the previous import, whose times of import are kept."""
    first_seen = {}
    if earlier is not None:
        first_seen = dict(
            zip(
                zip(earlier["file"], earlier["file_sha256"], strict=True),
                earlier["imported_at"],
                strict=True,
            )
        )
    now = time.strftime("%Y-%m-%dT%H:%M:%S")
    kept: dict[str, dict[int, int]] = {}
    rows, reports = [], []
    for number, folder in rounds.round_folders(root):
        try:
            round_ = rounds.read_round(folder)
        except InputError as exc:
            reports.append(
                RoundReport(
                    folder.name,
                    "unreadable round.json",
                    problems=[
                        {"file": f"{folder.name}/{rounds.ROUND_FILE}", "problem": exc.problem}
                    ],
                )
            )
            continue
        if round_ is None:
            reports.append(RoundReport(folder.name, "not exported by dlpose (no round.json)"))
            continue
        report = RoundReport(folder.name, "", exported=len(round_.frames), problems=[])
        listed = {f.json for f in round_.frames}
        for stray in sorted(folder.glob("*.json")):
            if stray.name not in listed and stray.name != rounds.ROUND_FILE:
                report.reject(stray, f"not a frame of this round (not in {rounds.ROUND_FILE})")
        for frame in round_.frames:
            state = round_.state(frame)
            if state == "pending":
                report.pending += 1
                continue
            if state == "missing":
                report.missing += 1
                continue
            report.saved += 1
            path = folder / frame.json
            try:
                if frame.video not in kept:
                    kept[frame.video] = _kept_frames(frames_root, frame.video)
                if frame.source_frame not in kept[frame.video]:
                    raise InputError(
                        path,
                        f"its frame (video {frame.video}, source frame {frame.source_frame}) is "
                        "not among the kept frames: the videos changed since this round was made",
                    )
                kp, polygon, simulated = check_annotation(path, frame, folder)
            except InputError as exc:
                report.reject(path, exc.problem)
                continue
            sha = rounds.sha256(path)
            relative = f"{folder.name}/{frame.json}"
            row = {
                "video": frame.video,
                "source_frame": frame.source_frame,
                "frame": kept[frame.video][frame.source_frame],
                "round": number,
                **dict(zip(COORD_COLUMNS, kp.reshape(-1).astype(np.float32), strict=True)),
                "polygon": json.dumps(polygon.round(3).tolist()) if polygon is not None else "",
                "annotator": "simulated" if simulated else "person",
                "file": relative,
                "file_sha256": sha,
                "imported_at": first_seen.get((relative, sha), now),
                "superseded": 0,
            }
            rows.append(row)
            report.imported += 1
        report.state = (
            "not started" if report.saved == 0 else ("in progress" if report.pending else "done")
        )
        reports.append(report)
    table = pd.DataFrame(rows) if rows else label_table.empty()
    return label_table.mark_superseded(table), reports


def _kept_frames(frames_root: Path, video: str) -> dict[int, int]:
    """source frame -> kept frame index, for one video."""
    path = frames_root / video / "frames.csv"
    if not path.is_file():
        return {}
    table = pd.read_csv(path)
    return dict(zip(table["source_frame"].astype(int), table["frame"].astype(int), strict=True))


def kept_frame_count(frames_root: Path) -> int:
    total = 0
    for video in videos_of(frames_root):
        path = frames_root / video / "frames.csv"
        if path.is_file():
            total += len(pd.read_csv(path))
    return total


def run(ctx: Context) -> None:
    root, frames_root = ctx.inputs["annotations"], ctx.inputs["frames"]
    previous = ctx.previous.get("labels")
    earlier = label_table.read(previous) if previous is not None else None
    table, reports = import_rounds(root, frames_root, earlier)
    label_table.write(table, ctx.out / label_table.FILE_NAME)
    (ctx.out / REPORT_FILE).write_text(json.dumps([r.__dict__ for r in reports], indent=1))
    for report in reports:
        for problem in report.problems or []:
            ctx.warn(f"{root / problem['file']}: {problem['problem']}")
        number = report.round.removeprefix("round_")
        if number.isdigit():
            ctx.metric(f"annotation.frames_round{int(number)}", report.imported)
    annotated = len(table.drop_duplicates(["video", "source_frame"]))
    kept = kept_frame_count(frames_root)
    ctx.metric("annotation.frames", annotated)
    if kept:
        ctx.metric("annotation.fraction_annotated", annotated / kept)


STAGE = Stage(
    name="import-annotations",
    run=run,
    inputs=("annotations", "frames"),
    outputs=("labels",),
    key_files={"annotations": rounds.key_files},
    doc="read and check every saved labelme file of every round: the annotation table",
)
