"""Stage `pretrain-segmenter-curve` (demo: it needs the simulator's truth): what pretraining the
segmenter on simulated larvae is worth.

The segmenter's mask IoU and box recall against the truth on the held-out larvae's kept frames
(every frame `segment` sees, scored as `score-segment` scores them: the truth's body mask,
the box at IoU 0.5, a frame with no larva found counts as IoU 0) versus the number of annotated
frames, with and without pretraining. The annotated frames are the keypoint curve's (the same
draw of kept frames of the other larvae, nested, labelled by the simulated annotator:
stages/scoring/pretrain_curve.py); each point trains a segmenter as train-segmenter trains round 0
(its masks from the annotation's keypoints, its augmentation and loss), `steps` steps from the
pretrained weights or from random ones, with the same seeded draws in both arms; 0 annotated
frames is the pretrained segmenter alone. The masks are found as `segment` finds them (its
score threshold, the larva near where it was, the edge redrawn within `refine_margin`).

Output `pretrain_segmenter_curve/`: curve.csv, curve.md, scores.json; figures
`pretrain.mask_iou.annotated_N`, `pretrain.box_recall50.annotated_N` and their `_baseline`
twins. With pretrain off it writes only scores.json saying so.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from pipeline.errors import ConfigError
from pipeline.stage import Context, Stage
from stages.common import training
from stages.common.training import use_threads
from stages.formats.clips import clip_frames
from stages.formats.pretrained import SEGMENTER_FILE
from stages.formats.truth import load_truth
from stages.formats.videos import videos_of
from stages.scoring.curves import PICK_STREAM, check_curve_params, curve_is_off, draw_frames
from stages.scoring.mask_scores import score_frame, summary
from stages.segmentation import segmenters
from stages.segmentation import trainer as seg
from stages.segmentation.model import FORMAT as SEGMENTER_FORMAT
from stages.segmentation.model import SegmenterConfig
from stages.simulation.annotator import simulated_labels

#: The numpy stream of each point's training (the frames are the keypoint curve's draw).
TRAIN_STREAM = 47


@dataclass(frozen=True)
class Params:
    annotated: tuple[int, ...] = (0, 15, 30)
    steps: int = 4000  # every point, with and without pretraining (train-segmenter's round 0)
    batch_size: int = 8
    crop: int = 384  # training crops at the detector's scale (<= its input size)
    lr: float = 1e-3
    # as the segment section's: a detection below this is no larva; the edge redrawn
    score_threshold: float = segmenters.Params.score_threshold
    refine_margin: float = segmenters.Params.refine_margin
    cpu_precision: str = "fp32"  # training and scoring, as train-segmenter's and segment's
    holdout_videos: tuple[str, ...] = ()  # scored, never annotated (the demo's test larva)

    def __post_init__(self):
        check_curve_params(self, "pretrain-segmenter-curve")
        segmenters.Params(
            score_threshold=self.score_threshold,
            refine_margin=self.refine_margin,
            cpu_precision=self.cpu_precision,
        )


def score_segmenter(model, cfg, p: Params, frames_root: Path, clips_root: Path, truth_root: Path,
                    videos, device) -> dict:  # fmt: skip
    """score-segment's figures of a Mask R-CNN on the kept frames of `videos`, its masks found
    as the segment stage finds them."""
    finder = segmenters.MaskRCNNSegmenter(
        model, cfg, device, p.score_threshold, p.refine_margin, p.cpu_precision
    )
    pooled = {"iou": [], "recall": [], "missing": 0}
    for video in videos:
        truth = load_truth(Path(truth_root) / video)
        kept = clip_frames(Path(frames_root) / video, Path(clips_root) / video)
        finder.reset()
        for start in range(0, len(kept), 4):
            chunk = kept.iloc[start : start + 4]
            images = segmenters.read_frames(Path(frames_root) / video, list(chunk["file"]))
            for row, image, found in zip(
                chunk.itertuples(index=False), images, finder(images), strict=True
            ):
                mask, box = (None, None) if found is None else (found[0].full(), found[2])
                score_frame(pooled, image, truth.keypoints[int(row.source_frame)], mask, box)
    return summary(pooled)


def write_curve(out: Path, table: pd.DataFrame) -> None:
    table.to_csv(out / "curve.csv", index=False)
    lines = [
        "| annotated frames | mask IoU, pretrained start | box recall@0.5 | mask IoU, random start "
        "| box recall@0.5 |",
        "|---|---|---|---|---|",
    ]
    for n, rows in table.groupby("annotated"):
        cells = []
        for flag in (True, False):
            row = rows[rows["pretrained"] == flag]
            cells += (
                [f"{row['mask_iou'].iloc[0]:.4f}", f"{row['box_recall50'].iloc[0]:.4f}"]
                if len(row)
                else ["-", "-"]
            )
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    (out / "curve.md").write_text("\n".join(lines) + "\n")


def run(ctx: Context) -> None:
    p: Params = ctx.params
    folder = ctx.inputs["pretrained"]
    if curve_is_off(ctx):
        return
    use_threads()  # at most $DLPOSE_TORCH_THREADS: several trainings on a shared machine
    training.warn_cpu_precision(ctx, p.cpu_precision)
    ckpt = training.load_checkpoint(folder / SEGMENTER_FILE, SEGMENTER_FORMAT, "segmenter")
    model = SegmenterConfig(**ckpt["config"])
    if not 32 <= p.crop <= model.input_size:
        raise ConfigError(
            f"pretrain-segmenter-curve.crop = {p.crop}: must be in [32, {model.input_size}] "
            "(the pretrained segmenter's input_size)"
        )
    params = seg.Params(
        **ckpt["config"],
        steps=p.steps,
        batch_size=p.batch_size,
        crop=p.crop,
        lr=p.lr,
        cpu_precision=p.cpu_precision,
    )
    videos = videos_of(ctx.inputs["clips"])
    held_out = [v for v in videos if v in p.holdout_videos] or videos
    annotated_videos = [v for v in videos if v not in held_out] or videos
    frames, clips, truth = ctx.inputs["frames"], ctx.inputs["clips"], ctx.inputs["truth"]
    # the keypoint curve's draw and labels (the same seeded streams): the same annotated frames
    picks = draw_frames(frames, clips, annotated_videos, max(p.annotated), ctx.seed)
    labels = simulated_labels(
        picks, truth, np.random.default_rng([ctx.seed, PICK_STREAM, 1]), round_=0
    )
    results = []
    for pretrained in (True, False):
        for count in sorted(set(p.annotated)):
            if count == 0 and not pretrained:
                continue  # random weights: nothing to score
            start = time.perf_counter()
            stream = np.random.SeedSequence([ctx.seed, TRAIN_STREAM, count])
            torch.manual_seed(int(stream.generate_state(1)[0]))  # the random start's weights
            trainer = seg.Trainer(params, ctx.device, p.steps)
            if pretrained:
                trainer.load_state(ckpt, model_only=True)
            if count:
                examples = seg.load_examples(labels.iloc[:count], frames, params.input_size)
                rng = np.random.default_rng([ctx.seed, TRAIN_STREAM, count])
                arm = "pretrained" if pretrained else "baseline"
                seg.fit(
                    trainer, examples, [], p.steps, 0, 0, rng, [], lambda step: None,
                    lambda it, desc, c=count, a=arm: ctx.progress(it, desc=f"{a} {c} frames"),
                )  # fmt: skip
            trainer.model.eval()
            figures = score_segmenter(
                trainer.model, model, p, frames, clips, truth, held_out, trainer.device
            )
            suffix = "" if pretrained else "_baseline"
            for key in ("mask_iou", "box_recall50"):
                ctx.metric(f"pretrain.{key}{suffix}.annotated_{count}", figures[key])
            results.append({"annotated": count, "pretrained": pretrained, **figures})
            # logged, not written: the outputs of a run are the same on every machine
            seconds = time.perf_counter() - start
            ctx.log.info("pretrain-segmenter-curve: %d frames took %.0f s", count, seconds)
    write_curve(ctx.out, pd.DataFrame(results))
    scores = {
        "enabled": True,
        "videos": held_out,
        "annotated_from": annotated_videos,
        "steps": p.steps,
        "batch_size": p.batch_size,
        "curve": results,
    }
    (ctx.out / "scores.json").write_text(json.dumps(scores, indent=1))


STAGE = Stage(
    name="pretrain-segmenter-curve",
    run=run,
    inputs=("pretrained", "frames", "clips", "truth"),
    outputs=("pretrain_segmenter_curve",),
    params=Params,
    doc="demo: the segmenter's mask IoU against the truth versus annotated frames, with and "
    "without pretraining",
    gpu=True,
)
