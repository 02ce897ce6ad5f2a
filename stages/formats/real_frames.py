"""Real frames with reference keypoints: the folder bound as `inputs.real_frames` (a lab's own
annotated frames, or the project's 40 DLPose frames in shared/reference), scored by `score-real`.

The folder holds:
- the frames: one video source as `dlpose ingest` reads them (stages/common/video_io.py): a
  TIFF stack (a page a frame), a video file, or a subfolder of numbered images; gray, or colour
  taken to gray; 16-bit frames are brought to 8 bits as the stored frames are read
  (OpenCV's gray read). When the folder holds several, `score-real.frames` names the one.
- optionally the keypoints: one `.npy` file, float (n, 22, 2), the reference keypoints of the n
  frames in frame pixels (x, y), in dlpose's skeleton order (0 the tail, 1-10 side A from the
  tail, 11 the head, 12-21 side B back to the tail; side A follows the tail clockwise on
  screen, annotations/README.md); NaN where a point is not known. `score-real.keypoints` names
  it when there are several. Without one, only what needs no reference is scored.
Every problem is an InputError naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from stages.common.skeleton import N_KEYPOINTS
from stages.common.video_io import VideoProblem, probe, read_frames, source_kind

#: A reference point this far outside the frame (px) means the keypoints belong to frames of
#: another size (a point on the larva's edge may sit a pixel or two past a tight crop).
OUTSIDE_TOLERANCE_PX = 2.0


@dataclass(frozen=True)
class RealFrames:
    frames: list[np.ndarray]  # (h, w) uint8 each, one size
    keypoints: np.ndarray | None  # (n, 22, 2) float64, NaN where unknown; None: no reference
    frames_path: Path
    keypoints_path: Path | None

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the frames."""
        return self.frames[0].shape[:2]


def _one(folder: Path, candidates: list[Path], what: str, setting: str, name: str) -> Path | None:
    """The file `name` names, else the only candidate; None when there is none."""
    if name:
        path = folder / name
        if not path.exists():
            raise InputError(path, f"no such file ({setting} names it)")
        return path
    if len(candidates) > 1:
        names = ", ".join(p.name for p in candidates[:4]) + (", ..." if len(candidates) > 4 else "")
        raise InputError(
            folder, f"holds {len(candidates)} {what} ({names}): name one with {setting}"
        )
    return candidates[0] if candidates else None


def frame_sources(folder: Path) -> list[Path]:
    """The entries of `folder` that are video sources (TIFF stacks, video files, image
    folders), in name order."""
    entries = sorted(p for p in folder.iterdir() if not p.name.startswith("."))
    return [p for p in entries if source_kind(p) is not None]


def read(folder: Path, frames_name: str = "", keypoints_name: str = "") -> RealFrames:
    """The frames and keypoints of a real-frames folder (see the module docstring)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "no such folder (inputs.real_frames binds it)")
    source = _one(folder, frame_sources(folder), "frame sources", "score-real.frames", frames_name)
    if source is None:
        raise InputError(folder, "holds no frames (a TIFF stack, a video or a folder of images)")
    try:
        info = probe(source)
        reader = read_frames(info, range(info.n_frames))
        frames = [_eight_bit(image) for _, image in reader]
    except VideoProblem as problem:
        raise InputError(source, str(problem)) from None
    if reader.problem is not None:
        problem = reader.problem
        raise InputError(source, f"frame {problem.failed_frame} cannot be read: {problem.error}")
    if not frames:
        raise InputError(source, "holds no frames")
    npys = sorted(p for p in folder.glob("*.npy") if not p.name.startswith("."))
    keypoints_path = _one(folder, npys, "keypoint files", "score-real.keypoints", keypoints_name)
    keypoints = None
    if keypoints_path is not None:
        keypoints = _keypoints(keypoints_path, len(frames), frames[0].shape[:2])
    return RealFrames(frames, keypoints, source, keypoints_path)


def _eight_bit(image: np.ndarray) -> np.ndarray:
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:  # as cv2.imread(..., IMREAD_GRAYSCALE) reads a 16-bit PNG
        return (image >> 8).astype(np.uint8)
    raise VideoProblem("not_a_video", f"frames of type {image.dtype} (8 or 16 bits expected)")


def _keypoints(path: Path, n_frames: int, size: tuple[int, int]) -> np.ndarray:
    try:
        points = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise InputError(path, f"not a readable .npy array ({error})") from None
    if points.ndim != 3 or points.shape[1:] != (N_KEYPOINTS, 2):
        raise InputError(
            path, f"keypoints of shape {points.shape}; expected (frames, {N_KEYPOINTS}, 2)"
        )
    if not np.issubdtype(points.dtype, np.number):
        raise InputError(path, f"keypoints of type {points.dtype}; expected numbers")
    if len(points) != n_frames:
        raise InputError(path, f"keypoints of {len(points)} frames for {n_frames} frames")
    points = points.astype(np.float64)
    if np.isinf(points).any():
        raise InputError(path, "an infinite coordinate (NaN marks a point not known)")
    height, width = size
    x, y = points[..., 0], points[..., 1]
    tol = OUTSIDE_TOLERANCE_PX
    outside = (x < -tol) | (x > width - 1 + tol) | (y < -tol) | (y > height - 1 + tol)
    if outside.any():
        frame, point = (int(v) for v in np.argwhere(outside)[0])
        raise InputError(
            path,
            f"frame {frame} point {point} at ({x[frame, point]:.1f}, {y[frame, point]:.1f}) "
            f"lies outside the {width} x {height} frames: keypoints of frames of another size?",
        )
    return points
