"""Reading poses off crops (stages/keypoints/reading.py): the crop's and the pose's axes, and the
recut of a crop the mask put off the larva."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from stages.common.skeleton import body_mask
from stages.formats.crops import body_axis, crop_transform, to_frame, warp
from stages.keypoints import estimate, reading
from tests.stages.drawn_larva import straight_pose

SIZE = (64, 32)  # crop (height, width)
FRAME = (240, 320)
LENGTH = 100.0
TRUE_CENTRE, TRUE_ANGLE = np.array([160.0, 120.0]), 30.0


@pytest.mark.parametrize("angle", [0.0, 30.0, 90.0, 135.0, -60.0])
def test_crop_axis_gives_back_the_centre_and_axis_a_crop_was_cut_on(angle):
    centre = np.array([101.5, 57.25])
    middle, axis = reading.crop_axis(crop_transform(centre, angle, 0.7, SIZE), SIZE)
    np.testing.assert_allclose(middle, centre, atol=1e-9)
    assert reading.axis_turn(axis, angle) < 1e-6


def test_pose_axis_is_the_body_axis_of_the_pose_outline():
    pose = straight_pose(centre=(150.0, 90.0), angle_deg=40.0, length=80.0)
    centre, angle = reading.pose_axis(pose)
    whole = body_axis(body_mask(pose, *FRAME))
    np.testing.assert_allclose(centre, whole[0], atol=1e-6)
    assert abs(angle - whole[1]) < 1e-6
    assert reading.axis_turn(angle, 40.0) < 1.0
    assert reading.pose_axis(np.full((22, 2), np.nan)) is None


def test_axis_turn_has_no_sign():
    assert reading.axis_turn(10.0, 190.0) == pytest.approx(0.0)
    assert reading.axis_turn(-80.0, 80.0) == pytest.approx(20.0)
    assert reading.axis_turn(0.0, 90.0) == pytest.approx(90.0)


def fake_reader(full_area: float):
    """A keypoint model that reads the bright pixels of a crop as a straight larva over their
    extent, as sure as the share of the larva's area it sees (an end cut off: less sure, and
    the pose covers only what is in view)."""

    def read(model, cfg, crops, device, settings):
        points, conf = [], []
        for crop in crops:
            axis = body_axis(crop > 128)
            if axis is None:
                points.append(np.zeros((22, 2)))
                conf.append(np.zeros(22))
                continue
            centre, angle, length = axis
            points.append(straight_pose(centre, angle, length - 1.0, half_width=3.0))
            conf.append(np.full(22, min(1.0, (crop > 128).sum() / full_area)))
        return np.stack(points), np.stack(conf)

    return read


def frames_and_cuts(scale: float):
    image = np.zeros(FRAME, np.uint8)
    image[body_mask(straight_pose(TRUE_CENTRE, TRUE_ANGLE, LENGTH, half_width=8.0), *FRAME)] = 200
    right = crop_transform(TRUE_CENTRE, TRUE_ANGLE, scale, SIZE)
    # A mask that took in something beside the larva: its centre 0.4 body lengths along and
    # 0.15 across the body, its axis turned 25 degrees.
    a = np.radians(TRUE_ANGLE)
    shift = 0.4 * LENGTH * np.array([np.cos(a), np.sin(a)]) + 0.15 * LENGTH * np.array(
        [-np.sin(a), np.cos(a)]
    )
    wrong = crop_transform(TRUE_CENTRE + shift, TRUE_ANGLE + 25.0, scale, SIZE)
    return image, np.stack([right, wrong])


def first_reads(image, affines, read):
    crops = np.stack([warp(image, a, SIZE) for a in affines])
    points, conf = read(None, None, crops, None, None)
    poses = np.stack([to_frame(p, a) for p, a in zip(points, affines, strict=True)])
    return poses, conf


def test_a_crop_the_mask_put_off_the_larva_is_cut_again_around_the_pose(monkeypatch):
    scale = SIZE[0] / (1.3 * LENGTH)
    image, affines = frames_and_cuts(scale)
    full_area = (warp(image, affines[0], SIZE) > 128).sum()
    read = fake_reader(full_area)
    monkeypatch.setattr(reading, "read_keypoints", read)
    poses, conf = first_reads(image, affines, read)
    assert conf[1].mean() < 0.9 * conf[0].mean()  # the wrong crop cuts the larva's end off
    before = poses.copy()
    settings = estimate.Params(recut_passes=3)
    cfg = SimpleNamespace(crop_size=SIZE)
    kept = reading.recut(
        None, cfg, "cpu", settings, poses, conf, affines, lambda i: image, scale, 1.3
    )
    assert kept == 1
    np.testing.assert_array_equal(poses[0], before[0])  # the right crop keeps its read
    centre, angle = reading.pose_axis(poses[1])
    assert np.linalg.norm(centre - TRUE_CENTRE) < 0.03 * LENGTH
    assert reading.axis_turn(angle, TRUE_ANGLE) < 3.0
    assert conf[1].mean() == pytest.approx(conf[0].mean(), rel=0.05)
    middle, _ = reading.crop_axis(affines[1], SIZE)
    assert np.linalg.norm(middle - TRUE_CENTRE) < 0.05 * LENGTH  # the crop it was read in


def test_a_recut_read_the_model_is_less_sure_of_is_not_taken(monkeypatch):
    scale = SIZE[0] / (1.3 * LENGTH)
    image, affines = frames_and_cuts(scale)
    read = fake_reader((warp(image, affines[0], SIZE) > 128).sum())
    monkeypatch.setattr(reading, "read_keypoints", read)
    poses, conf = first_reads(image, affines, read)
    before, was = poses.copy(), affines.copy()
    blank = np.zeros(FRAME, np.uint8)  # the frame read again shows nothing: confidence 0
    settings = estimate.Params(recut_passes=2)
    cfg = SimpleNamespace(crop_size=SIZE)
    kept = reading.recut(
        None, cfg, "cpu", settings, poses, conf, affines, lambda i: blank, scale, 1.3
    )
    assert kept == 0
    np.testing.assert_array_equal(poses, before)
    np.testing.assert_array_equal(affines, was)


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("recut_passes", -1, "estimate.recut_passes must be 0 or more"),
        ("recut_offset", 0.0, "estimate.recut_offset must be above 0"),
        ("recut_angle", 120.0, "estimate.recut_angle must be in (0, 90]"),
    ],
)
def test_recut_settings_out_of_range_are_refused_naming_the_setting(field, value, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace("]", r"\]")):
        estimate.Params(**{field: value})
