"""Poses and labels in the field's own files, read and written through sleap-io: SLEAP `.slp`,
DeepLabCut's CSV, COCO keypoint JSON and NWB with ndx-pose. The one module that converts
between dlpose's poses and `sleap_io.Labels`; no format is parsed or written by hand here.

What a file says, and how dlpose reads it back:
- coordinates are in the pixels of the source video (a stored frame's pixels divided by
  `downsample.scale`), as every other tool that opens the video expects;
- a frame is named by its video and its index in the source video: `.slp` and NWB point at the
  source video itself (frame index = source frame); DLC and COCO name an image per frame,
  `labeled-data/<video>/img<source frame>.png` beside the file (DeepLabCut's own layout), and
  dlpose writes those images (the stored frames; hard links where they can be);
- reading another tool's images, a frame's video is the image's folder when that is a video
  dlpose ingested (DeepLabCut's layout), else the video whose name begins the image's name
  (`larva_00_0000450.png`, a labelme round's, or `larva_00_frame_000450.png`, sleap-io's), and
  its frame the last number of the image's name (the rule sleap-io's DLC reader uses).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import cv2
import numpy as np
import yaml

from pipeline.errors import InputError
from stages.common.skeleton import KEYPOINT_NAMES, N_KEYPOINTS, PAIRS

#: Format name -> what it is, for help texts and errors.
FORMATS = {
    "slp": "SLEAP (.slp)",
    "dlc": "DeepLabCut (CollectedData CSV)",
    "coco": "COCO keypoints (.json)",
    "nwb": "NWB with ndx-pose (.nwb)",
}
#: The formats labels are read from (NWB is written only: sleap-io's NWB reader renumbers the
#: frames of a pose series 0, 1, 2, ... whatever their times, so a frame could not be matched).
READABLE = ("slp", "dlc", "coco")
_SUFFIXES = {".slp": "slp", ".csv": "dlc", ".json": "coco", ".nwb": "nwb"}
#: Where DLC and COCO files name their frames' images, relative to the file.
IMAGES_FOLDER = "labeled-data"
#: A DeepLabCut project's file; its folder holds labeled-data/<video>/CollectedData_<scorer>.csv.
DLC_CONFIG = "config.yaml"


def format_of(path: Path, given: str | None = None) -> str:
    """The format of a label file: `given`, or its suffix's."""
    if given is not None:
        if given not in FORMATS:
            raise InputError(path, f"unknown format {given!r} (one of {', '.join(FORMATS)})")
        return given
    if Path(path).is_dir() or Path(path).name == DLC_CONFIG:
        return "dlc"  # a DeepLabCut project: every labeled-data/<video>/ of it
    suffix = Path(path).suffix.lower()
    if suffix == ".h5":
        raise InputError(
            path,
            "a DeepLabCut .h5 label file: give the CollectedData CSV DeepLabCut writes beside "
            "it (sleap-io reads DeepLabCut's CSV)",
        )
    if suffix not in _SUFFIXES:
        known = ", ".join(f"{s} ({FORMATS[f]})" for s, f in _SUFFIXES.items())
        raise InputError(path, f"no label format has the suffix {suffix!r}: one of {known}")
    return _SUFFIXES[suffix]


def skeleton():
    """The 22 keypoints as a sleap-io skeleton: edges along the contour and across the body
    (pairs (i, 22 - i)), the pairs as left/right symmetries."""
    import sleap_io as sio

    nodes = [sio.Node(name) for name in KEYPOINT_NAMES]
    contour = [(i, (i + 1) % N_KEYPOINTS) for i in range(N_KEYPOINTS)]
    across = [(int(a), int(b)) for a, b in PAIRS]
    edges = [sio.Edge(nodes[a], nodes[b]) for a, b in contour + across]
    symmetries = [sio.Symmetry([nodes[a], nodes[b]]) for a, b in across]
    return sio.Skeleton(nodes=nodes, edges=edges, symmetries=symmetries, name="larva22")


# --- dlpose's side ------------------------------------------------------------------------
@dataclass(frozen=True)
class SourceVideo:
    """A video as the files name it: its source file and how its stored frames relate to it."""

    video: str  # dlpose's id of it
    path: str  # the source file
    n_frames: int
    width: int  # source pixels
    height: int
    fps: float
    scale: float  # stored-frame pixels per source pixel (downsample.scale)


