"""The whole demo on a tiny preset, through the CLI: simulate -> annotation rounds (the
simulated annotator) -> segmentation -> keypoints -> refinement -> ... -> synthesize; killed
and resumed; rerun with one param changed."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import tifffile

from pipeline.cli import main
from stages.formats.truth import load_truth

ROOT = Path(__file__).resolve().parents[1]

TINY_CONFIG = """
run: {seed: 3}
simulate: {larvae: 2, seconds: 50, size: [256, 256], nuisance: mild}
# a 64 px larva under mild nuisances: a still pair's mask changes by up to 0.028 of the body
# (0.01 at the demo's 384 px), a moving pair's by 0.09 or more
clips: {still_threshold: 0.03}
sample: {rate: 5, holdout_videos: &test [larva_01]}
# Mask R-CNN needs minutes to find a larva (tests/stages/test_segmentation.py trains one); the
# classical segmenter keeps this run to seconds, and every other stage is the real one.
train-segmenter: {method: classical}
crop: {size: [64, 32]}
train-keypoints:
  {backbone: hrnet_w18_small, crop_size: [64, 32], steps: 10, refine_steps: 5, batch_size: 8,
   epoch_steps: 5}
outliers: {queue_size: 4, holdout_videos: *test}
export-queue: {max_rounds: 2}
refine-baseline: {holdout_videos: *test}
windows: {step: 10, test_videos: *test}
train-path2pose:
  batch_size: 16
  epochs: 4  # the kill test stops it after its first epoch
  pose_hidden: 16
  pose_out: 16
  mix_hidden: 32
  mix_out: 16
  enc_d_model: 32
  enc_d_k: 8
  enc_d_v: 8
  enc_d_inner: 32
  enc_heads: 2
  enc_layers: 1
  dec_embed: 32
  dec_widths: [16, 8]
  dec_d_model: 16
  dec_d_k: 8
  dec_d_v: 8
  dec_d_inner: 16
  dec_heads: 2
  dec_t_hidden: 16
  head_hidden: 16
  disc_channels: [8, 16, 16, 16, 32]
synthesize: {n_pieces: 1, n_sequences: 2, n_animations: 1}
train-baselines: {models: [cnn], epochs: 1, variant_epochs: 1, hidden: 8, layers: 1}
evaluate:
  folds: 2
  classifier_epochs: 1
  classifier_channels: [4, 8, 8, 8, 8]
  n_pieces: 1
