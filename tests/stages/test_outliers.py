"""The outlier detector: PersistAD's semantics on hand-computed series, and the whole detector
on gross errors injected into a crawling larva."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.errors import InputError
from stages.common.skeleton import HEAD_TAIL_SWAP
from stages.formats import posetable, segments
from stages.refinement import detector
from stages.refinement.detector import persist_ad
from stages.refinement.outliers import detection_areas
from stages.scoring import score_outliers
from tests.stages.peristalsis import crawl

NAN = np.nan


def test_persist_ad_flags_a_spike_on_each_side():
    # alternating 0, 1 with a spike of 10 at t = 6: d = x(t) - x(t - 1) is +-1 everywhere but
    # d(6) = 9 and d(7) = -9; |d| has Q1 = Q3 = 1, so the threshold is 1 for any c
    x = np.array([0, 1, 0, 1, 0, 1, 10, 1, 0, 1, 0, 1], float)
    both = [NAN, 0, 0, 0, 0, 0, 1, 1, 0, 0, 0, 0]
    np.testing.assert_array_equal(persist_ad(x), both)
    np.testing.assert_array_equal(persist_ad(x, side="positive"), [NAN] + [0] * 5 + [1] + [0] * 5)
    np.testing.assert_array_equal(persist_ad(x, side="negative"), [NAN] + [0] * 6 + [1] + [0] * 4)


def test_persist_ad_window_median_and_mean():
    # a step from 0 to 5 at t = 6; window 3. Median of the 3 before: d(6) = 5, d(7) = 5 -
    # median(0, 0, 5) = 5, d(8) = 5 - median(0, 5, 5) = 0. Mean: 5, 5 - 5/3, 5 - 10/3, 0.
    # |d| is 0 on 10 of its 13 defined values, so Q1 = Q3 = 0 and every nonzero d is flagged.
    x = np.array([0] * 6 + [5] * 10, float)
    undefined = [NAN] * 3
    np.testing.assert_array_equal(persist_ad(x, window=3), undefined + [0, 0, 0, 1, 1] + [0] * 8)
    np.testing.assert_array_equal(
        persist_ad(x, window=3, agg="mean"), undefined + [0, 0, 0, 1, 1, 1] + [0] * 7
    )
    # c scales the IQR: with |d| = 0, 0, 0, 5, 3.3, 1.7, 0, 0, 0 (the 12-value series), Q3 =
    # 1.67 and Q1 = 0, so c = 3 puts the threshold at 6.67 (nothing), c = 0 at 1.67
    short = x[:12]
    assert np.nansum(persist_ad(short, window=3, agg="mean")) == 0
    np.testing.assert_array_equal(persist_ad(short, window=3, agg="mean", c=0)[6:9], [1, 1, 0])


def test_persist_ad_min_periods_and_nan_gaps():
    x = np.array([0, 0, 0, 0, 0, 0, 5, 5, 5, 5, 5, 5], float)
    # one value before is enough: defined from t = 1
    assert np.isnan(persist_ad(x, window=3, min_periods=1)[0])
    assert not np.isnan(persist_ad(x, window=3, min_periods=1)[1:]).any()
    # a missing value is undefined itself and leaves the next one without a past (window 1)
    y = np.array([0, 1, 0, 1, NAN, 1, 10, 1, 0, 1, 0, 1], float)
    out = persist_ad(y)
    assert np.isnan(out[[0, 4, 5]]).all()
    np.testing.assert_array_equal(out[6:8], [1, 1])
    # with a window of 3 and min_periods 2, the value after the gap still has two before it
    assert not np.isnan(persist_ad(y, window=3, min_periods=2)[5])
    assert np.isnan(persist_ad(np.full(5, NAN))).all()


@pytest.mark.parametrize(
    "bad, match",
    [({"window": 0}, "window"), ({"side": "up"}, "side"), ({"agg": "max"}, "agg")],
)
def test_persist_ad_refuses_bad_settings(bad, match):
    with pytest.raises(ValueError, match=match):
        persist_ad(np.zeros(5), **bad)


@pytest.mark.parametrize(
    "settings",
    [{}, {"side": "positive"}, {"side": "negative"}, {"window": 3}, {"window": 3, "agg": "mean"}],
)
def test_the_ratio_passes_1_exactly_where_persist_ad_flags(settings):
    x = np.array([0, 1, 0, 1, 0, 1, 10, 1, 0, 1, 0, 1, 5, 5, 5, 0, 1], float)
    flags, ratio = persist_ad(x, **settings), detector.persist_ad_ratio(x, **settings)
    np.testing.assert_array_equal(np.isnan(ratio), np.isnan(flags))
    defined = ~np.isnan(flags)
    np.testing.assert_array_equal(ratio[defined] > 1, flags[defined] == 1)


def test_the_ratio_is_the_deviation_over_the_threshold():
    # the spike series of the first test: threshold 1, |d| = 1 everywhere but 9 at t = 6, 7
    x = np.array([0, 1, 0, 1, 0, 1, 10, 1, 0, 1, 0, 1], float)
    np.testing.assert_array_equal(detector.persist_ad_ratio(x), [NAN] + [1] * 5 + [9, 9] + [1] * 4)
    # side "positive" leaves d(7) = -9 out: 0 there
    assert detector.persist_ad_ratio(x, side="positive")[7] == 0
    # a flat series has a zero threshold: any step is infinitely far past it
    flat = np.array([2] * 10 + [3, 2], float)
    np.testing.assert_array_equal(detector.persist_ad_ratio(flat), [NAN] + [0] * 9 + [np.inf] * 2)


def test_a_frame_is_flagged_where_it_departs_from_both_neighbours():
    # PersistAD on the series forwards flags the spike at 6 and the return at 7; backwards, 6
    # and 5; both ways: the spike alone. At the ends, the one direction defined decides.
    def both(x):
        forward = detector.persist_ad_ratio(x)
        backward = detector.persist_ad_ratio(x[::-1])[::-1]
        return list(np.flatnonzero(detector.both_ways(forward, backward) > 1))

    assert both(np.array([0, 1, 0, 1, 0, 1, 10, 1, 0, 1, 0, 1], float)) == [6]
    y = np.tile([0.0, 1.0], 15)
    y[[0, 6]] = 10  # the first frame: only the step after it is defined
    assert both(y) == [0, 6]
    assert both(np.full(3, NAN)) == []


def crawling_table(rng) -> pd.DataFrame:
    """Two videos of a crawling larva with 1 % estimation jitter, 3 clips each."""
    parts = []
    for v in range(2):
        for c in range(3):
            kp = crawl(150, stride_hz=0.4, phase=c + v, start=(400.0 + 50 * c, 500.0))
            kp = kp + rng.normal(0, 0.01 * 200 / np.sqrt(np.pi / 2), kp.shape)
            frames = np.arange(150) + 200 * c
            parts.append(
                posetable.make_table(
                    f"larva_0{v}",
                    f"larva_0{v}_c{c:02d}",
                    frames,
                    frames / 3,
                    kp,
                    source_frame=frames * 33,
                )
            )
    return pd.concat(parts, ignore_index=True)


def test_injected_gross_errors_are_found():
    rng = np.random.default_rng(0)
    poses = crawling_table(rng)
    params = score_outliers.Params(share=0.05)
    injected, kind = score_outliers.inject(poses, params, rng)
    assert set(kind[kind >= 0]) == {0, 1, 2, 3} and (kind >= 0).sum() == round(0.05 * 900)
    moved = ~np.isclose(posetable.keypoints(injected), posetable.keypoints(poses)).all(axis=(1, 2))
    np.testing.assert_array_equal(moved, kind >= 0)  # every injected pose changed, no other
    flags = detector.signals(injected, detector.Params())
    figures = score_outliers.score((flags["count"] > 0).to_numpy(), kind, np.zeros(len(kind), bool))
    assert figures["outliers.recall"] >= 0.8, figures
    assert figures["outliers.precision"] >= 0.5, figures
    assert figures["outliers.recall_head_tail"] == 1.0, figures
    # a neighbour's pose has a plausible shape: the jump there and back gives it away
    assert figures["outliers.recall_neighbour"] >= 0.8, figures
    wrong_motion = flags["motion"].to_numpy() & (kind != score_outliers.KINDS.index("neighbour"))
    assert not (wrong_motion & (kind < 0)).any()  # the frames around a jump are not flagged


def test_low_confidence_is_judged_against_the_models_own_confidences():
    # a model whose confidences are all low (0.4 +- 0.01, as the demo's HRNet) flags only the
    # frame far below the others, not every frame under some fixed bar
    rng = np.random.default_rng(1)
    poses = crawling_table(rng)
    conf = np.clip(rng.normal(0.4, 0.01, (len(poses), 22)), 0, 1).astype(np.float32)
    conf[123] = 0.1
    table = posetable.make_table(
        poses["video"].to_numpy(),
        poses["clip"].to_numpy(),
        poses["frame"].to_numpy(),
        poses["time_s"].to_numpy(),
        posetable.keypoints(poses),
        conf,
        source_frame=poses[posetable.SOURCE_COLUMN].to_numpy(),
    )
    flags = detector.signals(table, detector.Params())
    assert list(np.flatnonzero(flags["confidence"])) == [123]


def test_the_queue_takes_the_flagged_frames_first_then_the_nearest_to_a_bar():
    # one gross error in a clean table: it leads the queue with the signals that found it, and
    # the rest of the queue is filled by the frames nearest to being flagged, as `nearest`
    poses = crawling_table(np.random.default_rng(2))
    kp = posetable.keypoints(poses).copy()
    kp[40] = kp[40][HEAD_TAIL_SWAP]
    table = posetable.with_keypoints(poses, kp)
    params = detector.Params(queue_size=6, min_gap=3)
    flags = detector.signals(table, params)
    assert list(np.flatnonzero(flags["count"] > 0)) == [40]
    queue = detector.choose(table, flags, params, set(), np.random.default_rng(0))
    assert len(queue) == 6 and queue.loc[0, "frame"] == table.loc[40, "frame"]
    assert "flip" in queue.loc[0, "signals"].split(",")
    assert (queue.loc[1:, "signals"] == detector.NEAREST).all()
    assert queue["score"].is_monotonic_decreasing
    ranked = flags.drop(index=40)["strength"].sort_values(ascending=False)
    assert queue.loc[1, "frame"] == table.loc[ranked.index[0], "frame"]  # the nearest first
    # an annotated frame is never queued again, flagged or not
    done = {(table.loc[40, "video"], int(table.loc[40, posetable.SOURCE_COLUMN]))}
    again = detector.choose(table, flags, params, done, np.random.default_rng(0))
    assert table.loc[40, "frame"] not in set(again.loc[again["video"] == "larva_00", "frame"])


def test_a_detection_that_is_not_the_larva_alone_is_flagged_and_queued():
    # the segmenter's masks of one larva keep their area within a few percent; a frame whose
    # detection took in a food clump (1.4x) or lost the tail end (0.7x) is flagged `segment`,
    # one at 1.15x (a contracted, wider body) is not, and the areas of each video are judged
    # against that video's own median (the second larva is imaged larger)
    rng = np.random.default_rng(3)
    poses = crawling_table(rng)
    areas = np.where(poses["video"] == "larva_00", 2000.0, 3100.0)
    areas = areas * (1 + rng.normal(0, 0.03, len(poses)))
    areas[[50, 500, 120]] *= [1.4, 0.7, 1.15]
    areas[700] = np.nan  # no detection: nothing to judge
    params = detector.Params(queue_size=4)
    flags = detector.signals(poses, params, areas)
    assert list(np.flatnonzero(flags["segment"])) == [50, 500]
    assert not detector.signals(poses, params)["segment"].any()  # no areas, no flag
    queue = detector.choose(poses, flags, params, set(), np.random.default_rng(0))
    led = queue.iloc[:2]
    assert set(led["frame"]) == {poses.loc[50, "frame"], poses.loc[500, "frame"]}
    assert all("segment" in s.split(",") for s in led["signals"])
    with pytest.raises(ValueError, match=r"outliers\.area_change must be above 0, got 0"):
        detector.Params(area_change=0)


def test_the_areas_come_from_each_videos_segments_table(tmp_path):
    poses = crawling_table(np.random.default_rng(4))
    for video, rows in poses.groupby("video"):
        table = pd.DataFrame(0, index=range(len(rows)), columns=segments.COLUMNS)
        table["frame"] = rows["frame"].to_numpy()[::-1]  # any order
        table["source_frame"] = rows[posetable.SOURCE_COLUMN].to_numpy()[::-1]
        table["status"] = "ok"
        table["area"] = table["source_frame"] + (0 if video == "larva_00" else 10**6)
        table.loc[0, "status"] = "missing"
        (tmp_path / video).mkdir()
        table.to_csv(tmp_path / video / segments.SEGMENTS_FILE, index=False)
    areas = detection_areas(poses, tmp_path)
    source = poses[posetable.SOURCE_COLUMN].to_numpy()
    expected = np.where(poses["video"] == "larva_00", source, source + 10**6).astype(float)
    last = poses.groupby("video").tail(1).index  # the rows written first, marked missing
    expected[last] = np.nan
    np.testing.assert_array_equal(areas, expected)
    (tmp_path / "larva_01" / segments.SEGMENTS_FILE).write_text("frame,status\n0,ok\n")
    with pytest.raises(InputError, match=r"larva_01/segments.csv: columns missing: source_frame"):
        detection_areas(poses, tmp_path)
