"""The `clips` artifact read with the `frames` one: the kept frames of a video that lie in a
clip."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from pipeline.errors import InputError


def clip_frames(frames_dir: Path, clips_dir: Path) -> pd.DataFrame:
    """The kept frames of one video that lie in a clip: frame, source_frame, file, clip."""
    frames_csv, clips_csv = frames_dir / "frames.csv", clips_dir / "clips.csv"
    for path in (frames_csv, clips_csv):
        if not path.is_file():
            raise InputError(path, "file not found")
    frames = pd.read_csv(frames_csv)
    clips = pd.read_csv(clips_csv, dtype={"clip": str})
    parts = []
    for row in clips.itertuples(index=False):
        inside = frames[(frames["frame"] >= row.first_frame) & (frames["frame"] <= row.last_frame)]
        parts.append(inside.assign(clip=row.clip))
    if not parts:
        return pd.DataFrame(columns=["frame", "source_frame", "file", "clip"])
    return pd.concat(parts, ignore_index=True)[["frame", "source_frame", "file", "clip"]]
