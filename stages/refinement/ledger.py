"""Stage `ledger`: one row per refinement round: the frames annotated and flagged, the models of
the round and their validation figures (ledger.csv, ledger.png): the held-out annotations'
NMPJPE, its 95th percentile and the share of gross errors (evaluate-poses), the figures a lab
can follow without a truth."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from pipeline.stage import Context, Stage
from stages.formats import labels as label_table
from stages.formats import model_record


def run(ctx: Context) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = label_table.read(ctx.inputs["labels"])
    keypoints = model_record.read(ctx.inputs["keypoint_model"])
    segmenter = model_record.read(ctx.inputs["segmenter"])
    queue = json.loads((ctx.inputs["queue"] / "queue.json").read_text())
    evaluation_file = ctx.inputs["pose_evaluation"] / "scores.json"
    evaluation = json.loads(evaluation_file.read_text()) if evaluation_file.is_file() else {}
    previous = ctx.previous.get("ledger")
    rows = {}
    if previous is not None and (previous / "ledger.csv").is_file():
        for row in pd.read_csv(previous / "ledger.csv").to_dict("records"):
            rows[int(row["round"])] = row
    # Rows of rounds whose models are no longer the chains' were made by other models.
    kp_chain = {int(r): k for r, k in keypoints["chain"]}

    def still_valid(r: int, row: dict) -> bool:
        seg = model_record.used_in_round(segmenter, r)[1]
        return kp_chain.get(r) == row.get("keypoint_model") and seg == row.get("segmenter_model")

    rows = {r: row for r, row in rows.items() if still_valid(r, row)}
    current = int(keypoints["round"])
    kp_round = keypoints["rounds"][str(current)]
    seg_trained, seg_key = model_record.used_in_round(segmenter, current)
    seg_round = segmenter.get("rounds", {}).get(str(seg_trained), {})
    upto = table[table["round"] <= current]
    rows[current] = {
        "round": current,
        "annotated_in_round": int((table["round"] == current).sum()),
        "annotated_total": len(upto.drop_duplicates(["video", "source_frame"])),
        "flagged_for_next": queue["flagged"],
        "queued_for_next": queue["queued"],
        "queued_flagged_for_next": queue["queued_flagged"],
        **{f"flagged_by_{k}": v for k, v in queue["flagged_by"].items()},
        "segmenter_model": seg_key,
        "segmenter_trained_in_round": np.nan if seg_trained is None else seg_trained,
        "keypoint_model": keypoints["model"],
        "segmenter_val_mask_iou": seg_round.get("val_mask_iou", np.nan),
        "keypoints_val_nmpjpe": kp_round.get("val_nmpjpe", np.nan),
        "held_out_pose_nmpjpe": evaluation.get("nmpjpe", np.nan),
        "held_out_pose_nmpjpe_p95": evaluation.get("nmpjpe_p95", np.nan),
        "held_out_pose_gross_rate": evaluation.get("gross_rate", np.nan),
    }
    ledger = pd.DataFrame([rows[r] for r in sorted(rows)])
    ledger.to_csv(ctx.out / "ledger.csv", index=False)
    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=100)
    ax.plot(
        ledger["round"], ledger["keypoints_val_nmpjpe"], "o-", label="held-out annotations (val)"
    )
    ax.plot(ledger["round"], ledger["held_out_pose_nmpjpe"], "s-", label="evaluate-poses")
    ax.axhline(0.0105, color="gray", ls="--", lw=0.8, label="DLPose (paper)")
    ax.set_xlabel("refinement round")
    ax.set_ylabel("NMPJPE (body lengths)")
    ax.set_xticks(ledger["round"])
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(ctx.out / "ledger.png")
    plt.close(fig)


STAGE = Stage(
    name="ledger",
    run=run,
    inputs=("labels", "segmenter", "keypoint_model", "queue", "pose_evaluation"),
    outputs=("ledger",),
    doc="per refinement round: frames annotated and flagged, models, validation figures",
)
