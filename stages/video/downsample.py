"""Stage `downsample`: keep the source frame nearest each target time k / target_fps.

The paper downsampled its 100-FPS recordings to 3 FPS. Kept frame k is the source frame nearest
the time k / target_fps: i_k = nearest integer to k * source_fps / target_fps, computed with exact
fractions (29.97 FPS is 30000/1001, never a float), and an exact tie (k * ratio ending in .5,
which happens for 29.97 -> 3 at k = 50, 150, ...) goes to the EARLIER source frame, so the kept
frame is never later than its target time by more than half a source frame. Kept frames run
while i_k is a frame of the video. Every kept frame is traced to (video, source frame, time).

Layout of `frames/<video_id>/`:
- 000000.png, 000001.png, ...: kept frame k as a lossless PNG (8- or 16-bit gray by default, or
  BGR), named by its kept index (six digits; more when a video keeps a million frames);
- frames.csv: frame, source_frame, time_s (= source_frame / source fps), target_s (= frame /
  target fps), file;
- frames.json: video, source path, exact source and target FPS, scale (image px per source px),
  image size, status ("ok" or "truncated") and, if truncated, the last good source frame.

Streaming: one frame is decoded, resized and handed to a small pool of PNG writers at a time
(bounded queue), so memory does not grow with the video's length.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pandas as pd

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.common.video_io import Color, VideoInfo, read_frames, write_video
from stages.video import sources


@dataclass(frozen=True)
class Params:
    # The paper's 100 -> 3 FPS; a float is read as the decimal it prints as (29.97 = 2997/100).
    target_fps: float = 3.0
    scale: float = 1.0  # optional spatial downscale of the stored frames (INTER_AREA), in (0, 1]
    image_format: Literal["png", "tiff"] = "png"  # both lossless; TIFF is LZW-compressed
    # zlib level: 1 is 3-4x faster to write than 9 and only about 10% bigger on noisy frames.
    png_compression: int = 1
    color: Color = "gray"  # GCaMP is one channel; "bgr" keeps color sources in color
    write_threads: int = 2  # image encoders running beside the decoder (they release the GIL)

    def __post_init__(self):
        if not (self.target_fps > 0 and math.isfinite(self.target_fps)):
            raise ValueError(f"downsample.target_fps must be > 0, got {self.target_fps}")
        if not 0 < self.scale <= 1:
            raise ValueError(f"downsample.scale must be in (0, 1], got {self.scale}")
        if not 0 <= self.png_compression <= 9:
            raise ValueError(f"downsample.png_compression must be 0..9, got {self.png_compression}")
        if self.write_threads < 1:
            raise ValueError(f"downsample.write_threads must be >= 1, got {self.write_threads}")


def exact_fps(value: float | str | Fraction) -> Fraction:
    """A frame rate as an exact fraction; a float is taken as the decimal it prints as."""
    return value if isinstance(value, Fraction) else Fraction(str(value))


def kept_source_frames(n_frames: int, source_fps: Fraction, target_fps: Fraction) -> list[int]:
    """Source frame nearest each target time k / target_fps, for k = 0, 1, ... while it exists.

    Exact ties go to the earlier frame: i = ceil(x - 1/2) with x = k * source_fps / target_fps.
    """
    if target_fps > source_fps:
        raise ValueError(f"target FPS {target_fps} is above the source FPS {source_fps}")
    step = source_fps / target_fps  # >= 1, so the kept frames are distinct and increasing
    kept = []
    k = 0
    while (index := math.ceil(k * step - Fraction(1, 2))) < n_frames:
        kept.append(index)
        k += 1
    return kept


def frame_file_name(frame: int, n_frames: int, image_format: str) -> str:
    return f"{frame:0{max(6, len(str(n_frames - 1)))}d}.{image_format}"


@dataclass
class DownsampleResult:
    table: pd.DataFrame  # frames.csv
    meta: dict  # frames.json
    decoded: int  # source frames the decoder produced


def downsample_video(
    info: VideoInfo, video: str, out: Path, params: Params, progress=lambda it, total: it
) -> DownsampleResult:
    """Select, read and store the kept frames of one source; writes frames.csv + frames.json."""
    target_fps = exact_fps(params.target_fps)
    kept = kept_source_frames(info.n_frames, info.fps, target_fps)
    reader = read_frames(info, kept, params.color)
    size = (max(1, round(info.width * params.scale)), max(1, round(info.height * params.scale)))
    png = params.image_format == "png"
    write_options = [cv2.IMWRITE_PNG_COMPRESSION, params.png_compression] if png else []
    rows = []
    dtype = None
    with ThreadPoolExecutor(params.write_threads) as pool:
        pending: deque[Future] = deque()
        for frame, (source_frame, image) in enumerate(progress(reader, len(kept))):
            if params.scale != 1:
                image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            dtype = str(image.dtype)
            file = frame_file_name(frame, len(kept), params.image_format)
            pending.append(pool.submit(_write_image, out / file, image, write_options))
            # Bounded queue: at most two frames per writer wait in memory.
            while len(pending) > 2 * params.write_threads:
                pending.popleft().result()
            time_s, target_s = float(source_frame / info.fps), float(frame / target_fps)
            rows.append((frame, source_frame, time_s, target_s, file))
        for future in pending:
            future.result()
    table = pd.DataFrame(rows, columns=["frame", "source_frame", "time_s", "target_s", "file"])
    table.to_csv(out / "frames.csv", index=False)
    problem = reader.problem
    meta = {
        "video": video,
        "source": str(info.path),
        "source_fps": str(info.fps),
        "target_fps": str(target_fps),
        "selection": "nearest source frame to k / target_fps; exact ties to the earlier frame",
        "scale": params.scale,
        "width": size[0],
        "height": size[1],
        "dtype": dtype,
        "color": params.color,
        "image_format": params.image_format,
        "n_planned": len(kept),
        "n_kept": len(rows),
        "status": "ok" if problem is None else "truncated",
        "last_good_source_frame": None if problem is None else problem.last_good_frame,
        "problem": None if problem is None else problem.error,
    }
    (out / "frames.json").write_text(json.dumps(meta, indent=1))
    return DownsampleResult(table, meta, reader.decoded)


def _write_image(path: Path, image: np.ndarray, options: list[int]) -> None:
    if not cv2.imwrite(str(path), image, options):
        raise OSError(f"could not write {path}")


def source_json(folder: Path, item: str | None) -> Path:
    """The per-video source.json inside a `sources` input (its item subfolder, or the root)."""
    direct = folder / "source.json"
    return direct if direct.exists() or item is None else folder / item / "source.json"


def run(ctx: Context) -> None:
    params: Params = ctx.params
    record_path = source_json(ctx.inputs["sources"], ctx.item)
    record = json.loads(record_path.read_text())
    info = sources.info_from_record(record)
    if sources.fingerprint(info.path) != record["fingerprint"]:
        raise InputError(info.path, "the file changed since `ingest` recorded it; rerun ingest")
    target_fps = exact_fps(params.target_fps)
    if target_fps > info.fps:
        raise InputError(
            info.path,
            f"downsample.target_fps {params.target_fps} is above the source FPS "
            f"{float(info.fps):g}",
        )
    result = downsample_video(
        info, record["video"], ctx.out, params, lambda it, total: ctx.progress(it, total, "frames")
    )
    meta = result.meta
    if meta["n_kept"] == 0:
        raise InputError(info.path, f"no frame could be read ({meta['problem']})")
    if meta["status"] != "ok":
        ctx.warn(
            f"{info.path}: truncated or corrupt after source frame "
            f"{meta['last_good_source_frame']} "
            f"({meta['problem']}); kept {meta['n_kept']} of {meta['n_planned']} planned frames"
        )
    ctx.metric(f"downsample.kept_frames.{record['video']}", meta["n_kept"])


# --- benchmark ----------------------------------------------------------------------------------
def _benchmark_frames(n_frames: int, size: int = 2000, seed: int = 0):
    """Microscope-like 8-bit frames: a bright larva-sized ellipse crawling on a dark noisy field.

    Noise is drawn for 8 frames and cycled (drawing 4 Mpx of noise per frame would dominate the
    time to make the video); the blob moves every frame, so no two frames are equal.
    """
    rng = np.random.default_rng(seed)
    noise = [rng.normal(0, 3, (size, size)).astype(np.float32) for _ in range(8)]
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    for i in range(n_frames):
        x = 0.3 * size + 2.0 * i
        body = ((xx - x) / (0.12 * size)) ** 2 + ((yy - size / 2) / (0.02 * size)) ** 2
        image = 10 + 150 * np.clip(1.2 - body, 0, 1) + noise[i % 8]
        yield np.clip(image, 0, 255).astype(np.uint8)


def _read_every_frame(path: Path) -> tuple[int, float]:
    """The naive reader: cv2.VideoCapture.read() on every frame; (frames, seconds)."""
    start = time.perf_counter()
    capture = cv2.VideoCapture(str(path))
    count = 0
    while capture.read()[0]:
        count += 1
    capture.release()
    return count, time.perf_counter() - start


def _time_downsample(path: Path, out: Path, params: Params) -> tuple[DownsampleResult, float]:
    info = sources.info_from_record(asdict(sources.examine(path, sources.Params())))
    out.mkdir()
    start = time.perf_counter()
    result = downsample_video(info, path.stem, out, params)
    return result, time.perf_counter() - start


# VmHWM, not getrusage's ru_maxrss: Linux carries ru_maxrss over exec, so a child would report
# the peak of the (big) benchmark process that spawned it.
_PEAK_RSS_SCRIPT = """
import re, sys
from pathlib import Path
from stages.video.downsample import Params, _time_downsample
_time_downsample(Path(sys.argv[1]), Path(sys.argv[2]), Params(target_fps=50.0))
status = Path("/proc/self/status").read_text()
print(int(re.search(r"VmHWM:\\s+(\\d+) kB", status).group(1)) / 1024)
"""


def _peak_rss_mb(path: Path, out: Path) -> float:
    """Peak RSS (MiB) of a fresh process downsampling `path` to 50 FPS (many frames kept)."""
    done = subprocess.run(
        [sys.executable, "-c", _PEAK_RSS_SCRIPT, str(path), str(out)],
        check=True,
        capture_output=True,
        text=True,
    )
    return float(done.stdout.split()[-1])


def benchmark() -> dict[str, float]:
    """Throughput against cv2.VideoCapture.read() on every frame, on the same 2000 x 2000 files.

    Throughput = source frames covered per second (100 -> 3 FPS, PNG writing included). The
    H.264 file is encoded with PyAV's libx264 (veryfast, crf 18, B-frames on: the sequential
    path). Peak RSS is measured in subprocesses on a 100- and a 300-frame MJPG file keeping 50
    FPS; `peak_rss_growth_mb` (300 minus 100 frames) shows memory is flat in video length.
    """
    params = Params()
    results = {}
    with tempfile.TemporaryDirectory(prefix="dlpose-bench-") as tmp:
        tmp = Path(tmp)
        mjpg = tmp / "bench.avi"
        write_video(mjpg, _benchmark_frames(300), 100, "mjpeg")
        naive_count, naive_s = _read_every_frame(mjpg)
        result, ours_s = _time_downsample(mjpg, tmp / "mjpg", params)
        results["downsample.speedup_mjpg_2000"] = (naive_count / ours_s) / (naive_count / naive_s)
        png_bytes = sum(f.stat().st_size for f in (tmp / "mjpg").glob("*.png"))
        results["downsample.png_mb_per_1000_frames_2000"] = (
            png_bytes / len(result.table) * 1000 / 2**20
        )

        h264 = tmp / "bench.mp4"
        write_video(h264, _benchmark_frames(150), 100, "libx264")
        naive_count, naive_s = _read_every_frame(h264)
        _, ours_s = _time_downsample(h264, tmp / "h264", params)
        results["downsample.speedup_h264"] = naive_s / ours_s

        short = tmp / "short.avi"
        write_video(short, _benchmark_frames(100), 100, "mjpeg")
        rss_short = _peak_rss_mb(short, tmp / "rss_short")
        rss_long = _peak_rss_mb(mjpg, tmp / "rss_long")
        results["downsample.peak_rss_mb"] = max(rss_short, rss_long)
        results["downsample.peak_rss_growth_mb"] = rss_long - rss_short
    return results


STAGE = Stage(
    name="downsample",
    run=run,
    inputs=("sources",),
    outputs=("frames",),
    params=Params,
    scope="per_video",
    doc="keep the source frame nearest each k / target_fps (exact), stored as lossless images",
)
