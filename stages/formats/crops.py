"""The `crops` artifact (crops.npy, crops.csv, crop.json) and the geometry of a crop: the body axis
of a mask, the affine map from frame to crop and back, and the warp that cuts a crop."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline.errors import InputError

AFFINE = ["a00", "a01", "a02", "a10", "a11", "a12"]
CROPS_FILE = "crops.npy"
TABLE_FILE = "crops.csv"
META_FILE = "crop.json"


def body_axis(mask: np.ndarray) -> tuple[np.ndarray, float, float] | None:
    """(centre (x, y), axis angle in degrees, length along the axis) of a mask; None if empty.

    The axis is the principal direction of the mask's pixels; the length is their extent along
    it. Used alike for the segmenter's masks and for the masks of annotated keypoints."""
    ys, xs = np.nonzero(mask)
    if len(xs) < 3:
        return None
    points = np.stack([xs, ys], axis=1).astype(np.float64)
    centre = points.mean(axis=0)
    cov = np.cov((points - centre).T)
    _, evecs = np.linalg.eigh(cov)
    axis = evecs[:, -1]
    along = (points - centre) @ axis
    # The middle of the extent, so an asymmetric mask (head narrower than tail) stays centred.
    centre = centre + axis * 0.5 * (along.max() + along.min())
    angle = float(np.degrees(np.arctan2(axis[1], axis[0])))
    return centre, angle, float(along.max() - along.min() + 1.0)


def video_scale(lengths: np.ndarray, size: tuple[int, int], margin: float) -> float:
    """One scale for a video (crop px per frame px): its median body length times `margin`
    fills the crop's height (size is height, width)."""
    lengths = lengths[np.isfinite(lengths)]
    if not len(lengths):
        return 1.0
    return size[0] / (margin * float(np.median(lengths)))


def crop_transform(
    centre: np.ndarray, angle_deg: float, scale: float, size: tuple[int, int]
) -> np.ndarray:
    """The 2 x 3 affine (frame px -> crop px) that turns the axis at `angle_deg` vertical,
    scales by `scale` and puts `centre` in the middle of a crop of `size` (height, width)."""
    height, width = size
    # Rotating by (angle - 90) degrees maps the axis direction onto the vertical.
    m = cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])), angle_deg - 90.0, scale)
    # getRotationMatrix2D rotates about the centre; then move the centre to the crop's middle
    # (pixel centres at integer coordinates: the middle of W pixels is (W - 1) / 2).
    m[:, 2] += np.array([(width - 1) / 2, (height - 1) / 2]) - np.asarray(centre, np.float64)
    return m


def to_crop(points: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Points (..., 2) in frame pixels mapped into the crop."""
    points = np.asarray(points, np.float64)
    return points @ affine[:, :2].T + affine[:, 2]


def to_frame(points: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Points (..., 2) in crop pixels mapped back to the frame: the inverse of to_crop."""
    inverse = cv2.invertAffineTransform(np.asarray(affine, np.float64))
    return to_crop(points, inverse)


def warp(image: np.ndarray, affine: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The crop (height, width) of a frame under `affine`; outside the frame is black."""
    height, width = size
    return cv2.warpAffine(
        image, affine, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )


def read_crops(folder: Path) -> tuple[np.ndarray, pd.DataFrame, dict]:
    """(crops (n, h, w) uint8 memory-mapped, table, meta) of one video's crops folder."""
    folder = Path(folder)
    for name in (CROPS_FILE, TABLE_FILE, META_FILE):
        if not (folder / name).is_file():
            raise InputError(folder / name, "missing (the `crops` artifact of a video)")
    crops = np.load(folder / CROPS_FILE, mmap_mode="r", allow_pickle=False)
    return crops, pd.read_csv(folder / TABLE_FILE), json.loads((folder / META_FILE).read_text())
