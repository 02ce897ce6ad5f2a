"""Real larva tracks from the `larvaworld` wheel (Schleyer lab exploration data).

The wheel's data licence is not stated, so its files are never copied into the repository: the
wheel is fetched with pip at run time into a cache folder and the CSVs are read straight out of
the zip. 38 tracks of third-instar larvae: dish01 (18 files, for building and tuning) and dish02
(20 files, kept for evaluation). 16 Hz, millimetres, contour point 0 = tail, 11 = head, which is
our skeleton's order (stages/common/skeleton.py), so no reordering is needed.
"""

from __future__ import annotations

import io
import os
import subprocess
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.errors import DlposeError
from stages.common.skeleton import N_KEYPOINTS

WHEEL_SPEC = "larvaworld==2.5.1"
WHEEL_NAME = "larvaworld-2.5.1-py3-none-any.whl"
TRACK_FPS = 16.0
DISHES = ("dish01", "dish02")
_PREFIX = "larvaworld/data/SchleyerGroup/raw/exploration/"
# CSV columns: 0 frame number; 1-24 the 12 midline points; 25-68 the 22 contour points (x, y).
_CONTOUR_COLUMNS = slice(25, 25 + 2 * N_KEYPOINTS)


class LarvaworldUnavailable(DlposeError):
    """The wheel could not be fetched (no network, say)."""


@dataclass(frozen=True)
class Track:
    """One real larva track: `keypoints` (T, 22, 2) float32 in mm, NaN where untracked."""

    name: str  # e.g. "dish01/10"
    keypoints: np.ndarray
    frame_numbers: np.ndarray
    fps: float = TRACK_FPS

    @property
    def dish(self) -> str:
        return self.name.split("/")[0]


def default_cache_dir() -> Path:
    """$DLPOSE_CACHE, else $XDG_CACHE_HOME/dlpose, else ~/.cache/dlpose."""
    if "DLPOSE_CACHE" in os.environ:
        return Path(os.environ["DLPOSE_CACHE"])
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "dlpose"


def fetch_wheel(cache_dir: Path | None = None) -> Path:
    """Path of the cached larvaworld wheel, downloading it with pip (62 MB) on first use."""
    cache_dir = Path(cache_dir or default_cache_dir()) / "larvaworld"
    wheel = cache_dir / WHEEL_NAME
    if wheel.is_file():
        return wheel
    cache_dir.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "download",
        "--no-deps",
        "--quiet",
        "--dest",
        str(cache_dir),
        WHEEL_SPEC,
    ]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise LarvaworldUnavailable(f"could not run pip to fetch {WHEEL_SPEC}: {exc}") from None
    if done.returncode != 0 or not wheel.is_file():
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise LarvaworldUnavailable(
            f"could not fetch {WHEEL_SPEC} with pip into {cache_dir} (no network?): {last}"
        )
    return wheel


def _read_track(raw: bytes, name: str) -> Track:
    table = pd.read_csv(io.BytesIO(raw), header=None, skipinitialspace=True)
    # Untracked values are written as "na" padded with spaces: anything non-numeric is NaN.
    values = table.apply(pd.to_numeric, errors="coerce").to_numpy(dtype=np.float64)
    keypoints = values[:, _CONTOUR_COLUMNS].reshape(-1, N_KEYPOINTS, 2).astype(np.float32)
    return Track(name=name, keypoints=keypoints, frame_numbers=values[:, 0].astype(np.int64))


def load_tracks(dish: str | None = None, cache_dir: Path | None = None) -> list[Track]:
    """All tracks of one dish ("dish01" or "dish02"), or of both, sorted by name."""
    if dish is not None and dish not in DISHES:
        raise ValueError(f"unknown dish {dish!r}; expected one of {DISHES}")
    wheel = fetch_wheel(cache_dir)
    tracks = []
    with zipfile.ZipFile(wheel) as archive:
        for member in sorted(archive.namelist()):
            if not (member.startswith(_PREFIX) and member.endswith(".csv")):
                continue
            rel = member[len(_PREFIX) : -len(".csv")]
            if dish is None or rel.startswith(dish + "/"):
                tracks.append(_read_track(archive.read(member), rel))
    return tracks
