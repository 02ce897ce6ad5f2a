"""Stage `score-segment` (demo): the segmenter's masks and boxes against the simulator's truth.

Scored on the larvae no annotation came from (videos without a row in the annotation table;
all videos when every one has annotations, said in scores.json): mean mask IoU against the
truth's body mask (stages/skeleton.body_mask), box recall at IoU 0.5, the classical
segmenter's IoU on the same frames beside it, and the frames with no detection.

Round after round: each pass scores the segments of the newest annotation round r (the labels'
last round), made by the segmenter that round used (the last trained up to it: a round whose
corrections showed it right keeps the one before), as segment.<figure>.round<r>; the earlier
rounds' figures are kept from the pass that scored them while their segmenter is still the one
the segmenter's chain names for them (rounds.json), so the rounds' segmentation can be read
beside score-poses' figures of the same rounds.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd

from pipeline.stage import Context, Stage
from stages.common.skeleton import body_mask
from stages.formats import labels as label_table
from stages.formats import model_record
from stages.formats.segments import SEGMENTS_FILE, read_mask
from stages.formats.truth import load_truth
from stages.formats.videos import videos_of
from stages.scoring.mask_scores import score_frame, summary
from stages.segmentation.classical import classical_mask, mask_iou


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


HISTORY_FILE = "rounds.json"
#: The figures recorded for every round, as segment.<name>.round<r> (the classical threshold's,
#: the same every round, only as segment.mask_iou_classical).
ROUND_FIGURES = ("mask_iou", "box_recall50", "missing_frames")


def run(ctx: Context) -> None:
    videos = videos_of(ctx.inputs["segments"])
    labels = label_table.read(ctx.inputs["labels"])
    annotated = set(labels["video"])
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
    for key in (*ROUND_FIGURES, "mask_iou_classical"):
        ctx.metric(f"segment.{key}", scores[key])
    round_ = int(labels["round"].max()) if len(labels) else 0
    segmenter = model_record.read(ctx.inputs["segmenter"])
    history = {}
    previous = ctx.previous.get("segment_scores")
    if previous is not None and (previous / HISTORY_FILE).is_file():
        history = json.loads((previous / HISTORY_FILE).read_text())
    used = model_record.used_in_round(segmenter, round_)[1]  # the segments' segmenter
    current = {"model": used, **{k: scores[k] for k in ROUND_FIGURES}}
    history = model_record.round_history(history, segmenter, round_, current)
    (ctx.out / HISTORY_FILE).write_text(json.dumps(history, indent=1))
    for r, h in sorted(history.items(), key=lambda item: int(item[0])):
        for key in ROUND_FIGURES:
            ctx.metric(f"segment.{key}.round{r}", h[key])


STAGE = Stage(
    name="score-segment",
    run=run,
    inputs=("segments", "frames", "truth", "labels", "segmenter"),
    outputs=("segment_scores",),
    doc="demo: the segmenter's masks and boxes against the truth, on larvae not annotated",
)