report: {n_labelled: 1, labelled_frames: 6, labelled_size: 64, animation_size: 64}
"""


def demo(config, work, *extra: str) -> int:
    """What `make demo` does (`dlpose demo`): the refinement rounds (the simulated annotator),
    then the rest, then the figures."""
    return main(
        ["demo", "--jobs", "2", "--config", str(config), "--workdir", str(work), "-q", *extra]
    )


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    config = root / "tiny.yaml"
    config.write_text(TINY_CONFIG)
    work = root / "work"
    started = time.monotonic()
    code = demo(config, work)
    (root / "elapsed_s").write_text(str(time.monotonic() - started))  # as the test saw it
    return code, config, work


def test_every_stage_runs_and_records_its_figures(demo_run):
    code, _, work = demo_run
    assert code == 0
    metrics = json.loads((work / "metrics.json").read_text())
    # the demo's own wall time, within the time the test saw it take
    assert 0 < metrics["demo.wall_s"] <= float((work.parent / "elapsed_s").read_text())
    made = {
        (m["stage"], m["item"])
        for m in map(json.loads, map(Path.read_text, work.rglob(".manifest.json")))
    }
    # every job it made, some several times (a round's retraining, re-estimation)
    assert metrics["demo.jobs_run"] > len(made) > 30
    # where its time went: every stage that made something, its jobs' seconds summed over the
    # passes (train-keypoints ran once per round: more than its last manifest says)
    stage_s = {k.removeprefix("demo.stage_s."): v for k, v in metrics.items() if "stage_s" in k}
    assert set(stage_s) == {stage for stage, _ in made}
    last = json.loads((work / "keypoint_model" / ".manifest.json").read_text())["seconds"]
    assert stage_s["train-keypoints"] > last > 0
    assert sum(stage_s.values()) > 0.5 * metrics["demo.wall_s"]
    for key in (
        "clips.boundary_error_frames",
        "annotation.frames_round0",
        "annotation.frames_round1",
        "annotation.frames_round2",
        "annotation.fraction_annotated",
        "annotation.label_nmpjpe",
        "segment.mask_iou",
        "segment.box_recall50",
        "segment.mask_iou.round0",  # each round's masks, kept over the passes
        "segment.mask_iou.round2",
        "pose.nmpjpe.round0",
        "pose.nmpjpe.round1",
        "pose.nmpjpe.round2",
        "pose.pck05.round2",
        "pose.swap_rate.round2",
        "pose.gross_rate.round2",
        "pose.nmpjpe_p95.round2",
        "refine.nmpjpe.round1.random",
        "refine.gross_rate.round1.random",
        "refine.gross_rate.round0",
        "smooth.nmpjpe_before",
        "smooth.nmpjpe_after",
        "dataset.windows_train",
        "dataset.windows_test",
        "path2pose.path_nmpjpe",
        "path2pose.path_cc",
        "eval.path2pose.accuracy",
        "eval.cnn.fdd",
    ):
        assert np.isfinite(metrics[key]), key
    # what the truth lets us check already on a 50 s video
    assert metrics["clips.boundary_error_frames"] <= 1
    # each refinement round is exported filled to outliers.queue_size; what imports is that,
    # less the files the import refused (the simulated annotator's slips it caught)
    report = {r["round"]: r for r in json.loads((work / "labels" / "report.json").read_text())}
    for r in (1, 2):
        assert report[f"round_0{r}"]["exported"] == 4
        imported = report[f"round_0{r}"]["exported"] - report[f"round_0{r}"]["rejected"]
        assert metrics[f"annotation.frames_round{r}"] == imported >= 3
    assert 0.009 < metrics["annotation.label_nmpjpe"] < 0.02
    ledger = (work / "ledger" / "ledger.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in ledger[1:]] == ["0", "1", "2"]
    train = np.load(work / "dataset" / "train.npy", allow_pickle=False)
    assert train.shape[1:] == (40, 22, 2) and len(train) == metrics["dataset.windows_train"]
    assert np.abs(train).max() <= 1.0
    # every pose was estimated from the pixels: the dataset's poses are the estimates'
    assert (work / "poses" / "larva_00" / "poses.csv").is_file()
    assert (work / "exports" / "smoothed.slp").is_file()
    assert "Tables 1 and 2" in (work / "report" / "index.html").read_text()


PRETRAIN_CONFIG = """
pretrain:
  {enabled: true, backbone: hrnet_w18_small, crop_size: [64, 32], frames: 16, sequences: 4,
   val_frames: 4, steps: 2, batch_size: 4, epoch_steps: 2, look_frames: 4,
   segmenter_backbone: resnet18, segmenter_input_size: 64, segmenter_crop: 48,
   segmenter_frames: 4, segmenter_steps: 2, segmenter_batch_size: 2}
pretrain-curve: {annotated: [0, 4], steps: 2, batch_size: 4, holdout_videos: [larva_01]}
pretrain-segmenter-curve:
  {annotated: [0, 2], steps: 1, batch_size: 2, crop: 48, holdout_videos: [larva_01]}
train-segmenter:
  {method: maskrcnn, backbone: resnet18, input_size: 64, crop: 48, steps: 2, refine_steps: 0,
   batch_size: 2, epoch_steps: 2, val_fraction: 0.5}
