"""Demo-only scoring of the outlier detector: gross errors injected into the estimated poses.

A share of the estimated poses (`share`, spread over every clip) is replaced by one of four
gross errors, in turn: head and tail swapped (the 180-degree confusion), the two sides
swapped, the pose of a frame `neighbour_gap` kept frames away in the same clip, or one
keypoint thrown `throw` body lengths off. The detector (stages.refinement.detector.signals, at the
outliers stage's default settings, the demo's) then flags frames of the injected table.

- recall: the share of injected frames flagged;
- precision: the share of flagged frames that are wrong: injected, or an estimate already off
  the truth by more than `gross_error` (NMPJPE) before injection, since flagging those is what
  the detector is for.

Per error kind the recall is recorded too (`outliers.recall_<kind>`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pandas as pd

from pipeline.stage import Context, Stage
from stages.common.skeleton import HEAD_TAIL_SWAP, MIRROR, N_KEYPOINTS, body_length, nmpjpe
from stages.formats import posetable
from stages.formats.truth import truth_at
from stages.formats.videos import videos_of
from stages.refinement import detector

KINDS = ("head_tail", "sides", "neighbour", "thrown")


@dataclass(frozen=True)
class Params:
    share: float = 0.05  # of the complete poses, replaced by a gross error
    neighbour_gap: int = 10  # kept frames (about 3 s at 3 FPS): the larva has moved
    throw: float = 0.2  # body lengths, the "thrown off by 20 %"
    gross_error: float = 0.1  # NMPJPE above which an estimate counts as wrong already

    def __post_init__(self):
        if not 0 < self.share < 0.5:
            raise ValueError(f"score-outliers.share must be in (0, 0.5), got {self.share}")
        if self.neighbour_gap < 1:
            raise ValueError(f"score-outliers.neighbour_gap must be >= 1, got {self.neighbour_gap}")


def inject(poses: pd.DataFrame, p: Params, rng: np.random.Generator):
    """(the table with the errors in, (n,) error kind index or -1 per row)."""
    kp = posetable.keypoints(poses).astype(np.float64)
    complete = np.flatnonzero(np.isfinite(kp).all(axis=(1, 2)))
    chosen = rng.choice(complete, size=max(1, round(p.share * len(complete))), replace=False)
    kind = np.full(len(poses), -1)
    kind[np.sort(chosen)] = np.arange(len(chosen)) % len(KINDS)
    out = kp.copy()
    position = {index: i for i, index in enumerate(poses.index)}
    clip_rows = {c: rows.sort_values("frame").index for c, rows in poses.groupby("clip")}
    for row in np.flatnonzero(kind >= 0):
        name = KINDS[kind[row]]
        if name == "head_tail":
            out[row] = kp[row][HEAD_TAIL_SWAP]
        elif name == "sides":
            out[row] = kp[row][MIRROR]
        elif name == "neighbour":
            order = clip_rows[poses["clip"].iloc[row]]
            at = order.get_loc(poses.index[row])
            other = (
                at + p.neighbour_gap if at + p.neighbour_gap < len(order) else at - p.neighbour_gap
            )
            if 0 <= other < len(order):
                out[row] = kp[position[order[other]]]
            else:  # a clip shorter than the gap: a keypoint thrown instead
                kind[row] = KINDS.index("thrown")
        if KINDS[kind[row]] == "thrown":
            point = rng.integers(N_KEYPOINTS)
            angle = rng.uniform(0, 2 * np.pi)
            step = p.throw * body_length(kp[row][None])[0]
            out[row, point] += step * np.array([np.cos(angle), np.sin(angle)])
    return posetable.with_keypoints(poses, out), kind


def score(flagged: np.ndarray, kind: np.ndarray, already_wrong: np.ndarray) -> dict:
    injected = kind >= 0
    wrong = injected | already_wrong
    figures = {
        "outliers.recall": float(flagged[injected].mean()),
        "outliers.precision": float(wrong[flagged].mean()) if flagged.any() else float("nan"),
        "outliers.flagged_share": float(flagged.mean()),
    }
    for k, name in enumerate(KINDS):
        figures[f"outliers.recall_{name}"] = float(flagged[kind == k].mean())
    return figures


def run(ctx: Context) -> None:
    p: Params = ctx.params
    videos = videos_of(ctx.inputs["poses"])
    tables = []
    for video in videos:
        path = ctx.inputs["poses"] / video / posetable.FILE_NAME
        table = posetable.read(path)
        tables.append((table, truth_at(table, ctx.inputs["truth"] / video, path)))
    poses = pd.concat([t for t, _ in tables], ignore_index=True)
    truth = pd.concat([t for _, t in tables], ignore_index=True)
    error = nmpjpe(posetable.keypoints(poses), posetable.keypoints(truth))
    injected, kind = inject(poses, p, np.random.default_rng([ctx.seed, 29]))
    flags = detector.signals(injected, detector.Params())
    flagged = (flags["count"] > 0).to_numpy()
    figures = score(flagged, kind, np.nan_to_num(error, nan=0.0) > p.gross_error)
    for name, value in figures.items():
        ctx.metric(name, value)
    rows = injected[["video", "clip", "frame", posetable.SOURCE_COLUMN]].copy()
    rows["injected"] = [KINDS[k] if k >= 0 else "" for k in kind]
    rows["error_before"] = error
    rows = pd.concat([rows, flags[list(detector.SIGNALS)].reset_index(drop=True)], axis=1)
    rows.to_csv(ctx.out / "injected.csv", index=False)
    (ctx.out / "scores.json").write_text(json.dumps(figures, indent=1))


STAGE = Stage(
    name="score-outliers",
    run=run,
    inputs=("poses", "truth"),
    outputs=("outlier_scores",),
    params=Params,
    scope="once",
    doc="demo: recall and precision of the outlier detector on injected gross errors",
)
