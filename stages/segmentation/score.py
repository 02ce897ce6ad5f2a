"""Stage `score-segment` (demo): the segmenter's masks and boxes against the simulator's truth.

Scored on the larvae no annotation came from (videos without a row in the annotation table;
all videos when every one has annotations, said in scores.json): mean mask IoU against the
truth's body mask (stages/skeleton.body_mask), box recall at IoU 0.5, the classical
segmenter's IoU on the same frames beside it, and the frames with no detection.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd

from pipeline.stage import Context, Stage
from stages import labels as label_table
from stages.sample import videos_of
from stages.segmentation.classical import classical_mask, mask_iou
from stages.segmentation.segment import SEGMENTS_FILE, box_iou, read_mask
from stages.skeleton import body_mask


def score_frame(out: dict[str, list], image, keypoints, mask, box) -> None:
    """Append one frame's figures to `out` ("iou", "recall", "missing"): the mask's IoU with the
    truth's body mask of `keypoints` and whether the box (x0, y0, x1, y1) covers the truth's
    at IoU 0.5; a frame with no larva found (mask None) counts as missing, IoU 0, not recalled."""
    true = body_mask(keypoints, *image.shape)
    if mask is None:
        out["missing"] += 1
        out["iou"].append(0.0)
        out["recall"].append(False)
        return
    ys, xs = np.nonzero(true)
    true_box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)
    out["iou"].append(mask_iou(mask, true))
    out["recall"].append(box_iou(np.asarray(box, float), true_box) >= 0.5)


def summary(pooled: dict[str, list]) -> dict:
    """The figures of score_frame's lists: mean mask IoU, its 10th percentile, box recall."""
    return {
        "mask_iou": float(np.mean(pooled["iou"])),
        "mask_iou_p10": float(np.percentile(pooled["iou"], 10)),
        "box_recall50": float(np.mean(pooled["recall"])),
        "missing_frames": int(pooled["missing"]),
    }


def score_video(segments_dir, frames_dir, truth) -> dict[str, list]:
    table = pd.read_csv(segments_dir / SEGMENTS_FILE)
    files = pd.read_csv(frames_dir / "frames.csv").set_index("frame")["file"]
    out = {"iou": [], "classical": [], "recall": [], "missing": 0}
    for row in table.itertuples(index=False):
        image = cv2.imread(str(frames_dir / files[int(row.frame)]), cv2.IMREAD_GRAYSCALE)
        keypoints = truth.keypoints[int(row.source_frame)]
        out["classical"].append(mask_iou(classical_mask(image), body_mask(keypoints, *image.shape)))
        mask = read_mask(segments_dir, row, image.shape)
        score_frame(out, image, keypoints, mask, (row.x0, row.y0, row.x1, row.y1))
    return out


def run(ctx: Context) -> None:
    from stages.simulate import load_truth

    videos = videos_of(ctx.inputs["segments"])
    annotated = set(label_table.read(ctx.inputs["labels"])["video"])
    held_out = [v for v in videos if v not in annotated]
    scored = held_out or videos
    pooled = {"iou": [], "classical": [], "recall": [], "missing": 0}
    per_video = {}
    for video in scored:
        truth = load_truth(ctx.inputs["truth"] / video)
        result = score_video(ctx.inputs["segments"] / video, ctx.inputs["frames"] / video, truth)
        per_video[video] = {
            "mask_iou": float(np.mean(result["iou"])),
            "mask_iou_classical": float(np.mean(result["classical"])),
            "frames": len(result["iou"]),
            "missing": result["missing"],
        }
        for key in ("iou", "classical", "recall"):
            pooled[key] += result[key]
        pooled["missing"] += result["missing"]
    figures = summary(pooled)
    scores = {
        "videos": scored,
        "held_out": bool(held_out),
        **{k: figures[k] for k in ("mask_iou", "mask_iou_p10", "box_recall50")},
        "mask_iou_classical": float(np.mean(pooled["classical"])),
        "missing_frames": figures["missing_frames"],
        "per_video": per_video,
    }
    (ctx.out / "scores.json").write_text(json.dumps(scores, indent=1))
    if not held_out:
        ctx.warn("every video has annotations: the segmenter is scored on frames it may know")
    for key in ("mask_iou", "box_recall50", "mask_iou_classical", "missing_frames"):
        ctx.metric(f"segment.{key}", scores[key])


STAGE = Stage(
    name="score-segment",
    run=run,
    inputs=("segments", "frames", "truth", "labels"),
    outputs=("segment_scores",),
    doc="demo: the segmenter's masks and boxes against the truth, on larvae not annotated",
)
