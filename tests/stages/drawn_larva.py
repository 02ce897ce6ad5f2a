"""A drawn larva for the segmentation and keypoint tests: the body outline of a 22-keypoint pose
filled on a dark, noisy field, with a bright spot at the head so that the head end can be seen;
and the frames and labels artifacts (frames.csv + PNGs, labels.csv) of a few such frames, as
the ingest and import stages write them."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from stages.common.skeleton import HEAD, body_mask, contour_from_centerline
from stages.formats import labels as label_table
from stages.formats.posetable import COORD_COLUMNS


def straight_pose(
    centre=(64.0, 64.0), angle_deg: float = 0.0, length: float = 60.0, half_width: float = 7.0
) -> np.ndarray:
    """(22, 2) float64: a straight larva, tail to head along `angle_deg` (image coordinates)."""
    a = np.radians(angle_deg)
    direction = np.array([np.cos(a), np.sin(a)])
    t = np.linspace(-0.5, 0.5, 12)[:, None] * length
    nodes = np.asarray(centre, np.float64) + t * direction
    half = half_width * np.sin(np.linspace(0.3, np.pi - 0.3, 10)) ** 0.5
    return contour_from_centerline(nodes[None], half[None])[0]


def draw(
    pose: np.ndarray, size=(128, 128), seed: int = 0, brightness: float = 120.0, head_spot=True
) -> np.ndarray:
    """A uint8 frame (height, width) of the pose: the body filled and blurred on a dark noisy
    field; with `head_spot`, the brightest pixels are a small disc at the head."""
    height, width = size
    rng = np.random.default_rng(seed)
    image = np.full((height, width), 12.0)
    image[body_mask(pose, height, width)] = brightness
    image = cv2.GaussianBlur(image, (0, 0), 1.0)
    if head_spot:
        yy, xx = np.mgrid[0:height, 0:width]
        hx, hy = pose[HEAD]
        spot = np.exp(-((xx - hx) ** 2 + (yy - hy) ** 2) / (2 * 1.5**2))
        image += 130.0 * spot
    image += rng.normal(0.0, 3.0, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def write_frames(root: Path, video: str, images: list[np.ndarray]) -> Path:
    """A frames artifact of one video: PNGs and frames.csv (frame i = source frame 10 i)."""
    folder = root / video
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, image in enumerate(images):
        name = f"{i:06d}.png"
        cv2.imwrite(str(folder / name), image)
        rows.append((i, 10 * i, i / 3.0, i / 3.0, name))
    pd.DataFrame(rows, columns=["frame", "source_frame", "time_s", "target_s", "file"]).to_csv(
        folder / "frames.csv", index=False
    )
    return folder


def labels_table(video: str, poses: np.ndarray, rounds_: list[int] | None = None) -> pd.DataFrame:
    """An annotation table (stages/formats/labels.py) of the poses of frames 0..n-1 of one video."""
    rows = []
    for i, pose in enumerate(poses):
        rows.append(
            {
                "video": video,
                "source_frame": 10 * i,
                "frame": i,
                "round": 0 if rounds_ is None else rounds_[i],
                **dict(zip(COORD_COLUMNS, np.asarray(pose, np.float32).ravel(), strict=True)),
                "polygon": "",
                "annotator": "simulated",
                "file": f"round_00/{video}_{i}.json",
                "file_sha256": "0" * 64,
                "imported_at": "2024-01-01T00:00:00",
                "superseded": 0,
            }
        )
    return label_table.mark_superseded(pd.DataFrame(rows))


def write_labels(folder: Path, table: pd.DataFrame) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    label_table.write(table, folder / label_table.FILE_NAME)
    return folder
