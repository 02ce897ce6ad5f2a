"""`dlpose annotate` (status, export, import, the simulated annotator, the guide's picture, other
tools' labels in and out) and `dlpose clean`, which keeps every annotation round a person saved
files in."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from pipeline import cli, registry
from pipeline.command import Command
from pipeline.errors import DlposeError, InputError
from pipeline.workdir import Workdir, holding
from stages.annotation.import_labels import check_labels, import_labels
from stages.annotation.picture import write_picture
from stages.formats import label_files, rounds
from stages.formats import labels as label_table
from stages.formats.labelme import read_annotation
from stages.formats.labels import REPORT_FILE
from stages.formats.rounds import status_lines
from stages.formats.samples import FILE_NAME as SAMPLES_FILE
from stages.simulation.annotator import (
    simulate_round,
)


def _annotations_folder(args) -> Path:
    return cli.resolve_config(args, registry.load()).inputs["annotations"]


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
    parser.add_argument(
        "action",
        choices=[
            "sample",
            "export",
            "import",
            "status",
            "simulate",
            "picture",
            "import-labels",
            "export-labels",
        ],
        help="sample: choose round 0's frames; export: write round 0; import: read every "
        "round; status: what each round holds; simulate: the demo's simulated annotator fills "
        "the latest round; picture: draw the keypoint picture of annotations/README.md; "
        "import-labels FILE: another tool's labels (SLEAP, DeepLabCut, COCO) as the next round; "
        "export-labels --format F --out FILE: the annotations in another tool's format",
    )
    parser.add_argument("file", nargs="?", type=Path, help="import-labels: the label file")
    parser.add_argument(
        "--format",
        choices=list(label_files.FORMATS),
        help="import-labels: the file's format (default: by its suffix); export-labels: the "
        "format to write",
    )
    parser.add_argument(
        "--skeleton-map",
        type=Path,
        metavar="MAP.yaml",
        help="import-labels: which node of the file's skeleton is which keypoint (lines "
        "'keypoint: node'); not needed when the nodes carry dlpose's names",
    )
    parser.add_argument(
        "--round",
        type=int,
        dest="round_number",
        help="export-labels: only this round's annotations (default: the latest of each frame)",
    )
    parser.add_argument(
        "--out", type=Path, help="picture: the PNG to write; export-labels: the file to write"
    )
    cli.add_common_arguments(parser)


def _annotate(args: argparse.Namespace) -> int:
    if args.action == "picture":
        out = args.out or Path("annotations") / "keypoints.png"
        print(f"wrote {write_picture(out)}")
        return 0
    root = _annotations_folder(args)
    if args.action == "status":
        print("\n".join(status_lines(root)))
        return 0
    if args.action == "simulate":
        return _simulate_latest(args, root)
    if args.action == "import-labels":
        return _import_labels(args, root)
    if args.action == "export-labels":
        return _export_labels(args)
    target = {"sample": "sample", "export": "export-round", "import": "import-annotations"}
    ok, _ = cli.run_pipeline(args, registry.load(), [target[args.action]])
    if args.action == "sample" and ok:
        print((Path(args.workdir) / "samples" / SAMPLES_FILE).read_text())
    if args.action == "import":
        print("\n".join(_import_report(args)))
    if args.action == "export":
        print("\n".join(status_lines(root)))
    return 0 if ok else 1


def _simulate_latest(args, root: Path) -> int:
    config = cli.resolve_config(args, registry.load())
    existing = rounds.read_rounds(root)
    if not existing:
        raise DlposeError(f"{root}: no round to annotate yet (run `dlpose annotate export`)")
    truth = Path(args.workdir) / "truth"
    if "truth" in config.inputs or not truth.is_dir():
        raise DlposeError(f"{truth}: the simulated annotator needs the simulator's truth")
    written = simulate_round(existing[-1], truth, config.run.seed)
    print(f"{existing[-1].folder}: the simulated annotator wrote {written} file(s)")
    return 0


def _import_labels(args, root: Path) -> int:
    if args.file is None:
        raise DlposeError("import-labels needs the label file: dlpose annotate import-labels FILE")
    check_labels(args.file, args.format, args.skeleton_map)  # before any work
    reg = registry.load()
    ok, _ = cli.run_pipeline(args, reg, ["downsample"])  # the kept frames the labels must be
    if not ok:
        return 1
    frames_root = Workdir(args.workdir).artifact("frames", cli.resolve_config(args, reg).inputs)
    with holding(root, f"dlpose annotate import-labels of {args.workdir}"):
        round_, refused = import_labels(
            args.file, args.format, args.skeleton_map, root, frames_root
        )
    print(
        f"{round_.folder}: {len(round_.frames)} labelled frame(s) of {args.file} "
        f"({round_.source['format']}), as labelme files"
    )
    for line in refused:
        print(f"  refused {line}")
    partial = [f for f in round_.frames if not _complete(round_.folder / f.json)]
    if partial:
        print(
            f"{len(partial)} of the {len(round_.frames)} frames lack some of the 22 keypoints: "
            "the models train on complete outlines only; add the missing points in labelme: "
            + rounds.labelme_command(round_.folder, rounds.write_labels_file(root))
        )
    ok, _ = cli.run_pipeline(args, reg, ["import-annotations"])  # checks them as any round
    print("\n".join(_import_report(args)))
    return 0 if ok else 1


def _complete(path: Path) -> bool:
    return bool(np.isfinite(read_annotation(path).keypoints).all())


def _export_labels(args) -> int:
    if args.format is None or args.out is None:
        raise DlposeError("export-labels needs --format and --out FILE")
    reg = registry.load()
    ok, _ = cli.run_pipeline(args, reg, ["import-annotations"])
    if not ok:
        return 1
    config = cli.resolve_config(args, reg)
    workdir = Workdir(args.workdir)
    table = label_table.read(workdir.artifact("labels", config.inputs))
    if args.round_number is None:
        rows = label_table.current(table)
    else:
        rows = table[table["round"] == args.round_number].reset_index(drop=True)
    if rows.empty:
        which = "" if args.round_number is None else f" of round {args.round_number}"
        raise DlposeError(f"{workdir.root}: no imported annotation{which} to export")
    frames_root = workdir.artifact("frames", config.inputs)
    images = label_table.frame_files(rows, frames_root)
    poses = [
        label_files.FramePose(
            row.video, int(row.source_frame), label_table.row_keypoints(row), image=image
        )
        for (_, row), image in zip(rows.iterrows(), images, strict=True)
    ]
    videos = label_files.source_videos(
        workdir.artifact("sources", config.inputs), frames_root, sorted(set(rows["video"]))
    )
    for path in label_files.write(poses, videos, args.out, args.format):
        print(f"wrote {path}")
    print(f"{len(poses)} annotated frame(s) as {label_files.FORMATS[args.format]}")
    return 0


def _configure_clean(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("folders", nargs="*", type=Path, default=[Path("work")])


def _clean(args: argparse.Namespace) -> int:
    for folder in args.folders:
        _, kept = clean(folder)
        for path in kept:
            print(f"kept {path}: it holds annotations a person saved")
        print(f"cleaned {folder}" if kept else f"removed {folder}")
    return 0


ANNOTATE_COMMAND = Command(
    name="annotate",
    help="annotation rounds: sample | export | import | status | simulate | picture | "
    "import-labels | export-labels",
    configure=_configure_annotate,
    run=_annotate,
)


CLEAN_COMMAND = Command(
    name="clean",
    help="delete generated data (work/), keeping every annotation round a person saved files in",
    configure=_configure_clean,
    run=_clean,
)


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
