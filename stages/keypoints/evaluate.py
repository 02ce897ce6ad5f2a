"""How good the estimated poses are: `evaluate-poses` against held-out annotations (any lab) and
`score-poses` against the simulator's truth (the demo).

NMPJPE is the paper's: per frame, the mean distance of the 22 estimated keypoints to the
reference ones divided by the reference's body length (the sum of its 11 centerline segments).
PCK@0.05: the share of keypoints within 5 % of the body length. The head/tail swap rate: frames
whose estimated head is nearer the reference tail than the reference head. The side swap rate:
frames whose side-A points are nearer the reference's side B than its side A. Each stage writes
scores.json, a per-keypoint table (keypoints.csv), the per-frame errors (frames.csv) and a plot of
the error over time (error_over_time.png); the figures carry the keypoint model's round.

`evaluate-poses` scores the annotated frames the keypoint model did not train on: its held-out
frames (train-keypoints.val_fraction, by frame identity) and the frames of any video it saw no
annotation of. `score-poses` scores every kept frame of the larvae no annotation came from (the
demo's test larva; all larvae when every one was annotated), and all frames as a second figure.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.stage import Context, Stage
from stages import labels as label_table
from stages import posetable
from stages.keypoints.train import is_validation, nmpjpe_of
from stages.sample import videos_of
from stages.skeleton import HEAD, KEYPOINT_NAMES, PAIRS, TAIL, body_length

HISTORY_FILE = "rounds.json"


def pose_errors(estimate: np.ndarray, reference: np.ndarray) -> dict:
    """Per-frame and per-keypoint errors of estimates (n, 22, 2) against references (n, 22, 2);
    frames with a missing estimate count as failures (NMPJPE NaN, left out of the means, and
    reported as `missing`)."""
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
    return {
        "per_frame": per_frame,
        "nmpjpe": float(np.nanmean(per_frame)) if found.any() else float("nan"),
        "nmpjpe_sd": float(np.nanstd(per_frame)) if found.any() else float("nan"),
        "nmpjpe_median": float(np.nanmedian(per_frame)) if found.any() else float("nan"),
        "pck05": float(np.nanmean(dist < 0.05)) if found.any() else float("nan"),
        "swap_rate": float(head_tail.mean()) if found.any() else float("nan"),
        "side_swap_rate": float((crossed < right).mean()) if found.any() else float("nan"),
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
    segmenter's masks: what `estimate` sees), with the flip test, against the simulator's
    truth: how the demo scores a keypoint model that never made a `poses` artifact."""
    from stages.keypoints.train import predict
    from stages.segmentation.crop import AFFINE, read_crops, to_frame
    from stages.simulate import load_truth

    estimate, reference = [], []
    for video in videos:
        crops, table, _ = read_crops(Path(crops_root) / video)
        truth = load_truth(Path(truth_root) / video)
        ok = np.flatnonzero((table["status"] == "ok").to_numpy())
        batch = crops[ok].astype(np.float32) / 255.0
        points, _ = predict(model, batch, cfg, device, flip_test=True, cpu_precision=cpu_precision)
        for i, row in enumerate(ok):
            affine = table.loc[row, AFFINE].to_numpy(np.float64).reshape(2, 3)
            estimate.append(to_frame(points[i], affine))
            reference.append(truth.keypoints[int(table.loc[row, "source_frame"])])
    return pose_errors(np.stack(estimate), np.stack(reference))


