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


#: Three or more clicked points within this share of the outline's length lie on one spot: a
#: point clicked several times, or points a tool dropped at one place. Two close points are not
#: enough: on a tightly bent larva the inner edge's points come within 0.3 % of the outline in
#: the simulator's truth. No frame of the 40 real DLPose frames, 6000 simulated truths or their
#: simulated annotations has three within it (note of issue 33).
CLUSTER_SHARE = 0.005
#: A piece of the outline (two neighbouring keypoints) this many times longer than the same
#: piece of the other files' larvae, at this file's scale: a point dropped far off the body.
#: The real frames' pieces lie within 1.21x of the others', the simulator's truth within 1.76x,
#: its simulated annotations (click noise and misplaced points) within 3.83x.
PIECE_FACTOR = 4.0
#: The files with all 22 points that the pieces' typical lengths are taken from, at the least.
PIECE_REFERENCE_FILES = 5


def outline_pieces(kp: np.ndarray) -> np.ndarray:
    """(..., 22) lengths of the outline's pieces, keypoint i to i + 1 (21 to 0), NaN where a
    point is hidden."""
    return np.linalg.norm(np.roll(kp, -1, axis=-2) - kp, axis=-1)


def clustered_points(kp: np.ndarray) -> list[int]:
    """The clicked keypoints on one spot: the largest group of 3 or more within CLUSTER_SHARE
    of the outline through the clicked points of one of them; [] when there is none."""
    clicked = np.flatnonzero(np.isfinite(kp).all(axis=1))
    if len(clicked) < 3:
        return []
    points = kp[clicked].astype(np.float64)
    outline = float(outline_pieces(points).sum())  # through the clicked points only
    near = np.linalg.norm(points[:, None] - points[None], axis=-1) <= CLUSTER_SHARE * outline
    centre = int(np.argmax(near.sum(axis=1)))
    group = clicked[near[centre]]
    return [int(i) for i in group] if len(group) >= 3 else []


def outline_crossing(kp: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """Two pieces of the outline through the clicked points (in skeleton order) that cross
    each other, as ((a, b), (c, d)) keypoint indices, or None: a larva's outline never crosses
    itself, so a crossing is a point clicked on the wrong side or at the wrong place."""
    clicked = np.flatnonzero(np.isfinite(kp).all(axis=1))
    n = len(clicked)
    if n < 4:
        return None
    start = kp[clicked].astype(np.float64)
    end = np.roll(start, -1, axis=0)

    def side(a, b, c):  # sign of the turn a -> b -> c, for every pair of pieces at once
        return np.sign(
            (b[:, None, 0] - a[:, None, 0]) * (c[None, :, 1] - a[:, None, 1])
            - (b[:, None, 1] - a[:, None, 1]) * (c[None, :, 0] - a[:, None, 0])
        )

    separates = side(start, end, start) * side(start, end, end) < 0  # [i, j]: i splits j's ends
    apart = np.abs(np.arange(n)[:, None] - np.arange(n)[None])
    neighbours = (apart <= 1) | (apart == n - 1)  # they share a point: touching, not crossing
    proper = separates & separates.T & ~neighbours
    pairs = np.argwhere(np.triu(proper))
    if not len(pairs):
        return None
    i, j = pairs[0]
    return (
        (int(clicked[i]), int(clicked[(i + 1) % n])),
        (int(clicked[j]), int(clicked[(j + 1) % n])),
    )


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
    group = clustered_points(kp)
    if group:
        names = ", ".join(repr(KEYPOINT_NAMES[i]) for i in group)
        x, y = kp[group[0]]
        raise InputError(
            path,
            f"{len(group)} points lie on one spot near ({x:.1f}, {y:.1f}): {names}; each "
            "keypoint is its own place on the body edge: move them, or delete those not seen",
        )
    crossing = outline_crossing(kp)
    if crossing is not None:
        (a, b), (c, d) = ((KEYPOINT_NAMES[i] for i in piece) for piece in crossing)
        raise InputError(
            path,
            f"the outline crosses itself: {a}-{b} crosses {c}-{d}; a point is on the wrong "
            "side or out of order (annotations/README.md)",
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
    exported: list[RoundReport] = []  # the rounds dlpose wrote (with a readable round.json)
    # the files that passed their own checks, before the check against each other
    candidates: list[tuple[RoundReport, Path, np.ndarray, dict]] = []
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
                "provenance": json.dumps(round_.source, sort_keys=True) if round_.source else "",
            }
            candidates.append((report, path, kp, row))
        reports.append(report)
        exported.append(report)
    reference = piece_reference(np.array([kp for _, _, kp, _ in candidates]))
    for report, path, kp, row in candidates:
        problem = long_piece(kp, reference)
        if problem:
            report.reject(path, problem)
        else:
            rows.append(row)
            report.imported += 1
    for report in exported:
        report.state = (
            "not started" if report.saved == 0 else ("in progress" if report.pending else "done")
        )
    table = pd.DataFrame(rows) if rows else label_table.empty()
    return label_table.mark_superseded(table), reports


def piece_reference(poses: np.ndarray) -> np.ndarray | None:
    """(22,) each outline piece's typical share of the outline: the median over the files
    with all 22 points; None when fewer than PIECE_REFERENCE_FILES have them all."""
    if not len(poses):
        return None
    complete = poses[np.isfinite(poses).all(axis=(1, 2))]
    if len(complete) < PIECE_REFERENCE_FILES:
        return None
    pieces = outline_pieces(complete.astype(np.float64))
    return np.median(pieces / pieces.sum(axis=1, keepdims=True), axis=0)


def long_piece(kp: np.ndarray, reference: np.ndarray | None) -> str:
    """Why a pose has an outline piece no larva has (PIECE_FACTOR times the reference's at
    the pose's own scale), or "" when it has none or there is no reference."""
    if reference is None:
        return ""
    ratio = outline_pieces(kp.astype(np.float64)) / reference
    if np.isfinite(ratio).sum() < 3:
        return ""
    ratio /= np.nanmedian(ratio)
    worst = int(np.nanargmax(ratio))
    if ratio[worst] <= PIECE_FACTOR:
        return ""
    a, b = KEYPOINT_NAMES[worst], KEYPOINT_NAMES[(worst + 1) % len(KEYPOINT_NAMES)]
    return (
        f"the outline from {a!r} to {b!r} is {ratio[worst]:.1f}x as long as the other files' "
        f"larvae have it (at this larva's size; more than {PIECE_FACTOR:g}x is no larva): one "
        "of the two points is far off the body edge"
    )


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
