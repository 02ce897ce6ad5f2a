"""Demo-only pose source: the simulator's true poses at the kept frames, with estimator-like error.

Until the keypoint estimator exists, this stage stands in for it. For each kept frame inside a
clip it looks up the true pose at that frame's 100-FPS source frame and adds the error of
independent per-frame estimates: a Gaussian per frame, keypoint and coordinate, independent
across frames, so that the smoothing stage has real frame-to-frame jitter to remove. It writes
`poses/<video>/poses.csv` (jittered; the pipeline's pose source) and `poses/<video>/truth.csv`
(the same frames without jitter, read only by the scoring stage).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages import posetable
from stages.skeleton import body_length

TRUTH_FILE = "truth.csv"


@dataclass(frozen=True)
class Params:
    # Expected NMPJPE of the added error (a fraction of body length). 0.01 is DLPose's
    # per-frame estimate error against manual annotation (NMPJPE 0.0105, paper 2.1.5).
    jitter: float = 0.01

    def __post_init__(self):
        if not 0 <= self.jitter < 1:
            raise ValueError(f"jitter must be in [0, 1), got {self.jitter}")


def add_jitter(kp: np.ndarray, jitter: float, rng: np.random.Generator) -> np.ndarray:
    """kp (T, 22, 2) plus independent Gaussian error whose expected NMPJPE is `jitter`.

    For an isotropic 2-D Gaussian of per-coordinate sigma, E||e|| = sigma * sqrt(pi / 2), so
    sigma = jitter * L / sqrt(pi / 2) with L each frame's true body length.
    """
    kp = np.asarray(kp, dtype=np.float64)
    sigma = jitter * body_length(kp) / np.sqrt(np.pi / 2)
    noise = rng.standard_normal(kp.shape) * sigma[..., None, None]
    return (kp + noise).astype(np.float32)


def _read_csv(path: Path, columns: tuple[str, ...]) -> pd.DataFrame:
    if not path.is_file():
        raise InputError(path, "file not found")
    table = pd.read_csv(path)
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise InputError(path, f"lacks column {missing[0]!r}")
    return table


def _read_truth(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints (T, 22, 2), source frame index (T,)) from truth.npz (see the contracts)."""
    path = folder / "truth.npz"
    if not path.is_file():
        raise InputError(path, "file not found")
    with np.load(path, allow_pickle=False) as data:
        for key in ("keypoints", "frame"):
            if key not in data:
                raise InputError(path, f"lacks key {key!r}")
        return data["keypoints"].astype(np.float32), data["frame"].astype(np.int64)


def truth_tables(
    video: str,
    frames: pd.DataFrame,
    clips: pd.DataFrame,
    truth_kp: np.ndarray,
    truth_frame: np.ndarray,
    frames_path: Path | str = "frames.csv",
) -> pd.DataFrame:
    """The true pose table of every kept frame inside a clip (rows in clip, frame order)."""
    by_frame = frames.set_index("frame")
    index_of_source = pd.Series(np.arange(len(truth_frame)), index=truth_frame)
    parts = []
    for row in clips.itertuples(index=False):
        kept = np.arange(int(row.first_frame), int(row.last_frame) + 1)
        absent = np.setdiff1d(kept, by_frame.index.to_numpy())
        if absent.size:
            raise InputError(
                frames_path, f"clip {row.clip} needs kept frame {absent[0]}, which is not listed"
            )
        source = by_frame.loc[kept, "source_frame"].to_numpy(np.int64)
        untrue = np.setdiff1d(source, index_of_source.index.to_numpy())
        if untrue.size:
            raise InputError(frames_path, f"source frame {untrue[0]} has no true pose")
        kp = truth_kp[index_of_source.loc[source].to_numpy()]
        time_s = by_frame.loc[kept, "time_s"].to_numpy(np.float64)
        parts.append(posetable.make_table(video, str(row.clip), kept, time_s, kp))
    if not parts:
        return posetable.make_table(video, "", np.zeros(0), np.zeros(0), np.zeros((0, 22, 2)))
    return pd.concat(parts, ignore_index=True)


def run(ctx: Context) -> None:
    p: Params = ctx.params
    frames_path = ctx.inputs["frames"] / "frames.csv"
    frames = _read_csv(frames_path, ("frame", "source_frame", "time_s"))
    clips = _read_csv(
        ctx.inputs["clips"] / "clips.csv", ("clip", "first_frame", "last_frame")
    ).astype({"clip": str})
    truth_kp, truth_frame = _read_truth(ctx.inputs["truth"])
    truth = truth_tables(ctx.item or "", frames, clips, truth_kp, truth_frame, frames_path)
    jittered = posetable.with_keypoints(
        truth, add_jitter(posetable.keypoints(truth), p.jitter, ctx.rng)
    )
    posetable.write(jittered, ctx.out / posetable.FILE_NAME)
    posetable.write(truth, ctx.out / TRUTH_FILE)
    if clips.empty:
        ctx.warn("no clips: the pose table is empty")


STAGE = Stage(
    name="truth-poses",
    run=run,
    inputs=("frames", "clips", "truth"),
    outputs=("poses",),
    params=Params,
    scope="per_video",
    doc="demo only: true poses at the kept frames plus per-frame estimate jitter",
)
