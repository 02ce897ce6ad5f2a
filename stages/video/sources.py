"""The `sources` record of a video: what probing it finds (frame rate, size, frames) and its
fingerprint, so that a changed file is noticed."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Literal

from stages.common.video_io import (
    CONTAINER_EXTENSIONS,
    TIFF_EXTENSIONS,
    VideoInfo,
    VideoProblem,
    numbered_images,
    probe,
)

_CHUNK = 1 << 20  # bytes hashed at each end of a file by the quick fingerprint


@dataclass(frozen=True)
class Params:
    # The frame rate of the sources, over their metadata (wrong container metadata; image
    # folders and TIFFs without ImageJ metadata have none): a number for every source, or per
    # source a mapping of its file name or video id to its rate ({dish_b.tif: 100}; the sources
    # it does not name keep their metadata's). None: the metadata's.
    fps_override: float | dict[str, float] | None = None
    extensions: tuple[str, ...] = CONTAINER_EXTENSIONS + TIFF_EXTENSIONS
    fingerprint: Literal["quick", "full"] = "quick"

    def __post_init__(self):
        if isinstance(self.fps_override, dict):
            for name, fps in self.fps_override.items():
                if not fps > 0:
                    raise ValueError(f"ingest.fps_override[{name!r}] must be > 0, got {fps}")
        elif self.fps_override is not None and not self.fps_override > 0:
            raise ValueError(f"ingest.fps_override must be > 0 or None, got {self.fps_override}")
        for extension in self.extensions:
            if not extension.startswith("."):
                raise ValueError(f"ingest.extensions must start with '.', got {extension!r}")


@dataclass(frozen=True)
class SourceRecord:
    video: str
    path: str
    fps: float | None
    n_frames: int | None
    width: int | None
    height: int | None
    codec: str | None
    duration_s: float | None
    fingerprint: str | None
    status: str  # "ok" or the problem's code (not_a_video, no_frames, no_fps, mixed_sizes, ...)
    kind: str | None
    fps_exact: str | None
    fps_from: str | None
    can_skip: bool | None
    problem: str | None


def fingerprint(path: Path, mode: Literal["quick", "full"] = "quick") -> str:
    """sha256 content fingerprint of a file or an image folder (see the module docstring)."""
    path = Path(path)
    digest = hashlib.sha256()
    if path.is_dir():
        files = numbered_images(path)
        for file in files:
            digest.update(f"{file.name}\0{file.stat().st_size}\n".encode())
        for file in files if mode == "full" else files[:1] + files[-1:]:
            _hash_file(digest, file, whole=True)
    else:
        _hash_file(digest, path, whole=mode == "full")
    return f"sha256-{mode}:{digest.hexdigest()}"


def _hash_file(digest, path: Path, whole: bool) -> None:
    size = path.stat().st_size
    digest.update(str(size).encode())
    with path.open("rb") as file:
        if whole or size <= 2 * _CHUNK:
            while block := file.read(16 * _CHUNK):
                digest.update(block)
        else:
            digest.update(file.read(_CHUNK))
            file.seek(size - _CHUNK)
            digest.update(file.read(_CHUNK))


def examine(path: Path, params: Params) -> SourceRecord:
    """Probe and validate one folder entry; never raises for a bad source (status says why)."""
    video = path.name if path.is_dir() else path.stem
    blank = dict.fromkeys(
        ["fps", "n_frames", "width", "height", "codec", "duration_s", "fingerprint", "kind"]
    ) | {"fps_exact": None, "fps_from": None, "can_skip": None}

    def bad(code: str, problem: str) -> SourceRecord:
        return SourceRecord(video, str(path), **blank, status=code, problem=problem)

    if path.is_file() and path.suffix.lower() not in params.extensions:
        return bad(
            "not_a_video", f"not a video (extension {path.suffix!r} is not in ingest.extensions)"
        )
    try:
        info = probe(path)
    except VideoProblem as problem:
        return bad(problem.code, str(problem))
    override = fps_override_for(path, video, params)
    if override is not None:
        fps, fps_from = Fraction(str(override)), "override"
    elif info.fps:
        fps, fps_from = info.fps, "metadata"
    else:
        return bad(
            "no_fps",
            f"no frame rate in the metadata; set ingest.fps_override ({{{path.name}: FPS}})",
        )
    return SourceRecord(
        video=video,
        path=str(path.resolve()),
        fps=float(fps),
        n_frames=info.n_frames,
        width=info.width,
        height=info.height,
        codec=info.codec,
        duration_s=float(info.n_frames / fps),
        fingerprint=fingerprint(path, params.fingerprint),
        status="ok",
        kind=info.kind,
        fps_exact=str(fps),
        fps_from=fps_from,
        can_skip=info.can_skip,
        problem=None,
    )


def fps_override_for(path: Path, video: str, params: Params) -> float | None:
    """The frame rate ingest.fps_override gives this source (by file name, else video id)."""
    override = params.fps_override
    if isinstance(override, dict):
        return override.get(path.name, override.get(video))
    return override


def info_from_record(record: dict) -> VideoInfo:
    """The VideoInfo a source.json describes (with the FPS ingest settled on)."""
    return VideoInfo(
        path=Path(record["path"]),
        kind=record["kind"],
        n_frames=int(record["n_frames"]),
        width=int(record["width"]),
        height=int(record["height"]),
        codec=record["codec"],
        fps=Fraction(record["fps_exact"]),
        can_skip=bool(record["can_skip"]),
    )
