"""labelme JSON of the 22 keypoints, and the simulated annotator that writes it."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest
from labelme import LabelFile

from pipeline.errors import InputError
from stages.common.skeleton import KEYPOINT_NAMES, PAIRS, body_length
from stages.formats.labelme import read_annotation, write_annotation
from stages.simulation.annotator import AnnotatorSettings, annotate
from tests.stages.peristalsis import crawl


@pytest.fixture
def image(tmp_path):
    path = tmp_path / "frames" / "f0000.png"
    path.parent.mkdir()
    cv2.imwrite(str(path), np.zeros((120, 160), np.uint8))
    return path


def test_round_trip_and_labelme_opens_it(tmp_path, image):
    kp = np.random.default_rng(0).uniform(10, 100, (22, 2)).astype(np.float32)
    kp[5] = np.nan  # not clicked
    json_path = write_annotation(tmp_path / "frames" / "f0000.json", "f0000.png", kp, 160, 120)
    back = read_annotation(json_path)
    np.testing.assert_array_equal(back.keypoints, kp)
    assert (back.width, back.height, back.simulated) == (160, 120, False)
    opened = LabelFile(str(json_path))  # labelme itself loads it, image and all
    labels = [s["label"] for s in opened.shapes]
    assert labels == [n for i, n in enumerate(KEYPOINT_NAMES) if i != 5]
    assert all(s["shape_type"] == "point" for s in opened.shapes)


def test_absolute_image_path_is_stored_relative(tmp_path, image):
    json_path = write_annotation(tmp_path / "frames" / "a.json", image, np.zeros((22, 2)), 160, 120)
    assert json.loads(json_path.read_text())["imagePath"] == "f0000.png"


@pytest.mark.parametrize(
    ("shape", "message"),
    [
        ({"label": "nose", "points": [[1, 2]], "shape_type": "point"}, "unknown label"),
        ({"label": "head", "points": [[1, 2], [3, 4]], "shape_type": "line"}, "single point"),
    ],
)
def test_bad_files_name_the_problem(tmp_path, shape, message):
    path = tmp_path / "bad.json"
    path.write_text(
        json.dumps({"shapes": [shape], "imagePath": "x.png", "imageWidth": 9, "imageHeight": 9})
    )
    with pytest.raises(InputError, match=message):
        read_annotation(path)
    path.write_text("{not json")
    with pytest.raises(InputError, match="not a readable labelme JSON"):
        read_annotation(path)


def _labelme_text(shapes: str, width: object = 9) -> str:
    """A labelme file's text around `shapes` (JSON text: NaN and Infinity are kept as written)."""
    size = json.dumps({"imagePath": "x.png", "imageWidth": width, "imageHeight": 9})
    return '{"shapes": [' + shapes + "], " + size[1:]


@pytest.mark.parametrize("x", ["NaN", "Infinity", "-Infinity", "1e999", "1e308", "1" + "0" * 400])
def test_a_coordinate_that_is_not_a_finite_number_is_refused_by_name(tmp_path, x):
    # JSON's NaN and Infinity (and 1e999, which parses as infinity) are floats to Python: a
    # hidden point is a deleted point, never a number that is not one; 1e308 is infinity once
    # stored as float32, and a 401-digit integer no float at all (found by the importer's fuzz
    # test: it was imported as x = inf beside a finite y)
    path = tmp_path / "bad.json"
    path.write_text(_labelme_text(f'{{"label": "head", "points": [[{x}, 10.0]]}}'))
    with pytest.raises(InputError, match=r"label 'head': point \[.*\] is not a finite position"):
        read_annotation(path)


@pytest.mark.parametrize(
    ("width", "shown"), [(-4, "-4"), (1.5, "1.5"), ("9", "'9'"), (True, "True")]
)
def test_an_image_size_that_is_not_a_whole_number_of_pixels_is_refused(tmp_path, width, shown):
    path = tmp_path / "bad.json"
    path.write_text(_labelme_text("", width=width))
    with pytest.raises(
        InputError, match=f"imageWidth must be a whole number of pixels, got {shown}"
    ):
        read_annotation(path)


def test_a_file_saved_with_a_byte_order_mark_reads_as_any_other(tmp_path, image):
    kp = np.random.default_rng(1).uniform(10, 100, (22, 2)).astype(np.float32)
    plain = write_annotation(tmp_path / "frames" / "f0000.json", "f0000.png", kp, 160, 120)
    marked = tmp_path / "frames" / "marked.json"
    marked.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    np.testing.assert_array_equal(read_annotation(marked).keypoints, kp)


def test_annotator_click_noise_and_marking(tmp_path, image):
    truth = crawl(60, body_length=100.0)
    jsons = [tmp_path / "frames" / f"f{i:04d}.json" for i in range(60)]
    slips = annotate(
        jsons,
        ["f0000.png"] * 60,
        truth,
        (1000, 1000),
        np.random.default_rng(0),
        AnnotatorSettings(swap_rate=0.0, misplace_rate=0.0),
    )
    assert slips == []
    read = [read_annotation(p) for p in jsons]
    assert all(a.simulated and "simulated" in a.description for a in read)
    error = np.stack([a.keypoints for a in read]) - truth
    noise_sd = error.std() / body_length(truth).mean()
    assert noise_sd == pytest.approx(0.01, rel=0.15)


def test_annotator_reports_its_slips(tmp_path, image):
    truth = crawl(40, body_length=100.0)
    jsons = [tmp_path / "frames" / f"f{i:04d}.json" for i in range(40)]
    settings = AnnotatorSettings(click_noise=0.0, swap_rate=0.25, misplace_rate=0.02)
    slips = annotate(
        jsons, ["f0000.png"] * 40, truth, (1000, 1000), np.random.default_rng(1), settings
    )
    swapped = {s.json_path for s in slips if s.kind == "swap_sides"}
    misplaced = {(s.json_path, k) for s in slips if s.kind == "misplaced" for k in s.keypoints}
    assert swapped and misplaced
    for path, true in zip(jsons, truth, strict=True):
        got = read_annotation(path).keypoints
        expected = true.copy()
        if path in swapped:
            expected[PAIRS[:, 0]], expected[PAIRS[:, 1]] = true[PAIRS[:, 1]], true[PAIRS[:, 0]]
        wrong = np.linalg.norm(got - expected, axis=1) > 1.0
        assert {k for k in np.nonzero(wrong)[0]} == {k for p, k in misplaced if p == path}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (_labelme_text('{"label": ["head"], "points": [[1, 2]]}'), "label must be a name"),
        (_labelme_text('{"label": null, "points": [[1, 2]]}'), "a shape's label must be a name"),
        (_labelme_text("").replace('"x.png"', "null"), "imagePath must be a file name, got None"),
        (_labelme_text("")[:-1] + ', "flags": [1]}', "flags must be an object of check boxes"),
    ],
)
def test_a_field_of_the_wrong_type_is_refused_by_name(tmp_path, text, message):
    # found by the importer's fuzz test: each was a TypeError or AttributeError before
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(InputError, match=re.escape(message)):
        read_annotation(path)
