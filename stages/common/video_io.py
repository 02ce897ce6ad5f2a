"""Reading microscope videos: probe them, and read only the frames a stage keeps.

Three kinds of source, one interface:
- "container": AVI/MP4/MKV/MOV (any codec FFmpeg decodes), read with PyAV;
- "tiff": a multi-page TIFF stack (one page per frame, 8 or 16 bit), read with tifffile;
- "images": a folder of numbered image files (one per frame), read with OpenCV.

`probe(path)` returns a VideoInfo; `read_frames(info, wanted)` yields (index, image) for the
wanted source frame indices, in order, without decoding what it can skip:
- containers whose codec never reorders frames (MJPG, raw, FFV1, PNG-in-AVI, VP8...): packets
  are demuxed (cheap: no decoding) and only the packets needed for a wanted frame are decoded:
  the wanted packet itself, plus, for codecs with inter frames but no reordering (FFV1 with a
  GOP > 1), the packets from the last keyframe up to it. For intra-only codecs every packet is a
  keyframe, so exactly the wanted frames are decoded.
- codecs that reorder (H.264, HEVC, MPEG-4 with B-frames): every frame is decoded in sequence
  (frame threads), but only the wanted ones are converted to an array (the pixel-format
  conversion is the part cv2.VideoCapture.read() pays for every frame).
- TIFF stacks and image folders: random access by page / file.

Frame index = position in presentation order (0-based); time = index / nominal fps. Container
timestamps are not used: microscope cameras record at a constant rate, and the nominal rate is
what a user can override when the metadata is wrong.

A frame that cannot be read (truncated file, corrupt packet) ends the iteration with a
`ReadProblem` recorded on the returned reader: the frames read before it are kept.
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Literal

import av
import cv2
import numpy as np
import tifffile
from PIL import Image

SourceKind = Literal["container", "tiff", "images"]
Color = Literal["gray", "bgr"]

CONTAINER_EXTENSIONS = (".avi", ".mp4", ".mkv", ".mov")
TIFF_EXTENSIONS = (".tif", ".tiff")
IMAGE_EXTENSIONS = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp")

# FFmpeg's AV_CODEC_PROP_REORDER: the codec may output frames in another order than its packets
# (B-frames), so a packet index is not a frame index and frames cannot be skipped safely.
_PROP_REORDER = 1 << 3


class VideoProblem(Exception):
    """A source that cannot be used; `code` is the short status written to sources.csv."""

    def __init__(self, code: str, message: str):
        self.code = code
        super().__init__(message)


@dataclass(frozen=True)
class VideoInfo:
    """What a probe finds. fps is None when the metadata has no (or a zero) frame rate."""

    path: Path
    kind: SourceKind
    n_frames: int
    width: int
    height: int
    codec: str
    fps: Fraction | None
    can_skip: bool  # frames that are not wanted need not be decoded

    @property
    def duration_s(self) -> float | None:
        return None if not self.fps else float(self.n_frames / self.fps)


@dataclass
class ReadProblem:
    """Why reading stopped early: the first source frame that could not be read, and the error."""

    failed_frame: int
    last_good_frame: int  # -1 when not even the first frame could be read
    error: str


@dataclass
class FrameReader:
    """Iterate over the wanted frames of a source; `problem` is set if reading stopped early."""

    info: VideoInfo
    wanted: list[int]
    color: Color = "gray"
    problem: ReadProblem | None = None
    decoded: int = 0  # frames the decoder produced (for tests and benchmarks)
    seen: int = 0  # source frames the reader went past (demuxed or decoded)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        wanted = sorted(set(self.wanted))
        if not wanted:
            return iter(())
        reader = {
            "container": self._container,
            "tiff": self._tiff,
            "images": self._images,
        }[self.info.kind]
        return reader(wanted)

    # --- containers -------------------------------------------------------------------------
    def _container(self, wanted: list[int]) -> Iterator[tuple[int, np.ndarray]]:
        last_good = -1
        try:
            with av.open(str(self.info.path)) as container:
                stream = container.streams.video[0]
                # Frame threads: decode ahead on the other cores; frames still come out in order.
                stream.thread_type = "AUTO"
                frames = (
                    self._skipping_decode(container, stream, wanted)
                    if self.info.can_skip
                    else self._sequential_decode(container, stream, wanted)
                )
                for index, image in frames:
                    yield index, image
                    last_good = index
        except av.FFmpegError as error:
            failed = next(i for i in wanted if i > last_good)
            self.problem = ReadProblem(failed, last_good, f"{type(error).__name__}: {error}")
            return
        missing = [i for i in wanted if i > last_good]
        if missing:
            self.problem = ReadProblem(
                missing[0], last_good, f"the file ends after {self.seen} frames"
            )

    def _skipping_decode(self, container, stream, wanted: list[int]):
        """Decode only the packets a wanted frame needs (codecs that do not reorder frames).

        Packets since the last keyframe wait in `pending` (compressed, so small); when a wanted
        index arrives they are decoded in order, then the wanted frame is converted. Frames that
        come out of the decoder are matched to packet indices through a queue, because frame
        threads return frames a few packets late.
        """
        wanted_set = set(wanted)
        last_wanted = wanted[-1]
        pending: list[tuple[int, av.Packet]] = []
        in_flight: deque[int] = deque()  # packet indices sent to the decoder, oldest first
        index = -1
        for packet in container.demux(stream):
            if packet.size == 0:  # the demuxer's end-of-stream flush packet
                continue
            index += 1
            self.seen = index + 1
            if packet.is_keyframe:
                pending.clear()  # a keyframe resets the decoder: older packets are not needed
            pending.append((index, packet))
            if index in wanted_set:
                for packet_index, pending_packet in pending:
                    in_flight.append(packet_index)
                    yield from self._emit(stream.decode(pending_packet), in_flight, wanted_set)
                pending.clear()
            if index >= last_wanted:
                break
        yield from self._emit(stream.decode(None), in_flight, wanted_set)

    def _emit(self, frames, in_flight: deque[int], wanted_set: set[int]):
        for frame in frames:
            self.decoded += 1
            index = in_flight.popleft()
            if index in wanted_set:
                yield index, self._to_array(frame)

    def _sequential_decode(self, container, stream, wanted: list[int]):
        """Decode every frame up to the last wanted one; convert only the wanted ones."""
        wanted_set = set(wanted)
        for index, frame in enumerate(container.decode(stream)):
            self.decoded += 1
            self.seen = index + 1
            if index in wanted_set:
                yield index, self._to_array(frame)
            if index >= wanted[-1]:
                break

    def _to_array(self, frame: av.VideoFrame) -> np.ndarray:
        source_format = frame.format.name
        if self.color == "bgr":
            return frame.to_ndarray(format="bgr24")
        # Gray: the Y plane of YUV formats as it is (no resampling); 16-bit formats keep 16 bits.
        deep = any(tag in source_format for tag in ("16", "12", "10"))
        return frame.to_ndarray(format="gray16le" if deep else "gray")

    # --- TIFF stacks and image folders: random access ------------------------------------------
    def _tiff(self, wanted: list[int]) -> Iterator[tuple[int, np.ndarray]]:
        last_good = -1
        with tifffile.TiffFile(self.info.path) as tif:
            series = tif.series[0]
            for index in wanted:
                try:
                    image = series.asarray(key=index)
                except Exception as error:  # tifffile raises many types for a damaged file
                    self.problem = ReadProblem(index, last_good, f"{type(error).__name__}: {error}")
                    return
                self.decoded += 1
                last_good = index
                yield index, self._convert(image)

    def _images(self, wanted: list[int]) -> Iterator[tuple[int, np.ndarray]]:
        files = numbered_images(self.info.path)
        last_good = -1
        for index in wanted:
            image = cv2.imread(str(files[index]), cv2.IMREAD_UNCHANGED)
            if image is None:
                self.problem = ReadProblem(index, last_good, f"cannot read {files[index].name}")
                return
            self.decoded += 1
            last_good = index
            yield index, self._convert(image)

    def _convert(self, image: np.ndarray) -> np.ndarray:
        """An image from TIFF/OpenCV (gray, BGR or BGRA) to the requested color layout."""
        if image.ndim == 3 and image.shape[2] == 4:
            image = image[:, :, :3]
        if self.color == "gray" and image.ndim == 3:
            return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self.color == "bgr" and image.ndim == 2:
            return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        return image


def read_frames(info: VideoInfo, wanted: Iterable[int], color: Color = "gray") -> FrameReader:
    """A reader over the wanted source frame indices (sorted, duplicates dropped)."""
    return FrameReader(info, list(wanted), color)


# --- probing ------------------------------------------------------------------------------------
def source_kind(path: Path) -> SourceKind | None:
    """Which reader a folder entry needs, from its name alone; None if it is no known source."""
    if path.is_dir():
        return "images"
    suffix = path.suffix.lower()
    if suffix in TIFF_EXTENSIONS:
        return "tiff"
    if suffix in CONTAINER_EXTENSIONS:
        return "container"
    return None


def probe(path: Path, kind: SourceKind | None = None) -> VideoInfo:
    """Frame count, size, codec and nominal FPS of a source; raises VideoProblem if unusable."""
    path = Path(path)
    kind = kind or source_kind(path)
    if kind == "container":
        info = _probe_container(path)
    elif kind == "tiff":
        info = _probe_tiff(path)
    elif kind == "images":
        info = _probe_images(path)
    else:
        raise VideoProblem("not_a_video", f"unknown video type {path.suffix!r}")
    if info.n_frames == 0:
        raise VideoProblem("no_frames", "the video has no frames")
    return info


def _probe_container(path: Path) -> VideoInfo:
    try:
        container = av.open(str(path))
    except (av.FFmpegError, UnicodeDecodeError) as error:
        raise VideoProblem("not_a_video", f"not a readable video ({error})") from error
    with container:
        if not container.streams.video:
            raise VideoProblem("not_a_video", "the file has no video stream")
        stream = container.streams.video[0]
        codec = stream.codec_context.codec
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        fps = Fraction(rate) if rate and rate > 0 else None
        n_frames = stream.frames
        if n_frames <= 0:
            # MKV and some MOVs do not store a count: count the packets (no decoding).
            n_frames = sum(1 for packet in container.demux(stream) if packet.size > 0)
        return VideoInfo(
            path=path,
            kind="container",
            n_frames=int(n_frames),
            width=stream.codec_context.width,
            height=stream.codec_context.height,
            codec=codec.name,
            fps=fps,
            can_skip=not (codec.properties & _PROP_REORDER),
        )


def _probe_tiff(path: Path) -> VideoInfo:
    try:
        tif = tifffile.TiffFile(path)
    except Exception as error:  # tifffile raises TiffFileError, ValueError, struct.error...
        raise VideoProblem("not_a_video", f"not a readable TIFF ({error})") from error
    with tif:
        if not tif.series:
            raise VideoProblem("no_frames", "the TIFF has no images")
        series = tif.series[0]
        shape, axes = series.shape, series.axes
        # Trailing samples axis (RGB) and the image plane; every other axis counts as time.
        plane = 3 if axes.endswith("S") else 2
        height, width = shape[-plane], shape[-plane + 1]
        n_frames = int(np.prod(shape[:-plane], dtype=np.int64))
        fps = None
        meta = tif.imagej_metadata or {}
        if meta.get("fps"):
            fps = Fraction(str(meta["fps"]))
        elif meta.get("finterval"):
            fps = 1 / Fraction(str(meta["finterval"]))
        return VideoInfo(
            path=path,
            kind="tiff",
            n_frames=n_frames,
            width=int(width),
            height=int(height),
            codec=f"tiff-{series.dtype}",
            fps=fps,
            can_skip=True,
        )


_NUMBER = re.compile(r"(\d+)(?!.*\d)")  # the last group of digits in a file name


def numbered_images(folder: Path) -> list[Path]:
    """The image files of a folder in frame order: sorted by the last number in their name."""
    numbered = []
    for file in folder.iterdir():
        if file.name.startswith(".") or file.suffix.lower() not in IMAGE_EXTENSIONS:
            continue
        match = _NUMBER.search(file.stem)
        if match is None:
            raise VideoProblem("not_a_video", f"image {file.name} has no frame number")
        numbered.append((int(match.group(1)), file))
    numbered.sort()
    numbers = [number for number, _ in numbered]
    if len(set(numbers)) != len(numbers):
        raise VideoProblem("not_a_video", "two images carry the same frame number")
    return [file for _, file in numbered]


def _probe_images(folder: Path) -> VideoInfo:
    files = numbered_images(folder)
    if not files:
        raise VideoProblem("no_frames", "the folder holds no numbered images")
    # PIL reads only the header to get the size, so checking every file stays cheap.
    sizes: dict[tuple[int, int], str] = {}
    for file in files:
        try:
            with Image.open(file) as image:
                sizes.setdefault(image.size, file.name)
        except OSError as error:
            raise VideoProblem("not_a_video", f"{file.name} is not a readable image") from error
        if len(sizes) > 1:
            (first_size, first), (other_size, other) = list(sizes.items())[:2]
            raise VideoProblem(
                "mixed_sizes",
                f"mixed frame sizes: {first} is {first_size[0]}x{first_size[1]}, "
                f"{other} is {other_size[0]}x{other_size[1]}",
            )
    (width, height), _ = next(iter(sizes.items()))
    return VideoInfo(
        path=folder,
        kind="images",
        n_frames=len(files),
        width=width,
        height=height,
        codec=f"images-{files[0].suffix.lower().lstrip('.')}",
        fps=None,  # a folder of images carries no frame rate: the user gives fps_override
        can_skip=True,
    )


# --- writing (synthetic sources for tests, benchmarks and the simulator) -------------------------
# codec -> (pixel format, encoder options). yuvj420p: full-range JPEG YUV, what MJPG cameras give.
_ENCODERS: dict[str, tuple[str, dict[str, str]]] = {
    "mjpeg": ("yuvj420p", {}),
    "ffv1": ("gray", {}),
    "rawvideo": ("gray", {}),
    "libx264": ("yuv420p", {"preset": "veryfast", "crf": "18"}),
}


def write_video(
    path: Path,
    frames: Iterable[np.ndarray],
    fps: Fraction | float,
    codec: str = "mjpeg",
    options: dict[str, str] | None = None,
) -> int:
    """Encode 8-bit gray frames (H, W) into a container with PyAV; returns the frame count.

    `options` adds encoder options (e.g. {"g": "12"} for a GOP of 12 frames).
    """
    pix_fmt, defaults = _ENCODERS[codec]
    rate = Fraction(fps).limit_denominator(1_000_000)
    count = 0
    with av.open(str(path), "w") as container:
        stream = None
        for image in frames:
            if stream is None:
                stream = container.add_stream(codec, rate=rate)
                stream.width, stream.height = image.shape[1], image.shape[0]
                stream.pix_fmt = pix_fmt
                stream.options = {**defaults, **(options or {})}
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="gray")
            for packet in stream.encode(frame):
                container.mux(packet)
            count += 1
        if stream is not None:
            for packet in stream.encode(None):
                container.mux(packet)
    return count