def write_results(out: Path, result: dict, frames: pd.DataFrame, title: str) -> dict:
    """scores.json, keypoints.csv, frames.csv and error_over_time.png; returns the scores."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scores = {k: v for k, v in result.items() if k not in ("per_frame", "per_keypoint")}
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


def _model_info(folder: Path) -> dict:
    return json.loads((Path(folder) / "model.json").read_text())


def read_poses(root: Path, videos: list[str]) -> pd.DataFrame:
    return pd.concat([posetable.read(root / v) for v in videos], ignore_index=True)


def run_evaluate(ctx: Context) -> None:
    info = _model_info(ctx.inputs["keypoint_model"])
    fraction = info["params"]["val_fraction"]
    table = label_table.current(label_table.read(ctx.inputs["labels"]))
    trained_videos = {
        v
        for v, s in zip(table["video"], table["source_frame"], strict=True)
        if not is_validation(v, s, fraction)
    }
    held = table[
        [
            is_validation(v, s, fraction) or v not in trained_videos
            for v, s in zip(table["video"], table["source_frame"], strict=True)
        ]
    ]
    videos = [v for v in videos_of(ctx.inputs["poses"]) if v in set(held["video"])]
    poses = read_poses(ctx.inputs["poses"], videos) if videos else None
    estimate, rows = [], []
    for row in held.itertuples(index=False):
        if poses is None:
            break
        match = poses[(poses["video"] == row.video) & (poses["source_frame"] == row.source_frame)]
        estimate.append(
            posetable.keypoints(match)[0] if len(match) else np.full((22, 2), np.nan, np.float32)
        )
        rows.append(
            {
                "video": row.video,
                "frame": row.frame,
                "time_s": float(match["time_s"].iloc[0]) if len(match) else np.nan,
            }
        )
    round_ = info["round"]
    if not estimate:
        ctx.warn("no held-out annotated frame to evaluate the poses on")
        (ctx.out / "scores.json").write_text(json.dumps({"frames": 0}))
        return
    result = pose_errors(np.stack(estimate), label_table.keypoints(held))
    scores = write_results(
        ctx.out,
        result,
        pd.DataFrame(rows),
        f"held-out annotated frames, keypoint model of round {round_}",
    )
    ctx.metric(f"pose.val_nmpjpe.round{round_}", scores["nmpjpe"])


def run_score(ctx: Context) -> None:
    from stages.simulate import load_truth

    info = _model_info(ctx.inputs["keypoint_model"])
    round_ = info["round"]
    videos = videos_of(ctx.inputs["poses"])
    annotated = set(label_table.read(ctx.inputs["labels"])["video"])
    held_out = [v for v in videos if v not in annotated] or videos
    results = {}
    for name, chosen in (("held_out", held_out), ("all", videos)):
        poses = read_poses(ctx.inputs["poses"], chosen)
        truth = {v: load_truth(ctx.inputs["truth"] / v) for v in chosen}
        reference = np.stack(
            [
                truth[v].keypoints[int(s)]
                for v, s in zip(poses["video"], poses["source_frame"], strict=True)
            ]
        )
        results[name] = (pose_errors(posetable.keypoints(poses), reference), poses)
    result, poses = results["held_out"]
    scores = write_results(
        ctx.out,
        result,
        poses[["video", "frame", "time_s"]],
        f"larvae {', '.join(held_out)} (no annotation from them), every kept frame in a clip, "
        f"against the truth; keypoint model of round {round_}",
    )
    scores["videos"] = held_out
    scores["all_videos"] = {
        k: v for k, v in results["all"][0].items() if k not in ("per_frame", "per_keypoint")
    }
    (ctx.out / "scores.json").write_text(json.dumps(scores, indent=1))
    # The figures of the earlier rounds' models, kept while those models are still the chain's
    # (each round is scored when it is the newest; an earlier model is not run again).
    history = {}
    previous = ctx.previous.get("pose_scores")
    if previous is not None and (previous / HISTORY_FILE).is_file():
        history = json.loads((previous / HISTORY_FILE).read_text())
    chain = {str(r): k for r, k in info["chain"]}
    history = {r: h for r, h in history.items() if chain.get(r) == h["model"]}
    history[str(round_)] = {
        "model": info["model"],
        **{k: scores[k] for k in ("nmpjpe", "pck05", "swap_rate", "side_swap_rate")},
        "nmpjpe_all": scores["all_videos"]["nmpjpe"],
    }
    (ctx.out / HISTORY_FILE).write_text(json.dumps(history, indent=1))
    write_rounds(ctx.out, history, held_out)
    for r, h in sorted(history.items(), key=lambda item: int(item[0])):
        for name in ("nmpjpe", "pck05", "swap_rate", "side_swap_rate", "nmpjpe_all"):
            ctx.metric(f"pose.{name}.round{r}", h[name])


def write_rounds(out: Path, history: dict, held_out: list[str]) -> None:
    """rounds.csv and rounds.png: the truth's NMPJPE of every round's model (the ledger's
    column a lab cannot have)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = pd.DataFrame([{"round": int(r), **h} for r, h in history.items()]).sort_values("round")
    table.to_csv(out / "rounds.csv", index=False)
    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=100)
    ax.plot(table["round"], table["nmpjpe"], "o-", label=f"{', '.join(held_out)} (no labels)")
    ax.plot(table["round"], table["nmpjpe_all"], "s-", label="every larva")
    ax.axhline(0.0105, color="gray", ls="--", lw=0.8, label="DLPose (paper): 0.0105")
    ax.set_xticks(table["round"])
    ax.set_xlabel("refinement round")
    ax.set_ylabel("NMPJPE against the truth")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "rounds.png")
    plt.close(fig)


EVALUATE_STAGE = Stage(
    name="evaluate-poses",
    run=run_evaluate,
    inputs=("poses", "labels", "keypoint_model"),
    outputs=("pose_evaluation",),
    doc="pose NMPJPE, PCK and swap rates on held-out annotated frames",
)
SCORE_STAGE = Stage(
    name="score-poses",
    run=run_score,
    inputs=("poses", "labels", "keypoint_model", "truth"),
    outputs=("pose_scores",),
    doc="demo: pose NMPJPE, PCK and swap rates of every kept frame against the truth",
)
