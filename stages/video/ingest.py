"""Stage `ingest`: find the videos in a folder, probe and validate them, record them as `sources`.

A source is a container video (AVI/MP4/MKV/MOV), a multi-page TIFF stack, or a subfolder of
numbered images; its video id is the file (or folder) name without extension. Every entry of
the folder gets a row in sources.csv; the usable ones (status "ok") become the items that
per-video stages iterate over. A problem with one source (not a video, zero frames, no FPS and no
override, mixed frame sizes, a duplicate id) is a warning naming the file and its status; only
when no usable source remains is it an InputError.

Layout of `sources/`:
- sources.csv: video, path, fps, n_frames, width, height, codec, duration_s, fingerprint, status,
  plus kind, fps_exact ("30000/1001"), fps_from ("metadata" | "override"), can_skip, problem;
- items.json: the usable video ids;
- <video_id>/source.json: the same fields for one usable video.

Fingerprint (`fingerprint="quick"`, the default): sha256 over the file size and its first and
last MiB. Microscope videos are tens of GB, and hashing them whole would make every ingest read
all of them; any re-encode, trim or append changes the head, the tail or the size, which is what
the fingerprint must catch (downsample refuses a file whose fingerprint changed). For a folder
of images: every file's name and size, plus the first and last image in full. `"full"` hashes
every byte.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pandas as pd

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.video.sources import Params, SourceRecord, examine

COLUMNS = [
    "video",
    "path",
    "fps",
    "n_frames",
    "width",
    "height",
    "codec",
    "duration_s",
    "fingerprint",
    "status",
    "kind",
    "fps_exact",
    "fps_from",
    "can_skip",
    "problem",
]


def ingest_folder(folder: Path, params: Params) -> list[SourceRecord]:
    """A record per entry of the folder (dot-files ignored), sorted by name; duplicates flagged."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "the videos folder does not exist")
    entries = sorted(entry for entry in folder.iterdir() if not entry.name.startswith("."))
    if not entries:
        raise InputError(folder, "the videos folder is empty")
    if isinstance(params.fps_override, dict):
        known = {e.name for e in entries} | {e.name if e.is_dir() else e.stem for e in entries}
        unknown = [name for name in params.fps_override if name not in known]
        if unknown:
            raise InputError(
                folder,
                f"ingest.fps_override names {', '.join(map(repr, unknown))}, not in this folder "
                f"(its entries: {', '.join(e.name for e in entries)})",
            )
    records = []
    seen: dict[str, str] = {}
    for entry in entries:
        record = examine(entry, params)
        if record.status == "ok" and record.video in seen:
            record = SourceRecord(
                **asdict(record)
                | {"status": "duplicate_id", "problem": f"same video id as {seen[record.video]}"}
            )
        elif record.status == "ok":
            seen[record.video] = entry.name
        records.append(record)
    return records


def run(ctx: Context) -> None:
    params: Params = ctx.params
    folder = ctx.inputs["videos"]
    records = ingest_folder(folder, params)
    for record in records:
        if record.status != "ok":
            ctx.warn(f"{record.path}: skipped ({record.status}): {record.problem}")
    usable = [record for record in records if record.status == "ok"]
    if not usable:
        problems = "; ".join(f"{Path(r.path).name}: {r.problem}" for r in records)
        raise InputError(folder, f"no usable video ({problems})")
    out = ctx.out
    table = pd.DataFrame([asdict(record) for record in records], columns=COLUMNS)
    table.to_csv(out / "sources.csv", index=False)
    for record in usable:
        (out / record.video).mkdir()
        (out / record.video / "source.json").write_text(json.dumps(asdict(record), indent=1))
    ctx.set_items([record.video for record in usable])
    ctx.metric("ingest.videos", len(usable))
    ctx.metric("ingest.skipped", len(records) - len(usable))


STAGE = Stage(
    name="ingest",
    run=run,
    inputs=("videos",),
    outputs=("sources",),
    params=Params,
    scope="once",
    doc="find, probe and validate the videos; record them (metadata, FPS, fingerprint)",
)
