"""Demo stage `score-clips`: how well `clips` found the simulator's still periods.

Truth: the simulator's "pause" intervals (the body is exactly still) lasting longer than
`still_min_s`, each mapped to the kept frames whose source frame lies inside it (frames.csv
`source_frame`). Found: the runs of `still` frames in motion.csv. A truth pause within one kept
frame of the threshold (|duration - still_min_s| <= 1 / target FPS) may be cut or not: 3-FPS
sampling cannot tell 1.9 s from 2.1 s, so such pauses are neither required nor false alarms.

Boundary error of a required pause: max(|found first - true first|, |found last - true last|) in
kept frames (a missed pause counts its length); a found period overlapping no pause counts its
length. `clip_scores/<video_id>/score.json` holds the per-period errors and their maximum,
and `clip_scores/scores.json` the largest over all videos, the metric clips.boundary_error_frames.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.stage import ITEMS_FILE, Context, Stage


@dataclass(frozen=True)
class Params:
    still_min_s: float = 2.0  # must equal clips.still_min_s: the periods clips was asked to cut

    def __post_init__(self):
        if not self.still_min_s >= 0:
            raise ValueError(f"score-clips.still_min_s must be >= 0, got {self.still_min_s}")


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) of each maximal run of True values."""
    padded = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def truth_pauses(
    state: np.ndarray, state_names: np.ndarray, fps: float
) -> list[tuple[int, int, float]]:
    """(first, last source frame, duration s) of each pause; duration = (last - first) / fps."""
    pause = int(np.flatnonzero(np.asarray(state_names) == "pause")[0])
    return [(a, b, (b - a) / fps) for a, b in runs(np.asarray(state) == pause)]


def score_still_periods(
    found: list[tuple[int, int]],
    pauses: list[tuple[int, int, float]],
    source_frame: np.ndarray,
    still_min_s: float,
    frame_s: float,
) -> dict:
    """Compare found still periods (kept frames) with truth pauses (source frames)."""
    required, optional = [], []
    for first, last, duration in pauses:
        inside = np.flatnonzero((source_frame >= first) & (source_frame <= last))
        if len(inside) == 0:
            continue
        kept = (int(inside[0]), int(inside[-1]))
        if abs(duration - still_min_s) <= frame_s:
            optional.append(kept)
        elif duration > still_min_s:
            required.append(kept)

    def overlaps(a, b):
        return a[0] <= b[1] and b[0] <= a[1]

    periods = []
    for truth in required:
        hits = [period for period in found if overlaps(period, truth)]
        if hits:
            first, last = min(h[0] for h in hits), max(h[1] for h in hits)
            error = max(abs(first - truth[0]), abs(last - truth[1]))
        else:
            first = last = None
            error = truth[1] - truth[0] + 1
        periods.append({"truth": list(truth), "found": [first, last], "error": error})
    false_alarms = [
        period for period in found if not any(overlaps(period, t) for t in required + optional)
    ]
    for period in false_alarms:
        periods.append({"truth": None, "found": list(period), "error": period[1] - period[0] + 1})
    return {
        "boundary_error_frames": max((p["error"] for p in periods), default=0),
        "n_required": len(required),
        "n_optional": len(optional),
        "n_found": len(found),
        "missed": sum(p["found"][0] is None for p in periods),
        "false_alarms": len(false_alarms),
        "periods": periods,
    }


def score_video(clips_dir: Path, frames_dir: Path, truth_file: Path, still_min_s: float) -> dict:
    motion = pd.read_csv(clips_dir / "motion.csv")
    frames = pd.read_csv(frames_dir / "frames.csv")
    target_fps = Fraction(json.loads((frames_dir / "frames.json").read_text())["target_fps"])
    with np.load(truth_file, allow_pickle=False) as truth:
        pauses = truth_pauses(truth["state"], truth["state_names"], float(truth["fps"]))
    return score_still_periods(
        runs(motion["still"].to_numpy(bool)),
        pauses,
        frames["source_frame"].to_numpy(),
        still_min_s,
        float(1 / target_fps),
    )


def run(ctx: Context) -> None:
    """Score every video (one pass over all of them, so the demo gets one figure: the max)."""
    clips, frames, truth = (ctx.inputs[name] for name in ("clips", "frames", "truth"))
    videos = json.loads((clips / ITEMS_FILE).read_text())
    worst = {}
    for video in videos:
        score = score_video(
            clips / video, frames / video, truth / video / "truth.npz", ctx.params.still_min_s
        )
        (ctx.out / video).mkdir()
        (ctx.out / video / "score.json").write_text(json.dumps({"video": video, **score}, indent=1))
        worst[video] = score["boundary_error_frames"]
    (ctx.out / "scores.json").write_text(json.dumps(worst, indent=1))
    ctx.metric("clips.boundary_error_frames", max(worst.values(), default=0))


STAGE = Stage(
    name="score-clips",
    run=run,
    inputs=("clips", "frames", "truth"),
    outputs=("clip_scores",),
    params=Params,
    doc="demo: compare the still periods cut by `clips` with the simulator's pauses",
)
