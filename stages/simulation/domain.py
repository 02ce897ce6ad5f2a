"""Simulated larvae for pretraining: frames rendered across a range of looks (domain
randomization), with their exact keypoints.

Each sample sequence is one procedural larva (stages/simulation/behaviour.py; never a larvaworld
track, so no target video's motion is ever replayed) in its own small dish, drawn by the same
renderer as `simulate` (stages/simulation/render.py, nuisances included) with its own body, look
and scene: body length, width, signal, background, read and shot noise, blur and the nuisance
level are drawn around a `Look` measured on the target recordings
(stages/refinement/target_look.py), so the pretrained model has seen the target's look and a good
deal around it without ever seeing the target's exact distribution. Headings are the procedural
larva's own (uniform over the circle), so every rotation occurs. Frames are drawn at random times
of each sequence, as a 3-FPS recording samples a 100-FPS one.

The seeds: every sequence's streams come from SeedSequence([seed, DOMAIN_STREAM, i]), a key
`simulate` never uses (its are (seed, video index, k) with k < 4), so even with the run's seed
the pretraining larvae are other larvae.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from stages.common.skeleton import contour_from_centerline
from stages.simulation.nuisance import LEVELS
from stages.simulation.render import calcium_trace
from stages.simulation.world import Params, larva_motion, video_renderer

#: The entropy word that keeps pretraining streams apart from the simulate stage's.
DOMAIN_STREAM = 0x50524554  # "PRET"
#: The view of a sample frame, in body lengths (of a 1 mm larva: mm), as the paper's 4 mm
#: field: the nuisances' debris and bubbles are sized for it (a smaller view would be buried).
VIEW_BODY_LENGTHS = 4.0
#: Seconds of motion per sequence: the sampled frames are spread over it.
SEQUENCE_S = 40.0


@dataclass(frozen=True)
class TargetLook:
    """What the target recordings look like (stages/refinement/target_look.py measures it): the
    larva's rest body length in px (as the simulator's body_length_px), the resting signal and the
    background in gray levels, the camera's read noise (gray levels) and the optics' blur
    sigma (px)."""

    length_px: float
    signal: float
    background: float
    read_noise: float
    blur_px: float


@dataclass(frozen=True)
class Ranges:
    """How far each sampled look strays from the target's: factors (low, high) drawn
    log-uniformly, the width ratio uniformly, the nuisance level uniformly among `nuisances`."""

    size: tuple[float, float] = (0.85, 1.15)
    width_ratio: tuple[float, float] = (0.21, 0.31)  # the simulator's 0.27 in the middle
    signal: tuple[float, float] = (0.6, 1.6)
    background: tuple[float, float] = (0.5, 2.5)
    noise: tuple[float, float] = (0.5, 2.0)
    gain: tuple[float, float] = (0.5, 2.0)  # times the simulator's 0.5 gray levels / electron
    blur: tuple[float, float] = (0.7, 2.0)
    # JPEG quality of the frames (a lab's MJPG or H.264 smooths the noise; 100: stored raw)
    jpeg: tuple[float, float] = (60.0, 100.0)
    nuisances: tuple[str, ...] = ("none", "mild", "hard")

    def __post_init__(self):
        for name in ("size", "width_ratio", "signal", "background", "noise", "gain", "blur"):
            low, high = getattr(self, name)
            if not 0 < low <= high:
                raise ValueError(f"{name} range {(low, high)!r}: expected 0 < low <= high")
        if not 1 <= self.jpeg[0] <= self.jpeg[1] <= 100:
            raise ValueError(f"jpeg range {self.jpeg!r}: expected 1 <= low <= high <= 100")
        unknown = [n for n in self.nuisances if n not in LEVELS]
        if not self.nuisances or unknown:
            raise ValueError(f"nuisances {self.nuisances!r}: expected some of {', '.join(LEVELS)}")


def sequence_params(look: TargetLook, ranges: Ranges | None, rng: np.random.Generator):
    """The simulate.Params of one sample sequence: the target's look with each quantity drawn
    from its range (`ranges` None: exactly the target's look, no nuisances, frames stored raw).
    The JPEG quality is its `jpeg_quality`."""

    def draw(span):
        return float(np.exp(rng.uniform(np.log(span[0]), np.log(span[1]))))

    if ranges is None:
        size = signal = background = noise = gain = blur = 1.0
        width_ratio, level, quality = Params.width_ratio, "none", 100
    else:
        size, signal, background = draw(ranges.size), draw(ranges.signal), draw(ranges.background)
        noise, gain, blur = draw(ranges.noise), draw(ranges.gain), draw(ranges.blur)
        width_ratio = float(rng.uniform(*ranges.width_ratio))
        level = str(ranges.nuisances[rng.integers(len(ranges.nuisances))])
        quality = round(rng.uniform(*ranges.jpeg))
    length = look.length_px * size
    view = int(np.ceil(VIEW_BODY_LENGTHS * length))
    # A 1 mm larva at `length` px per mm: the renderer's scale-dependent look (its soft edge,
    # the glow) follows the magnification, as in simulate.
    px_per_mm = length
    return Params(
        larvae=1,
        seconds=SEQUENCE_S,
        size=(view, view),
        px_per_mm=px_per_mm,
        dish_mm=float(rng.uniform(1.0, 1.5) * VIEW_BODY_LENGTHS),  # the rim in the corners, or not
        body_length_mm=1.0,
        width_ratio=width_ratio,
        drive="procedural",
        signal=look.signal * signal,
        background=look.background * background,
        read_noise=look.read_noise * noise,
        gain=Params.gain * gain,
        # simulate's blur is in micrometres (sigma px = blur_um * px_per_mm / 1000, at least
        # 0.5 px: the renderer's floor)
        blur_um=look.blur_px * blur * 1000.0 / px_per_mm,
        nuisance=level,
        codec="mjpg" if quality < 100 else "raw",
        jpeg_quality=quality,
    )


def render_sequence(params, frames: int, seed: int, index: int):
    """`frames` frames of one procedural larva at random times: (images (n, H, W) uint8,
    keypoints (n, 22, 2) float32, its rest body length px)."""
    motion, length, _ = larva_motion(params, index, seed)
    keypoints = contour_from_centerline(motion.nodes, motion.half_widths).astype(np.float32)
    calcium = calcium_trace(motion.shortening, params.fps)
    renderer = video_renderer(params, length, index, seed)
    pick_rng = np.random.default_rng(np.random.SeedSequence([seed, index, DOMAIN_STREAM]))
    times = np.sort(pick_rng.choice(np.arange(1, params.n_frames), frames, replace=False))
    images = []
    for t in times:
        image = renderer.render(
            keypoints[t].astype(np.float64), calcium[t], 1.0, int(t), keypoints[t - 1]
        )
        if params.codec == "mjpg":  # what the simulate stage's MJPG videos do to a frame
            quality = [cv2.IMWRITE_JPEG_QUALITY, params.jpeg_quality]
            image = cv2.imdecode(cv2.imencode(".jpg", image, quality)[1], cv2.IMREAD_GRAYSCALE)
        images.append(image)
    return np.stack(images), keypoints[times], float(length)


def render_samples(
    look: TargetLook,
    ranges: Ranges | None,
    sequences: int,
    frames: int,
    seed: int,
    first: int = 0,
) -> Iterator[tuple[np.ndarray, np.ndarray, float]]:
    """`frames` frames in all from `sequences` procedural larvae (numbered from `first`: other
    numbers are other larvae), each with its own look drawn from `ranges` around `look`: one
    (images, keypoints, rest length) per sequence (render_sequence's), rendered as it is asked
    for. A view is VIEW_BODY_LENGTHS body lengths square (at the paper's 500 px larva, 2,000 px
    and more: 4 MB a frame), so a caller keeps of each sequence only what it needs of it
    (stages/refinement/pretrain.py: the window its crops reach) and never all the frames at once."""
    per = np.full(sequences, frames // sequences)
    per[: frames % sequences] += 1
    for i, n in enumerate(per, start=first):
        if n == 0:
            continue
        stream = np.random.SeedSequence([seed, DOMAIN_STREAM, i])
        rng = np.random.default_rng(stream)
        params = sequence_params(look, ranges, rng)
        yield render_sequence(params, int(n), int(stream.generate_state(1)[0]), i)
