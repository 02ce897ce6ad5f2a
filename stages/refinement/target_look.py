"""The look of the target recordings, measured on their kept frames: what pretraining renders
around (stages/simulation/domain.py).

On each of a few kept frames of a video the classical segmenter (stages/segmentation/classical.py)
finds the larva, and five figures are read off the pixels: the mask's length along its axis,
the background (median gray level away from the larva), the camera noise (from the differences
of neighbouring background pixels, which the smooth nuisances barely touch), the larva's signal
(95th percentile inside the mask over the background) and its edge sharpness (the gradient on
the mask's edge over that signal; a blurrier picture has a softer edge). A frame where no larva
stands out of the noise counts for nothing; a video with no such frame is an error naming it.

The figures are the renderer's own once calibrated: the same measurements on frames rendered at
known settings (no nuisances) give the length, signal and background ratios and a sharpness
curve over blur sigma, which is inverted. So the estimate is of the simulator's parameters, and
on frames the simulator made, known ones come back (tests/stages/test_pretrain.py).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError
from stages.formats.crops import body_axis
from stages.segmentation.classical import classical_mask
from stages.simulation.domain import TargetLook, render_samples

#: A larva must cover this many pixels and stand this many noise s.d. above the background.
MIN_AREA_PX = 30
MIN_CONTRAST_SD = 8.0
#: Blur sigmas (px) the sharpness curve is rendered at (the renderer's floor is 0.5 px).
BLUR_GRID = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0)
#: Calibration renders (larvae, frames): a few at each blur of the sharpness curve; many at the
#: blur found, since the mask's extent over the rest length varies with the pose (a bent larva
#: is shorter along its axis) and with each larva's behaviour.
CURVE_SAMPLES, RATIO_SAMPLES = (2, 8), (8, 32)
REFERENCE_SIGNAL = 100.0


@dataclass(frozen=True)
class FrameStats:
    length_px: float
    signal: float
    background: float
    noise_sd: float
    sharpness: float


def frame_stats(image: np.ndarray) -> FrameStats | None:
    """The five raw figures of one frame, or None when no larva stands out in it."""
    mask = classical_mask(image)
    axis = body_axis(mask)
    if axis is None or mask.sum() < MIN_AREA_PX:
        return None
    length = axis[2]
    img = image.astype(np.float32)
    reach = max(3, int(0.2 * length))
    near = cv2.dilate(mask.astype(np.uint8), np.ones((2 * reach + 1,) * 2, np.uint8)) > 0
    outside = ~near
    if outside.sum() < 100:
        return None
    # Means of the middle of the distributions, not medians: at a few gray levels a median
    # moves in whole levels (8-bit), a trimmed mean does not.
    away = img[outside]
    low, high = np.percentile(away, [10, 90])
    background = float(away[(away >= low) & (away <= high)].mean())
    both = outside[:, 1:] & outside[:, :-1]
    diff = (img[:, 1:] - img[:, :-1])[both]  # the smooth nuisances cancel, the noise does not
    spread = max(5.0 * 1.4826 * float(np.median(np.abs(diff - np.median(diff)))), 3.0)
    noise = float(diff[np.abs(diff - np.median(diff)) <= spread].std() / np.sqrt(2.0))
    signal = float(np.percentile(img[mask], 95)) - background
    if signal < MIN_CONTRAST_SD * max(noise, 0.5):
        return None
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    m8 = mask.astype(np.uint8)
    edge = (m8 - cv2.erode(m8, np.ones((3, 3), np.uint8))) > 0
    sharpness = float(np.median(np.hypot(gx, gy)[edge])) / signal
    return FrameStats(length, signal, background, noise, sharpness)


def median_stats(images, what: Path | str) -> tuple[FrameStats, int]:
    """The median figures over the frames a larva was found in, and their count; InputError
    naming `what` (the video) when it was found in none."""
    found = [s for s in (frame_stats(im) for im in images) if s is not None]
    if not found:
        raise InputError(
            what,
            f"no larva found in any of its {len(images)} kept frames looked at (nothing bright "
            f"of {MIN_AREA_PX} px or more stands {MIN_CONTRAST_SD:g} noise s.d. above the "
            "background): the look of the recording cannot be estimated",
        )
    values = {
        k: float(np.median([getattr(s, k) for s in found])) for k in asdict(found[0])
    }  # fmt: skip
    return FrameStats(**values), len(found)


def reference_stats(raw: FrameStats, blur: float, larvae: int, frames: int, seed: int):
    """The figures of frames rendered at the measured length, background and noise, a signal of
    REFERENCE_SIGNAL and `blur`, and the rest length of the larvae drawn: (stats, rest px)."""
    look = TargetLook(raw.length_px, REFERENCE_SIGNAL, raw.background, raw.noise_sd, blur)
    samples = list(render_samples(look, None, larvae, frames, seed))  # tens of frames
    stats, _ = median_stats([im for ims, _, _ in samples for im in ims], "the calibration frames")
    return stats, float(np.median([rest for _, _, rest in samples]))


def calibrate(raw: FrameStats, seed: int) -> tuple[TargetLook, dict]:
    """The renderer's settings that give the figures `raw`. The sharpness of frames rendered at
    every blur of BLUR_GRID (the same larvae and noise at each: the curve varies by blur alone)
    gives the blur; frames of many larvae at that blur give the ratios that undo the
    measurement's own bias. The length is the rest body length (the simulator's
    body_length_px; a crawling larva's centerline is shorter most of the time). Returns (look,
    the curve and the reference figures)."""
    curve = []
    for blur in BLUR_GRID:
        stats, _ = reference_stats(raw, blur, *CURVE_SAMPLES, seed)
        curve.append({"blur_px": blur, **asdict(stats)})
    sharp = np.array([c["sharpness"] for c in curve])
    order = np.argsort(sharp)  # sharpness falls with blur: interpolate on the sorted values
    blur = float(np.interp(raw.sharpness, sharp[order], np.array(BLUR_GRID)[order]))
    ref, rest = reference_stats(raw, blur, *RATIO_SAMPLES, seed)
    # The renderer's noise is read noise and the shot noise of the background: rendered with
    # read noise = the measured s.d., the background's s.d. comes out some factor above it.
    look = TargetLook(
        length_px=raw.length_px * rest / ref.length_px,
        signal=REFERENCE_SIGNAL * raw.signal / ref.signal,
        background=raw.background * raw.background / max(ref.background, 1e-3),
        read_noise=max(raw.noise_sd * raw.noise_sd / max(ref.noise_sd, 1e-3), 0.1),
        blur_px=blur,
    )
    return look, {"curve": curve, "reference": {**asdict(ref), "rest_length_px": rest}}


def estimate_look(videos: dict[str, list[np.ndarray]], seed: int) -> tuple[TargetLook, dict]:
    """The pooled look of the target videos ({video: its frames}): each video's raw figures
    (InputError naming a video in whose frames no larva is found), their medians over the
    videos, calibrated. Returns (look, report with every video's figures and the curve)."""
    per_video = {}
    for name, images in videos.items():
        stats, used = median_stats(images, name)
        per_video[name] = {**asdict(stats), "frames": len(images), "frames_with_larva": used}
    keys = list(asdict(FrameStats(0, 0, 0, 0, 0)))
    pooled = FrameStats(**{k: float(np.median([v[k] for v in per_video.values()])) for k in keys})
    look, report = calibrate(pooled, seed)
    return look, {"videos": per_video, "raw": asdict(pooled), "look": asdict(look), **report}
