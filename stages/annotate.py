"""Annotation rounds in the DAG: export the first round, import what people saved, and the
`dlpose annotate` and `dlpose clean` commands.

Stages:
- `export-round`: writes round_00 of the annotations folder from `sample`'s frames (empty
  labelme files: there is no model yet), unless a round holding saved files is there already.
  It is the one kind of stage that writes outside its output folder, into the folder people
  work in, and only as stages/rounds.py allows: a whole round at once, never into a round that
  holds a saved file. Its output folder keeps a copy of round.json and the labelme command.
- `import-annotations`: reads every saved labelme file of every round, checks it, and writes
  the annotation table (stages/labels.py), with a report per round (exported, saved,
  imported, rejected and why, pending). A bad file is named with its problem and left out;
  the others are imported. It goes stale only when a round.json or a saved file changes.
- `score-annotations` (demo): the imported labels against the simulator's truth.

The annotations folder is the source artifact `annotations` (the registry's SOURCES): by
default <workdir>/annotations, or the folder `inputs.annotations` names. Nothing here deletes
or overwrites a file a person saved; `dlpose clean` (make clean) keeps every round holding one.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline.command import Command
from pipeline.errors import DlposeError, InputError
from pipeline.stage import Context, Stage
from stages import labels as label_table
from stages import rounds
from stages.labelme_format import read_annotation, write_annotation
from stages.posetable import COORD_COLUMNS
from stages.sample import FILE_NAME as SAMPLES_FILE
from stages.sample import videos_of
from stages.simulation.annotator import DESCRIPTION, AnnotatorSettings, click
from stages.skeleton import KEYPOINT_NAMES, N_KEYPOINTS, nmpjpe

REPORT_FILE = "report.json"
LABELS_FILE = "labels.txt"  # the 22 labels, written beside the rounds for labelme --labels
SLIPS_FILE = "simulated_slips.csv"  # what the simulated annotator got wrong, per round
SWAPPED = "the two sides are swapped"


# --- export -------------------------------------------------------------------------------
def write_labels_file(root: Path) -> Path:
    """The 22 keypoint labels in skeleton order (and `body`), for `labelme --labels`."""
    from stages.labelme_format import BODY_LABEL

    path = Path(root) / LABELS_FILE
    text = "\n".join([*KEYPOINT_NAMES, BODY_LABEL]) + "\n"
    if not path.is_file() or path.read_text() != text:
        path.write_text(text)
    return path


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
    labels_path = write_labels_file(root)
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
    from stages.outliers import QUEUE_FILE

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
        labels_path = write_labels_file(root)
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


# --- import -------------------------------------------------------------------------------
def contour_orientation(kp: np.ndarray) -> float:
    """Signed area of the contour through the clicked keypoints in skeleton order, in image
    coordinates (x right, y down): positive when side A follows the tail clockwise on screen,
    as annotations/README.md asks; 0 when fewer than three points were clicked."""
    points = kp[np.isfinite(kp).all(axis=1)]
    if len(points) < 3:
        return 0.0
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def check_annotation(
    path: Path, frame: rounds.RoundFrame, folder: Path
) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """Read one saved labelme file of a round and check it against its frame; returns
    (keypoints, polygon, simulated) or raises InputError naming the file and the problem."""
    ann = read_annotation(path)
    image_path = Path(ann.image_path.replace("\\", "/"))
    target = (folder / image_path).resolve()
    if image_path.is_absolute() or folder.resolve() not in target.parents:
        raise InputError(
            path,
            f"imagePath {ann.image_path!r} points outside the round folder (not followed); "
            f"this file belongs to {frame.image}",
        )
    if target.name != frame.image:
        raise InputError(
            path, f"imagePath {ann.image_path!r} is not this file's frame {frame.image!r}"
        )
    if (ann.width, ann.height) != (frame.width, frame.height):
        raise InputError(
            path,
            f"imageWidth x imageHeight {ann.width} x {ann.height} do not match the image "
            f"({frame.width} x {frame.height})",
        )
    kp = ann.keypoints
    outside = np.isfinite(kp).all(axis=1) & (
        (kp[:, 0] < 0) | (kp[:, 0] > frame.width) | (kp[:, 1] < 0) | (kp[:, 1] > frame.height)
    )
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise InputError(
            path,
            f"point {KEYPOINT_NAMES[i]!r} at ({kp[i, 0]:.1f}, {kp[i, 1]:.1f}) lies outside "
            f"the {frame.width} x {frame.height} image",
        )
    if contour_orientation(kp) < 0:
        raise InputError(
            path,
            f"{SWAPPED}: side_a_01..side_a_10 must follow the tail clockwise on screen "
            "(annotations/README.md); swap the side_a and side_b labels and save again",
        )
    return kp, ann.polygon, ann.simulated


@dataclass
class RoundReport:
    round: str
    state: str  # not exported by dlpose | not started | in progress | done
    exported: int = 0
    saved: int = 0
    imported: int = 0
    rejected: int = 0
    pending: int = 0
    missing: int = 0
    problems: list[dict] | None = None  # {"file": round_NN/x.json, "problem": why it was left out}

    def reject(self, path: Path, problem: str) -> None:
        self.problems.append({"file": f"{path.parent.name}/{path.name}", "problem": problem})
        self.rejected += 1


def import_rounds(
    root: Path, frames_root: Path, earlier: pd.DataFrame | None
) -> tuple[pd.DataFrame, list[RoundReport]]:
    """The annotation table of every saved file of every round, and a report per round.
    `earlier`: the table of the previous import, whose times of import are kept."""
    first_seen = {}
    if earlier is not None:
        first_seen = dict(
            zip(
                zip(earlier["file"], earlier["file_sha256"], strict=True),
                earlier["imported_at"],
                strict=True,
            )
        )
    now = time.strftime("%Y-%m-%dT%H:%M:%S")
    kept: dict[str, dict[int, int]] = {}
    rows, reports = [], []
    for number, folder in rounds.round_folders(root):
        try:
            round_ = rounds.read_round(folder)
        except InputError as exc:
            reports.append(
                RoundReport(
                    folder.name,
                    "unreadable round.json",
                    problems=[
                        {"file": f"{folder.name}/{rounds.ROUND_FILE}", "problem": exc.problem}
                    ],
                )
            )
            continue
        if round_ is None:
            reports.append(RoundReport(folder.name, "not exported by dlpose (no round.json)"))
            continue
        report = RoundReport(folder.name, "", exported=len(round_.frames), problems=[])
        listed = {f.json for f in round_.frames}
        for stray in sorted(folder.glob("*.json")):
            if stray.name not in listed and stray.name != rounds.ROUND_FILE:
                report.reject(stray, f"not a frame of this round (not in {rounds.ROUND_FILE})")
        for frame in round_.frames:
            state = round_.state(frame)
            if state == "pending":
                report.pending += 1
                continue
            if state == "missing":
                report.missing += 1
                continue
            report.saved += 1
            path = folder / frame.json
            try:
                if frame.video not in kept:
                    kept[frame.video] = _kept_frames(frames_root, frame.video)
                if frame.source_frame not in kept[frame.video]:
                    raise InputError(
                        path,
                        f"its frame (video {frame.video}, source frame {frame.source_frame}) is "
                        "not among the kept frames: the videos changed since this round was made",
                    )
                kp, polygon, simulated = check_annotation(path, frame, folder)
            except InputError as exc:
                report.reject(path, exc.problem)
                continue
            sha = rounds.sha256(path)
            relative = f"{folder.name}/{frame.json}"
            row = {
                "video": frame.video,
                "source_frame": frame.source_frame,
                "frame": kept[frame.video][frame.source_frame],
                "round": number,
                **dict(zip(COORD_COLUMNS, kp.reshape(-1).astype(np.float32), strict=True)),
                "polygon": json.dumps(polygon.round(3).tolist()) if polygon is not None else "",
                "annotator": "simulated" if simulated else "person",
                "file": relative,
                "file_sha256": sha,
                "imported_at": first_seen.get((relative, sha), now),
                "superseded": 0,
            }
            rows.append(row)
            report.imported += 1
        report.state = (
            "not started" if report.saved == 0 else ("in progress" if report.pending else "done")
        )
        reports.append(report)
    table = pd.DataFrame(rows) if rows else label_table.empty()
    return label_table.mark_superseded(table), reports


def _kept_frames(frames_root: Path, video: str) -> dict[int, int]:
    """source frame -> kept frame index, for one video."""
    path = frames_root / video / "frames.csv"
    if not path.is_file():
        return {}
    table = pd.read_csv(path)
    return dict(zip(table["source_frame"].astype(int), table["frame"].astype(int), strict=True))


def kept_frame_count(frames_root: Path) -> int:
    total = 0
    for video in videos_of(frames_root):
        path = frames_root / video / "frames.csv"
        if path.is_file():
            total += len(pd.read_csv(path))
    return total


def run_import(ctx: Context) -> None:
    root, frames_root = ctx.inputs["annotations"], ctx.inputs["frames"]
    previous = ctx.previous.get("labels")
    earlier = label_table.read(previous) if previous is not None else None
    table, reports = import_rounds(root, frames_root, earlier)
    label_table.write(table, ctx.out / label_table.FILE_NAME)
    (ctx.out / REPORT_FILE).write_text(json.dumps([r.__dict__ for r in reports], indent=1))
    for report in reports:
        for problem in report.problems or []:
            ctx.warn(f"{root / problem['file']}: {problem['problem']}")
        number = report.round.removeprefix("round_")
        if number.isdigit():
            ctx.metric(f"annotation.frames_round{int(number)}", report.imported)
    annotated = len(table.drop_duplicates(["video", "source_frame"]))
    kept = kept_frame_count(frames_root)
    ctx.metric("annotation.frames", annotated)
    if kept:
        ctx.metric("annotation.fraction_annotated", annotated / kept)


# --- the demo's check of the labels ----------------------------------------------------------
def run_score(ctx: Context) -> None:
    """The imported labels against the truth: label NMPJPE (all, and on frames without a slip)
    and whether import caught exactly the side swaps the simulated annotator reported."""
    from stages.simulate import load_truth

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


# --- the simulated annotator (demo) ----------------------------------------------------------
def simulated_slips(root: Path) -> pd.DataFrame:
    """Every round's simulated_slips.csv: round, file (round_NN/x.json), kind, keypoints."""
    parts = [
        pd.read_csv(folder / SLIPS_FILE, dtype={"file": str, "kind": str, "keypoints": str})
        for _, folder in rounds.round_folders(root)
        if (folder / SLIPS_FILE).is_file()
    ]
    return (
        pd.concat(parts, ignore_index=True)
        if parts
        else pd.DataFrame(columns=["round", "file", "kind", "keypoints"])
    )


