"""The simulated world: the settings of a simulated recording, the larva's motion (procedural or
a larvaworld track), its renderer, and the videos and truth files they make."""

from __future__ import annotations

import dataclasses
import multiprocessing
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from fractions import Fraction
from functools import partial
from pathlib import Path
from typing import Literal

import av
import cv2
import numpy as np
import tifffile

from pipeline.errors import DlposeError
from pipeline.pools import ended_on_interrupt
from stages.common import appearance
from stages.common.skeleton import body_mask, body_outline, contour_from_centerline
from stages.formats.truth import TRUTH_FILE
from stages.segmentation.classical import classical_mask, mask_iou
from stages.simulation import nuisance
from stages.simulation.behaviour import (
    STATE_NAMES,
    Arena,
    Motion,
    ProceduralLarva,
    RareBouts,
)
from stages.simulation.body import make_body_plan
from stages.simulation.playback import playback_motion
from stages.simulation.render import Look, Renderer, body_texture, calcium_trace, clean_background

DRIVES = ("procedural", "larvaworld")
CODECS = ("mjpg", "raw", "tiff")
FIELD_MM = 4.0  # the paper's camera field: a 2000 px frame at ~500 px/mm (the real crop's scale)
PAPER_PX_PER_MM = 500.0  # the scale the renderer's look (blur, edge, glow) is tuned at
#: Every this many video frames the classical segmenter is scored on the rendered frame
#: (simulate.classical_iou: how hard the frames are): once a second at 100 FPS.
#: Frames of each video (spread over it) whose look is measured as real frames' are
#: (stages/common/appearance.py; truth's look_*, simulate.look.*).
LOOK_FRAMES = 20
CLASSICAL_EVERY_S = 1.0


#: Params' fields of the rare bouts' shares: <bout>_share for each field of RareBouts.
RARE_SHARES = tuple(f"{bout.name}_share" for bout in dataclasses.fields(RareBouts))


