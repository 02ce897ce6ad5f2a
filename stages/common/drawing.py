"""Drawing larvae the way people read them, for animations (GIF) and labelled frames.

A pose (22 keypoints, see stages/common/skeleton.py) is drawn as its contour, the segment lines
between the two sides (the pairs (i, 22 - i): the body's segments show as the rungs of a
ladder, and a peristaltic wave as rungs crowding together), the head as a filled dot and the
tail as a hollow one. An animation adds the guiding path (grey), the head's trace so far, the
frame time, a one-body-length scale bar, and in side-by-side mode one panel per sequence
(real | synthesized, say) on a shared scale, so that sizes and positions compare directly.
Labelled frames draw the keypoints over the source images, coloured along the body from tail
to head, as DeepLabCut's create_labeled_video does.

PIL draws everything: no well-kept library draws a larva skeleton, and matplotlib is ten times
slower per GIF frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from PIL import Image, ImageDraw, ImageFont

from stages.common.skeleton import HEAD, PAIRS, TAIL, body_length

GUIDE = (175, 175, 175)
TRACE = (215, 70, 50)
TEXT = (20, 20, 20)
#: Pillow's own scalable font (no font file to ship or find).
FONT = ImageFont.load_default(size=13)
SMALL_FONT = ImageFont.load_default(size=11)
#: Colours of the panels of a side-by-side animation, in order (real first, when given).
COLOURS = [
    (40, 130, 60),
    (40, 60, 170),
    (150, 60, 150),
    (190, 110, 20),
    (20, 140, 160),
    (120, 120, 40),
]


@dataclass(frozen=True)
class View:
    """The map from data coordinates to a panel's pixels: (xy - lo) * zoom + margin."""

    lo: np.ndarray
    zoom: float
    margin: float

    def px(self, xy: np.ndarray) -> list[tuple[float, float]]:
        return [
            tuple(p)
            for p in ((np.asarray(xy, np.float64) - self.lo) * self.zoom + self.margin).tolist()
        ]


def fit_view(arrays: list[np.ndarray], size: int, margin: int, top: int = 0) -> View:
    """A view that fits every point of `arrays` (..., 2) into a size x size panel, leaving
    `margin` pixels around and `top` more at the top (for the text)."""
    points = np.concatenate([np.asarray(a, np.float64).reshape(-1, 2) for a in arrays])
    points = points[np.isfinite(points).all(1)]
    lo, hi = points.min(0), points.max(0)
    span = max(float((hi - lo).max()), 1e-9)
    zoom = (size - 2 * margin - top) / span
    # Centre the drawing in the panel.
    lo = lo - ((size - 2 * margin) / zoom - (hi - lo)) / 2
    lo[1] -= top / zoom / 2
    return View(lo, zoom, margin)


def lighter(colour: tuple[int, int, int], amount: float) -> tuple[int, int, int]:
    return tuple(int(c + (255 - c) * amount) for c in colour)


def draw_larva(
    draw: ImageDraw.ImageDraw,
    pose: np.ndarray,
    view: View,
    colour: tuple[int, int, int],
    width: int = 2,
) -> None:
    """Contour (lightly filled), segment lines between the sides, head dot, hollow tail dot."""
    if not np.isfinite(pose).all():
        return
    points = view.px(pose)
    draw.polygon(points, fill=lighter(colour, 0.8), outline=colour, width=width)
    for a, b in PAIRS:
        draw.line([points[a], points[b]], fill=lighter(colour, 0.35), width=1)
    r = max(2.0, 1.6 * width)
    hx, hy = points[HEAD]
    draw.ellipse([hx - r, hy - r, hx + r, hy + r], fill=colour)
    tx, ty = points[TAIL]
    draw.ellipse([tx - r, ty - r, tx + r, ty + r], outline=colour, width=1)


@dataclass(frozen=True)
class Panel:
    """One sequence of an animation: poses (T, 22, 2); `guide` (N, 2) the guiding head path
    of the frames after the first `n_given` (given initial poses, drawn lighter)."""

    title: str
    poses: np.ndarray
    guide: np.ndarray | None = None
    n_given: int = 0
    colour: tuple[int, int, int] | None = None


