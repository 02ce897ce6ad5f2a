"""Stage `refine-baseline` (demo: it needs the simulator's truth): round 1 with the frames chosen
otherwise than by the outlier detector, at the same budget, labelled by the simulated annotator.

Each strategy of `strategies` (stages/refinement/frame_choice.py: the detector's own round,
`queue`, against `random`, `uniform` in time and DeepLabCut's `kmeans`) chooses as many frames as
round 1 annotated, from the kept frames of the annotated larvae that round 0 did not annotate; the
simulated annotator labels them from the truth; round 1 is trained from round 0's keypoint model
on round 0's annotations plus them, as train-keypoints trains it; the model is scored on every
kept frame of the held-out larvae, as score-poses scores the rounds (on the crops of the newest
segmenter, the same crops for every strategy). `seeds` repeats this with another draw of the
frames, the annotator's clicks and the training's batches; within a seed every strategy gets the
same clicks' noise and batch order (paired by seed). Round 0's model is scored on the same crops
as the row every strategy starts from.

The demo runs `random` alone, once (a round's training is minutes on a CPU); `make frame-choice`
(stages/presets/frame_choice.yaml) compares all four over 5 seeds on a finished demo's folders:
`refine.gross_rate.round1.<strategy>` and `refine.nmpjpe.round1.<strategy>` (means over seeds),
`refine.queue_wins` (seeds in which the queue's gross-error rate is below both random's and
uniform's) of `refine.seeds`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from pipeline.errors import ConfigError, Waiting
from pipeline.stage import Context, Stage
from stages.common import training
from stages.formats import labels as label_table
from stages.formats.clips import clip_frames
from stages.formats.videos import videos_of
from stages.keypoints import trainer as kp
from stages.keypoints.accuracy import score_crops
from stages.keypoints.model import FORMAT as KEYPOINT_FORMAT
from stages.keypoints.model import load_model
from stages.refinement.frame_choice import check_strategies, choose_frames
from stages.simulation.annotator import simulated_labels

#: What each (strategy, seed) row of frame_choice.csv holds (pose_errors' figures).
FIGURES = ("nmpjpe", "nmpjpe_p95", "gross_rate", "pck05", "swap_rate", "side_swap_rate")


@dataclass(frozen=True)
class Params:
    holdout_videos: tuple[str, ...] = ()  # never drawn (the demo's test larva), as the queue's
    strategies: tuple[str, ...] = ("random",)  # frame_choice.STRATEGIES
    seeds: int = 1  # repeats, each with its own frames, clicks and batches

    def __post_init__(self):
        check_strategies(self.strategies, "refine-baseline.strategies")
        if self.seeds < 1:
            raise ValueError(f"refine-baseline.seeds must be at least 1, got {self.seeds}")


def run(ctx: Context) -> None:
    p: Params = ctx.params
    table = label_table.read(ctx.inputs["labels"])
    round1 = table[table["round"] == 1].drop_duplicates(["video", "source_frame"])
    if round1.empty:
        raise Waiting("round 1 is not annotated yet: the frame choices compare with it")
    info = json.loads((ctx.inputs["keypoint_model"] / "model.json").read_text())
    params = replace(kp.Params(**_tuples(info["params"])), resume=None)
    candidates = _candidates(ctx, table, p.holdout_videos)
    if len(round1) > len(candidates):
        raise ConfigError(
            f"refine-baseline: round 1 annotated {len(round1)} frames, but only "
            f"{len(candidates)} kept frames of the annotated larvae are left to choose from "
            "(refine-baseline.holdout_videos holds the others out)"
        )
    start = training.load_checkpoint(
        ctx.inputs["keypoint_model"] / training.round_file(0), KEYPOINT_FORMAT, "keypoint"
    )
    held_out = [v for v in videos_of(ctx.inputs["crops"]) if v in p.holdout_videos]
    held_out = held_out or videos_of(ctx.inputs["clips"])

    def scored(model, cfg) -> dict:
        crops, truth = ctx.inputs["crops"], ctx.inputs["truth"]
        result = score_crops(model, cfg, crops, truth, held_out, ctx.device, params.cpu_precision)
        return {k: result[k] for k in FIGURES}

    round0 = load_model(ctx.inputs["keypoint_model"], ctx.device, round_=0)
    rows = [{"strategy": "round 0", "seed": -1, "frames": 0, **scored(*round0)}]
    queued = round1[["video", "source_frame", "frame"]].reset_index(drop=True)
    for seed in range(p.seeds):
        for k, strategy in enumerate(p.strategies):
            if strategy == "queue":
                picks = queued
            else:
                draw = np.random.default_rng([ctx.seed, 37, seed, k])
                where = choose_frames(strategy, candidates, len(round1), draw, ctx.inputs["frames"])
                picks = candidates.iloc[where][["video", "source_frame", "frame"]]
            # one generator per seed, drawn in the same order for every strategy: the same
            # clicks' noise and the same batches (paired by seed)
            rng = np.random.default_rng([ctx.seed, 31, seed])
            labels = simulated_labels(picks, ctx.inputs["truth"], rng, round_=1)
            training_rows = pd.concat([training.rows_of_round(table, 0), labels], ignore_index=True)
            trainer = kp.Trainer(params, ctx.device, params.refine_steps)
            trainer.load_state(start, model_only=True)
            label = f"{strategy}, seed {seed}"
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
                progress=lambda it, desc, label=label: ctx.progress(it, desc=f"{label}: {desc}"),
            )
            scores = scored(trainer.model, trainer.cfg)
            row = {"strategy": strategy, "seed": seed, "frames": len(picks), **scores}
            rows.append(row)
    results = pd.DataFrame(rows)
    results.to_csv(ctx.out / "frame_choice.csv", index=False)
    summary = summarize(results, p.strategies)
    (ctx.out / "frame_choice.md").write_text(table_markdown(results, p.strategies, held_out))
    (ctx.out / "scores.json").write_text(
        json.dumps({"videos": held_out, "frames": len(round1), **summary}, indent=1)
    )
    for name, value in summary.items():
        ctx.metric(name, value)


def _candidates(ctx: Context, table: pd.DataFrame, holdout: tuple[str, ...]) -> pd.DataFrame:
    """The kept frames in clips of the larvae not held out that round 0 did not annotate, in
    time order per video: what a round-1 strategy chooses from."""
    round0 = table[table["round"] == 0]
    round0 = set(zip(round0["video"], round0["source_frame"].astype(int), strict=True))
    videos = [v for v in videos_of(ctx.inputs["clips"]) if v not in holdout]
    frames = pd.concat(
        [
            clip_frames(ctx.inputs["frames"] / v, ctx.inputs["clips"] / v).assign(video=v)
            for v in videos
        ],
        ignore_index=True,
    )
    fresh = [
        (v, int(s)) not in round0
        for v, s in zip(frames["video"], frames["source_frame"], strict=True)
    ]
    return frames[fresh].sort_values(["video", "source_frame"]).reset_index(drop=True)


def summarize(results: pd.DataFrame, strategies: tuple[str, ...]) -> dict[str, float]:
    """The metrics: round 0's figures, each strategy's means over seeds, and how often the queue
    beats random and uniform on the gross-error rate (when it was compared with both)."""
    out = {f"refine.{k}.round0": float(results.iloc[0][k]) for k in ("nmpjpe", "gross_rate")}
    by = results[results["seed"] >= 0]
    for strategy in strategies:
        rows = by[by["strategy"] == strategy]
        for k in ("nmpjpe", "nmpjpe_p95", "gross_rate", "swap_rate"):
            out[f"refine.{k}.round1.{strategy}"] = float(rows[k].mean())
    out["refine.seeds"] = float(by["seed"].nunique())
    if {"queue", "random", "uniform"} <= set(strategies):
        gross = by.pivot(index="seed", columns="strategy", values="gross_rate")
        wins = (gross["queue"] < gross["random"]) & (gross["queue"] < gross["uniform"])
        out["refine.queue_wins"] = float(wins.sum())
    return out


def table_markdown(results: pd.DataFrame, strategies: tuple[str, ...], videos: list[str]) -> str:
    by = results[results["seed"] >= 0]
    lines = [
        f"Round 1 by frame choice, scored on every kept frame of {', '.join(videos)} "
        f"({by['seed'].nunique()} seeds; mean, and min-max over seeds):",
        "",
        "| choice | frames | gross-error rate | NMPJPE | NMPJPE p95 | head/tail swaps |",
        "|---|---|---|---|---|---|",
    ]
    columns = ("gross_rate", "nmpjpe", "nmpjpe_p95", "swap_rate")
    first = results.iloc[0]
    lines.append("| round 0 (start) | 0 | " + " | ".join(f"{first[k]:.4f}" for k in columns) + " |")
    for strategy in strategies:
        rows = by[by["strategy"] == strategy]
        cells = [_spread(rows[k]) for k in columns]
        lines.append(f"| {strategy} | {int(rows['frames'].iloc[0])} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _spread(values: pd.Series) -> str:
    """The mean, and the range over seeds when there are several."""
    if len(values) == 1:
        return f"{values.mean():.4f}"
    return f"{values.mean():.4f} ({values.min():.4f}-{values.max():.4f})"


def _tuples(values: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}


STAGE = Stage(
    name="refine-baseline",
    run=run,
    inputs=("labels", "keypoint_model", "crops", "frames", "clips", "truth"),
    outputs=("refine_baseline",),
    params=Params,
    doc="demo: round 1 with the frames chosen at random, uniformly, by k-means or by the queue",
    gpu=True,
)
