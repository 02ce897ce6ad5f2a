"""What pretraining keeps of a rendered frame (issue 19: at the paper's 2,000 px views, 20,000
whole frames were ~100 GB): the window its keypoint crops reach, which gives the crops the whole
frame gives, and the segmenter's frame reduced and stored in 8 bits, as it was read."""

from __future__ import annotations

import numpy as np
import pytest

from stages.common.skeleton import body_mask
from stages.formats.crops import body_axis, crop_transform, to_frame
from stages.keypoints import trainer as kp
from stages.refinement import pretrain
from stages.segmentation import trainer as seg
from stages.segmentation.model import reduce
from stages.simulation import domain
from stages.simulation.domain import Ranges, TargetLook, render_samples

LOOK = TargetLook(60.0, 120.0, 4.0, 1.0, 1.0)


def _crops(example: kp.Example, params: kp.Params, draws: int) -> list:
    """`draws` augmented crops of an example, each of its own seed (the same seeds each call)."""
    return [kp.Augment(params, np.random.default_rng(i))(example) for i in range(draws)]


def test_a_window_gives_the_crops_its_whole_frame_gives():
    """Known answer: a bright noise frame (a pixel read beyond the window would read 0, not
    ~180), the larva in the middle and at a corner (the window partly beyond the frame: black
    there, as warp's border), the augmentation at its widest: the same crops within OpenCV's
    rounding (a gray level), the same keypoints."""
    rng = np.random.default_rng(0)
    frame = rng.integers(100, 256, (480, 640)).astype(np.uint8)
    points = rng.uniform(-20, 20, (22, 2))
    wide = kp.Params(crop_size=(64, 32), rotate_deg=180.0, scale_jitter=0.4, shift_jitter=0.2)
    for params in (kp.Params(crop_size=(64, 32)), wide):
        for centre, angle in (((300.0, 250.0), 30.0), ((6.5, 470.0), -70.0)):
            affine = crop_transform(np.array(centre), angle, 0.8, params.crop_size)
            whole = kp.Example("v", 0, frame, points + centre, affine)
            window = kp.window(whole, params)
            assert window.image.size < 0.2 * frame.size
            for a, b in zip(_crops(whole, params, 60), _crops(window, params, 60), strict=True):
                assert np.abs(a[0] - b[0]).max() <= 1.5 / 255  # a level, times the gain
                assert np.abs(a[0] - b[0]).mean() < 0.01 / 255  # in a few pixels
                np.testing.assert_allclose(a[1], b[1], atol=1e-9)
            # and the window is no larger than it must be: the crops' farthest corners (the
            # widest jitter, by `reach`) lie within 2 px of its edge
            h, w = params.crop_size
            corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64)
            centre_px = to_frame(np.array([(w - 1) / 2, (h - 1) / 2]), window.affine)
            farthest = kp.reach(params) / 0.8
            assert window.image.shape[0] == pytest.approx(2 * farthest + 5, abs=1.5)
            assert np.all(np.abs(to_frame(corners, window.affine) - centre_px) <= farthest)


def test_rendered_windows_give_the_crops_of_the_whole_rendered_frames():
    """The round trip on renders: every example as the stage made it before (its whole frame)
    and as it makes it now (the window) gives the same crops and the same validation crops."""
    params = kp.Params(crop_size=(64, 32))
    samples = list(render_samples(LOOK, Ranges(), 2, 6, seed=3))
    windows, _ = pretrain.rendered_sets(samples, 6, params, 1, 192, 1.0, "sim")
    whole = []
    for images, keypoints, _ in samples:
        axes = [body_axis(body_mask(k, *images.shape[1:])) for k in keypoints]
        scale = params.crop_size[0] / (params.margin * float(np.median([a[2] for a in axes])))
        for image, points, (centre, angle, _) in zip(images, keypoints, axes, strict=True):
            affine = crop_transform(centre, angle, scale, params.crop_size)
            whole.append(kp.Example("v", 0, image, points.astype(np.float64), affine))
    assert len(windows) == len(whole) == 6
    for a, b in zip(whole, windows, strict=True):
        for (ia, pa), (ib, pb) in zip(_crops(a, params, 5), _crops(b, params, 5), strict=True):
            assert np.abs(ia - ib).max() <= 1.5 / 255 and np.abs(ia - ib).mean() < 0.01 / 255
            np.testing.assert_allclose(pa, pb, atol=1e-9)
    # validation reads the example's own crop and maps its points back to the example's frame:
    # the window's frame is the whole frame moved, so the errors are the same
    from stages.formats.crops import warp

    for a, b in zip(whole, windows, strict=True):
        ca = warp(a.image, a.affine, params.crop_size)
        cb = warp(b.image, b.affine, params.crop_size)
        assert np.abs(ca.astype(int) - cb).max() <= 1 and np.mean(ca != cb) < 0.01


def test_the_bytes_a_rendered_frame_holds_do_not_grow_with_its_view(monkeypatch):
    """Views of 4 and 8 body lengths (4x the pixels), the same crop: each keypoint example
    holds its window, whose size is set by the larva's length alone (frame_bytes, the figure
    `make bench` computes at the paper's settings, says what a render holds), a fraction of
    the view's bytes, and the smaller the larger the view."""
    p = pretrain.Params(crop_size=(64, 32))
    params = p.keypoint_params()
    for lengths, fraction in ((4.0, 0.3), (8.0, 0.08)):
        monkeypatch.setattr(domain, "VIEW_BODY_LENGTHS", lengths)
        samples = list(render_samples(LOOK, None, 1, 3, seed=1))
        images, keypoints, _ = samples[0]
        view = images.shape[1]
        assert view == int(np.ceil(lengths * LOOK.length_px))
        examples, _ = pretrain.rendered_sets(samples, 3, params, 0, 192, 1.0, "sim")
        length = float(np.median([body_axis(body_mask(k, view, view))[2] for k in keypoints]))
        computed = pretrain.frame_bytes(p, length, view, 1.0)
        assert computed["frame"] == images[0].nbytes
        for ex in examples:
            assert pretrain.held_bytes(ex) == pytest.approx(computed["keypoints"], rel=0.03)
            assert pretrain.held_bytes(ex) < fraction * images[0].nbytes
        # the window is the larva's: the same in any view
        larger = pretrain.frame_bytes(p, length, 3 * view, 1.0)
        assert larger["keypoints"] == computed["keypoints"]
        assert larger["frame"] == 9 * computed["frame"]


def test_the_segmenter_reads_the_frame_it_read_before_from_its_8_bits():
    """Its image is stored as the reduced gray levels: read, it is model.reduce's float32 frame
    bit for bit; the full-resolution mask is held as its patch, whole when asked for."""
    samples = list(render_samples(LOOK, None, 1, 2, seed=2))
    images, keypoints, _ = samples[0]
    mask = body_mask(keypoints[0], *images.shape[1:])
    for factor in (0.37, 1.0):
        ex = seg.example_of("v", 0, images[0], mask, 192, factor)
        assert ex.image.dtype == np.uint8
        assert np.array_equal(ex.pixels(), reduce(images[0], 192, factor)[0])
        assert np.array_equal(ex.full_mask.full(), mask)
        assert ex.full_mask.patch.size < 0.25 * mask.size
