"""The simulator's nuisances: none stays today's frames, the truth never depends on them, the
truth says where each one is, they make frames harder, and bad settings are refused."""

from __future__ import annotations

import hashlib

import av
import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.errors import ConfigError
from stages.common.skeleton import body_mask
from stages.formats import truth as truth_file
from stages.segmentation.classical import classical_mask, mask_iou
from stages.simulation import simulate as sim
from stages.simulation import world
from stages.simulation.nuisance import LEVELS, Nuisances


def _frames(path) -> np.ndarray:
    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="gray") for f in container.decode(video=0)])


def _simulate(tmp_path, name: str, **change):
    params = world.Params(larvae=2, seconds=0.5, size=(160, 160), codec="raw", **change)
    world.simulate(params, 7, tmp_path / name / "videos", tmp_path / name / "truth")
    return [truth_file.load_truth(tmp_path / name / "truth" / v) for v in ("larva_00", "larva_01")]


def test_no_nuisance_gives_the_frames_of_before_byte_for_byte(tmp_path):
    truths = _simulate(tmp_path, "none")
    digest = hashlib.sha256()
    for truth in truths:
        digest.update(_frames(tmp_path / "none" / "videos" / truth.video_file).tobytes())
        digest.update(truth.keypoints.tobytes())
    # The digest of these frames and poses as the simulator made them before nuisances existed.
    assert digest.hexdigest() == "3c65a69520e1384cf06f1f5fe59c8ec35c0abd55ee79b1916106ed0dfff4dba6"


def test_the_truth_does_not_depend_on_the_nuisances(tmp_path):
    clean, mild = _simulate(tmp_path, "none"), _simulate(tmp_path, "mild", nuisance="mild")
    for a, b in zip(clean, mild, strict=True):
        np.testing.assert_array_equal(a.keypoints, b.keypoints)
        np.testing.assert_array_equal(a.box, b.box)
        assert b.nuisance == "mild" and len(b.debris) > 0 and len(b.bubbles) == 1
    frames = [_frames(tmp_path / n / "videos" / "larva_00.avi") for n in ("none", "mild")]
    assert not np.array_equal(*frames)


def test_the_truth_says_where_each_nuisance_is(tmp_path):
    # Bright static debris, drifting debris and bubbles, nothing else, so each shows alone.
    change = dict(nuisance="none", debris_per_mm2=3.0, debris_radius_um=(60.0, 70.0),
                  debris_brightness=(0.8, 1.0), drifting_share=0.5, bubbles=2)  # fmt: skip
    (truth,) = _simulate(tmp_path, "d", **change)[:1]
    frames = _frames(tmp_path / "d" / "videos" / truth.video_file).astype(np.float32)
    larva = body_mask(truth.keypoints[-1], 160, 160)
    drifting = np.flatnonzero(truth.debris[:, 4] > 0)
    assert 0 < len(drifting) < len(truth.debris)
    checked = 0
    for i, (x, y, _reach, brightness, drifts) in enumerate(truth.debris):
        if drifts:
            x, y = truth.debris_xy[-1, list(drifting).index(i)]
        inside = (0 <= x < 160) and (0 <= y < 160)
        if (
            not inside
            or larva[max(int(y) - 8, 0) : int(y) + 8, max(int(x) - 8, 0) : int(x) + 8].any()
        ):
            continue
        assert frames[-1, int(y), int(x)] > 0.5 * brightness, (i, x, y)
        checked += 1
    assert checked >= 3
    for x, y, r in truth.bubbles:
        ring = frames[-1, int(y), int(min(x + r, 159))]
        assert ring > frames[-1, int(y), int(x)] + 10  # a bright rim around a dark disc


def test_hard_frames_defeat_the_threshold_that_clean_ones_do_not(tmp_path):
    scores = {}
    for level in ("none", "hard"):
        params = world.Params(larvae=2, seconds=3.0, size=(192, 192), nuisance=level)
        ids = world.simulate(params, 1, tmp_path / level / "videos", tmp_path / level / "truth")
        scores[level] = sim.classical_ious(tmp_path / level / "truth", ids)
    assert scores["none"].min() > 0.85
    assert scores["hard"].mean() < scores["none"].mean() - 0.2


def test_the_classical_segmenter_finds_the_largest_bright_object():
    image = np.full((60, 80), 3, np.uint8)
    image[10:30, 10:50] = 150  # the big one
    image[40:45, 60:65] = 200  # a small brighter speck
    image[18:22, 28:32] = 3  # a hole, filled
    mask = classical_mask(image, blur_sigma_px=0)
    expected = np.zeros_like(mask)
    expected[10:30, 10:50] = True
    assert mask_iou(mask, expected) == 1.0
    assert not classical_mask(np.zeros((8, 8), np.uint8)).any()


def test_levels_grow_harder_and_single_fields_override():
    assert LEVELS["none"] == Nuisances() and LEVELS["none"].is_none
    assert LEVELS["mild"].debris_per_mm2 < LEVELS["hard"].debris_per_mm2
    params = world.Params(nuisance="mild", bubbles=4)
    assert params.nuisances.bubbles == 4
    assert params.nuisances.debris_per_mm2 == LEVELS["mild"].debris_per_mm2


@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ("simulate.nuisance=extreme", "simulate.nuisance = 'extreme'"),
        ("simulate.debris_per_mm2=-1", "simulate.debris_per_mm2 = -1.0: must not be negative"),
        ("simulate.bubble_radius_um=[50, -3]", "simulate.bubble_radius_um"),
        ("simulate.rest_brightness=1.5", "simulate.rest_brightness = 1.5"),
    ],
)
def test_bad_nuisance_settings_name_the_param(assignment, message):
    from pipeline import registry

    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("(", r"\(")):
        load_config(registry.load().param_types(), sets=(assignment,))


def test_debris_that_would_bury_the_larva_is_refused(tmp_path):
    params = world.Params(larvae=1, seconds=0.1, size=(160, 160), debris_per_mm2=200.0)
    with pytest.raises(ValueError, match=r"simulate\.debris_per_mm2 = 200 .* covers \d+ %"):
        world.simulate(params, 0, tmp_path / "videos", tmp_path / "truth")


def test_clumps_on_the_path_lie_where_the_larva_passes(tmp_path):
    # two clumps per larva, on its path: each within 0.3 body lengths (each way) of where the
    # larva's centroid was at some frame; off, the same seed puts them anywhere, as before
    change = dict(nuisance="mild", large_debris=2)
    on = _simulate(tmp_path, "on", clumps_on_path=True, **change)
    off = _simulate(tmp_path, "off", **change)
    for near, far in zip(on, off, strict=True):
        centroid = near.keypoints.mean(axis=1)
        clumps, others = near.debris[-2:, :2], far.debris[-2:, :2]
        reach = 0.3 * np.sqrt(2) * near.body_length_px + 1.0  # a node's contour, rounding
        gap = np.linalg.norm(clumps[:, None] - centroid[None], axis=2).min(axis=1)
        assert (gap <= reach).all(), gap
        np.testing.assert_array_equal(near.debris[:-2], far.debris[:-2])  # the rest as before
        assert not np.array_equal(clumps, others)
