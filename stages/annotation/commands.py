"""`dlpose annotate` (status, export, import, the simulated annotator, the guide's picture) and
`dlpose clean`, which keeps every annotation round a person saved files in."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from pipeline import cli, registry
from pipeline.command import Command
from pipeline.errors import DlposeError, InputError
from stages.annotation.picture import write_picture
from stages.formats import rounds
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
        choices=["sample", "export", "import", "status", "simulate", "picture"],
        help="sample: choose round 0's frames; export: write round 0; import: read every "
        "round; status: what each round holds; simulate: the demo's simulated annotator fills "
        "the latest round; picture: draw the keypoint picture of annotations/README.md",
    )
    parser.add_argument("--out", type=Path, help="picture: the PNG to write")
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
