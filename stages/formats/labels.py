"""The annotation table: every imported labelme annotation of every round, and the only code that
reads or writes it (`labels/labels.csv`, written by the import stage).

One row per imported file, with the columns
    video (str), source_frame (int), frame (int, the kept-frame index now), round (int),
    x00, y00, ..., x21, y21 (float32 pixels; NaN = not clicked), polygon (a JSON list of [x, y]
    when the person drew the body outline, else empty), annotator ("person" or "simulated"),
    file (the labelme file, relative to the annotations folder), file_sha256, imported_at (when
    that file content was first imported), superseded (1 when a later round annotated the same
    frame again: that later row is the one used for training; both stay in the table),
    provenance (for labels imported from another tool's file, the round's `source` as JSON:
    file, format, sha256, skeleton map; empty for labelme's).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline.errors import InputError
from stages.common.skeleton import N_KEYPOINTS, body_mask, polygon_mask
from stages.formats.posetable import COORD_COLUMNS

FILE_NAME = "labels.csv"
ID_COLUMNS = ("video", "source_frame", "frame", "round")
INFO_COLUMNS = (
    "polygon",
    "annotator",
    "file",
    "file_sha256",
    "imported_at",
    "superseded",
    "provenance",
)
#: Columns a table written before them lacks, and what they read as there.
_ADDED_LATER = {"provenance": ""}
COLUMNS = (*ID_COLUMNS, *COORD_COLUMNS, *INFO_COLUMNS)


def empty() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=_dtype(c)) for c in COLUMNS})


def _dtype(column: str):
    if column in (
        "video",
        "polygon",
        "annotator",
        "file",
        "file_sha256",
        "imported_at",
        "provenance",
    ):
        return object
    if column in ("source_frame", "frame", "round", "superseded"):
        return np.int64
    return np.float32


def mark_superseded(table: pd.DataFrame) -> pd.DataFrame:
    """Set `superseded` on every row whose frame a later round annotated again."""
    out = table.sort_values(["video", "source_frame", "round"], kind="stable").copy()
    latest = out.groupby(["video", "source_frame"])["round"].transform("max")
    out["superseded"] = (out["round"] < latest).astype(np.int64)
    return out.reset_index(drop=True)


def current(table: pd.DataFrame) -> pd.DataFrame:
    """The rows training uses: the latest annotation of each frame."""
    return table[table["superseded"] == 0].reset_index(drop=True)


def keypoints(table: pd.DataFrame) -> np.ndarray:
    """(n, 22, 2) float32 poses of the rows, NaN where not clicked."""
    return table[list(COORD_COLUMNS)].to_numpy(np.float32).reshape(-1, N_KEYPOINTS, 2)


def row_keypoints(row: pd.Series) -> np.ndarray:
    """(22, 2) float32 pose of one row."""
    return row[list(COORD_COLUMNS)].to_numpy(np.float32).reshape(N_KEYPOINTS, 2)


def polygon(row: pd.Series) -> np.ndarray | None:
    """The body outline the person drew, (P, 2), or None."""
    text = row["polygon"]
    if not isinstance(text, str) or not text:
        return None
    return np.asarray(json.loads(text), dtype=np.float32)


def mask(row: pd.Series, height: int, width: int) -> np.ndarray | None:
    """The body mask an annotation gives: the drawn polygon if any, else the outline through the
    22 keypoints; None when neither is complete (a keypoint not clicked, no polygon)."""
    drawn = polygon(row)
    if drawn is not None:
        return polygon_mask(drawn, height, width)
    kp = row_keypoints(row)
    if not np.isfinite(kp).all():
        return None
    return body_mask(kp, height, width)


def frame_files(rows: pd.DataFrame, frames_root: Path):
    """The stored frame each row of the table annotates, in the `frames` artifact (its
    frames.csv names each kept frame's file), in the rows' order."""
    files: dict[str, dict[int, str]] = {}
    for video, frame in zip(rows["video"], rows["frame"], strict=True):
        if video not in files:
            table = pd.read_csv(frames_root / video / "frames.csv")
            files[video] = dict(zip(table["frame"], table["file"], strict=True))
        yield frames_root / video / files[video][int(frame)]


def labelled_frames(rows: pd.DataFrame, frames_root: Path):
    """(row, the stored gray frame it annotates, its mask or None) for each row of the table."""
    paths = frame_files(rows, frames_root)
    for (_, row), path in zip(rows.iterrows(), paths, strict=True):
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise InputError(path, "cannot read the stored frame")
        yield row, image, mask(row, *image.shape)


def write(table: pd.DataFrame, path: str | Path) -> Path:
    path = Path(path)
    if path.is_dir():
        path = path / FILE_NAME
    table = table.reindex(columns=list(COLUMNS))
    table.to_csv(path, index=False)
    return path


def read(path: str | Path) -> pd.DataFrame:
    """Read and check an annotation table (a folder means <folder>/labels.csv)."""
    path = Path(path)
    if path.is_dir():
        path = path / FILE_NAME
    if not path.is_file():
        raise InputError(path, "annotation table not found")
    try:
        table = pd.read_csv(
            path,
            dtype={"video": str, "polygon": str, "annotator": str, "file": str, "provenance": str},
            keep_default_na=False,
            na_values={c: [""] for c in COORD_COLUMNS},
        )
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not a readable annotation table: {exc}") from None
    table = table.assign(**{c: v for c, v in _ADDED_LATER.items() if c not in table.columns})
    missing = [c for c in COLUMNS if c not in table.columns]
    if missing:
        raise InputError(path, f"annotation table lacks column {missing[0]!r}")
    out = table[list(COLUMNS)].copy()
    for column in COLUMNS:
        if _dtype(column) is not object:
            out[column] = pd.to_numeric(out[column], errors="raise").astype(_dtype(column))
    return out


REPORT_FILE = "report.json"


SWAPPED = "the two sides are swapped"


def rejected_lines(workdir: Path) -> list[str]:
    """The saved files the last import refused, each with what is wrong: a round whose files
    are all saved is not done until these are fixed."""
    report = Path(workdir) / "labels" / REPORT_FILE
    if not report.is_file():
        return []
    problems = [p for r in json.loads(report.read_text()) for p in r["problems"] or []]
    if not problems:
        return []
    head = f"{len(problems)} saved file(s) refused at import: fix, save, run again"
    return [head] + [f"  {p['file']}: {p['problem']}" for p in problems]
