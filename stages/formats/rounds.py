"""Annotation rounds: the folders people annotate in labelme, what dlpose puts in them, and
how it tells a file a person saved from one it wrote itself.

An annotations folder (a source folder the user names with `inputs.annotations=DIR`; the
demo's is <workdir>/annotations) holds one folder per round:

    round_00/round.json                  what was exported, last written (see below)
    round_00/larva_00_0000450.png        the frame: <video>_<source frame, 7 digits>.png
    round_00/larva_00_0000450.json       its labelme file: empty, or pre-filled by a model
    round_01/...

Frames are named by (video, source frame), never by the kept-frame index, so a round stays
valid when the kept frames are renumbered. `round.json` lists every exported frame with the
sha256 of the labelme file as exported: a file whose content differs from that has been
*saved* (by a person in labelme, or by the demo's simulated annotator); an unchanged one is
*pending*. A round imported from another tool's labels (`dlpose annotate import-labels`)
records where they came from (`source`: file, format, its sha256, the skeleton map) and the hash
of the empty file each frame would have had, so its files count as saved from the start. A
whole round is written into a hidden folder beside it and renamed into place, so
an interrupted export never leaves a half round, and a round that holds a saved file is never
written again by any program.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from stages.common.skeleton import KEYPOINT_NAMES
from stages.formats.labelme import BODY_LABEL, SIMULATED_FLAG, write_annotation

ROUND_FILE = "round.json"
#: Image-level flag of exported files: a person who finds a pre-filled pose right as it is
#: ticks it in labelme, which saves the file (so it counts as annotated).
REVIEWED_FLAG = "reviewed"
_ROUND_DIR = re.compile(r"^round_(\d{2,})$")


def round_name(number: int) -> str:
    return f"round_{number:02d}"


def frame_stem(video: str, source_frame: int) -> str:
    return f"{video}_{int(source_frame):07d}"


@dataclass(frozen=True)
class RoundFrame:
    """One exported frame of a round (an entry of round.json)."""

    video: str
    source_frame: int
    frame: int  # the kept-frame index when it was exported (for people; identity is above)
    image: str  # file names inside the round folder
    json: str
    width: int
    height: int
    reason: str  # why it was chosen ("uniform, 1 in 30", "outlier: pc2, confidence", ...)
    prefill_sha256: str


@dataclass(frozen=True)
class Round:
    number: int
    folder: Path
    strategy: str
    model: str | None  # the model whose predictions pre-filled the files (None: empty files)
    created: str
    frames: tuple[RoundFrame, ...]
    source: dict | None = None  # imported labels: where they came from (None: labelme's)

    def state(self, frame: RoundFrame) -> str:
        """'saved', 'pending' (as exported) or 'missing' (the file was deleted)."""
        path = self.folder / frame.json
        if not path.is_file():
            return "missing"
        return "pending" if sha256(path) == frame.prefill_sha256 else "saved"

    def saved(self) -> list[RoundFrame]:
        return [f for f in self.frames if self.state(f) == "saved"]

    def saved_by_a_person(self) -> list[RoundFrame]:
        """Saved files that are not the simulated annotator's."""
        return [f for f in self.saved() if not _is_simulated(self.folder / f.json)]


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _is_simulated(path: Path) -> bool:
    try:
        flags = json.loads(path.read_text(encoding="utf-8")).get("flags") or {}
    except (OSError, ValueError, AttributeError):
        return False
    return bool(flags.get(SIMULATED_FLAG))


def round_folders(root: Path) -> list[tuple[int, Path]]:
    """(number, folder) of every round folder in an annotations folder, in order."""
    if not Path(root).is_dir():
        return []
    found = []
    for path in Path(root).iterdir():
        match = _ROUND_DIR.match(path.name)
        if match and path.is_dir():
            found.append((int(match.group(1)), path))
    return sorted(found)


def read_round(folder: Path) -> Round | None:
    """The round in `folder`, or None when it has no round.json (not exported by dlpose)."""
    path = Path(folder) / ROUND_FILE
    if not path.is_file():
        return None
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
        frames = tuple(RoundFrame(**f) for f in raw["frames"])
        return Round(
            number=int(raw["round"]),
            folder=Path(folder),
            strategy=str(raw["strategy"]),
            model=raw.get("model"),
            created=str(raw["created"]),
            frames=frames,
            source=raw.get("source"),
        )
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"not a round file written by dlpose: {exc}") from None


def read_rounds(root: Path) -> list[Round]:
    return [r for _, folder in round_folders(root) if (r := read_round(folder)) is not None]


def key_files(root: Path) -> list[Path]:
    """What of an annotations folder makes the stages reading it stale: the saved labelme files
    and the round.json of their rounds. What dlpose wrote itself and nobody touched (a new
    round, its pre-filled files) does not count: a person's work is the input."""
    files = []
    for round_ in read_rounds(root):
        saved = round_.saved()
        if saved:
            files += [round_.folder / ROUND_FILE, *(round_.folder / f.json for f in saved)]
    return files


def no_files(root: Path) -> list[Path]:
    """For a stage that needs the annotations folder's place but not its content."""
    return []