def animation_frames(
    panels: list[Panel], fps: float, size: int = 300, time_offset: float = 0.0
) -> list[Image.Image]:
    """One RGB image per frame, the panels side by side on one shared scale."""
    margin, top = 12, 34
    length = max(len(p.poses) for p in panels)
    everything = [p.poses for p in panels] + [p.guide for p in panels if p.guide is not None]
    view = fit_view(everything, size, margin, top)
    body = float(np.nanmedian(body_length(panels[0].poses)))
    frames = []
    for t in range(length):
        image = Image.new("RGB", (size * len(panels), size), "white")
        draw = ImageDraw.Draw(image)
        for i, panel in enumerate(panels):
            colour = panel.colour or COLOURS[i % len(COLOURS)]
            shifted = View(view.lo - np.array([i * size / view.zoom, 0.0]), view.zoom, margin)
            if panel.guide is not None and len(panel.guide) > 1:
                draw.line(shifted.px(panel.guide), fill=GUIDE, width=3)
            k = min(t, len(panel.poses) - 1)
            heads = panel.poses[: k + 1, HEAD]
            if len(heads) > 1:
                draw.line(shifted.px(heads), fill=TRACE, width=1)
            given = k < panel.n_given
            draw_larva(draw, panel.poses[k], shifted, lighter(colour, 0.45) if given else colour)
            label = panel.title + (" (given)" if given else "")
            draw.text((i * size + 6, 3), label, fill=colour, font=FONT)
            if i:
                draw.line([(i * size, 0), (i * size, size)], fill=(220, 220, 220), width=1)
        seconds = time_offset + t / fps
        draw.text((6, 18), f"t = {seconds:5.1f} s  (frame {t})", fill=TEXT, font=SMALL_FONT)
        # Scale bar: one body length of the first panel's larva.
        bar = body * view.zoom
        width = size * len(panels)
        x0, y0 = width - bar - 10, size - 10
        draw.line([(x0, y0), (x0 + bar, y0)], fill=TEXT, width=2)
        label = "1 body length"
        # Right-aligned with the bar's end, so a short bar's label stays inside the image.
        x_text = min(x0, width - 6 - draw.textlength(label, font=SMALL_FONT))
        draw.text((x_text, y0 - 14), label, fill=TEXT, font=SMALL_FONT)
        frames.append(image)
    return frames


def save_gif(path: Path, frames: list[Image.Image], fps: float) -> None:
    """An endlessly looping GIF (GIF delays are in 10 ms steps; 20 ms is the shortest that
    every browser honours)."""
    frames[0].save(
        path,
        save_all=True,
        append_images=frames[1:],
        loop=0,
        optimize=True,
        duration=max(int(round(1000 / fps, -1)), 20),
    )


def write_animation(path: Path, panels: list[Panel], fps: float, size: int = 300) -> None:
    save_gif(path, animation_frames(panels, fps, size), fps)


# ------------------------------------------------------------------- labelled frames


def keypoint_colours(n: int) -> list[tuple[int, int, int]]:
    """A colour per keypoint around the contour (DeepLabCut's default map is rainbow)."""
    cmap = colormaps["rainbow"]
    return [tuple(int(255 * c) for c in cmap(i / max(n - 1, 1))[:3]) for i in range(n)]


def crop_box(poses: np.ndarray, margin: float, shape: tuple[int, int]) -> tuple[int, ...]:
    """(x0, y0, x1, y1): a square box around every pose of a clip, `margin` px wider, in the
    frame; the box stays put, so the larva is seen moving over the dish."""
    points = poses.reshape(-1, 2)
    points = points[np.isfinite(points).all(1)]
    lo, hi = points.min(0) - margin, points.max(0) + margin
    side = float((hi - lo).max())
    centre = (lo + hi) / 2
    h, w = shape
    side = min(side, w, h)
    x0 = int(np.clip(centre[0] - side / 2, 0, w - side))
    y0 = int(np.clip(centre[1] - side / 2, 0, h - side))
    return x0, y0, x0 + int(side), y0 + int(side)


def labelled_frame(
    image: np.ndarray, pose: np.ndarray, box: tuple[int, ...], scale: float, text: str
) -> Image.Image:
    """A source frame (grey or RGB array) cropped to box, enlarged `scale` times, with the
    keypoints (coloured tail -> head), the contour and the segment lines drawn over it."""
    x0, y0, x1, y1 = box
    crop = Image.fromarray(np.asarray(image)[y0:y1, x0:x1]).convert("RGB")
    side = (round((x1 - x0) * scale), round((y1 - y0) * scale))
    crop = crop.resize(side, Image.Resampling.BILINEAR)
    draw = ImageDraw.Draw(crop)
    if np.isfinite(pose).all():
        view = View(np.array([x0, y0], np.float64), scale, 0.0)
        points = view.px(pose)
        draw.polygon(points, outline=(255, 255, 255), width=1)
        for a, b in PAIRS:
            draw.line([points[a], points[b]], fill=(200, 200, 200), width=1)
        for (x, y), colour in zip(points, keypoint_colours(len(points)), strict=True):
            draw.ellipse([x - 2.5, y - 2.5, x + 2.5, y + 2.5], fill=colour)
    draw.text((4, 4), text, fill=(255, 255, 0), font=SMALL_FONT)
    return crop
