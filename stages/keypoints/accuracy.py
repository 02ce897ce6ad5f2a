"""How close estimated poses are to reference ones: NMPJPE, PCK and head/tail swaps, and the
scores of a keypoint model on the crops of videos with a known truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from stages.common.skeleton import HEAD, KEYPOINT_NAMES, PAIRS, TAIL, body_length, nmpjpe_of
from stages.formats import posetable
from stages.formats.crops import AFFINE, read_crops, to_frame
from stages.formats.truth import load_truth
from stages.keypoints.model import FLIP_TEST, TURN_TEST, predict

#: A frame's pose is a gross error when its NMPJPE is above this (a twentieth of the body
#: length: about twice the paper's DLPose error, where a point sits on the wrong segment) or its
#: head and tail or its two sides are swapped; a frame with no pose at all counts as one too.
GROSS_NMPJPE = 0.05


def pose_errors(estimate: np.ndarray, reference: np.ndarray) -> dict:
    """Per-frame and per-keypoint errors of estimates (n, 22, 2) against references (n, 22, 2);
    frames with a missing estimate count as failures (NMPJPE NaN, left out of the means, and
    reported as `missing`; in `gross_rate` they are gross errors). `gross_rate`: the share of
    the frames whose pose is a gross error (GROSS_NMPJPE); `nmpjpe_p95` the 95th percentile of
    the found frames' NMPJPE: what a mean over mostly good frames hides."""
    found = np.isfinite(estimate).all(axis=(1, 2))
    est, ref = estimate[found], reference[found]
    length = body_length(ref)
    fallback = np.nanmedian(length) if np.isfinite(length).any() else np.nan
    length = np.where(np.isfinite(length), length, fallback)
    dist = np.linalg.norm(est - ref, axis=-1) / length[:, None]  # (n, 22) in body lengths
    head_tail = np.linalg.norm(est[:, HEAD] - ref[:, TAIL], axis=-1) < np.linalg.norm(
        est[:, HEAD] - ref[:, HEAD], axis=-1
    )
    a, b = PAIRS[:, 0], PAIRS[:, 1]
    right = np.nanmean(np.linalg.norm(est[:, a] - ref[:, a], axis=-1), axis=1)
    crossed = np.nanmean(np.linalg.norm(est[:, a] - ref[:, b], axis=-1), axis=1)
    per_frame = np.full(len(estimate), np.nan)
    per_frame[found] = nmpjpe_of(est, ref)
    side_swapped = crossed < right
    gross = ~found
    gross[found] = (per_frame[found] > GROSS_NMPJPE) | head_tail | side_swapped
    return {
        "per_frame": per_frame,
        "per_frame_gross": gross,
        "nmpjpe": float(np.nanmean(per_frame)) if found.any() else float("nan"),
        "nmpjpe_sd": float(np.nanstd(per_frame)) if found.any() else float("nan"),
        "nmpjpe_median": float(np.nanmedian(per_frame)) if found.any() else float("nan"),
        "nmpjpe_p95": float(np.nanpercentile(per_frame, 95)) if found.any() else float("nan"),
        "gross_rate": float(gross.mean()) if len(gross) else float("nan"),
        "pck05": float(np.nanmean(dist < 0.05)) if found.any() else float("nan"),
        "swap_rate": float(head_tail.mean()) if found.any() else float("nan"),
        "side_swap_rate": float(side_swapped.mean()) if found.any() else float("nan"),
        "frames": len(estimate),
        "missing": int((~found).sum()),
        "per_keypoint": pd.DataFrame(
            {
                "keypoint": list(KEYPOINT_NAMES),
                "nmpjpe": np.nanmean(dist, axis=0),
                "median": np.nanmedian(dist, axis=0),
                "pck05": np.nanmean(dist < 0.05, axis=0),
            }
        ),
    }


def score_crops(
    model, cfg, crops_root: Path, truth_root: Path, videos, device, cpu_precision: str = "fp32"
) -> dict:
    """pose_errors of `model` on every segmented crop of `videos` (the crop stage's, from the
    segmenter's masks: what `estimate` sees), with the flip and turn tests (estimate's
    defaults), against the simulator's truth: how the demo scores a keypoint model that never
    made a `poses` artifact."""
    estimate, reference = [], []
    for video in videos:
        crops, table, _ = read_crops(Path(crops_root) / video)
        truth = load_truth(Path(truth_root) / video)
        ok = np.flatnonzero((table["status"] == "ok").to_numpy())
        batch = crops[ok].astype(np.float32) / 255.0
        points, _ = predict(
            model,
            batch,
            cfg,
            device,
            flip_test=FLIP_TEST,
            cpu_precision=cpu_precision,
            turn_test=TURN_TEST,
        )
        for i, row in enumerate(ok):
            affine = table.loc[row, AFFINE].to_numpy(np.float64).reshape(2, 3)
            estimate.append(to_frame(points[i], affine))
            reference.append(truth.keypoints[int(table.loc[row, "source_frame"])])
    return pose_errors(np.stack(estimate), np.stack(reference))


#: pose_errors' per-frame and per-keypoint entries; the rest is its summary.
PER_FRAME = ("per_frame", "per_frame_gross", "per_keypoint")


def summary(result: dict) -> dict:
    """pose_errors' figures without its per-frame and per-keypoint entries (JSON-ready)."""
    return {k: v for k, v in result.items() if k not in PER_FRAME}


def by_state(result: dict, states: np.ndarray) -> dict[str, dict]:
    """pose_errors' frames grouped by the behaviour (`states`, a name per frame) the truth says
    the larva was in: frames, NMPJPE and gross-error rate of each."""
    out = {}
    for name in dict.fromkeys(states):
        chosen = np.asarray(states) == name
        errors = result["per_frame"][chosen]
        out[str(name)] = {
            "frames": int(chosen.sum()),
            "nmpjpe": float(np.nanmean(errors)) if np.isfinite(errors).any() else float("nan"),
            "gross_rate": float(result["per_frame_gross"][chosen].mean()),
        }
    return out


def write_results(out: Path, result: dict, frames: pd.DataFrame, title: str) -> dict:
    """scores.json, keypoints.csv, frames.csv and error_over_time.png; returns the scores."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scores = summary(result)
    (out / "scores.json").write_text(json.dumps(scores, indent=1))
    result["per_keypoint"].round(5).to_csv(out / "keypoints.csv", index=False)
    frames = frames.assign(nmpjpe=result["per_frame"])
    frames.to_csv(out / "frames.csv", index=False)
    fig, ax = plt.subplots(figsize=(9, 3.2), dpi=100)
    for video, rows in frames.groupby("video"):
        ax.plot(rows["time_s"], rows["nmpjpe"], lw=0.8, label=video)
    ax.axhline(0.0105, color="gray", ls="--", lw=0.8, label="DLPose (paper): 0.0105")
    ax.set_xlabel("time in the video (s)")
    ax.set_ylabel("NMPJPE (body lengths)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "error_over_time.png")
    plt.close(fig)
    return scores


def read_poses(root: Path, videos: list[str]) -> pd.DataFrame:
    return pd.concat([posetable.read(root / v) for v in videos], ignore_index=True)
