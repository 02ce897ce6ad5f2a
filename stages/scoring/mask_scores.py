"""Masks and boxes against the simulator's truth: the per-frame scores and their summary."""

from __future__ import annotations

import numpy as np

from stages.common.skeleton import body_mask
from stages.segmentation.classical import mask_iou
from stages.segmentation.mask import box_iou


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