@dataclass(frozen=True)
class FramePose:
    """One frame's pose: (22, 2) stored-frame pixels, NaN where hidden; `scores` (22,) for a
    model's prediction, None for a person's label; `image` the stored frame."""

    video: str
    source_frame: int
    keypoints: np.ndarray
    scores: np.ndarray | None = None
    image: Path | None = None


def image_name(video: str, source_frame: int) -> str:
    """Where DLC and COCO files name a frame's image (sleap-io's DLC writer's own naming)."""
    return f"{IMAGES_FOLDER}/{video}/img{int(source_frame):04d}.png"


def to_labels(poses: Iterable[FramePose], videos: dict[str, SourceVideo], tracks: bool):
    """A sleap_io.Labels of the poses; `tracks`: one track per video (SLEAP's and NWB's
    identity of a larva; DeepLabCut reads tracks as several animals, so not for DLC)."""
    import sleap_io as sio

    skel = skeleton()
    clips = {
        v.video: sio.Video(
            filename=v.path,
            open_backend=False,  # the shape below is all the writers need of the video
            backend_metadata={"shape": (v.n_frames, v.height, v.width, 1)},
        )
        for v in videos.values()
    }
    track_of = {name: sio.Track(name=name) for name in clips} if tracks else {}
    frames = []
    for pose in poses:
        source = videos[pose.video]
        points = np.asarray(pose.keypoints, np.float64) / source.scale
        if not np.isfinite(points).any():
            continue
        track = track_of.get(pose.video)
        if pose.scores is None:
            instance = sio.Instance.from_numpy(points, skel, track=track)
        else:
            scores = np.asarray(pose.scores, np.float64)
            instance = sio.PredictedInstance.from_numpy(
                points, skel, point_scores=scores, score=float(np.nanmean(scores)), track=track
            )
        frames.append(
            sio.LabeledFrame(
                video=clips[pose.video], frame_idx=int(pose.source_frame), instances=[instance]
            )
        )
    return sio.Labels(
        labeled_frames=frames,
        videos=list(clips.values()),
        skeletons=[skel],
        tracks=list(track_of.values()),
    )


def write(
    poses: list[FramePose], videos: dict[str, SourceVideo], path: Path, fmt: str
) -> list[Path]:
    """Write the poses as `fmt` at `path` (NWB: one file per video, `<stem>.<video>.nwb`, as
    NWB keeps one recording per file); DLC and COCO also get their frames' images. Returns the
    files written."""
    import sleap_io as sio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "slp":
        sio.save_slp(to_labels(poses, videos, tracks=True), str(path))
        return [path]
    if fmt == "nwb":
        return [_write_nwb(poses, videos[v], path) for v in sorted({p.video for p in poses})]
    labels = to_labels(poses, videos, tracks=False)
    named = [p for p in poses if np.isfinite(np.asarray(p.keypoints, float)).any()]
    images = [image_name(p.video, p.source_frame) for p in named]
    for pose, name in zip(named, images, strict=True):
        _place_image(pose.image, path.parent / name, videos[pose.video])
    if fmt == "dlc":
        # x and y only: sleap-io 0.9's DLC writer takes a likelihood from a point's third
        # value, which its instances do not carry, and would write NaN for every score
        sio.save_csv(labels, str(path), format="dlc", scorer="dlpose", include_score=False)
    elif fmt == "coco":
        sio.save_coco(labels, str(path), image_filenames=images)
    else:
        raise InputError(path, f"unknown format {fmt!r} (one of {', '.join(FORMATS)})")
    return [path, *(path.parent / IMAGES_FOLDER / v for v in sorted({p.video for p in named}))]