def simulate_round(
    round_: rounds.Round,
    truth_root: Path,
    seed: int,
    settings: AnnotatorSettings | None = None,
) -> int:
    """Annotate the pending frames of a round as the simulated person: labelme files from the
    truth with click noise and slips (flagged simulated), and the slips in simulated_slips.csv.
    Each frame draws from its own random stream, so an interrupted round finishes the same.
    Returns the number of files written; refuses a round holding a person's files."""
    from stages.simulate import load_truth

    people = round_.saved_by_a_person()
    if people:
        raise DlposeError(
            f"{round_.folder}: holds {len(people)} file(s) a person saved; the simulated "
            "annotator leaves it alone"
        )
    truths: dict = {}
    written, slips = 0, []
    for frame in round_.frames:
        if frame.video not in truths:
            truths[frame.video] = load_truth(truth_root / frame.video)
        truth = truths[frame.video].keypoints[frame.source_frame]
        code = [seed, round_.number, frame.source_frame, *map(ord, frame.video)]
        rng = np.random.default_rng(code)
        clicked, made = click(
            truth, (frame.width, frame.height), rng, settings or AnnotatorSettings()
        )
        relative = f"{round_.folder.name}/{frame.json}"
        slips += [(round_.number, relative, kind, " ".join(map(str, k))) for kind, k in made]
        if round_.state(frame) == "pending":
            write_annotation(
                round_.folder / frame.json,
                frame.image,
                clicked,
                frame.width,
                frame.height,
                simulated=True,
                description=DESCRIPTION,
                flags={rounds.REVIEWED_FLAG: True},
            )
            written += 1
    table = pd.DataFrame(slips, columns=["round", "file", "kind", "keypoints"])
    table.to_csv(round_.folder / SLIPS_FILE, index=False)
    return written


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
IMPORT_STAGE = Stage(
    name="import-annotations",
    run=run_import,
    inputs=("annotations", "frames"),
    outputs=("labels",),
    key_files={"annotations": rounds.key_files},
    doc="read and check every saved labelme file of every round: the annotation table",
)
SCORE_STAGE = Stage(
    name="score-annotations",
    run=run_score,
    inputs=("labels", "truth", "annotations"),
    outputs=("annotation_scores",),
    key_files={"annotations": rounds.key_files},
    doc="demo: the imported labels against the simulator's truth",
)


