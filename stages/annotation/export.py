"""Stages `export-round` and `export-queue`: the frames to annotate as a labelme round.

- `export-round` writes round_00 of the annotations folder from `sample`'s frames (empty labelme
  files: there is no model yet), unless a round holding saved files is there already.
- `export-queue` writes the next round from the outlier queue, pre-filled with the poses.

They are the one kind of stage that writes outside its output folder, into the folder people
work in, and only as stages/formats/rounds.py allows: a whole round at once, never into a round
that holds a saved file. The output folder keeps a copy of round.json and the labelme command.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.common.skeleton import N_KEYPOINTS
from stages.formats import labels as label_table
from stages.formats import rounds
from stages.formats.posetable import COORD_COLUMNS
from stages.formats.queue import QUEUE_FILE
from stages.formats.samples import FILE_NAME as SAMPLES_FILE


# --- export -------------------------------------------------------------------------------
def image_size(path: Path) -> tuple[int, int]:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(path, "cannot read the stored frame")
    return image.shape[1], image.shape[0]


def export_frames(samples: pd.DataFrame, frames_root: Path) -> list[rounds.ExportFrame]:
    """The export list of a table of chosen frames (video, source_frame, frame, reason)."""
    files = {}
    out = []
    for row in samples.itertuples(index=False):
        if row.video not in files:
            table = pd.read_csv(frames_root / row.video / "frames.csv")
            files[row.video] = dict(zip(table["frame"], table["file"], strict=True))
        image = frames_root / row.video / files[row.video][int(row.frame)]
        out.append(
            rounds.ExportFrame(row.video, int(row.source_frame), int(row.frame), image, row.reason)
        )
    return out


def run_export_round(ctx: Context) -> None:
    root = ctx.inputs["annotations"]
    samples = pd.read_csv(ctx.inputs["samples"] / SAMPLES_FILE, dtype={"video": str})
    existing = rounds.read_rounds(root)
    labels_path = rounds.write_labels_file(root)
    if existing and existing[0].number != 0:
        ctx.warn(f"{root}: the rounds start at {existing[0].folder.name}; no round_00 exported")
        exported = existing[0]
    else:
        exported = rounds.export_round(
            root, 0, export_frames(samples, ctx.inputs["frames"]), "sample", None, image_size
        )
    command = rounds.labelme_command(exported.folder, labels_path)
    shutil.copyfile(exported.folder / rounds.ROUND_FILE, ctx.out / rounds.ROUND_FILE)
    (ctx.out / "labelme.txt").write_text(command + "\n")
    state = "saved files in it" if exported.saved() else "ready to annotate"
    ctx.log.info("%s: %d frames, %s: %s", exported.folder, len(exported.frames), state, command)


@dataclass(frozen=True)
class QueueParams:
    # The last refinement round to export: after it, the queue is kept but no round is written
    # (the demo stops after two; a lab stops whenever it is content). None: no limit.
    max_rounds: int | None = None

    def __post_init__(self):
        if self.max_rounds is not None and self.max_rounds < 0:
            raise ValueError(f"export-queue.max_rounds must be >= 0, got {self.max_rounds}")


def run_export_queue(ctx: Context) -> None:
    """The next round: the queued frames, pre-filled with the keypoint model's predictions."""
    params: QueueParams = ctx.params
    root = ctx.inputs["annotations"]
    table = label_table.read(ctx.inputs["labels"])
    queue = pd.read_csv(ctx.inputs["queue"] / QUEUE_FILE, dtype={"video": str, "clip": str})
    model = json.loads((ctx.inputs["keypoint_model"] / "model.json").read_text())
    number = int(table["round"].max()) + 1 if len(table) else 0
    record = {"round": number, "model": model["model"], "frames": len(queue)}
    if params.max_rounds is not None and number > params.max_rounds:
        record["exported"] = False
        record["why"] = f"export-queue.max_rounds is {params.max_rounds}: refinement is finished"
        ctx.log.info("export-queue: %s", record["why"])
    elif queue.empty:
        record["exported"] = False
        record["why"] = "the queue is empty: no frame was flagged"
        ctx.warn(record["why"])
    else:
        frames = export_frames(queue.assign(reason=queue["signals"]), ctx.inputs["frames"])
        coords = queue[list(COORD_COLUMNS)].to_numpy(np.float64).reshape(-1, N_KEYPOINTS, 2)
        frames = [replace(f, prefill=kp) for f, kp in zip(frames, coords, strict=True)]
        labels_path = rounds.write_labels_file(root)
        exported = rounds.export_round(root, number, frames, "outliers", model["model"], image_size)
        record.update(
            exported=True,
            folder=str(exported.folder),
            saved=len(exported.saved()),
            labelme=rounds.labelme_command(exported.folder, labels_path),
        )
        ctx.log.info(
            "%s: %d frames to correct: %s", exported.folder, len(frames), record["labelme"]
        )
    (ctx.out / "next_round.json").write_text(json.dumps(record, indent=1))


# --- stages -------------------------------------------------------------------------------
EXPORT_STAGE = Stage(
    name="export-round",
    run=run_export_round,
    inputs=("samples", "frames", "labels", "annotations"),
    outputs=("first_round",),
    key_files={"annotations": rounds.no_files},
    doc="write round_00 (the sampled frames) into the annotations folder, for labelme",
)


QUEUE_STAGE = Stage(
    name="export-queue",
    run=run_export_queue,
    inputs=("queue", "frames", "labels", "keypoint_model", "annotations"),
    outputs=("next_round",),
    params=QueueParams,
    key_files={"annotations": rounds.no_files},
    doc="write the next round (the queued frames, pre-filled) into the annotations folder",
)
