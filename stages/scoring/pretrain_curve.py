"""Stage `pretrain-curve` (demo: it needs the simulator's truth): what pretraining is worth.

Pose NMPJPE against the truth on the held-out larvae's kept frames (every segmented crop, as
`score-poses` scores the pipeline's poses) versus the number of annotated frames, with and
without pretraining. The annotated frames are drawn at random from the other larvae's kept
frames in clips, one draw nested (the 15 are the first 15 of the 30, ...), and labelled by the
simulated annotator (the truth plus its click noise and slips; stages/simulation/annotator.py).
Each point trains a keypoint model exactly as train-keypoints trains round 0 (its crops from the
annotation's mask, its augmentation), `steps` steps from the pretrained weights or from random
ones, with the same seeded draws in both arms; 0 annotated frames is the pretrained model alone.
The test crops are the pipeline's own (the crop stage's, from the segmenter's masks): the error
a lab would get, segmentation included.

Output `pretrain_curve/`: curve.csv, curve.md, curve.png, scores.json; figures
`pretrain.nmpjpe.annotated_N` and `pretrain.nmpjpe_baseline.annotated_N`. With pretrain off it
writes only scores.json saying so.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from pipeline.stage import Context, Stage
from stages.common import training
from stages.common.training import use_threads
from stages.formats.pretrained import WEIGHTS_FILE
from stages.formats.videos import videos_of
from stages.keypoints import trainer as kp
from stages.keypoints.accuracy import score_crops
from stages.keypoints.model import FORMAT as KEYPOINT_FORMAT
from stages.keypoints.model import KeypointConfig
from stages.scoring.curves import (
    PICK_STREAM,
    TRAIN_STREAM,
    check_curve_params,
    curve_is_off,
    draw_frames,
)
from stages.simulation.annotator import simulated_labels


@dataclass(frozen=True)
class Params:
    annotated: tuple[int, ...] = (0, 15, 30, 60, 120)
    steps: int = 600  # every point, with and without pretraining (the demo's round 0)
    batch_size: int = 32
    lr: float = 2e-3
    holdout_videos: tuple[str, ...] = ()  # scored, never annotated (the demo's test larva)

    def __post_init__(self):
        check_curve_params(self, "pretrain-curve")


def write_curve(out: Path, table: pd.DataFrame, videos: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table.to_csv(out / "curve.csv", index=False)
    wide = table.pivot(index="annotated", columns="pretrained", values="nmpjpe")
    lines = ["| annotated frames | NMPJPE with pretraining | without |", "|---|---|---|"]
    for n, row in wide.iterrows():
        cells = [f"{row.get(flag, np.nan):.5f}" for flag in (True, False)]
        lines.append(f"| {n} | " + " | ".join(c.replace("nan", "-") for c in cells) + " |")
    (out / "curve.md").write_text("\n".join(lines) + "\n")
    fig, ax = plt.subplots(figsize=(6, 3.4), dpi=100)
    for flag, label, style in ((True, "pretrained on simulated larvae", "o-"),
                               (False, "from random weights", "s--")):  # fmt: skip
        rows = table[table["pretrained"] == flag]
        ax.plot(rows["annotated"], rows["nmpjpe"], style, label=label)
    ax.axhline(0.0105, color="gray", ls=":", lw=0.8, label="DLPose (paper): 0.0105")
    ax.set_xlabel("annotated frames")
    ax.set_ylabel("NMPJPE against the truth")
    ax.set_title(f"{', '.join(videos)}: every kept frame (no labels from it)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "curve.png")
    plt.close(fig)


def run(ctx: Context) -> None:
    p: Params = ctx.params
    folder = ctx.inputs["pretrained"]
    if curve_is_off(ctx):
        return
    use_threads()  # at most $DLPOSE_TORCH_THREADS: nine trainings on a shared machine
    ckpt = training.load_checkpoint(folder / WEIGHTS_FILE, KEYPOINT_FORMAT, "keypoint")
    model = {f.name: ckpt["config"][f.name] for f in fields(KeypointConfig)}
    model["crop_size"] = tuple(model["crop_size"])
    params = kp.Params(**model, steps=p.steps, batch_size=p.batch_size, lr=p.lr)
    videos = videos_of(ctx.inputs["crops"])
    held_out = [v for v in videos if v in p.holdout_videos] or videos
    annotated_videos = [v for v in videos if v not in held_out] or videos
    picks = draw_frames(
        ctx.inputs["frames"], ctx.inputs["clips"], annotated_videos, max(p.annotated), ctx.seed
    )
    labels = simulated_labels(
        picks, ctx.inputs["truth"], np.random.default_rng([ctx.seed, PICK_STREAM, 1]), round_=0
    )
    results = []
    for pretrained in (True, False):
        for count in sorted(set(p.annotated)):
            if count == 0 and not pretrained:
                continue  # random weights: nothing to score
            start = time.perf_counter()
            trainer = kp.Trainer(params, ctx.device, p.steps)
            if pretrained:
                trainer.load_state(ckpt, model_only=True)
            if count:
                examples = kp.load_examples(labels.iloc[:count], ctx.inputs["frames"], params)
                rng = np.random.default_rng([ctx.seed, TRAIN_STREAM, count])
                stream = np.random.SeedSequence([ctx.seed, TRAIN_STREAM, count])
                torch.manual_seed(int(stream.generate_state(1)[0]))
                arm = "pretrained" if pretrained else "baseline"
                kp.fit(
                    trainer, examples, [], p.steps, 0, 0, rng, [], lambda step: None,
                    lambda it, desc, c=count, a=arm: ctx.progress(it, desc=f"{a} {c} frames"),
                )  # fmt: skip
            result = score_crops(
                trainer.model, trainer.cfg, ctx.inputs["crops"], ctx.inputs["truth"], held_out,
                ctx.device, params.cpu_precision,
            )  # fmt: skip
            key = "nmpjpe" if pretrained else "nmpjpe_baseline"
            ctx.metric(f"pretrain.{key}.annotated_{count}", result["nmpjpe"])
            results.append(
                {
                    "annotated": count,
                    "pretrained": pretrained,
                    "nmpjpe": result["nmpjpe"],
                    "pck05": result["pck05"],
                    "swap_rate": result["swap_rate"],
                }
            )
            # logged, not written: the outputs of a run are the same on every machine
            ctx.log.info(
                "pretrain-curve: %d frames took %.0f s", count, time.perf_counter() - start
            )
    table = pd.DataFrame(results)
    write_curve(ctx.out, table, held_out)
    scores = {
        "enabled": True,
        "videos": held_out,
        "annotated_from": annotated_videos,
        "steps": p.steps,
        "batch_size": p.batch_size,
        "curve": results,
    }
    wide = table.pivot(index="annotated", columns="pretrained", values="nmpjpe")
    if 30 in wide.index and 120 in wide.index:
        # the bar: 4x fewer annotations for the same accuracy
        scores["pretrained_30_vs_baseline_120"] = float(wide.loc[30, True] / wide.loc[120, False])
        ctx.metric("pretrain.ratio_30_vs_baseline_120", scores["pretrained_30_vs_baseline_120"])
    (ctx.out / "scores.json").write_text(json.dumps(scores, indent=1))


STAGE = Stage(
    name="pretrain-curve",
    run=run,
    inputs=("pretrained", "frames", "clips", "crops", "truth"),
    outputs=("pretrain_curve",),
    params=Params,
    doc="demo: pose NMPJPE against the truth versus annotated frames, with and without pretraining",
    gpu=True,
)
