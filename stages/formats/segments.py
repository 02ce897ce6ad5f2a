"""The `segments` artifact: segments.csv (a box, score and status per kept frame), segment.json
and the masks/ folder of one PNG per frame."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline.errors import InputError

SEGMENTS_FILE = "segments.csv"


META_FILE = "segment.json"


MASKS = "masks"


COLUMNS = [
    "frame",
    "source_frame",
    "status",
    "score",
    "x0",
    "y0",
    "x1",
    "y1",
    "area",
    "cx",
    "cy",
    "angle",
    "length",
    "others",
]


def read_table(folder: Path) -> pd.DataFrame:
    """A video's segments.csv (its COLUMNS); InputError naming the file when it is missing or
    lacks a column."""
    path = Path(folder) / SEGMENTS_FILE
    if not path.is_file():
        raise InputError(path, "no segments table")
    table = pd.read_csv(path)
    missing = [c for c in COLUMNS if c not in table.columns]
    if missing:
        raise InputError(path, f"columns missing: {', '.join(missing)}")
    return table


def read_mask(folder: Path, row, shape: tuple[int, int]) -> np.ndarray | None:
    """The full-frame mask (H, W) bool of one segments.csv row; None for a missing frame."""
    if row.status != "ok":
        return None
    patch = cv2.imread(
        str(Path(folder) / MASKS / f"{int(row.frame):06d}.png"), cv2.IMREAD_GRAYSCALE
    )
    if patch is None:
        raise InputError(Path(folder) / MASKS / f"{int(row.frame):06d}.png", "mask file missing")
    mask = np.zeros(shape, bool)
    y0, x0 = int(row.y0), int(row.x0)
    mask[y0 : y0 + patch.shape[0], x0 : x0 + patch.shape[1]] = patch > 0
    return mask
