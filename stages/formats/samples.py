"""The `samples` artifact: samples.csv, the frames chosen for round 0 and why."""

from __future__ import annotations

FILE_NAME = "samples.csv"


COLUMNS = ["video", "source_frame", "frame", "clip", "reason"]
