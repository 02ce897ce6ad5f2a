"""Stage `score-poses` (demo): the poses of every kept frame against the simulator's truth, round
after round (pose.nmpjpe.round<r> and the other figures: pose.gross_rate.round<r>, the share of
frames with a gross error, and pose.nmpjpe_p95.round<r>, the error of the worst twentieth, are
what a refinement round should move; rounds.csv, rounds.png), and the gross-error rate by
the behaviour the truth says the larva was in (pose.by_behaviour.<name>.gross_rate.round<r>:
where a round's corrections should land)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.stage import Context, Stage
from stages.formats import labels as label_table
from stages.formats import model_record, posetable
from stages.formats.truth import load_truth
from stages.formats.videos import videos_of
from stages.keypoints.accuracy import (
    by_state,
    pose_errors,
    read_poses,
    summary,
    write_results,
)

HISTORY_FILE = "rounds.json"

#: A round's figures (pose_errors'), each recorded as pose.<name>.round<r>.
ROUND_FIGURES = ("nmpjpe", "nmpjpe_p95", "gross_rate", "pck05", "swap_rate", "side_swap_rate")


def run(ctx: Context) -> None:
    info = model_record.read(ctx.inputs["keypoint_model"])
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
        if name == "held_out":
            states = np.array([
                truth[v].state_names[truth[v].state[int(s)]]
                for v, s in zip(poses["video"], poses["source_frame"], strict=True)
            ])  # fmt: skip
    result, poses = results["held_out"]
    scores = write_results(
        ctx.out,
        result,
        poses[["video", "frame", "time_s"]],
        f"larvae {', '.join(held_out)} (no annotation from them), every kept frame in a clip, "
        f"against the truth; keypoint model of round {round_}",
    )
    scores["videos"] = held_out
    scores["all_videos"] = summary(results["all"][0])
    scores["by_state"] = by_state(result, states)
    (ctx.out / "scores.json").write_text(json.dumps(scores, indent=1))
    # The figures of the earlier rounds' models, kept while those models are still the chain's.
    history = {}
    previous = ctx.previous.get("pose_scores")
    if previous is not None and (previous / HISTORY_FILE).is_file():
        history = json.loads((previous / HISTORY_FILE).read_text())
    current = {
        "model": info["model"],
        **{k: scores[k] for k in ROUND_FIGURES},
        "nmpjpe_all": scores["all_videos"]["nmpjpe"],
        "by_state": scores["by_state"],
    }
    history = model_record.round_history(history, info, round_, current)
    (ctx.out / HISTORY_FILE).write_text(json.dumps(history, indent=1))
    write_rounds(ctx.out, history, held_out)
    for r, h in sorted(history.items(), key=lambda item: int(item[0])):
        for name in (*ROUND_FIGURES, "nmpjpe_all"):
            if name in h:  # a round scored before a figure existed lacks it until rescored
                ctx.metric(f"pose.{name}.round{r}", h[name])
        for state, figures in h.get("by_state", {}).items():  # the behaviours the truth holds
            ctx.metric(f"pose.by_behaviour.{state}.gross_rate.round{r}", figures["gross_rate"])


def write_rounds(out: Path, history: dict, held_out: list[str]) -> None:
    """rounds.csv and rounds.png: the truth's NMPJPE of every round's model (the ledger's
    column a lab cannot have)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = pd.DataFrame(
        [{"round": int(r), **{k: v for k, v in h.items() if k != "by_state"}}
         for r, h in history.items()]
    ).sort_values("round")  # fmt: skip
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


STAGE = Stage(
    name="score-poses",
    run=run,
    inputs=("poses", "labels", "keypoint_model", "truth"),
    outputs=("pose_scores",),
    doc="demo: pose NMPJPE, PCK and swap rates of every kept frame against the truth",
)
