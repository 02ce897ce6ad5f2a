"""Real frames with reference keypoints (stages/formats/real_frames.py) and the views
score-real makes of them (stages/scoring/score_real.py): read as a lab hands them over, bad
folders refused in one line naming the file, and every view keeping the reference on the larva."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile

from pipeline.errors import InputError
from stages.common.skeleton import body_mask
from stages.formats import real_frames
from stages.scoring.score_real import View, field_level, in_field, shrunk, turned
from tests.stages.drawn_larva import draw, straight_pose

SIZE = (120, 80)  # height, width: a larva that fills most of the frame


def poses(n: int) -> np.ndarray:
    return np.stack(
        [straight_pose(centre=(40.0, 60.0), angle_deg=80 + 5 * i, length=90.0, half_width=14.0)
         for i in range(n)]
    )  # fmt: skip


def real_folder(tmp_path, n=4, keypoints=None, frames=None):
    folder = tmp_path / "real"
    folder.mkdir()
    points = poses(n)
    stack = (
        np.stack([draw(p, SIZE, seed=i) for i, p in enumerate(points)])
        if frames is None
        else frames
    )
    tifffile.imwrite(folder / "frames.tif", stack, photometric="minisblack")
    if keypoints is not False:
        np.save(folder / "keypoints.npy", points if keypoints is None else keypoints)
    return folder, points


def test_frames_and_keypoints_are_read_as_handed_over(tmp_path):
    folder, points = real_folder(tmp_path)
    (folder / "overlay.gif").write_bytes(b"GIF89a")  # not a frame source: left alone
    (folder / "README.md").write_text("the authors' frames")
    real = real_frames.read(folder)
    assert len(real.frames) == 4 and real.size == SIZE and real.frames[0].dtype == np.uint8
    np.testing.assert_array_equal(real.keypoints, points)
    assert real.frames_path.name == "frames.tif" and real.keypoints_path.name == "keypoints.npy"


def test_sixteen_bit_frames_come_to_eight_bits_as_stored_frames_are_read(tmp_path):
    stack = np.full((2, *SIZE), 51200, np.uint16)
    folder, _ = real_folder(tmp_path, n=2, frames=stack)
    assert real_frames.read(folder).frames[0].max() == 200


def test_frames_without_keypoints_are_read_with_no_reference(tmp_path):
    folder, _ = real_folder(tmp_path, keypoints=False)
    assert real_frames.read(folder).keypoints is None


@pytest.mark.parametrize(
    ("keypoints", "problem"),
    [
        (np.zeros((4, 20, 2)), "shape (4, 20, 2); expected (frames, 22, 2)"),
        (np.zeros((3, 22, 2)), "keypoints of 3 frames for 4 frames"),
        (np.full((4, 22, 2), 500.0), "outside the 80 x 120 frames: keypoints of frames of"),
        (np.full((4, 22, 2), np.inf), "an infinite coordinate"),
        (np.array([["a"] * 2] * 22 * 4).reshape(4, 22, 2), "of type <U1; expected numbers"),
    ],
)  # fmt: skip
def test_keypoints_that_do_not_fit_the_frames_are_refused_naming_the_file(
    tmp_path, keypoints, problem
):
    folder, _ = real_folder(tmp_path, keypoints=keypoints)
    with pytest.raises(InputError, match=r"keypoints\.npy") as error:
        real_frames.read(folder)
    assert problem in str(error.value)


def test_a_folder_with_no_frames_or_two_sources_says_what_to_do(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="holds no frames"):
        real_frames.read(empty)
    folder, _ = real_folder(tmp_path)
    tifffile.imwrite(folder / "more.tif", np.zeros((4, *SIZE), np.uint8), photometric="minisblack")
    with pytest.raises(InputError, match=r"2 frame sources .*name one with score-real\.frames"):
        real_frames.read(folder)
    assert real_frames.read(folder, frames_name="frames.tif").frames_path.name == "frames.tif"
    np.save(folder / "other.npy", poses(4))
    with pytest.raises(InputError, match=r"score-real\.keypoints"):
        real_frames.read(folder, frames_name="frames.tif")
    with pytest.raises(InputError, match=r"nothing\.npy: no such file"):
        real_frames.read(folder, "frames.tif", "nothing.npy")
    with pytest.raises(InputError, match="no such folder"):
        real_frames.read(tmp_path / "absent")


def test_a_damaged_stack_is_refused_naming_it(tmp_path):
    folder, _ = real_folder(tmp_path)
    (folder / "frames.tif").write_bytes(b"II*\x00 not a tiff")
    with pytest.raises(InputError, match=r"frames\.tif"):
        real_frames.read(folder)


@pytest.mark.parametrize(
    "make",
    [
        lambda v, lvl, rng: turned(v, 35.0, lvl, rng),
        lambda v, lvl, rng: turned(v, 90.0, lvl, rng),
        lambda v, lvl, rng: turned(v, 180.0, lvl, rng),
        lambda v, lvl, rng: shrunk(v, 0.3, lvl, rng),
        lambda v, lvl, rng: in_field(v, 2.5, lvl, rng),
    ],
)
def test_every_view_keeps_the_reference_on_the_larva(make):
    """Known answer: the drawn larva's mask in the view and the outline of the moved
    reference keypoints are the same region; the new field has the border's level."""
    points = poses(2)
    view = View("as_is", [draw(p, SIZE, seed=i) for i, p in enumerate(points)], points)
    level = field_level(view.frames)
    other = make(view, level, np.random.default_rng(0))
    for frame, pose in zip(other.frames, other.keypoints, strict=True):
        bright = frame > 0.5 * frame.max()
        outline = body_mask(pose, *frame.shape)
        iou = (bright & outline).sum() / (bright | outline).sum()
        assert iou > 0.7, (other.name, iou)
        assert abs(np.median(frame[~outline]) - level[0]) <= 3