# --- commands -----------------------------------------------------------------------------
def status_lines(root: Path) -> list[str]:
    """Per round: frames exported, saved, pending; and how to open the next one."""
    if not Path(root).is_dir() or not rounds.round_folders(root):
        return [f"{root}: no round yet (run `dlpose run` or `dlpose annotate export`)"]
    lines = [f"{'round':<10} {'exported':>8} {'saved':>6} {'pending':>8} {'missing':>8}  state"]
    for _, folder in rounds.round_folders(root):
        round_ = rounds.read_round(folder)
        if round_ is None:
            lines.append(f"{folder.name:<10} not exported by dlpose (no round.json)")
            continue
        states = [round_.state(f) for f in round_.frames]
        saved, pending, missing = (states.count(s) for s in ("saved", "pending", "missing"))
        state = "not started" if not saved else ("in progress" if pending else "done")
        lines.append(
            f"{folder.name:<10} {len(states):>8} {saved:>6} {pending:>8} {missing:>8}  {state}"
        )
    last = rounds.read_rounds(root)[-1]
    if any(last.state(f) == "pending" for f in last.frames):
        lines.append(
            "open it with: " + rounds.labelme_command(last.folder, Path(root) / LABELS_FILE)
        )
    return lines


def rejected_lines(workdir: Path) -> list[str]:
    """The saved files the last import refused, each with what is wrong: a round whose files
    are all saved is not done until these are fixed."""
    report = Path(workdir) / "labels" / REPORT_FILE
    if not report.is_file():
        return []
    problems = [p for r in json.loads(report.read_text()) for p in r["problems"] or []]
    if not problems:
        return []
    head = f"{len(problems)} saved file(s) refused at import: fix, save, run again"
    return [head] + [f"  {p['file']}: {p['problem']}" for p in problems]


