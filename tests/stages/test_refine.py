"""The refinement loop's edges: `dlpose refine` stops at a round that waits for a person (a
round not started brought up to date first, one in progress left alone), and export-queue
writes the next round pre-filled, or says why it did not."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from pipeline import cli
from pipeline.stage import Context
from stages.annotation import export
from stages.formats import labels as label_table
from stages.formats import rounds
from stages.formats.labelme import read_annotation, write_annotation
from stages.formats.posetable import COORD_COLUMNS
from stages.formats.queue import QUEUE_FILE
from tests.stages.drawn_larva import draw, labels_table, straight_pose, write_frames, write_labels

POSES = [straight_pose((64.0, 64.0), a, 60.0, 8.0) for a in (0, 45, 90)]


@pytest.fixture
def work(tmp_path):
    """A work folder whose annotations hold round_00 (3 frames, none saved yet)."""
    frames = write_frames(tmp_path / "frames", "vid", [draw(p) for p in POSES])
    exports = [
        rounds.ExportFrame("vid", 10 * i, i, frames / f"{i:06d}.png", "test") for i in range(3)
    ]
    work = tmp_path / "work"
    round_ = rounds.export_round(
        work / "annotations", 0, exports, "sample", None, lambda p: (128,) * 2
    )
    return work, round_


def refine_with(monkeypatch, work, fake_run) -> int:
    monkeypatch.setattr(cli, "run_pipeline", fake_run)
    return cli.main(["refine", "--workdir", str(work), "-q"])


def test_a_round_waiting_for_a_person_stops_refine_after_bringing_it_up_to_date(
    work, monkeypatch, capsys
):
    work, round_ = work
    passes = []

    def export_only(args, reg, targets, jobs=1, workers=None):
        passes.append(targets)
        return True, SimpleNamespace(waiting=[], ran=[], reused=[], stage_seconds={})

    # Not started: one pass (a video added, a frame rate given, frames saved since, show now),
    # then it stops and says what to open.
    assert refine_with(monkeypatch, work, export_only) == 0
    assert len(passes) == 1 and "export-round" in passes[0] and "export-queue" in passes[0]
    out = capsys.readouterr().out
    assert "round_00" in out and "not started" in out and "labelme" in out

    def must_not_run(*args, **kwargs):
        raise AssertionError("refine ran the pipeline while a round is being annotated")

    # Some files saved, others not: the round is a person's work in progress, nothing runs.
    frame = round_.frames[0]
    write_annotation(round_.folder / frame.json, frame.image, POSES[0], 128, 128)
    assert refine_with(monkeypatch, work, must_not_run) == 0
    assert "in progress" in capsys.readouterr().out


def test_a_finished_round_runs_one_pass_and_ends_where_export_queue_says(work, monkeypatch, capsys):
    work, round_ = work
    for frame, pose in zip(round_.frames, POSES, strict=True):
        write_annotation(round_.folder / frame.json, frame.image, pose, 128, 128)
    passes = []

    def one_pass(args, reg, targets, jobs=1, workers=None):
        passes.append(targets)
        record = work / "next_round" / "next_round.json"
        record.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(json.dumps({"exported": False, "why": "max_rounds is 0"}))
        # the import refused one of the saved files
        (work / "labels").mkdir(exist_ok=True)
        problem = {"file": "round_00/vid_0000010.json", "problem": "the two sides are swapped"}
        report = [{"round": "round_00", "problems": [problem]}]
        (work / "labels" / label_table.REPORT_FILE).write_text(json.dumps(report))
        return True, SimpleNamespace(waiting=[], ran=[], reused=[], stage_seconds={})

    assert refine_with(monkeypatch, work, one_pass) == 0
    assert len(passes) == 1 and "export-queue" in passes[0] and "ledger" in passes[0]
    out = capsys.readouterr().out
    assert "refinement finished: max_rounds is 0" in out and "done" in out
    # every file saved, but one refused: the person is told which and why
    assert "1 saved file(s) refused at import: fix, save, run again" in out
    assert "  round_00/vid_0000010.json: the two sides are swapped" in out


# --- export-queue --------------------------------------------------------------------------
def queue_context(tmp_path, queue: pd.DataFrame, rounds_: list[int], **params) -> Context:
    write_frames(tmp_path / "frames", "vid", [draw(p) for p in POSES])
    (tmp_path / "annotations").mkdir()  # export-round made it, with round_00 (not needed here)
    labels = write_labels(tmp_path / "labels", labels_table("vid", np.stack(POSES), rounds_))
    folder = tmp_path / "queue"
    folder.mkdir()
    queue.to_csv(folder / QUEUE_FILE, index=False)
    model = tmp_path / "keypoint_model"
    model.mkdir()
    (model / "model.json").write_text(json.dumps({"model": "abcd"}))
    out = tmp_path / "next_round"
    out.mkdir()
    return Context(
        stage="export-queue",
        params=export.QueueParams(**params),
        inputs={
            "queue": folder,
            "frames": tmp_path / "frames",
            "labels": labels,
            "keypoint_model": model,
            "annotations": tmp_path / "annotations",
        },
        outputs={"next_round": out},
        device="cpu",
        seed=0,
        show_progress=False,
    )


def queue_of(frames: list[int]) -> pd.DataFrame:
    rows = []
    for i in frames:
        predicted = POSES[i] + 1.5  # the keypoint model's guess, to be corrected
        coords = dict(zip(COORD_COLUMNS, predicted.ravel(), strict=True))
        rows.append({"video": "vid", "clip": "c0", "frame": i, "source_frame": 10 * i,
                     "signals": "pca", **coords})  # fmt: skip
    columns = ["video", "clip", "frame", "source_frame", "signals", *COORD_COLUMNS]
    return pd.DataFrame(rows, columns=columns)


def test_export_queue_writes_the_next_round_prefilled(tmp_path):
    ctx = queue_context(tmp_path, queue_of([1, 2]), [0, 0, 0])
    export.run_export_queue(ctx)
    record = json.loads((ctx.out / "next_round.json").read_text())
    assert record["exported"] and record["round"] == 1 and record["frames"] == 2
    (round_,) = rounds.read_rounds(tmp_path / "annotations")
    assert round_.number == 1 and [f.source_frame for f in round_.frames] == [10, 20]
    # Pre-filled with the predictions, and pending until a person saves it.
    kp = read_annotation(round_.folder / round_.frames[0].json).keypoints
    np.testing.assert_allclose(kp, POSES[1] + 1.5, atol=1e-3)
    assert all(round_.state(f) == "pending" for f in round_.frames)


def test_export_queue_says_why_no_round_is_written(tmp_path):
    ctx = queue_context(tmp_path / "a", queue_of([]), [0, 0, 0])
    export.run_export_queue(ctx)
    record = json.loads((ctx.out / "next_round.json").read_text())
    assert record["exported"] is False and "queue is empty" in record["why"]
    assert any("queue is empty" in w for w in ctx.warnings)
    ctx = queue_context(tmp_path / "b", queue_of([1]), [0, 0, 1], max_rounds=1)
    export.run_export_queue(ctx)
    record = json.loads((ctx.out / "next_round.json").read_text())
    assert record["exported"] is False and record["round"] == 2 and "max_rounds" in record["why"]
    assert rounds.read_rounds(tmp_path / "b" / "annotations") == []


@pytest.mark.parametrize("command", ["refine", "run"])
def test_a_second_command_on_one_annotations_folder_stops_naming_the_first(
    tmp_path, capsys, command
):
    """Two work folders sharing a lab's annotations folder: while one refine holds it, a
    refine or a run of the other stops before any work, one line naming the holder."""
    folder = tmp_path / "lab_annotations"
    holder = (
        "import sys, time; from pathlib import Path; from pipeline.workdir import holding\n"
        "with holding(Path(sys.argv[1]), 'dlpose refine of work/a'):\n"
        "    print('held', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", holder, str(folder)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "held"
        started = time.time()
        argv = [command, "--workdir", str(tmp_path / "b"), "--preset", "demo"]
        code = cli.main([*argv, "--set", f"inputs.annotations={folder}"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and time.time() - started < 30
        assert err == (
            f"dlpose: error: {folder} is in use by dlpose refine of work/a (process {proc.pid}): "
            "one command at a time writes into it; run again when that one has ended"
        )
        assert not (tmp_path / "b" / "videos").exists()  # nothing ran
    finally:
        proc.kill()
        proc.wait()
    assert [p.name for p in folder.iterdir()] == [".dlpose-lock"]  # nothing else written