@dataclass(frozen=True)
class Params:
    """Simulation settings; defaults are paper-like (2000 x 2000 px, 100 FPS, L1 larvae)."""

    larvae: int = 4  # videos, one larva each
    seconds: float = 120.0  # per video
    fps: float = 100.0  # the paper's camera rate
    size: tuple[int, int] = (2000, 2000)  # width, height in px
    px_per_mm: float | None = None  # None: min(size) / 4 mm, the paper's field of view
    dish_mm: float = 5.0  # dish diameter; its wall bounds the motion (and so does the view)
    body_length_mm: float = 1.0  # L1: 0.8-1.2 mm (the paper); each larva varies by +-10%
    width_ratio: float = 0.27  # widest point / body length (0.3 on the real crop, at rest)
    drive: Literal["procedural", "larvaworld"] = "procedural"
    codec: Literal["mjpg", "raw", "tiff"] = "mjpg"
    jpeg_quality: int = 85  # MJPG quality: 6 kB a 384 px frame, 150 kB at 2000 px
    signal: float = 175.0  # resting gray level of the body's bright sides
    background: float = 2.0  # background gray level (a few percent of the signal)
    read_noise: float = 1.0  # camera read noise, gray levels
    gain: float = 0.5  # gray levels per photo-electron: sets the Poisson (shot) noise
    blur_um: float = 4.0  # Gaussian blur sigma in micrometres (2 px at 500 px/mm)
    bleach_tau_s: float = 1200.0  # photobleaching time constant (guess: 5-60 min)
    # Rare bouts of the procedural drive (stages/simulation/behaviour.py RareBouts): the share
    # of a free larva's bouts that are C-bends, rears and rolls; 0 = none (the shares of time
    # they take are in the report's kinematics table).
    c_bend_share: float = 0.0
    rear_share: float = 0.0
    roll_share: float = 0.0
    # What a real dish adds (stages/simulation/nuisance.py): a level sets them all together,
    # and any of the fields below, when set, overrides its level's value.
    nuisance: Literal["none", "mild", "hard"] = "none"
    illumination: float | None = None
    background_field: float | None = None
    agar_texture: float | None = None
    agar_grain_um: float | None = None
    rim: float | None = None
    rim_width_um: float | None = None
    debris_per_mm2: float | None = None
    debris_radius_um: tuple[float, float] | None = None
    debris_brightness: tuple[float, float] | None = None
    drifting_share: float | None = None
    drift_um_per_s: float | None = None
    large_debris: int | None = None
    large_debris_drifts: bool | None = None
    clumps_on_path: bool | None = None
    bubbles: int | None = None
    bubble_radius_um: tuple[float, float] | None = None
    focus_drift_um: float | None = None
    focus_period_s: float | None = None
    exposure_ms: float | None = None
    rest_brightness: float | None = None
    leave_view_bl: float | None = None

    def __post_init__(self):
        def bad(name, why):
            raise ValueError(f"simulate.{name} = {getattr(self, name)!r}: {why}")

        if self.larvae < 1:
            bad("larvae", "need at least one larva")
        for name in (
            "seconds",
            "fps",
            "dish_mm",
            "body_length_mm",
            "width_ratio",
            "signal",
            "gain",
            "bleach_tau_s",
        ):
            if not getattr(self, name) > 0:
                bad(name, "must be positive")
        for name in ("background", "read_noise", "blur_um", *RARE_SHARES):
            if not getattr(self, name) >= 0:
                bad(name, "must not be negative")
        rare = sum(getattr(self, name) for name in RARE_SHARES)
        if rare > 1:
            raise ValueError(
                "simulate." + " + ".join(RARE_SHARES) + f" = {rare:g}: shares of the bouts, "
                "they must not sum past 1"
            )
        if rare > 0 and self.drive != "procedural":
            first = next(name for name in RARE_SHARES if getattr(self, name) > 0)
            bad(first, "rare bouts are the procedural drive's (larvaworld plays real tracks)")
        if len(self.size) != 2 or min(self.size) < 32:
            bad("size", "must be (width, height), each at least 32 px")
        if self.px_per_mm is not None and not self.px_per_mm > 0:
            bad("px_per_mm", "must be positive (or null for size / 4 mm)")
        if self.drive not in DRIVES:
            bad("drive", f"unknown drive mode; expected one of {DRIVES}")
        if self.codec not in CODECS:
            bad("codec", f"unknown codec; expected one of {CODECS}")
        if not 1 <= self.jpeg_quality <= 100:
            bad("jpeg_quality", "must be 1..100")
        self.nuisances  # noqa: B018 (validates the level and every nuisance value)
        if self.n_frames < 2:
            bad("seconds", f"gives {self.n_frames} frame(s) at {self.fps} FPS; need 2 or more")
        view_mm = min(self.size) / self.scale
        if view_mm < 2.5 * self.body_length_mm * 1.1:
            bad(
                "size",
                f"shows {view_mm:.2f} mm at {self.scale:.1f} px/mm: too small for a "
                f"{self.body_length_mm} mm larva to move (need 2.75 body lengths)",
            )

    @property
    def rare_bouts(self) -> RareBouts:
        return RareBouts(*(getattr(self, name) for name in RARE_SHARES))

    @property
    def scale(self) -> float:
        """Pixels per millimetre."""
        return self.px_per_mm if self.px_per_mm is not None else min(self.size) / FIELD_MM

    @property
    def n_frames(self) -> int:
        return round(self.seconds * self.fps)

    @property
    def nuisances(self) -> nuisance.Nuisances:
        """The nuisance settings: the level's, with the fields set here overriding them."""
        names = [f.name for f in dataclasses.fields(nuisance.Nuisances)]
        return nuisance.resolve(self.nuisance, {name: getattr(self, name) for name in names})

    @property
    def look(self) -> Look:
        base = Look(
            signal=self.signal,
            background=self.background,
            read_noise=self.read_noise,
            gain=self.gain,
            blur_sigma=self.blur_um * PAPER_PX_PER_MM / 1000.0,
            rest_brightness=self.nuisances.rest_brightness,
        )
        return base.scaled(self.scale / PAPER_PX_PER_MM)


# --- video files ----------------------------------------------------------------------------
class VideoSink:
    """Writes 8-bit grayscale frames as an MJPG AVI, a raw AVI or a TIFF stack."""

    def __init__(self, path: Path, codec: str, fps: float, size: tuple[int, int], quality: int):
        self.codec, self.path = codec, path
        width, height = size
        self.quality, self.index = quality, 0
        if codec in ("mjpg", "raw"):
            self.container = av.open(str(path), "w", format="avi")
            rate = Fraction(fps).limit_denominator(1000)
            self.time_base = 1 / rate
        if codec == "mjpg":
            # Each frame is a grayscale JPEG from libjpeg (cv2.imencode), muxed as is into the
            # AVI by FFmpeg (PyAV): deterministic bytes, and a third of the size of OpenCV's own
            # MJPG writer (which only writes 3-channel 4:4:4 JPEGs reliably).
            self.stream = self.container.add_stream("mjpeg", rate=rate)
            self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuvj420p"
        elif codec == "raw":
            self.stream = self.container.add_stream("rawvideo", rate=rate)
            self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "gray"
        else:
            self.writer = tifffile.TiffWriter(str(path), bigtiff=True)

    def write(self, frame: np.ndarray) -> None:
        if self.codec == "mjpg":
            ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            if not ok:
                raise DlposeError(f"OpenCV could not JPEG-encode frame {self.index} of {self.path}")
            packet = av.Packet(jpeg.tobytes())
            packet.stream, packet.time_base = self.stream, self.time_base
            packet.pts = packet.dts = self.index
            packet.is_keyframe = True
            self.container.mux(packet)
            self.index += 1
        elif self.codec == "raw":
            for packet in self.stream.encode(av.VideoFrame.from_ndarray(frame, format="gray")):
                self.container.mux(packet)
        else:
            self.writer.write(frame, contiguous=True, photometric="minisblack")

    def close(self) -> None:
        if self.codec == "mjpg":
            self.container.close()
        elif self.codec == "raw":
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
        else:
            self.writer.close()


