"""The pose table: the one file format for per-frame poses (the `poses`, `smoothed` and dataset
artifacts all hold it), and the only code that reads or writes it.

A pose table is a pandas DataFrame, one row per frame, with the columns
    video (str), clip (str), frame (int, the kept-frame index), optionally source_frame (int,
    the frame of the source video it was kept from), time_s (float),
    x00, y00, x01, y01, ..., x21, y21 (float32 pixels, x right, y down; NaN = missing),
    and optionally conf00 .. conf21 (float32 keypoint confidences in [0, 1]).
Keypoint numbering follows stages/common/skeleton.py (0 = tail, 11 = head). On disk it is a CSV with
exactly these columns (NaN written as an empty field), so any tool can read it.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.errors import InputError
from stages.common.skeleton import N_KEYPOINTS

ID_COLUMNS = ("video", "clip", "frame", "time_s")
COORD_COLUMNS = tuple(f"{axis}{k:02d}" for k in range(N_KEYPOINTS) for axis in "xy")
CONF_COLUMNS = tuple(f"conf{k:02d}" for k in range(N_KEYPOINTS))
SOURCE_COLUMN = "source_frame"
FILE_NAME = "poses.csv"


def make_table(
    video: str | np.ndarray,
    clip: str | np.ndarray,
    frame: np.ndarray,
    time_s: np.ndarray,
    keypoints: np.ndarray,
    conf: np.ndarray | None = None,
    source_frame: np.ndarray | None = None,
) -> pd.DataFrame:
    """A pose table from arrays: keypoints (T, 22, 2), conf (T, 22) or None, source_frame (T,)
    or None; video and clip are one id for all rows or one per row."""
    keypoints = np.asarray(keypoints, dtype=np.float32)
    n = len(keypoints)
    if keypoints.shape != (n, N_KEYPOINTS, 2):
        raise ValueError(f"expected keypoints (T, {N_KEYPOINTS}, 2), got {keypoints.shape}")
    columns: dict[str, np.ndarray] = {
        "video": np.broadcast_to(np.asarray(video, dtype=object), (n,)),
        "clip": np.broadcast_to(np.asarray(clip, dtype=object), (n,)),
        "frame": np.asarray(frame, dtype=np.int64).reshape(n),
    }
    if source_frame is not None:
        columns[SOURCE_COLUMN] = np.asarray(source_frame, dtype=np.int64).reshape(n)
    columns["time_s"] = np.asarray(time_s, dtype=np.float64).reshape(n)
    flat = keypoints.reshape(n, 2 * N_KEYPOINTS)
    columns.update({name: flat[:, i] for i, name in enumerate(COORD_COLUMNS)})
    if conf is not None:
        conf = np.asarray(conf, dtype=np.float32)
        if conf.shape != (n, N_KEYPOINTS):
            raise ValueError(f"expected conf of shape (T, {N_KEYPOINTS}), got {conf.shape}")
        columns.update({name: conf[:, i] for i, name in enumerate(CONF_COLUMNS)})
    table = pd.DataFrame(columns)
    table["video"] = table["video"].astype(str)
    table["clip"] = table["clip"].astype(str)
    return table


def keypoints(table: pd.DataFrame) -> np.ndarray:
    """The poses of a table as an array (T, 22, 2) float32, in row order."""
    return table[list(COORD_COLUMNS)].to_numpy(np.float32).reshape(-1, N_KEYPOINTS, 2)


def confidences(table: pd.DataFrame) -> np.ndarray | None:
    """The keypoint confidences (T, 22) float32, or None when the table has none."""
    if CONF_COLUMNS[0] not in table.columns:
        return None
    return table[list(CONF_COLUMNS)].to_numpy(np.float32)


def with_keypoints(table: pd.DataFrame, kp: np.ndarray) -> pd.DataFrame:
    """A copy of `table` with its coordinates replaced by kp (T, 22, 2)."""
    kp = np.asarray(kp, dtype=np.float32)
    if kp.shape != (len(table), N_KEYPOINTS, 2):
        raise ValueError(f"expected keypoints ({len(table)}, {N_KEYPOINTS}, 2), got {kp.shape}")
    out = table.copy()
    out[list(COORD_COLUMNS)] = kp.reshape(len(table), -1)
    return out


def clips(table: pd.DataFrame) -> Iterator[tuple[str, pd.DataFrame]]:
    """(clip id, its rows sorted by frame) for each clip, in order of first appearance."""
    for clip_id, rows in table.groupby("clip", sort=False):
        yield str(clip_id), rows.sort_values("frame", kind="stable")


def validate(table: pd.DataFrame, path: str | Path) -> pd.DataFrame:
    """Check a table against the format; returns it with canonical dtypes and column order.

    Raises InputError naming `path` and the first bad column: a missing or unknown column, a
    non-numeric value, a non-integer frame, a confidence outside [0, 1], or a frame listed
    twice in one clip.
    """
    has_conf = CONF_COLUMNS[0] in table.columns
    ids = list(ID_COLUMNS)
    if SOURCE_COLUMN in table.columns:
        ids.insert(3, SOURCE_COLUMN)
    expected = ids + list(COORD_COLUMNS) + (list(CONF_COLUMNS) if has_conf else [])
    missing = [c for c in expected if c not in table.columns]
    if missing:
        raise InputError(path, f"pose table lacks column {missing[0]!r} ({len(missing)} missing)")
    unknown = [c for c in table.columns if c not in expected]
    if unknown:
        raise InputError(path, f"pose table has unknown column {unknown[0]!r}")
    for name in ("video", "clip"):
        if table[name].isna().any():
            raise InputError(path, f"column {name!r} has an empty value")
    out = pd.DataFrame({"video": table["video"].astype(str), "clip": table["clip"].astype(str)})
    for name in expected[2:]:
        values = pd.to_numeric(table[name], errors="coerce")
        bad = values.isna() & table[name].notna()
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            value = table[name].iloc[row]
            raise InputError(path, f"column {name!r} has a non-numeric value {value!r} (row {row})")
        out[name] = values
    integers = ["frame", *([SOURCE_COLUMN] if SOURCE_COLUMN in ids else [])]
    for name in (*integers, "time_s"):
        if out[name].isna().any():
            raise InputError(path, f"column {name!r} has an empty value")
    for name in integers:
        if not np.all(out[name].to_numpy() == np.round(out[name].to_numpy())):
            raise InputError(path, f"column {name!r} has a non-integer value")
        out[name] = out[name].astype(np.int64)
    out["time_s"] = out["time_s"].astype(np.float64)
    for name in expected[len(ids) :]:
        out[name] = out[name].astype(np.float32)
    if has_conf:
        conf = out[list(CONF_COLUMNS)].to_numpy()
        outside = (conf < 0) | (conf > 1)
        if outside.any():
            name = CONF_COLUMNS[int(np.flatnonzero(outside.any(axis=0))[0])]
            raise InputError(path, f"column {name!r} has a confidence outside [0, 1]")
    duplicated = out.duplicated(["clip", "frame"])
    if duplicated.any():
        row = out[duplicated].iloc[0]
        raise InputError(path, f"frame {row['frame']} of clip {row['clip']!r} is listed twice")
    return out.reset_index(drop=True)


def write(table: pd.DataFrame, path: str | Path) -> Path:
    """Validate and write a pose table as CSV (a folder means <folder>/poses.csv)."""
    path = Path(path)
    if path.is_dir():
        path = path / FILE_NAME
    validate(table, path).to_csv(path, index=False)
    return path


def read(path: str | Path) -> pd.DataFrame:
    """Read and validate a pose table (a folder means <folder>/poses.csv)."""
    path = Path(path)
    if path.is_dir():
        path = path / FILE_NAME
    if not path.is_file():
        raise InputError(path, "pose table not found")
    try:
        # Ids stay strings (a clip called "007" must not become 7).
        table = pd.read_csv(path, dtype={"video": str, "clip": str})
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not a readable CSV pose table: {exc}") from None
    return validate(table, path)
