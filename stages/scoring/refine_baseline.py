"""Stage `refine-baseline` (demo: it needs the simulator's truth): round 1 with as many frames
chosen at random instead of by the outlier detector, labelled by the simulated annotator."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from pipeline.errors import Waiting
from pipeline.stage import Context, Stage
from stages.common import training
from stages.formats import labels as label_table
from stages.formats.clips import clip_frames
from stages.formats.videos import videos_of
from stages.keypoints import trainer as kp
from stages.keypoints.accuracy import score_crops
from stages.keypoints.model import FORMAT as KEYPOINT_FORMAT
from stages.simulation.annotator import simulated_labels


@dataclass(frozen=True)
class Params:
    holdout_videos: tuple[str, ...] = ()  # never drawn (the demo's test larva), as the queue's


def run(ctx: Context) -> None:
    """Round 1 with the frames chosen at random: round 0's annotations plus as many random
    frames as round 1 annotated, labelled by the simulated annotator from the truth, trained
    from round 0's keypoint model as train-keypoints trains round 1; then every kept frame of
    the held-out larvae is estimated and scored against the truth, as score-poses does."""
    p: Params = ctx.params
    table = label_table.read(ctx.inputs["labels"])
    round1 = table[table["round"] == 1]
    if round1.empty:
        raise Waiting("round 1 is not annotated yet: the random baseline compares with it")
    info = json.loads((ctx.inputs["keypoint_model"] / "model.json").read_text())
    params = replace(kp.Params(**_tuples(info["params"])), resume=None)
    rng = np.random.default_rng([ctx.seed, 31])
    annotated = set(zip(table["video"], table["source_frame"].astype(int), strict=True))
    videos = [v for v in videos_of(ctx.inputs["clips"]) if v not in p.holdout_videos]
    candidates = pd.concat(
        [
            clip_frames(ctx.inputs["frames"] / v, ctx.inputs["clips"] / v).assign(video=v)
            for v in videos
        ],
        ignore_index=True,
    )
    fresh = [
        (v, int(s)) not in annotated
        for v, s in zip(candidates["video"], candidates["source_frame"], strict=True)
    ]
    candidates = candidates[fresh].reset_index(drop=True)
    picks = candidates.iloc[np.sort(rng.choice(len(candidates), len(round1), replace=False))]
    rows = simulated_labels(picks, ctx.inputs["truth"], rng, round_=1)
    training_rows = pd.concat([training.rows_of_round(table, 0), rows], ignore_index=True)
    trainer = kp.Trainer(params, ctx.device, params.refine_steps)
    start = training.load_checkpoint(
        ctx.inputs["keypoint_model"] / training.round_file(0), KEYPOINT_FORMAT, "keypoint"
    )
    trainer.load_state(start, model_only=True)
    kp.fit_round(
        trainer,
        training_rows,
        params.refine_steps,
        1,
        0,
        rng,
        [],
        lambda step: None,
        frames_root=ctx.inputs["frames"],
        progress=lambda it, desc: ctx.progress(it, desc=desc),
    )
    held_out = [v for v in videos_of(ctx.inputs["crops"]) if v in p.holdout_videos] or videos
    result = score_crops(
        trainer.model,
        trainer.cfg,
        ctx.inputs["crops"],
        ctx.inputs["truth"],
        held_out,
        ctx.device,
        params.cpu_precision,
    )
    scores = {
        "frames_random": len(rows),
        "videos": held_out,
        "nmpjpe": result["nmpjpe"],
        "pck05": result["pck05"],
        "swap_rate": result["swap_rate"],
    }
    (ctx.out / "scores.json").write_text(json.dumps(scores, indent=1))
    ctx.metric("refine.random_nmpjpe.round1", result["nmpjpe"])


def _tuples(values: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}


STAGE = Stage(
    name="refine-baseline",
    run=run,
    inputs=("labels", "keypoint_model", "crops", "frames", "clips", "truth"),
    outputs=("refine_baseline",),
    params=Params,
    doc="demo: round 1 with as many frames chosen at random instead of by the detector",
    gpu=True,
)