def video_suffix(codec: str) -> str:
    return ".tif" if codec == "tiff" else ".avi"


# --- simulation -----------------------------------------------------------------------------
def video_ids(n: int) -> list[str]:
    return [f"larva_{i:02d}" for i in range(n)]


def larva_motion(params: Params, index: int, seed: int) -> tuple[Motion, float, str]:
    """The motion of larva `index`: (Motion, rest body length px, larvaworld track name)."""
    motion_seed = np.random.SeedSequence([seed, index, 0])
    rng = np.random.default_rng(motion_seed)
    length = params.body_length_mm * params.scale * rng.uniform(0.9, 1.1)
    plan = make_body_plan(length, params.width_ratio)
    width, height = params.size
    dish_radius = params.dish_mm * params.scale / 2
    # The view bounds the motion too, unless the larva may leave it (a nuisance), by so much.
    view_radius = min(width, height) / 2 + params.nuisances.leave_view_bl * length
    # Keep the trail inside the wall by what a cast and the half width can add on top of it.
    arena = Arena(
        center=(width / 2, height / 2), radius=min(dish_radius, view_radius) - 0.45 * length
    )
    if params.drive == "procedural":
        larva = ProceduralLarva(plan, arena, params.fps, rng, params.rare_bouts)
        return larva.simulate(params.n_frames), length, ""

    motion, track = playback_motion(plan, arena, params.fps, params.n_frames, index, rng)
    return motion, length, track


def video_renderer(
    params: Params, length: float, index: int, seed: int, path: np.ndarray | None = None
) -> Renderer:
    """The renderer of video `index`: its look (signal varies +-15 % between larvae), texture,
    noise stream and, unless the level is none, its scene of nuisances (`path`: the larva's
    centroid at every frame, for clumps on its path)."""
    look_rng = np.random.default_rng(np.random.SeedSequence([seed, index, 1]))
    look = replace(params.look, signal=params.look.signal * look_rng.uniform(0.85, 1.15))
    noise_rng = np.random.default_rng(np.random.SeedSequence([seed, index, 2]))
    width, height = params.size
    scene = None
    if not params.nuisances.is_none:
        scene = nuisance.make_scene(
            params.nuisances,
            width,
            height,
            params.scale,
            length,
            look.signal,
            clean_background(width, height, look),
            look.blur_sigma,
            params.fps,
            params.n_frames,
            params.dish_mm * params.scale / 2,
            np.random.default_rng(np.random.SeedSequence([seed, index, 3])),
            path,
        )
    return Renderer(width, height, look, body_texture(look_rng), noise_rng, scene)


