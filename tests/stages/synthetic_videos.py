"""Tiny synthetic sources for the video-stage tests.

- `index_frame(i)`: a frame that carries its own index as a row of 12 black/white blocks (bit b
  of i is block b), big enough to survive JPEG and H.264 compression; `read_index` decodes it.
- `blob_video(...)`: a bright elliptical "larva" crawling left to right on a dark, noisy
  background, exactly still during given pauses, dimming by photobleaching and flickering in
  brightness while still (as GCaMP does), so the still test is not a test of a perfect world.
"""

from __future__ import annotations

import numpy as np

BITS = 12
BLOCK = 16


def index_frame(i: int, height: int = 64, width: int = BITS * BLOCK) -> np.ndarray:
    frame = np.full((height, width), 30, np.uint8)
    for b in range(BITS):
        if (i >> b) & 1:
            frame[height // 4 : 3 * height // 4, BLOCK * b : BLOCK * (b + 1)] = 220
    return frame


def read_index(image: np.ndarray) -> int:
    height = image.shape[0]
    value = 0
    for b in range(BITS):
        block = image[3 * height // 8 : 5 * height // 8, BLOCK * b + 4 : BLOCK * (b + 1) - 4]
        if block.mean() > 128:
            value |= 1 << b
    return value


def blob_positions(n_frames: int, pauses: list[tuple[int, int]], speed_px: float) -> np.ndarray:
    """x of the blob per source frame: moves speed_px per frame except inside the pauses."""
    moving = np.ones(n_frames)
    for first, last in pauses:
        moving[first : last + 1] = 0
    # frame i's position = distance travelled over the steps into frames 1..i
    steps = np.concatenate([[0.0], moving[1:]]) * speed_px
    return np.cumsum(steps)


def blob_video(
    n_frames: int,
    pauses: list[tuple[int, int]],
    height: int = 128,
    width: int = 256,
    speed_px: float = 0.1,
    seed: int = 0,
):
    """Yields uint8 frames; the blob is exactly still over each (first, last) source range."""
    rng = np.random.default_rng(seed)
    xs = 30 + blob_positions(n_frames, pauses, speed_px)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    for i in range(n_frames):
        # Wiggle the body's width while moving (peristalsis-like shape change).
        moving = not any(first <= i <= last for first, last in pauses)
        half_length = 40 + (2 * np.sin(i / 15) if moving else 0)
        body = ((xx - xs[i]) / half_length) ** 2 + ((yy - height / 2) / 10) ** 2
        bleach = np.exp(-i / (4 * n_frames))  # photobleaching: dims by ~22% over the video
        flicker = 1 + 0.15 * np.sin(i / 7)  # GCaMP-like brightness change, also while still
        signal = 160 * bleach * flicker * np.clip(3 * (1.1 - body), 0, 1)  # edge ~2 px wide
        noisy = 12 + signal + rng.normal(0, 3, size=(height, width))
        yield np.clip(noisy, 0, 255).astype(np.uint8)


def run_stage(module, inputs: dict, out, item: str | None = None, **params):
    """Run a stage module's run() with a hand-built Context; returns the context."""
    from pipeline.stage import Context

    out.mkdir(parents=True, exist_ok=True)
    ctx = Context(
        stage=module.STAGE.name,
        params=module.Params(**params),
        inputs=inputs,
        outputs={module.STAGE.outputs[0]: out},
        device="cpu",
        seed=0,
        item=item,
        show_progress=False,
    )
    module.run(ctx)
    return ctx
