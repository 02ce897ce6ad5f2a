"""The crop geometry: exact round trips between frame and crop, the body axis of a mask, and the
crop stage's stack and table (a missing frame stays missing)."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.errors import InputError
from stages.common.skeleton import HEAD, TAIL, body_mask
from stages.formats import crops
from stages.formats.crops import body_axis, crop_transform, to_crop, to_frame, warp
from stages.formats.segments import COLUMNS
from stages.segmentation import crop
from tests.stages.drawn_larva import draw, straight_pose, write_frames
from tests.stages.synthetic_videos import run_stage


@pytest.mark.parametrize(
    "centre, angle, scale, size",
    [
        ((50.0, 40.0), 0.0, 1.0, (64, 32)),
        ((200.3, 121.7), 37.5, 0.43, (256, 128)),
        ((10.0, 300.0), -120.0, 2.5, (96, 64)),
        ((999.9, 0.5), 179.0, 0.125, (64, 64)),
    ],
)
def test_points_go_to_the_crop_and_back_exactly(centre, angle, scale, size):
    rng = np.random.default_rng(1)
    points = np.asarray(centre) + rng.uniform(-80, 80, (22, 2))
    affine = crop_transform(np.asarray(centre), angle, scale, size)
    back = to_frame(to_crop(points, affine), affine)
    assert np.abs(back - points).max() < 0.01
    # Known answers: the centre lands in the crop's middle, and a point one body unit along the
    # axis lands straight above or below it, `scale` crop px away (the axis turned vertical).
    height, width = size
    middle = np.array([(width - 1) / 2, (height - 1) / 2])
    # (1e-3: cv2.getRotationMatrix2D takes the centre as float32, 2e-5 px off at x = 1000)
    np.testing.assert_allclose(to_crop(np.asarray(centre), affine), middle, atol=1e-3)
    a = np.radians(angle)
    along = to_crop(np.asarray(centre) + 10 * np.array([np.cos(a), np.sin(a)]), affine)
    np.testing.assert_allclose(np.abs(along - middle), [0.0, 10 * scale], atol=1e-3)


def test_points_keep_leading_axes():
    affine = crop_transform(np.array([30.0, 30.0]), 20.0, 0.8, (64, 32))
    points = np.random.default_rng(0).uniform(0, 60, (3, 5, 22, 2))
    out = to_crop(points, affine)
    assert out.shape == points.shape
    np.testing.assert_allclose(out[1, 2], to_crop(points[1, 2], affine))


@pytest.mark.parametrize("angle", [0.0, 25.0, 90.0, 133.0, -60.0])
def test_body_axis_of_an_elongated_mask(angle):
    mask = np.zeros((200, 240), np.uint8)
    # An ellipse 120 px long, 24 px wide, centred at (118.0, 97.0).
    cv2.ellipse(mask, (118, 97), (60, 12), angle, 0, 360, 1, thickness=cv2.FILLED)
    centre, found, length = body_axis(mask.astype(bool))
    np.testing.assert_allclose(centre, [118.0, 97.0], atol=0.6)
    # The axis has no direction: compare modulo 180 degrees.
    assert abs((found - angle + 90.0) % 180.0 - 90.0) < 1.0
    assert abs(length - 121.0) < 2.5  # 2 x 60 + 1 px: the extent counts pixels, ends included


def test_body_axis_of_nothing_is_none():
    assert body_axis(np.zeros((20, 20), bool)) is None
    one = np.zeros((20, 20), bool)
    one[3, 4] = True
    assert body_axis(one) is None


@pytest.mark.parametrize("angle", [15.0, 100.0, -150.0])
def test_the_warped_larva_puts_its_head_where_to_crop_puts_the_head_keypoint(angle):
    pose = straight_pose(centre=(70.0, 58.0), angle_deg=angle, length=60.0)
    image = draw(pose, size=(128, 140))
    centre, axis, length = body_axis(body_mask(pose, 128, 140))
    size = (64, 32)
    scale = size[0] / (1.3 * length)
    affine = crop_transform(centre, axis, scale, size)
    picture = warp(image, affine, size)
    assert picture.shape == size
    head, tail = to_crop(pose[[HEAD, TAIL]], affine)
    # The head spot is the brightest place of the crop (smoothed against the camera noise); it
    # sits on the body's tip, so its peak leans a little into the body.
    smooth = cv2.GaussianBlur(picture.astype(np.float32), (0, 0), 1.0)
    y, x = np.unravel_index(np.argmax(smooth), smooth.shape)
    assert np.hypot(x - head[0], y - head[1]) <= 2.5
    # Exactly: the crop of the spot alone (the same frame drawn without it, subtracted) is
    # centred where to_crop puts the head keypoint.
    spot = picture.astype(np.float64) - warp(draw(pose, (128, 140), head_spot=False), affine, size)
    spot = np.clip(spot, 0, None)
    ys, xs = np.mgrid[0 : size[0], 0 : size[1]]
    centroid = np.array([(xs * spot).sum(), (ys * spot).sum()]) / spot.sum()
    assert np.hypot(*(centroid - head)) < 0.15
    # Body vertical, in the middle: head and tail on the crop's centre column.
    assert abs(head[0] - (size[1] - 1) / 2) < 1.0 and abs(tail[0] - (size[1] - 1) / 2) < 1.0
    assert abs(abs(head[1] - tail[1]) - 60.0 * scale) < 2.0


def _segments(frames: pd.DataFrame, masks: list[np.ndarray | None]) -> pd.DataFrame:
    rows = []
    for row, mask in zip(frames.itertuples(index=False), masks, strict=True):
        if mask is None:
            rows.append((row.frame, row.source_frame, "missing", *[np.nan] * 10, 0))
            continue
        (cx, cy), angle, length = body_axis(mask)
        ys, xs = np.nonzero(mask)
        box = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        found = (cx, cy, angle, length)
        rows.append((row.frame, row.source_frame, "ok", 1.0, *box, int(mask.sum()), *found, 0))
    return pd.DataFrame(rows, columns=COLUMNS)


def test_crop_stage_writes_one_crop_per_frame_and_keeps_missing_frames_missing(tmp_path):
    poses = [straight_pose(angle_deg=a) for a in (0.0, 50.0, 120.0)]
    folder = write_frames(tmp_path / "frames", "vid", [draw(p) for p in poses])
    frames = pd.read_csv(folder / "frames.csv")
    masks = [body_mask(poses[0], 128, 128), None, body_mask(poses[2], 128, 128)]
    segments = tmp_path / "segments"
    segments.mkdir()
    _segments(frames, masks).to_csv(segments / "segments.csv", index=False)
    out = tmp_path / "crops"
    run_stage(crop, {"frames": folder, "segments": segments}, out, item="vid", size=(64, 32))
    stack, table, meta = crops.read_crops(out)
    assert stack.shape == (3, 64, 32) and stack.dtype == np.uint8
    assert table["status"].tolist() == ["ok", "missing", "ok"]
    assert np.isnan(table.loc[1, crops.AFFINE].to_numpy(float)).all()
    assert not stack[1].any() and stack[0].max() > 100 and stack[2].max() > 100
    assert meta["size"] == [64, 32]
    # One scale for the video: the median body length times the margin fills the height.
    lengths = [body_axis(m)[2] for m in masks if m is not None]
    assert meta["scale"] == pytest.approx(64 / (1.3 * np.median(lengths)))
    # The stored transform is the one that maps the frame's keypoints into its crop.
    affine = table.loc[2, crops.AFFINE].to_numpy(float).reshape(2, 3)
    head = to_crop(poses[2][HEAD], affine)
    assert 0 <= head[0] < 32 and 0 <= head[1] < 64


def test_crop_stage_refuses_a_video_with_no_larva_found(tmp_path):
    folder = write_frames(tmp_path / "frames", "vid", [np.zeros((64, 64), np.uint8)])
    segments = tmp_path / "segments"
    segments.mkdir()
    _segments(pd.read_csv(folder / "frames.csv"), [None]).to_csv(
        segments / "segments.csv", index=False
    )
    with pytest.raises(InputError, match="found the larva in no frame") as info:
        run_stage(crop, {"frames": folder, "segments": segments}, tmp_path / "out", item="vid")
    assert "segments.csv" in str(info.value) and "\n" not in str(info.value)
