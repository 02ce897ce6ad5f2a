"""Refinement rounds: the `dlpose refine` driver, the round ledger, and the demo's baseline.

A round is a person's work between two runs, so the loop lives outside the DAG: each pass of
`dlpose refine` runs the DAG up to the next round's export (import the saved files, retrain the
segmenter and the keypoint model from the last round's, estimate, flag, export the queue),
then, if the newest round waits for annotation, either stops and says what to open in labelme
(a person) or, in the demo (`--annotator simulated`), lets the simulated annotator fill it
through the same files and import, and passes again. It stops when the refinement is finished
(`export-queue.max_rounds`) or a person is needed. Every pass is a plain DAG run, so an
interrupted refine resumes where it stopped.

Stages:
- `ledger`: one row per round: frames annotated (in the round and in all), the frames the round's
  model flagged (and by which signal) for the next one, the models' keys, their validation
  figures, and the held-out pose NMPJPE; ledger.csv and ledger.png.
- `refine-baseline` (demo): round 1 as it would be with the same number of frames chosen
  uniformly at random instead of by the detector (`refine.random_nmpjpe.round1`).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.command import Command
from pipeline.errors import DlposeError
from pipeline.stage import Context, Stage
from stages import labels as label_table
from stages import rounds

#: What a refine pass runs up to: everything that makes the next round, and the round's figures.
#: Not refine-baseline: it trains a model of its own and would retrain after every round (its
#: inputs change), while only round 1 counts for it; `dlpose run` runs it once, at the end.
PASS_TARGETS = ("export-round", "export-queue", "ledger", "score-poses", "score-segment",
                "score-annotations")  # fmt: skip


# --- the driver ---------------------------------------------------------------------------
def _configure(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_common_arguments

    parser.add_argument(
        "--annotator",
        choices=["person", "simulated"],
        default="person",
        help="who annotates a new round: a person in labelme (the pass stops and says how), "
        "or the demo's simulated annotator (needs the simulator's truth)",
    )
    parser.add_argument("--jobs", type=int, default=1, help="worker processes per-video stages use")
    add_common_arguments(parser)


def _pending(root: Path) -> rounds.Round | None:
    """The newest round, if some of its frames still wait for annotation."""
    found = rounds.read_rounds(root)
    if not found:
        return None
    newest = found[-1]
    return newest if any(newest.state(f) == "pending" for f in newest.frames) else None


def _refine(args: argparse.Namespace) -> int:
    return refine_rounds(args)[0]


def refine_rounds(args: argparse.Namespace) -> tuple[int, list[str], list[str]]:
    """`dlpose refine`: its exit code, the jobs its passes ran, and those they found up to
    date."""
    from pipeline import dag, registry
    from pipeline.cli import resolve_config, run_pipeline
    from stages.annotate import rejected_lines, simulate_round, status_lines

    reg = registry.load()
    config = resolve_config(args, reg)
    graph = dag.build_graph(reg.stages, bound=config.inputs)
    targets = [t for t in PASS_TARGETS if t in graph.stages and t not in graph.unavailable]
    root = config.inputs["annotations"]
    truth = Path(args.workdir) / "truth"
    ran: list[str] = []
    reused: list[str] = []
    for _ in range(1000):  # each pass either annotates a round or ends the loop
        waiting = _pending(root)
        if waiting is not None:
            if args.annotator == "person":
                if not waiting.saved():
                    # Not started: first a pass, so that what changed since the round was
                    # exported shows now, not after it is annotated: a video added or a setting
                    # changed (a frame rate given to a TIFF stack the last pass skipped), or
                    # frames of the round before saved after a `dlpose run` exported this one
                    # from a model of fewer frames. A round without saved files is exported
                    # anew where its inputs changed.
                    ok, runner = run_pipeline(args, reg, targets, jobs=args.jobs)
                    ran += runner.ran
                    reused += runner.reused
                    if not ok:
                        return 1, ran, reused
                print("\n".join(status_lines(root) + rejected_lines(args.workdir)))
                print(f"annotate {waiting.folder.name} in labelme, then run `dlpose refine` again")
                return 0, ran, reused
            if "truth" in config.inputs or not truth.is_dir():
                raise DlposeError(f"{truth}: the simulated annotator needs the simulator's truth")
            written = simulate_round(waiting, truth, config.run.seed)
            print(f"{waiting.folder}: the simulated annotator annotated {written} frames")
        ok, runner = run_pipeline(args, reg, targets, jobs=args.jobs)
        ran += runner.ran
        reused += runner.reused
        if not ok:
            return 1, ran, reused
        if _pending(root) is not None:
            continue
        if runner.waiting:
            return 0, ran, reused  # a stage waits for something a pass cannot make (it said what)
        record = Path(args.workdir) / "next_round" / "next_round.json"
        finished = record.is_file() and not json.loads(record.read_text()).get("exported")
        if finished:
            print("refinement finished: " + json.loads(record.read_text()).get("why", ""))
            print("\n".join(status_lines(root) + rejected_lines(args.workdir)))
            return 0, ran, reused
    raise DlposeError("dlpose refine: no end after 1000 passes (a round keeps coming back)")


REFINE_COMMAND = Command(
    name="refine",
    help="refinement rounds: import, retrain, re-estimate, flag, export the next round",
    configure=_configure,
    run=_refine,
)


# --- the ledger ---------------------------------------------------------------------------
def run_ledger(ctx: Context) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = label_table.read(ctx.inputs["labels"])
    keypoints = json.loads((ctx.inputs["keypoint_model"] / "model.json").read_text())
    segmenter = json.loads((ctx.inputs["segmenter"] / "model.json").read_text())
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
    seg_chain = {int(r): k for r, k in segmenter.get("chain", [])}

    def still_valid(r: int, row: dict) -> bool:
        seg = seg_chain.get(r, segmenter.get("model"))
        return kp_chain.get(r) == row.get("keypoint_model") and seg == row.get("segmenter_model")

    rows = {r: row for r, row in rows.items() if still_valid(r, row)}
    current = int(keypoints["round"])
    kp_round = keypoints["rounds"][str(current)]
    seg_round = segmenter.get("rounds", {}).get(str(current), {})
    upto = table[table["round"] <= current]
    rows[current] = {
        "round": current,
        "annotated_in_round": int((table["round"] == current).sum()),
        "annotated_total": len(upto.drop_duplicates(["video", "source_frame"])),
        "flagged_for_next": queue["flagged"],
        "queued_for_next": queue["queued"],
        "queued_flagged_for_next": queue["queued_flagged"],
        **{f"flagged_by_{k}": v for k, v in queue["flagged_by"].items()},
        "segmenter_model": seg_chain.get(current, segmenter.get("model")),
        "keypoint_model": keypoints["model"],
        "segmenter_val_mask_iou": seg_round.get("val_mask_iou", np.nan),
        "keypoints_val_nmpjpe": kp_round.get("val_nmpjpe", np.nan),
        "held_out_pose_nmpjpe": evaluation.get("nmpjpe", np.nan),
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


LEDGER_STAGE = Stage(
    name="ledger",
    run=run_ledger,
    inputs=("labels", "segmenter", "keypoint_model", "queue", "pose_evaluation"),
    outputs=("ledger",),
    doc="per refinement round: frames annotated and flagged, models, validation figures",
)


# --- the demo's baseline: round 1 with random frames ---------------------------------------
@dataclass(frozen=True)
class BaselineParams:
    holdout_videos: tuple[str, ...] = ()  # never drawn (the demo's test larva), as the queue's


def run_baseline(ctx: Context) -> None:
    """Round 1 with the frames chosen at random: round 0's annotations plus as many random
    frames as round 1 annotated, labelled by the simulated annotator from the truth, trained
    from round 0's keypoint model as train-keypoints trains round 1; then every kept frame of
    the held-out larvae is estimated and scored against the truth, as score-poses does."""
    from pipeline.errors import Waiting
    from stages import training
    from stages.keypoints import train as kp
    from stages.keypoints.evaluate import score_crops
    from stages.sample import clip_frames, videos_of

    p: BaselineParams = ctx.params
    table = label_table.read(ctx.inputs["labels"])
    round1 = table[table["round"] == 1]
    if round1.empty:
        raise Waiting("round 1 is not annotated yet: the random baseline compares with it")
    info = json.loads((ctx.inputs["keypoint_model"] / "model.json").read_text())
    params = replace(kp.Params(**_tuples(info["params"])), resume=None)
    rng = np.random.default_rng([ctx.seed, 31])
    annotated = set(zip(table["video"], table["source_frame"].astype(int), strict=True))
    videos = [v for v in videos_of(ctx.inputs["clips"]) if v not in p.holdout_videos]
    candidates = pd.concat(
        [
            clip_frames(ctx.inputs["frames"] / v, ctx.inputs["clips"] / v).assign(video=v)
            for v in videos
        ],
        ignore_index=True,
    )
    fresh = [
        (v, int(s)) not in annotated
        for v, s in zip(candidates["video"], candidates["source_frame"], strict=True)
    ]
    candidates = candidates[fresh].reset_index(drop=True)
    picks = candidates.iloc[np.sort(rng.choice(len(candidates), len(round1), replace=False))]
    rows = simulated_labels(picks, ctx.inputs["truth"], rng, round_=1)
    training_rows = pd.concat([training.rows_of_round(table, 0), rows], ignore_index=True)
    trainer = kp.Trainer(params, ctx.device, params.refine_steps)
    start = training.load_checkpoint(
        ctx.inputs["keypoint_model"] / training.round_file(0), kp.FORMAT, "keypoint"
    )
    trainer.load_state(start, model_only=True)
    kp.fit_round(
        trainer,
        training_rows,
        params.refine_steps,
        1,
        0,
        rng,
        [],
        lambda step: None,
        frames_root=ctx.inputs["frames"],
        progress=lambda it, desc: ctx.progress(it, desc=desc),
    )
    held_out = [v for v in videos_of(ctx.inputs["crops"]) if v in p.holdout_videos] or videos
    result = score_crops(
        trainer.model,
        trainer.cfg,
        ctx.inputs["crops"],
        ctx.inputs["truth"],
        held_out,
        ctx.device,
        params.cpu_precision,
    )
    scores = {
        "frames_random": len(rows),
        "videos": held_out,
        "nmpjpe": result["nmpjpe"],
        "pck05": result["pck05"],
        "swap_rate": result["swap_rate"],
    }
    (ctx.out / "scores.json").write_text(json.dumps(scores, indent=1))
    ctx.metric("refine.random_nmpjpe.round1", result["nmpjpe"])


def simulated_labels(
    picks: pd.DataFrame, truth_root: Path, rng: np.random.Generator, round_: int
) -> pd.DataFrame:
    """Annotation-table rows for frames (video, source_frame, frame) that the simulated
    annotator labelled from the truth (its click noise and slips), as of round `round_`."""
    from stages import posetable
    from stages.simulate import load_truth
    from stages.simulation.annotator import click

    truths, rows = {}, []
    for row in picks.itertuples(index=False):
        if row.video not in truths:
            truths[row.video] = load_truth(Path(truth_root) / row.video)
        truth = truths[row.video]
        clicked, _ = click(truth.keypoints[int(row.source_frame)], (truth.width, truth.height), rng)
        rows.append(
            {
                "video": row.video,
                "source_frame": int(row.source_frame),
                "frame": int(row.frame),
                "round": round_,
                **dict(zip(posetable.COORD_COLUMNS, clicked.ravel(), strict=True)),
                "polygon": "",
                "annotator": "simulated",
                "file": "",
                "file_sha256": "",
                "imported_at": "",
                "superseded": 0,
            }
        )
    return pd.DataFrame(rows)


def _tuples(values: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}


BASELINE_STAGE = Stage(
    name="refine-baseline",
    run=run_baseline,
    inputs=("labels", "keypoint_model", "crops", "frames", "clips", "truth"),
    outputs=("refine_baseline",),
    params=BaselineParams,
    code=("stages.keypoints.train", "stages.keypoints.evaluate", "stages.training"),
    doc="demo: round 1 with as many frames chosen at random instead of by the detector",
    gpu=True,
)
