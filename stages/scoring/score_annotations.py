"""Stage `score-annotations` (demo): the imported labels against the simulator's truth, and
whether import caught exactly the side swaps the simulated annotator made."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from pipeline.stage import Context, Stage
from stages.common.skeleton import nmpjpe
from stages.formats import labels as label_table
from stages.formats import rounds
from stages.formats.labels import REPORT_FILE, SWAPPED
from stages.formats.truth import load_truth
from stages.simulation.annotator import (
    simulated_slips,
)


# --- the demo's check of the labels ----------------------------------------------------------
def run(ctx: Context) -> None:
    """The imported labels against the truth: label NMPJPE (all, and on frames without a slip)
    and whether import caught exactly the side swaps the simulated annotator reported."""
    table = label_table.read(ctx.inputs["labels"])
    simulated = table[table["annotator"] == "simulated"]
    truths: dict = {}
    slips = simulated_slips(ctx.inputs["annotations"])
    slipped = set(slips["file"]) if len(slips) else set()
    errors, clean = [], []
    for row in simulated.itertuples(index=False):
        if row.video not in truths:
            truths[row.video] = load_truth(ctx.inputs["truth"] / row.video)
        truth = truths[row.video].keypoints[int(row.source_frame)]
        kp = label_table.keypoints(pd.DataFrame([row._asdict()]))[0]
        errors.append(float(nmpjpe(kp, truth)))
        if row.file not in slipped:
            clean.append(errors[-1])
    swaps = set(slips[slips["kind"] == "swap_sides"]["file"]) if len(slips) else set()
    report = json.loads((ctx.inputs["labels"] / REPORT_FILE).read_text())
    rejected_swaps = {
        p["file"] for r in report for p in r["problems"] or [] if p["problem"].startswith(SWAPPED)
    }
    scores = {
        "labels": len(errors),
        "label_nmpjpe": float(np.mean(errors)) if errors else float("nan"),
        "label_nmpjpe_without_slips": float(np.mean(clean)) if clean else float("nan"),
        "swaps_reported_by_the_annotator": len(swaps),
        "swaps_rejected_by_import": len(rejected_swaps),
        "swaps_caught_exactly": rejected_swaps == swaps,
    }
    (ctx.out / "scores.json").write_text(json.dumps(scores, indent=1))
    if errors:
        ctx.metric("annotation.label_nmpjpe", scores["label_nmpjpe"])
        ctx.metric("annotation.label_nmpjpe_without_slips", scores["label_nmpjpe_without_slips"])
    ctx.metric("annotation.swaps_caught", float(rejected_swaps == swaps))


STAGE = Stage(
    name="score-annotations",
    run=run,
    inputs=("labels", "truth", "annotations"),
    outputs=("annotation_scores",),
    key_files={"annotations": rounds.key_files},
    doc="demo: the imported labels against the simulator's truth",
)
