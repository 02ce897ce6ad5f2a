"""Stage `clips`: find the still periods of a video, cut out those longer than 2 s, split the rest.

The paper removed sequences in which the larva was still for more than 2 s, leaving 165 clips.

Motion between consecutive kept frames a, b is the change of the objects' regions:
    motion = max over objects O of |(A xor B) in O| / |O|
where A, B are the foreground masks (the frame reduced to `analysis_size` px on its long side,
only if larger, Gaussian-blurred with sigma `blur_sigma_px`, thresholded by Otsu's method) and
the objects O are the connected components of A or B that are at least `min_thickness_share` as
thick (largest inscribed radius) as the thickest one. With the larva alone in view this is
1 - IoU of the two masks. Real dishes hold more bright things: dust and food particles (some
drifting), a clump of food, the dish rim where the view reaches it. Counting each object on its
own makes a static clump neither dilute the larva's motion nor look still for it; objects count
only if they hold a bright core (above Otsu's threshold of the foreground pixels themselves),
since a dim thing near the threshold flickers with the noise; and the thickness floor drops
specks (a drifting one would make a still larva look like it moves) and thin arcs such as the
rim, whose edges flicker as much as a crawling larva's.
Why this measure:
- a still body gives (nearly) 0 whatever its brightness does: GCaMP fluorescence keeps changing
  after a larva stops (calcium decay over 0.2-1 s) and photobleaching dims the whole video; a
  difference of intensities calls both "motion", the mask does not (Otsu's threshold follows
  the brightness, so a uniform dimming leaves the mask in place);
- camera noise is averaged by the blur before thresholding, so a still mask only flickers by a
  fraction of a pixel along its edge;
- dividing by the union makes it independent of the larva's size.
(A morphological opening of the xor was tried to remove the edge flicker; it also erased the
sub-pixel crawling of slow backward bouts and turns on the small demo frames, and made them
look still.)

A pair is still when motion < `still_threshold`. A still period is a maximal run of still pairs;
its frames a..b (the kept frames in the still pose) are removed when it lasts longer than
`still_min_s`, where it lasts time_s[b] - time_s[a] (source timestamps from frames.csv). The
remaining frames split into clips at the removed periods; clips shorter than `min_clip_frames`
are dropped. Clip ids: <video>_c00, <video>_c01, ... in time order.

Threshold choice (still_threshold = 0.02), measured on kept frames (3 FPS):
- simulator, the demo's 4 larvae (384 x 384 px, 96 px/mm, MJPG q85): truly still pairs at
  most 0.010 (90th percentile 0.008) on clean frames and 0.018 (0.014) with the `mild`
  nuisances (a food clump, specks, the rim, bubbles); moving pairs 5th percentile 0.014-0.023,
  median 0.09-0.12;
- tests/stages/synthetic_videos.py blob (MJPG, noise, flicker, bleaching): still <= 0.018,
  moving >= 0.069.
Only a run of still pairs lasting > 2 s is cut, so an isolated slow moving pair is harmless.

Layout of `clips/<video_id>/`: clips.csv (video, clip, first_frame, last_frame, start_s, end_s,
duration_s, n_frames) and motion.csv (frame, time_s, motion, still): motion of frame k is the
change from frame k-1 (NaN for frame 0); still marks frames inside a removed still period.
duration_s of a clip = end_s - start_s + 1 / target FPS: the time its kept frames stand for.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from skimage.filters import threshold_otsu

from pipeline.errors import InputError
from pipeline.stage import Context, Stage

CLIP_COLUMNS = [
    "video",
    "clip",
    "first_frame",
    "last_frame",
    "start_s",
    "end_s",
    "duration_s",
    "n_frames",
]


@dataclass(frozen=True)
class Params:
    still_min_s: float = 2.0  # the paper: still for more than 2 s is cut out
    still_threshold: float = 0.02  # motion below which a pair of kept frames counts as still
    blur_sigma_px: float = 1.5  # Gaussian sigma at analysis resolution, against camera noise
    analysis_size: int = 512  # long side (px) the masks are computed at; speed, not accuracy
    # Objects thinner than this share of the thickest are not the larva: on the simulator's
    # `mild` dishes, specks and the rim arcs are 0.1-0.3 of the larva's half width, food clumps
    # about as thick as the larva.
    min_thickness_share: float = 0.5
    min_clip_frames: int = 1  # shorter clips are dropped (1 keeps everything)

    def __post_init__(self):
        if not self.still_min_s >= 0:
            raise ValueError(f"clips.still_min_s must be >= 0, got {self.still_min_s}")
        if not 0 < self.still_threshold < 1:
            raise ValueError(f"clips.still_threshold must be in (0, 1), got {self.still_threshold}")
        if not self.blur_sigma_px >= 0:
            raise ValueError(f"clips.blur_sigma_px must be >= 0, got {self.blur_sigma_px}")
        if self.analysis_size < 16:
            raise ValueError(f"clips.analysis_size must be >= 16, got {self.analysis_size}")
        if not 0 <= self.min_thickness_share <= 1:
            raise ValueError(
                f"clips.min_thickness_share must be in [0, 1], got {self.min_thickness_share}"
            )
        if self.min_clip_frames < 1:
            raise ValueError(f"clips.min_clip_frames must be >= 1, got {self.min_clip_frames}")


def foreground_mask(image: np.ndarray, analysis_size: int, blur_sigma_px: float) -> np.ndarray:
    """Bright-object levels (uint8): reduce, blur, Otsu: 1 = foreground, 2 = its bright core
    (above Otsu's threshold of the foreground itself), 0 = background. An image with no
    contrast has no foreground."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    image = image.astype(np.float32)
    factor = analysis_size / max(image.shape)
    if factor < 1:
        size = (max(1, round(image.shape[1] * factor)), max(1, round(image.shape[0] * factor)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    if blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur_sigma_px)
    levels = np.zeros(image.shape, np.uint8)
    if image.max() - image.min() < 1e-6 * max(1.0, abs(float(image.max()))):
        return levels
    foreground = image > threshold_otsu(image)
    levels[foreground] = 1
    bright = image[foreground]
    if bright.size and bright.max() > bright.min():
        levels[foreground & (image > threshold_otsu(bright))] = 2
    return levels


def mask_change(a: np.ndarray, b: np.ndarray, min_thickness_share: float = 0.5) -> float:
    """The largest change of any object between two frames' foreground levels (or boolean
    masks), see the module docstring; 0 when both are empty (nothing there, nothing moved).
    Where cores are marked (level 2), only objects holding one count: a dim thing near the
    threshold flickers with the noise; the larva is bright."""
    a, b = np.asarray(a, np.uint8), np.asarray(b, np.uint8)
    union = ((a > 0) | (b > 0)).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(union, connectivity=8)
    if count < 2:
        return 0.0
    areas = stats[1:, cv2.CC_STAT_AREA]
    inside = cv2.distanceTransform(union, cv2.DIST_L2, 3)
    thickness = np.zeros(count, np.float32)
    np.maximum.at(thickness, labels.ravel(), inside.ravel())
    candidates = np.ones(count - 1, bool)
    cored = np.bincount(labels[(a == 2) | (b == 2)], minlength=count)[1:] > 0
    if cored.any():
        candidates &= cored
    thick = candidates & (thickness[1:] >= min_thickness_share * thickness[1:][candidates].max())
    changed = np.bincount(labels[(a > 0) != (b > 0)], minlength=count)[1:]
    return float((changed[thick] / areas[thick]).max())


def motion_series(
    images, analysis_size: int = 512, blur_sigma_px: float = 1.5, min_thickness_share: float = 0.5
) -> np.ndarray:
    """Motion of each frame from the previous one (NaN for the first); streams over `images`."""
    motion = []
    previous = None
    for image in images:
        mask = foreground_mask(image, analysis_size, blur_sigma_px)
        motion.append(
            np.nan if previous is None else mask_change(previous, mask, min_thickness_share)
        )
        previous = mask
    return np.asarray(motion, dtype=np.float64)


def still_periods(
    motion: np.ndarray, time_s: np.ndarray, threshold: float, min_s: float
) -> list[tuple[int, int]]:
    """(first, last) kept frames of each still period lasting longer than min_s seconds."""
    still_pair = motion < threshold  # NaN (frame 0) compares False
    periods = []
    k = 1
    n = len(motion)
    while k < n:
        if not still_pair[k]:
            k += 1
            continue
        start = k - 1  # frame k-1 is already in the still pose
        while k < n and still_pair[k]:
            k += 1
        end = k - 1
        if time_s[end] - time_s[start] > min_s:
            periods.append((start, end))
    return periods


def split_clips(
    video: str,
    n_frames: int,
    removed: list[tuple[int, int]],
    time_s: np.ndarray,
    frame_s: float,
    min_clip_frames: int,
) -> pd.DataFrame:
    """The clips table: runs of frames between the removed periods, numbered in time order."""
    keep = np.ones(n_frames, bool)
    for first, last in removed:
        keep[first : last + 1] = False
    rows = []
    k = 0
    while k < n_frames:
        if not keep[k]:
            k += 1
            continue
        first = k
        while k < n_frames and keep[k]:
            k += 1
        last = k - 1
        if last - first + 1 >= min_clip_frames:
            start, end = float(time_s[first]), float(time_s[last])
            rows.append((first, last, start, end, end - start + frame_s, last - first + 1))
    table = pd.DataFrame(rows, columns=CLIP_COLUMNS[2:])
    table.insert(0, "clip", [f"{video}_c{i:02d}" for i in range(len(table))])
    table.insert(0, "video", video)
    return table


def find_clips(frames_dir: Path, video: str, params: Params, progress=lambda it, total: it):
    """(clips table, motion table) of one video's `frames/<video_id>/` folder."""
    table = pd.read_csv(frames_dir / "frames.csv")
    meta = json.loads((frames_dir / "frames.json").read_text())
    frame_s = float(1 / Fraction(meta["target_fps"]))
    time_s = table["time_s"].to_numpy(np.float64)

    def images():
        for file in table["file"]:
            image = cv2.imread(str(frames_dir / file), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise InputError(frames_dir / file, "cannot read the stored frame")
            yield image

    motion = motion_series(
        progress(images(), len(table)),
        params.analysis_size,
        params.blur_sigma_px,
        params.min_thickness_share,
    )
    removed = still_periods(motion, time_s, params.still_threshold, params.still_min_s)
    clips = split_clips(video, len(table), removed, time_s, frame_s, params.min_clip_frames)
    still = np.zeros(len(table), bool)
    for first, last in removed:
        still[first : last + 1] = True
    motion_table = pd.DataFrame(
        {"frame": table["frame"], "time_s": time_s, "motion": motion, "still": still}
    )
    return clips, motion_table


def run(ctx: Context) -> None:
    params: Params = ctx.params
    frames_dir = ctx.inputs["frames"]
    video = ctx.item or json.loads((frames_dir / "frames.json").read_text())["video"]
    clips, motion = find_clips(
        frames_dir, video, params, lambda it, total: ctx.progress(it, total, "motion")
    )
    clips.to_csv(ctx.out / "clips.csv", index=False)
    motion.to_csv(ctx.out / "motion.csv", index=False)
    if clips.empty:
        ctx.warn(f"{video}: no clip left (the larva is still throughout)")
    ctx.metric(f"clips.n_clips.{video}", len(clips))
    ctx.metric(f"clips.still_fraction.{video}", float(motion["still"].mean()))


STAGE = Stage(
    name="clips",
    run=run,
    inputs=("frames",),
    outputs=("clips",),
    params=Params,
    scope="per_video",
    doc="cut out still periods longer than still_min_s; split the rest into clips",
)
