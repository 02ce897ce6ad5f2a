"""The look figures (stages/common/appearance.py): known answers on drawn bodies, and the
simulator's renders measured with them as a real larva is (the figures its look was set to)."""

from __future__ import annotations

import numpy as np
import pytest

from stages.common.appearance import body_coordinates, look
from stages.common.skeleton import body_mask
from stages.simulation.render import Look, Renderer, body_texture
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


def test_the_renderer_draws_a_dark_core_sharp_bands_and_a_glow_as_real_larvae_show():
    """At the demo's scale (a 96 px larva, the look of 500 px/mm scaled to it), measured as the
    real DLPose frames are: midline / sides 0.27 real, band contrast 0.16, glow 0.06 (the
    renderer's own: 0.32, 0.14, 0.057 over 20 demo frames)."""
    renderer = Renderer(
        SHAPE[1], SHAPE[0], Look().scaled(96 / 500), body_texture(np.random.default_rng(0)),
        np.random.default_rng(1),
    )  # fmt: skip
    frames = [renderer.render(pose(), np.zeros(11), 1.0) for _ in range(4)]
    figures = look(frames, np.stack([pose()] * 4))
    assert figures["core"] < 0.45
    assert figures["band_contrast"] > 0.1
    assert 0.03 < figures["glow"] < 0.12
