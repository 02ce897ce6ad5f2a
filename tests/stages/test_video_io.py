"""Reading sources: every codec path returns exactly the wanted frames, and skips the rest."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
import tifffile

from stages.common.video_io import VideoProblem, numbered_images, probe, read_frames, write_video
from tests.stages.synthetic_videos import index_frame, read_index

WANTED = [0, 5, 13, 14, 50, 119]


@pytest.mark.parametrize(
    ("codec", "suffix", "options", "can_skip"),
    [
        ("mjpeg", ".avi", None, True),
        ("rawvideo", ".avi", None, True),
        ("ffv1", ".mkv", {"g": "12"}, True),  # inter frames without reordering: GOP replay
        ("libx264", ".mp4", None, False),
        ("libx264", ".mov", None, False),
    ],
)
def test_containers_give_exactly_the_wanted_frames(tmp_path, codec, suffix, options, can_skip):
    path = tmp_path / f"v{suffix}"
    write_video(path, (index_frame(i) for i in range(120)), Fraction(30000, 1001), codec, options)
    info = probe(path)
    assert (info.n_frames, info.width, info.height) == (120, 192, 64)
    assert info.fps == Fraction(30000, 1001)
    assert info.can_skip == can_skip
    reader = read_frames(info, WANTED)
    got = [(index, read_index(image)) for index, image in reader]
    assert got == [(i, i) for i in WANTED]
    assert reader.problem is None
    if codec in ("mjpeg", "rawvideo"):
        assert reader.decoded == len(WANTED)  # intra-only: nothing else is decoded
    if codec == "ffv1":
        # 0 | 1-5 (after 0) | 12-13 (keyframe 12) | 14 | 48-50 (keyframe 48) | 108-119
        assert reader.decoded == 1 + 5 + 2 + 1 + 3 + 12
    if codec == "libx264":
        assert reader.decoded == 120  # sequential decode up to the last wanted frame


def test_tiff_stack_and_image_folder(tmp_path):
    stack = np.stack([index_frame(i).astype(np.uint16) * 200 for i in range(40)])
    tifffile.imwrite(tmp_path / "s.tif", stack, imagej=True, metadata={"axes": "TYX", "fps": 100.0})
    info = probe(tmp_path / "s.tif")
    assert (info.kind, info.n_frames, info.fps) == ("tiff", 40, 100)
    got = dict(read_frames(info, [3, 39]))
    assert got[3].dtype == np.uint16
    assert np.array_equal(got[39], stack[39])

    folder = tmp_path / "imgs"
    folder.mkdir()
    import cv2

    for i in range(30):  # names not zero-padded: order comes from the number, not the text
        cv2.imwrite(str(folder / f"img_{i}.png"), index_frame(i))
    assert [f.name for f in numbered_images(folder)][:3] == ["img_0.png", "img_1.png", "img_2.png"]
    info = probe(folder)
    assert (info.kind, info.n_frames, info.fps) == ("images", 30, None)
    assert [read_index(im) for _, im in read_frames(info, [2, 10, 29])] == [2, 10, 29]


def test_truncated_file_keeps_what_was_read(tmp_path):
    path = tmp_path / "v.avi"
    write_video(path, (index_frame(i) for i in range(100)), 100, "mjpeg")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    info = probe(path)
    assert info.n_frames == 100  # the header still promises 100 frames
    reader = read_frames(info, range(0, 100, 10))
    got = [read_index(image) for _, image in reader]
    assert got == list(range(0, 10 * len(got), 10)) and 2 <= len(got) <= 6
    assert reader.problem.last_good_frame == got[-1]
    assert reader.problem.failed_frame == got[-1] + 10


def test_problems_are_named(tmp_path):
    (tmp_path / "fake.avi").write_text("not a video")
    with pytest.raises(VideoProblem) as error:
        probe(tmp_path / "fake.avi")
    assert error.value.code == "not_a_video"
    folder = tmp_path / "mixed"
    folder.mkdir()
    import cv2

    cv2.imwrite(str(folder / "f000.png"), np.zeros((10, 20), np.uint8))
    cv2.imwrite(str(folder / "f001.png"), np.zeros((12, 20), np.uint8))
    with pytest.raises(VideoProblem, match=r"f000.png is 20x10, f001.png is 20x12") as error:
        probe(folder)
    assert error.value.code == "mixed_sizes"