def simulate_video(
    params: Params,
    index: int,
    seed: int,
    videos_dir: Path,
    truth_dir: Path,
    progress: Callable[[Iterable, int, str], Iterator] | None = None,
) -> str:
    """Render one video and write its truth; returns the video id."""
    video_id = video_ids(params.larvae)[index]
    motion, length, track = larva_motion(params, index, seed)
    keypoints = contour_from_centerline(motion.nodes, motion.half_widths).astype(np.float32)
    calcium = calcium_trace(motion.shortening, params.fps)
    renderer = video_renderer(params, length, index, seed, motion.nodes.mean(axis=1))
    width, height = params.size
    n = params.n_frames
    scene = renderer.scene
    time_s = np.arange(n) / params.fps
    bleach = np.exp(-time_s / params.bleach_tau_s)
    video_file = video_id + video_suffix(params.codec)
    sink = VideoSink(
        videos_dir / video_file, params.codec, params.fps, params.size, params.jpeg_quality
    )
    score_every = max(1, round(CLASSICAL_EVERY_S * params.fps))
    look_every = max(1, n // LOOK_FRAMES)
    ious, looked = [], []
    frames = range(n) if progress is None else progress(range(n), n, video_id)
    try:
        for t in frames:
            # Render from the float32 keypoints the truth stores: the truth is the drawn pose.
            pose = keypoints[t].astype(np.float64)
            previous = keypoints[t - 1].astype(np.float64) if t > 0 else None
            image = renderer.render(pose, calcium[t], bleach[t], t, previous)
            sink.write(image)
            if t % score_every == 0:
                ious.append(mask_iou(classical_mask(image), body_mask(pose, height, width)))
            if t % look_every == 0 and len(looked) < LOOK_FRAMES:
                looked.append((image, pose))
    finally:
        sink.close()
    measured = appearance.look([f for f, _ in looked], np.stack([p for _, p in looked]))
    poly = body_outline(keypoints)
    box = np.concatenate([poly.min(axis=1), poly.max(axis=1)], axis=1).astype(np.float32)
    visible = np.ones(n, np.float32)
    if params.nuisances.leave_view_bl > 0:
        visible = visible_fractions(keypoints, width, height)
    out = truth_dir / video_id
    out.mkdir(parents=True, exist_ok=True)
    np.savez(
        out / TRUTH_FILE,
        keypoints=keypoints,
        frame=np.arange(n, dtype=np.int64),
        time_s=time_s,
        state=motion.state.astype(np.int8),
        state_names=np.array(STATE_NAMES),
        box=box,
        shortening=motion.shortening.astype(np.float32),
        calcium=calcium,
        fps=np.float64(params.fps),
        width=np.int64(width),
        height=np.int64(height),
        px_per_mm=np.float64(params.scale),
        body_length_px=np.float64(length),
        seed=np.int64(seed),
        video_file=np.array(video_file),
        drive=np.array(params.drive),
        track=np.array(track),
        nuisance=np.array(params.nuisance),
        blur_sigma_px=(
            np.full(n, renderer.look.blur_sigma, np.float32) if scene is None else scene.blur_sigma
        ),
        visible_fraction=visible,
        debris=np.zeros((0, 5), np.float32) if scene is None else scene.debris,
        debris_parts=np.zeros((0, 4), np.float32) if scene is None else scene.debris_parts,
        debris_xy=np.zeros((n, 0, 2), np.float32) if scene is None else scene.debris_xy,
        bubbles=np.zeros((0, 3), np.float32) if scene is None else scene.bubbles,
        rim=np.full(3, np.nan, np.float32) if scene is None else scene.rim,
        classical_iou=np.array(ious, np.float32),
        **{f"look_{k}": np.float64(measured.get(k, np.nan)) for k in appearance.LOOK_FIGURES},
    )
    return video_id


def visible_fractions(keypoints: np.ndarray, width: int, height: int) -> np.ndarray:
    """Share of each pose's body outline that lies inside the view (T,)."""
    out = np.empty(len(keypoints), np.float32)
    for t, pose in enumerate(keypoints):
        poly = body_outline(pose.astype(np.float64))
        area = 0.5 * abs(np.dot(poly[:, 0], np.roll(poly[:, 1], 1)) - np.dot(
            poly[:, 1], np.roll(poly[:, 0], 1)))  # fmt: skip
        out[t] = min(1.0, body_mask(pose, height, width).sum() / max(area, 1e-9))
    return out


def simulate(
    params: Params,
    seed: int,
    videos_dir: Path,
    truth_dir: Path,
    progress=None,
    log=None,
    jobs: int = 1,
) -> list[str]:
    """Simulate all videos into videos_dir and truth_dir (the stage and the command share this).

    With jobs > 1 the larvae render in that many processes; each larva has its own random
    streams (seeded by (seed, index)), so the files are the same whatever the number of jobs.
    """
    videos_dir.mkdir(parents=True, exist_ok=True)
    truth_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    if jobs > 1 and params.larvae > 1:
        context = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(min(jobs, params.larvae), mp_context=context)
        with ended_on_interrupt(pool):  # Ctrl-C / SIGTERM end the renders at once
            render = partial(
                simulate_video, params, seed=seed, videos_dir=videos_dir, truth_dir=truth_dir
            )
            ids = list(pool.map(render, range(params.larvae)))
    else:
        ids = [
            simulate_video(params, index, seed, videos_dir, truth_dir, progress)
            for index in range(params.larvae)
        ]
    if log is not None:
        rate = params.larvae * params.n_frames / (time.perf_counter() - start)
        log.info("simulated %d videos of %d frames: %.0f frames/s", len(ids), params.n_frames, rate)
    return ids