def _annotations_folder(args) -> Path:
    from pipeline import registry
    from pipeline.cli import resolve_config

    return resolve_config(args, registry.load()).inputs["annotations"]


def _import_report(args) -> list[str]:
    report = Path(args.workdir) / "labels" / REPORT_FILE
    if not report.is_file():
        return []
    lines = []
    for r in json.loads(report.read_text()):
        lines.append(
            f"{r['round']}: {r['state']}; {r['imported']} imported, {r['rejected']} rejected, "
            f"{r['pending']} pending"
        )
        lines += [f"  rejected {p['file']}: {p['problem']}" for p in r["problems"] or []]
    return lines


def _configure_annotate(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_common_arguments

    parser.add_argument(
        "action",
        choices=["sample", "export", "import", "status", "simulate", "picture"],
        help="sample: choose round 0's frames; export: write round 0; import: read every "
        "round; status: what each round holds; simulate: the demo's simulated annotator fills "
        "the latest round; picture: draw the keypoint picture of annotations/README.md",
    )
    parser.add_argument("--out", type=Path, help="picture: the PNG to write")
    add_common_arguments(parser)


def _annotate(args: argparse.Namespace) -> int:
    from pipeline import registry
    from pipeline.cli import run_pipeline

    if args.action == "picture":
        from stages.annotation_picture import write_picture

        out = args.out or Path("annotations") / "keypoints.png"
        print(f"wrote {write_picture(out)}")
        return 0
    root = _annotations_folder(args)
    if args.action == "status":
        print("\n".join(status_lines(root)))
        return 0
    if args.action == "simulate":
        return _simulate_latest(args, root)
    target = {"sample": "sample", "export": "export-round", "import": "import-annotations"}
    ok, _ = run_pipeline(args, registry.load(), [target[args.action]])
    if args.action == "sample" and ok:
        print((Path(args.workdir) / "samples" / SAMPLES_FILE).read_text())
    if args.action == "import":
        print("\n".join(_import_report(args)))
    if args.action == "export":
        print("\n".join(status_lines(root)))
    return 0 if ok else 1


def _simulate_latest(args, root: Path) -> int:
    from pipeline import registry
    from pipeline.cli import resolve_config

    config = resolve_config(args, registry.load())
    existing = rounds.read_rounds(root)
    if not existing:
        raise DlposeError(f"{root}: no round to annotate yet (run `dlpose annotate export`)")
    truth = Path(args.workdir) / "truth"
    if "truth" in config.inputs or not truth.is_dir():
        raise DlposeError(f"{truth}: the simulated annotator needs the simulator's truth")
    written = simulate_round(existing[-1], truth, config.run.seed)
    print(f"{existing[-1].folder}: the simulated annotator wrote {written} file(s)")
    return 0


def _configure_clean(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("folders", nargs="*", type=Path, default=[Path("work")])


def clean(folder: Path) -> tuple[list[Path], list[Path]]:
    """Delete what dlpose generated under `folder` but every annotation round holding a file a
    person saved (whole, with its images and round.json). Returns (removed, kept)."""
    folder = Path(folder)
    if not folder.exists():
        return [], []
    keep: set[Path] = set()
    for round_file in folder.rglob(rounds.ROUND_FILE):
        try:
            round_ = rounds.read_round(round_file.parent)
        except InputError:
            round_ = None
        if round_ is None or round_.saved_by_a_person():
            keep.add(round_file.parent.resolve())  # a person's work (or not ours to judge)
    removed = []

    def sweep(path: Path) -> bool:
        """Remove `path` unless it is or holds a kept round; True if it was removed."""
        resolved = path.resolve()
        if resolved in keep:
            return False
        if (
            path.is_dir()
            and not path.is_symlink()
            and any(k.is_relative_to(resolved) for k in keep)
        ):
            for child in list(path.iterdir()):
                sweep(child)
            return False
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
        removed.append(path)
        return True

    sweep(folder)
    return removed, sorted(keep)


def _clean(args: argparse.Namespace) -> int:
    for folder in args.folders:
        _, kept = clean(folder)
        for path in kept:
            print(f"kept {path}: it holds annotations a person saved")
        print(f"cleaned {folder}" if kept else f"removed {folder}")
    return 0


ANNOTATE_COMMAND = Command(
    name="annotate",
    help="annotation rounds: sample | export | import | status | simulate | picture",
    configure=_configure_annotate,
    run=_annotate,
)
CLEAN_COMMAND = Command(
    name="clean",
    help="delete generated data (work/), keeping every annotation round a person saved files in",
    configure=_configure_clean,
    run=_clean,
)