"""


def test_pretraining_on_a_finished_run_and_its_hand_over_to_train_keypoints(demo_run, tmp_path):
    """What `make pretrain-curve` does (a finished run's artifacts bound read-only into another
    work folder), at toy size: the look, the curves' figures, and round 0 of train-keypoints
    and of train-segmenter started from the pretrained weights."""
    code, config, work = demo_run
    assert code == 0
    extra = tmp_path / "pretrain.yaml"
    extra.write_text(PRETRAIN_CONFIG)
    bound = [f"inputs.{a}={work / a}" for a in ("frames", "clips", "crops", "truth", "labels")]
    args = ["--config", str(config), "--config", str(extra), "--workdir", str(tmp_path / "w")]
    args += [x for b in bound for x in ("--set", b)] + ["-q"]
    targets = ["pretrain-curve", "pretrain-segmenter-curve", "train-keypoints", "train-segmenter"]
    assert main(["run", *targets, *args]) == 0
    metrics = json.loads((tmp_path / "w" / "metrics.json").read_text())
    for key in ("annotated_0", "annotated_4"):
        assert np.isfinite(metrics[f"pretrain.nmpjpe.{key}"])
    assert np.isfinite(metrics["pretrain.nmpjpe_baseline.annotated_4"])
    assert 50 < metrics["pretrain.look.length_px"] < 80  # a 64 px larva in the 256 px frames
    seg_keys = ("mask_iou.annotated_0", "box_recall50.annotated_2", "mask_iou_baseline.annotated_2")
    for key in seg_keys:
        assert 0 <= metrics[f"pretrain.{key}"] <= 1
    for artifact in ("keypoint_model", "segmenter"):
        model = json.loads((tmp_path / "w" / artifact / "model.json").read_text())
        assert model["start"].startswith("pretrained:"), artifact


def real_folder(work: Path, out: Path, video: str = "larva_01", n: int = 12) -> np.ndarray:
    """A real-frames folder made of a simulated larva's stored frames and its true keypoints,
    as a lab hands its annotated frames over: a TIFF stack and a .npy."""
    table = pd.read_csv(work / "frames" / video / "frames.csv").iloc[:n]
    frames = [
        cv2.imread(str(work / "frames" / video / f), cv2.IMREAD_GRAYSCALE) for f in table["file"]
    ]
    truth = load_truth(work / "truth" / video)
    out.mkdir()
    tifffile.imwrite(out / "frames.tif", np.stack(frames), photometric="minisblack")
    points = truth.keypoints[table["source_frame"].to_numpy()]
    np.save(out / "keypoints.npy", points)
    return points


def test_real_frames_go_through_the_pose_path_of_every_round(demo_run, tmp_path, capsys):
    """score-real on a finished run's models, the frames bound as inputs.real_frames: the
    figures of every round and view; frames without keypoints scored as far as they can be;
    keypoints of other frames refused in one line naming the file."""
    code, config, work = demo_run
    assert code == 0
    real = tmp_path / "real"
    real_folder(work, real)
    models = [f"inputs.{a}={work / a}" for a in ("segmenter", "keypoint_model", "pretrained")]

    def score(folder: Path, workdir: Path) -> int:
        sets = [*models, f"inputs.real_frames={folder}"]
        args = ["run", "score-real", "--config", str(config), "--workdir", str(workdir), "-q"]
        return main([*args, *[x for s in sets for x in ("--set", s)]])

    assert score(real, tmp_path / "w") == 0
    metrics = json.loads((tmp_path / "w" / "metrics.json").read_text())
    assert metrics["real.frames"] == metrics["real.found"] == 12
    assert metrics["real.mask_iou"] > 0.6  # the classical segmenter on the simulator's frames
    for r in (0, 1, 2):
        assert (
            np.isfinite(metrics[f"real.nmpjpe.round{r}"])
            and 0 <= metrics[f"real.swap_rate.round{r}"] <= 1
        )
    for view in ("turn035", "turn090", "turn180", "turn270", "scale060", "scale030", "field250"):
        assert metrics[f"real.found.{view}"] == 12 and np.isfinite(metrics[f"real.nmpjpe.{view}"])
    out = tmp_path / "w" / "real_scores"
    assert np.load(out / "poses.npy").shape == (12, 22, 2) and (out / "real.png").is_file()
    assert set(pd.read_csv(out / "frames.csv")["model"]) == {"round0", "round1", "round2"}

    (real / "keypoints.npy").unlink()  # frames alone: what can be scored is
    capsys.readouterr()
    assert score(real, tmp_path / "w2") == 0
    metrics = json.loads((tmp_path / "w2" / "metrics.json").read_text())
    assert metrics["real.found"] == 12 and "real.mask_iou" not in metrics
    assert "no reference keypoints" in capsys.readouterr().err

    np.save(real / "keypoints.npy", np.zeros((5, 22, 2)))  # another count of frames
    capsys.readouterr()
    assert score(real, tmp_path / "w3") != 0
    captured = capsys.readouterr()
    err = captured.out + captured.err
    assert "keypoints.npy: keypoints of 5 frames for 12 frames" in err and "Traceback" not in err


def test_second_run_is_a_no_op(demo_run, capsys):
    code, config, work = demo_run
    assert code == 0
    before = json.loads((work / "metrics.json").read_text())
    capsys.readouterr()
    assert demo(config, work) == 0
    out = capsys.readouterr().out
    assert "> " not in out and "= report: up to date" in out
    assert "refinement finished" in out
    # the wall time stays that of the run that did the work
    assert "demo: every stage was up to date" in out
    assert json.loads((work / "metrics.json").read_text()) == before
    main(["status", "--config", str(config), "--workdir", str(work)])
    assert "stale" not in capsys.readouterr().out


def test_metrics_prints_the_headline_figures_then_says_how_many_more(demo_run, capsys):
    from fnmatch import fnmatch

    from stages.registry import HEADLINE

    code, config, work = demo_run
    assert code == 0
    capsys.readouterr()
    assert main(["metrics", "--config", str(config), "--workdir", str(work)]) == 0
    lines = capsys.readouterr().out.splitlines()
    keys = [line.split()[0] for line in lines[:-1]]
    figures = json.loads((work / "metrics.json").read_text())
    # every headline figure this run made, in HEADLINE's order, and nothing per-video
    expected = [k for pattern in HEADLINE for k in sorted(figures) if fnmatch(k, pattern)]
    assert keys == expected and "path2pose.path_cc" in keys
    assert (
        lines[-1] == f"({len(figures) - len(keys)} more figures: dlpose metrics --all shows them)"
    )


def test_the_figure_check_holds_the_run_to_every_bar(demo_run, capsys):
    from stages.registry import CHECKS, GOALS

    code, config, work = demo_run
    assert code == 0
    capsys.readouterr()
    # the tiny preset's models train for 10 steps: its poses miss the issues' bars
    assert main(["metrics", "--check", "--config", str(config), "--workdir", str(work)]) == 1
    lines = capsys.readouterr().out.splitlines()
    verdicts = [line.split()[:2] for line in lines if line.split()[0] in ("pass", "FAIL", "goal")]
    assert [name for _, name in verdicts] == [c.split()[0] for c in (*CHECKS, *GOALS)]
    assert ["FAIL", "pose.nmpjpe.round0"] in verdicts
    assert ["pass", "dataset.windows_train"] in verdicts
    assert any(
        line.startswith("goal  demo.wall_s <= 900") and line.endswith(": met") for line in lines
    )
    assert lines[-1].startswith("figure check: ") and "FAILED" in lines[-1]


def comparable(work, copied_from: Path | None = None) -> dict[str, object]:
    """Every result file of a run, with what must differ between two runs taken out: the work
    folder's own path (sources.csv names the videos' paths), the wall-clock timings the
    stages and the demo record (simulate.fps, the training history's seconds, demo.wall_s,
    demo.jobs_run: a resumed run's counts what it ran) and the times of day they
    write into text files (a round's `created`, say). A SLEAP file is compared by what it holds:
    sleap-io keeps a left/right symmetry as a set of two nodes, so the order it writes a pair in
    varies run to run; so is an NWB file, which holds the time it was made. `copied_from`: the
    folder `work` was copied from, whose path the copied files hold."""
    import csv
    import io
    import re

    import torch

    out: dict[str, object] = {}
    for path in sorted(work.rglob("*")):
        rel = path.relative_to(work)
        if not path.is_file() or any(p.startswith(".") for p in rel.parts):
            continue
        if path.suffix == ".pt":
            state = torch.load(path, weights_only=True)
            for row in state.get("history", []):
                row.pop("seconds", None)
            out[rel.as_posix()] = repr(state)  # tensors print their values
            continue
        if path.suffix == ".slp":
            out[rel.as_posix()] = slp_content(path)
            continue
        if path.suffix == ".nwb":
            out[rel.as_posix()] = nwb_content(path)
            continue
        data = path.read_bytes().replace(str(work).encode(), b"<work>")
        if copied_from is not None:
            data = data.replace(str(copied_from).encode(), b"<work>")
        if path.suffix in (".json", ".csv", ".md", ".txt", ".yaml"):
            data = re.sub(rb"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d", b"<time>", data)
        if rel.as_posix() == "metrics.json":
            figures = json.loads(data)
            figures.pop("simulate.fps", None)
            data = {k: v for k, v in figures.items() if not k.startswith("demo.")}
        elif rel.name == "history.csv":
            rows = list(csv.DictReader(io.StringIO(data.decode())))
            data = [{k: v for k, v in row.items() if k != "seconds"} for row in rows]
        out[rel.as_posix()] = data
    return out


def slp_content(path) -> tuple:
    import sleap_io as sio

    labels = sio.load_slp(str(path))
    (skeleton,) = labels.skeletons
    return (
        skeleton.node_names,
        [(e.source.name, e.destination.name) for e in skeleton.edges],
        sorted(sorted(n.name for n in s.nodes) for s in skeleton.symmetries),
        [(lf.video.filename.split("/")[-1], lf.frame_idx) for lf in labels.labeled_frames],
        labels.numpy(return_confidence=True).tobytes(),
    )


def nwb_content(path) -> list:
    """Each pose series of an NWB file: its name, points, confidences and times (or rate)."""
    from pynwb import NWBHDF5IO

    with NWBHDF5IO(str(path), "r") as io:
        nwb = io.read()
        out = []
        for module in nwb.processing.values():
            for interface in module.data_interfaces.values():
                for name, series in getattr(interface, "pose_estimation_series", {}).items():
                    times = series.timestamps
                    rate = repr((series.starting_time, series.rate))
                    out.append((
                        f"{module.name}/{interface.name}/{name}",
                        series.data[:].tobytes(),
                        series.confidence[:].tobytes(),
                        rate if times is None else times[:].tobytes(),
                    ))  # fmt: skip
        return sorted(out)


def test_the_dask_executor_gives_the_same_outputs(demo_run, dask_scheduler, tmp_path):
    code, config, work = demo_run
    assert code == 0
    dask_work = tmp_path / "work"
    on_dask = ["--set", "run.executor=dask", "--set", f"run.scheduler={dask_scheduler}"]
    assert demo(config, dask_work, *on_dask) == 0
    local, dask = comparable(work), comparable(dask_work)
    assert local.keys() == dask.keys()
    assert [name for name in local if local[name] != dask[name]] == []


#: Points in the middle of stages where the kill test stops the demo, in the order the demo
#: reaches them: a file or folder that exists only while that stage runs (the engine writes a
#: job's outputs into a .tmp-* folder and renames it into place when the job is done).
KILL_POINTS = (
    # the keypoint model's round 0, half trained: its history is written every 5 of 10 steps
    ".tmp-keypoint_model-*/history.csv",
    # one video's pose estimation (per-video jobs, in worker processes)
    "poses/.tmp-larva_0*",
    # Path2Pose after its first of 4 epochs
    ".tmp-path2pose-*/history.csv",
)


def test_killed_three_times_mid_stage_the_demo_completes_with_the_same_results(demo_run, tmp_path):
    """kill -9 of the demo's process group (its worker processes too) at three points, each
    rerun resuming it; the completed run equals the uninterrupted one. The kill waits for a
    stage's in-progress output to appear, not for a time."""
    code, config, reference = demo_run
    assert code == 0
    work = tmp_path / "work"
    # The simulator's videos as the uninterrupted run made them (up to date: same key), so the
    # test spends its time on the stages it kills, not on simulating them again.
    for artifact in ("videos", "truth"):
        shutil.copytree(reference / artifact, work / artifact)
    command = [sys.executable, "-m", "pipeline.cli", "demo", "--jobs", "2"]
    command += ["--config", str(config), "--workdir", str(work)]
    logs = []

    def start() -> subprocess.Popen:
        logs.append(tmp_path / f"run{len(logs)}.log")
        with logs[-1].open("w") as log:
            return subprocess.Popen(
                command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )

    for point in KILL_POINTS:
        proc = start()
        deadline = time.monotonic() + 600
        while not (found := list(work.glob(point))):
            assert proc.poll() is None, f"the demo ended before {point}: {logs[-1].read_text()}"
            assert time.monotonic() < deadline, f"no {point} after 10 minutes"
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        assert all(path.exists() for path in found), f"{point}: the stage ended before the kill"
    proc = start()
    assert proc.wait(timeout=600) == 0, logs[-1].read_text()
    assert "removed the partial output of an interrupted run" in logs[-1].read_text()
    assert not list(work.rglob(".tmp-*"))
    done, uninterrupted = comparable(work), comparable(reference)
    assert done.keys() == uninterrupted.keys()
    assert [name for name in done if done[name] != uninterrupted[name]] == []
    # the last run's figures say it resumed: fewer jobs than the uninterrupted run's
    figures = json.loads((work / "metrics.json").read_text())
    full = json.loads((reference / "metrics.json").read_text())
    assert 0 < figures["demo.jobs_run"] < full["demo.jobs_run"]
    # and it is no full run: the simulation it was given, and the killed runs' jobs, reused
    assert "demo.wall_s" not in figures and figures["demo.jobs_reused"] > 0


def test_a_frame_and_a_checkpoint_cut_short_are_named_and_made_again(demo_run, tmp_path, capsys):
    """Files damaged on disk after they were made: their stages say which file changed and
    run again, and the outputs are the uninterrupted run's."""
    code, config, reference = demo_run
    assert code == 0
    work = tmp_path / "work"
    shutil.copytree(reference, work, symlinks=True)
    frame = sorted((work / "frames" / "larva_00").glob("*.png"))[3]
    checkpoint = work / "keypoint_model" / "checkpoint.pt"
    for damaged in (frame, checkpoint):
        damaged.write_bytes(damaged.read_bytes()[: damaged.stat().st_size // 2])
    capsys.readouterr()
    assert main(["status", "--config", str(config), "--workdir", str(work)]) == 0
    out = capsys.readouterr().out
    assert f"larva_00 (its output changed since it was made: {frame.name} changed)" in out
    assert demo(config, work) == 0
    lines = capsys.readouterr().out.splitlines()
    assert (
        "> train-keypoints: running (its output changed since it was made: checkpoint.pt "
        "changed)" in lines
    )
    ran = {line[2:].split(":")[0] for line in lines if line.startswith("> ")}
    assert {"downsample[larva_00]", "train-keypoints"} <= ran
    # the frame made again has its bytes: nothing downstream of it runs again; a checkpoint
    # saved again differs in bytes (torch.save's serialization id), so the stages reading it
    # run again, and give what they gave
    assert not ran & {"clips[larva_00]", "segment[larva_00]", "crop[larva_00]"}
    done, uninterrupted = comparable(work, copied_from=reference), comparable(reference)
    assert [name for name in done if done[name] != uninterrupted[name]] == []


def test_one_param_changed_reruns_exactly_the_stages_downstream_of_it(demo_run, tmp_path, capsys):
    code, config, reference = demo_run
    assert code == 0
    work = tmp_path / "work"
    shutil.copytree(reference, work, symlinks=True)
    capsys.readouterr()
    assert demo(config, work, "--set", "smooth.sigma=0.6") == 0
    lines = capsys.readouterr().out.splitlines()
    ran = sorted(line[2:].split(":")[0] for line in lines if line.startswith("> "))
    assert ran == [
        "evaluate",
        "export-poses",
        "report",
        "score-smooth",
        "smooth[larva_00]",
        "smooth[larva_01]",
        "synthesize",
        "train-baselines",
        "train-path2pose",
        "windows",
    ]
    # a run that reused outputs does not take the demo's time: it says what it did, and the
    # full run's demo.wall_s stays
    figures = json.loads((work / "metrics.json").read_text())
    full = json.loads((reference / "metrics.json").read_text())
    assert figures["demo.wall_s"] == full["demo.wall_s"] and "demo.partial_wall_s" not in full
    assert figures["demo.jobs_run"] == len(ran) and figures["demo.jobs_reused"] > 20
    assert figures["demo.partial_wall_s"] > 0
    assert any(line.startswith(f"demo: {len(ran)} jobs in ") and "reused" in line for line in lines)
