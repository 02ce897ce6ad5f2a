"""The larva drawing: contour, segment lines, head, guide, head trace, time; side by side."""

import numpy as np
from PIL import Image

from stages.common import drawing
from stages.common.skeleton import HEAD, PAIRS, TAIL, contour_from_centerline


def straight_larva(x0: float = 0.0) -> np.ndarray:
    """A straight larva 10 long along x (tail at x0, head at x0 + 10), 2 wide."""
    nodes = np.stack([np.linspace(x0, x0 + 10, 12), np.zeros(12)], axis=-1)
    return contour_from_centerline(nodes, np.full(10, 1.0))


def colour_at(image: Image.Image, xy) -> tuple[int, int, int]:
    return image.getpixel((round(xy[0]), round(xy[1])))


def test_one_panel_shows_contour_segment_lines_head_guide_and_trace():
    # Crawling sideways, so the head's trace stays clear of the last body drawn.
    poses = np.stack([straight_larva() + np.array([0.0, y]) for y in np.linspace(0, 5, 8)])
    guide = np.stack([np.full(5, 12.0), np.linspace(0, 5, 5)], axis=-1)
    panel = drawing.Panel("synthesized", poses, guide, n_given=3, colour=(40, 60, 170))
    frames = drawing.animation_frames([panel], fps=3.0, size=200)
    assert len(frames) == 8 and frames[0].size == (200, 200)
    everything = [poses, guide]
    view = drawing.fit_view(everything, 200, 12, 34)
    last = frames[-1]
    # The head is a filled dot of the panel's colour; given frames are drawn lighter.
    assert colour_at(last, view.px(poses[-1, HEAD : HEAD + 1])[0]) == (40, 60, 170)
    assert colour_at(frames[0], view.px(poses[0, HEAD : HEAD + 1])[0]) != (40, 60, 170)
    # A segment line joins the two sides: its midpoint (on the centerline) is not background.
    a, b = PAIRS[4]
    middle = view.px((poses[-1, a] + poses[-1, b])[None] / 2)[0]
    assert colour_at(last, middle) != (255, 255, 255)
    # The guide is grey, the head trace red.
    assert colour_at(last, view.px(guide[2:3])[0]) == drawing.GUIDE
    trace_point = view.px(((poses[3, HEAD] + poses[4, HEAD]) / 2)[None])[0]
    assert colour_at(last, (trace_point[0], trace_point[1])) in (drawing.TRACE, (40, 60, 170))
    # The frame time is written: the text corner changes from frame to frame.
    corner = (0, 16, 120, 30)
    assert np.any(np.asarray(frames[0].crop(corner)) != np.asarray(frames[5].crop(corner)))
    # The tail is a hollow dot: its centre shows the contour's fill, not the solid colour.
    assert colour_at(last, view.px(poses[-1, TAIL : TAIL + 1])[0]) != (40, 60, 170)


def test_side_by_side_panels_share_one_scale():
    real = np.stack([straight_larva(0)] * 4)
    synth = np.stack([straight_larva(0) * 0.5] * 4)  # half the size
    frames = drawing.animation_frames(
        [drawing.Panel("real", real), drawing.Panel("synthesized", synth)], fps=3.0, size=160
    )
    image = np.asarray(frames[0])
    assert image.shape == (160, 320, 3)

    def drawn_width(half: np.ndarray) -> int:
        rows = half[60:125, 3:]  # below the text, above the scale bar, off the divider
        columns = np.flatnonzero((rows != 255).any(axis=(0, 2)))
        return columns.max() - columns.min()

    left, right = drawn_width(image[:, :160]), drawn_width(image[:, 160:])
    assert abs(right / left - 0.5) < 0.1  # the smaller larva looks smaller


def test_gif_and_labelled_frames(tmp_path):
    poses = np.stack([straight_larva(x) for x in range(4)])
    drawing.write_animation(tmp_path / "a.gif", [drawing.Panel("x", poses)], fps=3.0, size=64)
    with Image.open(tmp_path / "a.gif") as gif:
        assert gif.n_frames == 4 and gif.info["duration"] == 330
    frame = np.full((100, 100), 40, np.uint8)
    pose = straight_larva(40) + np.array([0.0, 50.0])
    box = drawing.crop_box(pose[None], 5, frame.shape)
    assert box[2] - box[0] == box[3] - box[1]
    labelled = drawing.labelled_frame(frame, pose, box, 3.0, "t = 0.0 s")
    assert labelled.size == (3 * (box[2] - box[0]),) * 2
    colours = drawing.keypoint_colours(22)
    head = (np.asarray(pose[HEAD]) - box[:2]) * 3
    assert colour_at(labelled, head) == colours[HEAD]
