"""The look figures (stages/common/appearance.py): known answers on drawn bodies."""

from __future__ import annotations

import numpy as np
import pytest

from stages.common.appearance import body_coordinates, look
from stages.common.skeleton import body_mask
from tests.stages.drawn_larva import straight_pose

SHAPE = (160, 200)


def pose():
    return straight_pose(centre=(100.0, 80.0), angle_deg=0.0, length=96.0, half_width=12.0)


def test_body_coordinates_run_tail_to_head_and_edge_to_edge():
    points = pose()
    index, s, d = body_coordinates(SHAPE, points)
    ys, xs = np.divmod(index, SHAPE[1])
    on_mid = (np.abs(ys - 80) < 0.5) & (np.abs(xs - 100) < 0.5)
    assert np.abs(d[on_mid]).max() < 0.1 and abs(s[on_mid][0] - 0.5) < 0.02
    inside = body_mask(points, *SHAPE).ravel()[index]
    assert (np.abs(d[inside & (s > 0.2) & (s < 0.8)]) <= 1.1).all()
    assert (np.abs(d[~inside & (s > 0.2) & (s < 0.8)]) >= 0.9).all()


def test_a_uniformly_bright_body_has_no_core_no_bands_and_no_glow():
    frame = np.where(body_mask(pose(), *SHAPE), 200, 10).astype(np.uint8)
    figures = look([frame], pose()[None])
    assert figures["core"] == pytest.approx(1.0, abs=0.02)
    assert figures["band_contrast"] < 0.02 and abs(figures["glow"]) < 0.02
    assert figures["noise"] < 1e-3


def test_a_dark_core_and_segment_bands_are_measured_as_drawn():
    """Known answer: a body drawn with its midline at 0.3 of its sides, rising to them at 0.85
    half widths, and bands across it."""
    points = pose()
    index, s, d = body_coordinates(SHAPE, points)
    inside = body_mask(points, *SHAPE).ravel()[index]
    level = np.clip(0.3 + 0.7 * np.abs(d) / 0.85, 0.3, 1.0)
    bands = 1.0 - 0.5 * (np.abs((s * 11) % 1.0 - 0.5) > 0.4)  # dark at the segment boundaries
    frame = np.full(SHAPE[0] * SHAPE[1], 10.0)
    frame[index[inside]] += 190.0 * level[inside]
    flat = frame.reshape(SHAPE).astype(np.uint8)
    banded = frame.copy()
    banded[index[inside]] = 10.0 + 190.0 * (level * bands)[inside]
    core = look([flat], points[None])["core"]
    assert core == pytest.approx(0.3 + 0.7 * 0.1 / 0.85, abs=0.03)  # its mean over |d| < 0.2
    assert look([flat], points[None])["band_contrast"] < 0.03
    assert look([banded.reshape(SHAPE).astype(np.uint8)], points[None])["band_contrast"] > 0.1


def test_a_bright_tail_end_is_measured_as_drawn_and_an_even_body_as_one():
    """Known answer: the body's second tenth from the tail drawn 1.5 times as bright as the rest
    gives tail_end 1.5; the head end so drawn, or an even body, gives 1."""
    points = pose()
    index, s, _ = body_coordinates(SHAPE, points)
    inside = body_mask(points, *SHAPE).ravel()[index]

    def drawn(bright):
        frame = np.full(SHAPE[0] * SHAPE[1], 10.0)
        frame[index[inside]] += 120.0 * np.where(bright, 1.5, 1.0)[inside]
        return look([frame.reshape(SHAPE).astype(np.uint8)], points[None])["tail_end"]

    assert drawn((s >= 0.1) & (s < 0.2)) == pytest.approx(1.5, abs=0.02)
    assert drawn((s >= 0.8) & (s < 0.9)) == pytest.approx(1.0, abs=0.02)
    assert drawn(np.zeros_like(s, bool)) == pytest.approx(1.0, abs=0.02)
