"""Stage `segment`: the larva's mask, box and score in every kept frame of the clips.

With a Mask R-CNN segmenter (stages/segmentation/model.py) each frame is reduced to the
detector's input size (OpenCV, area interpolation), frames go through the model in batches on
the chosen device, and the best detection above `score_threshold` is the larva (one per dish);
its mask is mapped back to full resolution, and its edge redrawn there by the classical
threshold within `refine_margin` detector pixels of it (the detector finds the larva; the
threshold draws its boundary to the pixel). Other confident detections that do not overlap it
are counted as other bright objects. With the classical segmenter (train-segmenter.method =
classical: blur, Otsu, largest component) the mask comes from the full frame directly. A frame
with no confident detection is recorded as missing, not an error, and counted.

Layout of `segments/<video>/`: segments.csv, one row per kept frame in a clip: frame,
source_frame, status ("ok" or "missing"), score, x0 y0 x1 y1 (box, full-res px), area, cx cy
angle length (the body axis: stages/segmentation/crop.body_axis), others (other detected
objects); masks/<frame>.png: the mask inside its box (0 / 255), to score it; segment.json:
the method, the model, and counts.
"""

from __future__ import annotations

import json
import time

from pipeline.stage import Context, Stage
from stages.common.training import warn_cpu_precision
from stages.formats.segments import META_FILE
from stages.segmentation.segmenters import Params, load_segmenter, segment_video


def run(ctx: Context) -> None:
    params: Params = ctx.params
    warn_cpu_precision(ctx, params.cpu_precision)
    segmenter, info = load_segmenter(ctx.inputs["segmenter"], ctx.device, params)
    started = time.perf_counter()
    table = segment_video(
        ctx.inputs["frames"],
        ctx.inputs["clips"],
        ctx.out,
        segmenter,
        params,
        lambda it: ctx.progress(it, desc="batches"),
    )
    seconds = time.perf_counter() - started
    # the speed is logged, not stored: outputs repeat run to run
    ctx.log.info("%s: %d frames in %.1f s", ctx.stage, len(table), seconds)
    missing = int((table["status"] == "missing").sum())
    meta = {
        "method": info["method"],
        "model": info.get("model"),
        "frames": len(table),
        "missing": missing,
        "others": int((table["others"] > 0).sum()),
    }
    (ctx.out / META_FILE).write_text(json.dumps(meta, indent=1))
    if missing:
        ctx.warn(f"no larva found in {missing} of {len(table)} frames (recorded as missing)")
    if meta["others"]:
        ctx.warn(f"{meta['others']} frames hold another bright object beside the larva")
    ctx.metric(f"segment.missing.{ctx.item}", missing)


STAGE = Stage(
    name="segment",
    run=run,
    inputs=("frames", "clips", "segmenter"),
    outputs=("segments",),
    params=Params,
    scope="per_video",
    doc="the larva's mask, box and score in every kept frame of the clips",
    gpu=True,
)
