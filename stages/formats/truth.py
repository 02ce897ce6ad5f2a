"""The simulator's `truth` artifact: truth.npz per video, the exact poses, states and boxes the
demo's figures are scored against."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.errors import InputError
from stages.formats import posetable

TRUTH_FILE = "truth.npz"


# --- ground truth ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Truth:
    """The ground truth of one video (see the module docstring for the fields)."""

    video_id: str
    keypoints: np.ndarray
    frame: np.ndarray
    time_s: np.ndarray
    state: np.ndarray
    state_names: tuple[str, ...]
    box: np.ndarray
    shortening: np.ndarray
    calcium: np.ndarray
    fps: float
    width: int
    height: int
    px_per_mm: float
    body_length_px: float
    video_file: str
    drive: str
    track: str
    nuisance: str = "none"  # the level; the scene's geometry below is in pixels
    blur_sigma_px: np.ndarray | None = None  # (T,) the optics' blur of every frame
    visible_fraction: np.ndarray | None = None  # (T,) share of the body inside the view
    debris: np.ndarray | None = None  # (n, 5) x, y, reach, brightness, drifting (0/1)
    debris_parts: np.ndarray | None = None  # (p, 4) item, dx, dy, radius: each item's discs
    debris_xy: np.ndarray | None = None  # (T, n_drifting, 2) drifting items over time
    bubbles: np.ndarray | None = None  # (m, 3) x, y, radius
    rim: np.ndarray | None = None  # (3,) dish wall centre x, y and radius

    def state_mask(self, name: str) -> np.ndarray:
        return self.state == self.state_names.index(name)


def load_truth(folder: str | Path) -> Truth:
    """Read truth/<video_id>/truth.npz (pass the folder or the file)."""
    path = Path(folder)
    if path.is_dir():
        path = path / TRUTH_FILE
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise InputError(path, f"not a readable truth file: {exc}") from None
    try:
        return Truth(
            video_id=path.parent.name,
            keypoints=data["keypoints"],
            frame=data["frame"],
            time_s=data["time_s"],
            state=data["state"],
            state_names=tuple(str(s) for s in data["state_names"]),
            box=data["box"],
            shortening=data["shortening"],
            calcium=data["calcium"],
            fps=float(data["fps"]),
            width=int(data["width"]),
            height=int(data["height"]),
            px_per_mm=float(data["px_per_mm"]),
            body_length_px=float(data["body_length_px"]),
            video_file=str(data["video_file"]),
            drive=str(data["drive"]),
            track=str(data["track"]),
            nuisance=str(data["nuisance"]),
            blur_sigma_px=data["blur_sigma_px"],
            visible_fraction=data["visible_fraction"],
            debris=data["debris"],
            debris_parts=data["debris_parts"],
            debris_xy=data["debris_xy"],
            bubbles=data["bubbles"],
            rim=data["rim"],
        )
    except KeyError as exc:
        raise InputError(path, f"truth file lacks {exc}") from None


def truth_at(poses: pd.DataFrame, truth_folder, path) -> pd.DataFrame:
    """The pose table of the true poses at the rows' source frames."""
    if posetable.SOURCE_COLUMN not in poses.columns:
        raise InputError(path, "the poses name no source frame to find the truth of")
    truth = load_truth(truth_folder)
    return posetable.with_keypoints(poses, truth.keypoints[poses[posetable.SOURCE_COLUMN]])
