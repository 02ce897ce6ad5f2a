"""A synthetic crawling larva for the smoothing and dataset tests: a peristaltic wave.

Forward waves run tail to head: each of the 11 segments shortens by up to `contraction` of its
rest length during `duty` of the stride cycle, one after the other, while the body advances by
`stride_length` body lengths per stride and swings its heading slowly. Built with
stages.common.skeleton.contour_from_centerline, so it is a valid 22-keypoint pose sequence.
"""

from __future__ import annotations

import numpy as np

from stages.common.skeleton import N_SEGMENTS, contour_from_centerline


def crawl(
    n_frames: int,
    fps: float = 3.0,
    stride_hz: float = 0.5,
    body_length: float = 200.0,
    contraction: float = 0.5,
    duty: float = 0.4,
    stride_length: float = 0.2,
    start: tuple[float, float] = (500.0, 500.0),
    phase: float = 0.0,
) -> np.ndarray:
    """(n_frames, 22, 2) float64 poses of a larva crawling forward (pixels)."""
    t = np.arange(n_frames) / fps
    rest = body_length / N_SEGMENTS
    # Segment k (0 = tail) starts contracting at phase k / 11 * 0.8 of the cycle: tail to head.
    onset = np.linspace(0.0, 0.8, N_SEGMENTS)
    cycle = (t[:, None] * stride_hz + phase - onset[None, :]) % 1.0
    pulse = np.where(cycle < duty, np.sin(np.pi * cycle / duty) ** 2, 0.0)
    lengths = rest * (1.0 - contraction * pulse)  # (T, 11)
    heading = 0.6 * np.sin(2 * np.pi * t / 40.0)  # a slow swing, radians
    bend = 0.15 * np.sin(2 * np.pi * t / 9.0)  # per-joint bend
    angles = heading[:, None] + bend[:, None] * np.linspace(-1, 1, N_SEGMENTS)[None, :]
    steps = lengths[..., None] * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    travel = stride_length * body_length * stride_hz * t
    tail = np.asarray(start)[None, :] + travel[:, None] * np.stack(
        [np.cos(heading), np.sin(heading)], axis=-1
    )
    nodes = tail[:, None, :] + np.concatenate([np.zeros((n_frames, 1, 2)), np.cumsum(steps, 1)], 1)
    half = 0.1 * body_length * np.sin(np.linspace(0.15, np.pi - 0.15, 10)) ** 0.5
    return contour_from_centerline(nodes, np.broadcast_to(half, (n_frames, 10)))