def _write_nwb(poses: list[FramePose], video: SourceVideo, path: Path) -> Path:
    from sleap_io.io import nwb_predictions

    out = path.with_name(f"{path.stem}.{video.video}{path.suffix}")
    mine = [p for p in poses if p.video == video.video]
    if any(p.scores is None for p in mine):
        raise ValueError("NWB is written for a model's poses (ndx-pose's PoseEstimation)")
    # sleap-io takes a series' times from this array by frame index: the source video's own
    # times, so every pose keeps its source frame (without it, frames would be numbered 0, 1, ...)
    count = max(video.n_frames, 1 + max(p.source_frame for p in mine))
    times = np.arange(count, dtype=np.float64) / video.fps
    nwb_predictions.write_nwb(
        to_labels(mine, {video.video: video}, tracks=True),
        str(out),
        nwb_file_kwargs={
            "session_description": f"dlpose poses of {video.video}",
            "identifier": f"dlpose-{video.video}-{out.stem}",
        },
        pose_estimation_metadata={"video_timestamps": times, "source_software": "dlpose"},
    )
    return out


def _place_image(stored: Path | None, target: Path, video: SourceVideo) -> None:
    """The stored frame at `target`, at the source video's size (a hard link when it is)."""
    if stored is None:
        raise ValueError(f"{target}: no stored frame given for this pose")
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists():
        target.unlink()
    if video.scale == 1.0:
        try:
            os.link(stored, target)
            return
        except OSError:  # another file system, or links not allowed: a copy
            pass
    image = cv2.imread(str(stored), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(stored, "cannot read the stored frame")
    if image.shape[:2] != (video.height, video.width):
        image = cv2.resize(image, (video.width, video.height), interpolation=cv2.INTER_LINEAR)
    if not cv2.imwrite(str(target), image):
        raise OSError(f"cannot write {target}")


# --- other tools' files -------------------------------------------------------------------
@dataclass(frozen=True)
class LabelledFrame:
    """One labelled frame of a file, as the file has it."""

    name: str  # how the file names the frame, for messages
    video: str | None  # the video it belongs to, None when no ingested video matches
    source_frame: int | None
    points: np.ndarray  # (nodes, 2) float64 in the file's pixels, NaN where not labelled
    image_size: tuple[int, int] | None  # (width, height) of the labelled image, where known
    instances: int  # the labelled instances in the frame (dlpose's videos hold one larva)


def read(path: Path, fmt: str, videos: Iterable[str]) -> tuple[list[str], list[LabelledFrame], int]:
    """(the skeleton's node names, the frames with a person's labels, the frames that hold only
    a model's predictions) of a label file; `videos`: the ingested video ids, to name frames.
    InputError naming the file when sleap-io cannot read it or it holds no labels."""
    import sleap_io as sio

    path = Path(path)
    project = fmt == "dlc" and (path.is_dir() or path.name == DLC_CONFIG)
    if project and path.is_dir():
        path = path / DLC_CONFIG
    if fmt not in READABLE:
        raise InputError(
            path, f"{FORMATS[fmt]} is not read as labels (one of {', '.join(READABLE)})"
        )
    if not path.is_file():
        found = "no config.yaml: not a DeepLabCut project" if project else "label file not found"
        raise InputError(path.parent if project else path, found)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            load = {"slp": sio.load_slp, "dlc": sio.load_dlc, "coco": sio.load_coco}[fmt]
            labels = (sio.load_dlc_project if project else load)(str(path))
        except Exception as exc:  # sleap-io's readers raise anything from KeyError to HDF5's
            raise InputError(path, f"sleap-io cannot read it as {FORMATS[fmt]}: {exc}") from None
    missing = [str(w.message) for w in caught if "not found" in str(w.message)]
    if missing:
        raise InputError(path, f"{missing[0]}: put the images where the file names them")
    if fmt == "dlc":  # sleap-io leaves out an image it cannot find, and numbers the rest wrong
        rows = sum(_dlc_rows(csv) for csv in (_project_csvs(path) if project else [path]))
        found = sum(len(v.filename) for v in labels.videos if isinstance(v.filename, list))
        if found < rows:
            raise InputError(
                path,
                f"{rows - found} of its {rows} labelled images are not "
                f"beside it ({IMAGES_FOLDER}/<video>/<image>): sleap-io reads a label only "
                "with its image",
            )
    if not labels.skeletons:
        raise InputError(path, "it has no skeleton (no node names)")
    if len(labels.skeletons) > 1:
        names = ", ".join(repr(s.name) for s in labels.skeletons)
        raise InputError(path, f"it has {len(labels.skeletons)} skeletons ({names}): give one")
    nodes = [node.name for node in labels.skeletons[0].nodes]
    known = set(videos)
    frames, predicted_only = [], 0
    for lf in labels.labeled_frames:
        labelled = [i for i in lf.instances if not isinstance(i, sio.PredictedInstance)]
        if not labelled:
            predicted_only += bool(lf.instances)
            continue
        name, video, source_frame = _frame_name(lf, known)
        shape = lf.video.shape
        frames.append(
            LabelledFrame(
                name=name,
                video=video,
                source_frame=source_frame,
                points=np.asarray(labelled[0].numpy(), np.float64)[:, :2],
                image_size=(int(shape[2]), int(shape[1])) if shape else None,
                instances=len(labelled),
            )
        )
    if not frames:
        only = f" (only predictions, in {predicted_only} frames)" if predicted_only else ""
        raise InputError(path, f"it holds no labelled frame{only}")
    return nodes, frames, predicted_only


def digest(path: Path) -> str:
    """sha256 of a label file, or of a DeepLabCut project's label files one after another."""
    path = Path(path)
    config = path / DLC_CONFIG if path.is_dir() else path
    files = _project_csvs(config) if config.name == DLC_CONFIG else [path]
    sha = hashlib.sha256()
    for file in files:
        sha.update(file.read_bytes())
    return sha.hexdigest()


def _project_csvs(config: Path) -> list[Path]:
    """A DeepLabCut project's label files, as DeepLabCut names them."""
    scorer = (yaml.safe_load(config.read_text(encoding="utf-8")) or {}).get("scorer")
    return sorted(config.parent.glob(f"{IMAGES_FOLDER}/*/CollectedData_{scorer}.csv"))


def _dlc_rows(path: Path) -> int:
    """The labelled images a DeepLabCut CSV lists: its rows below the header rows (which
    start with scorer, individuals, bodyparts or coords)."""
    header = {"scorer", "individuals", "bodyparts", "coords"}
    with open(path, newline="", encoding="utf-8-sig") as handle:
        return sum(1 for row in csv.reader(handle) if row and row[0] not in header)


def _frame_name(lf, videos: set[str]) -> tuple[str, str | None, int | None]:
    filename = lf.video.filename
    if isinstance(filename, list):  # an image per frame
        image = str(filename[lf.frame_idx])
        video, frame = frame_of_image(image, videos)
        path = PurePosixPath(image.replace("\\", "/"))
        return f"{path.parent.name}/{path.name}", video, frame
    stem = PurePosixPath(str(filename).replace("\\", "/")).stem
    name = f"{PurePosixPath(str(filename)).name} frame {lf.frame_idx}"
    return name, (stem if stem in videos else None), int(lf.frame_idx)


def frame_of_image(image: str, videos: Iterable[str]) -> tuple[str | None, int | None]:
    """(video, source frame) an image's name gives (the module's rule), (None, None) when
    no ingested video matches it or it has no number."""
    path = PurePosixPath(str(image).replace("\\", "/"))
    videos = set(videos)
    if path.parent.name in videos:
        numbers = re.findall(r"\d+", path.stem)
        return (path.parent.name, int(numbers[-1])) if numbers else (None, None)
    for video in sorted(videos, key=len, reverse=True):  # larva_10 before larva_1
        rest = path.stem[len(video) :]
        if path.stem.startswith(video) and rest and not rest[0].isalnum():
            numbers = re.findall(r"\d+", rest)
            if numbers:
                return video, int(numbers[-1])
    return None, None


def source_videos(
    sources_root: Path, frames_root: Path, videos: Iterable[str]
) -> dict[str, SourceVideo]:
    """The SourceVideo of each video, from ingest's source.json and downsample's frames.json."""
    out = {}
    for video in videos:
        source = json.loads((Path(sources_root) / video / "source.json").read_text())
        stored = json.loads((Path(frames_root) / video / "frames.json").read_text())
        out[video] = SourceVideo(
            video=video,
            path=str(source["path"]),
            n_frames=int(source["n_frames"] or 0),  # 0: a length the container did not say
            width=int(source["width"]),
            height=int(source["height"]),
            fps=float(source["fps"]),
            scale=float(stored["scale"]),
        )
    return out