def labelme_command(folder: Path, labels_file: Path) -> str:
    """The command line that opens a round in labelme: only the 22 labels (in skeleton order),
    files saved as you go, images not copied into the files. labelme 5 needs flags for the last
    two that labelme 6 does by default (and no longer accepts)."""
    import labelme

    major = int(str(labelme.__version__).split(".")[0])
    if major < 6:
        flags = "--nodata --autosave --validatelabel exact --nosortlabels"
    else:
        flags = "--validate-label exact --no-sort-labels"
    return f"labelme {folder} --labels {labels_file} {flags}"


@dataclass(frozen=True)
class ExportFrame:
    """A frame to export: where its image is, and the pose to pre-fill (None: empty file)."""

    video: str
    source_frame: int
    frame: int
    image_path: Path
    reason: str
    prefill: np.ndarray | None = None


def export_round(
    root: Path,
    number: int,
    frames: list[ExportFrame],
    strategy: str,
    model: str | None,
    image_size,
    source: dict | None = None,
) -> Round:
    """Write round `number` into the annotations folder `root` and return it.

    A round folder that already holds a saved file is left as it is (and returned as it is);
    one that holds none (an earlier export nobody worked on yet) is replaced. `image_size`
    maps a frame's image path to its (width, height). `source`: the frames' poses are labels
    imported from the file it describes (saved files, not pre-fills).
    """
    root = Path(root)
    final = root / round_name(number)
    existing = read_round(final) if final.is_dir() else None
    if existing is not None and existing.saved():
        return existing
    tmp = root / f".{round_name(number)}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    entries = []
    description = (
        f"pre-filled by dlpose with the predictions of model {model}: correct them" if model else ""
    )
    for item in frames:
        stem = frame_stem(item.video, item.source_frame)
        image, label = f"{stem}.png", f"{stem}.json"
        shutil.copyfile(item.image_path, tmp / image)
        width, height = image_size(item.image_path)
        empty = np.full((22, 2), np.nan)
        prefill = empty if item.prefill is None else np.asarray(item.prefill)
        write_annotation(
            tmp / label,
            image,
            empty if source else prefill,
            width,
            height,
            description=description,
            flags={REVIEWED_FLAG: False},
        )
        exported_sha256 = sha256(tmp / label)
        if source:  # the labels over the empty file: saved, as a person's would be
            imported = f"labels imported by dlpose from {source['file']} ({source['format']})"
            write_annotation(tmp / label, image, prefill, width, height, description=imported)
        entries.append(
            RoundFrame(
                video=item.video,
                source_frame=int(item.source_frame),
                frame=int(item.frame),
                image=image,
                json=label,
                width=int(width),
                height=int(height),
                reason=item.reason,
                prefill_sha256=exported_sha256,
            )
        )
    record = {
        "round": number,
        "strategy": strategy,
        "model": model,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "frames": [asdict(e) for e in entries],
        **({"source": source} if source else {}),
    }
    if (
        existing is not None
        and existing.frames == tuple(entries)
        and (
            existing.strategy,
            existing.model,
        )
        == (strategy, model)
    ):
        shutil.rmtree(tmp)  # the same round again: leave the one in place untouched
        return existing
    (tmp / ROUND_FILE).write_text(json.dumps(record, indent=1))
    if final.exists():
        shutil.rmtree(final)  # an export nobody saved anything in (checked above)
    os.rename(tmp, final)
    return read_round(final)


LABELS_FILE = "labels.txt"  # the 22 labels, written beside the rounds for labelme --labels


def write_labels_file(root: Path) -> Path:
    """The 22 keypoint labels in skeleton order (and `body`), for `labelme --labels`."""
    path = Path(root) / LABELS_FILE
    text = "\n".join([*KEYPOINT_NAMES, BODY_LABEL]) + "\n"
    if not path.is_file() or path.read_text() != text:
        path.write_text(text)
    return path


# --- for people -------------------------------------------------------------------------
def status_lines(root: Path) -> list[str]:
    """Per round: frames exported, saved, pending; and how to open the next one."""
    if not Path(root).is_dir() or not round_folders(root):
        return [f"{root}: no round yet (run `dlpose run` or `dlpose annotate export`)"]
    lines = [f"{'round':<10} {'exported':>8} {'saved':>6} {'pending':>8} {'missing':>8}  state"]
    for _, folder in round_folders(root):
        round_ = read_round(folder)
        if round_ is None:
            lines.append(f"{folder.name:<10} not exported by dlpose (no round.json)")
            continue
        states = [round_.state(f) for f in round_.frames]
        saved, pending, missing = (states.count(s) for s in ("saved", "pending", "missing"))
        state = "not started" if not saved else ("in progress" if pending else "done")
        lines.append(
            f"{folder.name:<10} {len(states):>8} {saved:>6} {pending:>8} {missing:>8}  {state}"
        )
    last = read_rounds(root)[-1]
    if any(last.state(f) == "pending" for f in last.frames):
        lines.append("open it with: " + labelme_command(last.folder, Path(root) / LABELS_FILE))
    return lines
