"""FrameMask: a mask held as its patch of the frame gives what the full-frame array gives."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.errors import InputError
from stages.formats.crops import body_axis
from stages.segmentation.mask import FrameMask
from stages.segmentation.segmenters import prefetched, read_frames


def an_ellipse(shape=(120, 200)) -> np.ndarray:
    full = np.zeros(shape, np.uint8)
    cv2.ellipse(full, (140, 50), (40, 9), 30, 0, 360, 1, thickness=-1)
    return full.astype(bool)


def test_a_full_mask_round_trips_through_its_patch():
    full = an_ellipse()
    mask = FrameMask.from_full(full)
    ys, xs = np.nonzero(full)
    assert (mask.x0, mask.y0) == (xs.min(), ys.min()) and mask.shape == full.shape
    assert mask.patch.shape == (ys.max() - ys.min() + 1, xs.max() - xs.min() + 1)
    np.testing.assert_array_equal(mask.full(), full)
    assert mask.area == full.sum()
    np.testing.assert_array_equal(mask.box(), [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    # the body axis is the full mask's, in frame pixels
    (cx, cy), angle, length = mask.axis()
    (fx, fy), full_angle, full_length = body_axis(full)
    np.testing.assert_allclose([cx, cy, angle, length], [fx, fy, full_angle, full_length])


def test_a_window_is_cut_to_the_frame_and_padded_where_the_patch_ends():
    full = an_ellipse()
    mask = FrameMask.from_full(full)
    np.testing.assert_array_equal(mask.window(90, 10, 190, 95), full[10:95, 90:190])
    np.testing.assert_array_equal(mask.window(-10, -5, 30, 20), full[:20, :30])  # all False
    np.testing.assert_array_equal(mask.window(150, 40, 260, 130), full[40:, 150:])
    # a patch with empty rows around its pixels is cut to them, the frame position kept
    loose = FrameMask(np.pad(mask.patch, 3), mask.x0 - 3, mask.y0 - 3, mask.shape)
    tight = loose.tight()
    assert (tight.x0, tight.y0, tight.patch.shape) == (mask.x0, mask.y0, mask.patch.shape)


def test_an_empty_mask_has_no_box_and_no_axis():
    empty = FrameMask.from_full(np.zeros((30, 40), bool))
    assert empty.area == 0 and empty.box() is None and empty.axis() is None
    assert empty.full().shape == (30, 40) and not empty.full().any()


def test_frames_are_read_ahead_in_order_and_a_bad_one_is_named(tmp_path):
    names = []
    for i in range(7):
        names.append(f"{i:06d}.png")
        cv2.imwrite(str(tmp_path / names[-1]), np.full((8, 10), 10 * i, np.uint8))
    batches = [names[0:3], names[3:6], names[6:]]
    read = list(prefetched(tmp_path, batches))
    assert [[int(image[0, 0]) for image in batch] for batch in read] == [
        [0, 10, 20],
        [30, 40, 50],
        [60],
    ]
    assert list(prefetched(tmp_path, [])) == []
    (tmp_path / "000004.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match=r"000004\.png.*cannot read the stored frame"):
        list(prefetched(tmp_path, batches))
    with pytest.raises(InputError, match=r"000004\.png"):
        read_frames(tmp_path, names)


def test_a_mask_turns_a_quarter_as_its_frame_does():
    rng = np.random.default_rng(0)
    full = np.zeros((9, 14), bool)
    full[2:6, 3:11] = rng.uniform(size=(4, 8)) > 0.3
    mask = FrameMask.from_full(full)
    for k in (1, 2, 3, -1):
        assert np.array_equal(mask.rot90(k).full(), np.rot90(full, k))
    assert np.array_equal(mask.rot90().rot90(-1).full(), full)
