"""Frame choice for a round (stages/refinement/frame_choice.py), the gross-error figures of
pose_errors, and the comparison's summary (stages/scoring/refine_baseline.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.config import build_params
from pipeline.errors import ConfigError
from stages.common.skeleton import HEAD_TAIL_SWAP, PAIRS, body_length
from stages.keypoints.accuracy import GROSS_NMPJPE, by_state, pose_errors
from stages.refinement import frame_choice
from stages.scoring import refine_baseline
from tests.stages.peristalsis import crawl


def test_random_and_uniform_choose_distinct_frames_in_order():
    rng = np.random.default_rng(0)
    for n, count in ((100, 15), (15, 15), (7, 1)):
        for picks in (frame_choice.random_frames(count, n, rng),
                      frame_choice.uniform_frames(count, n, rng)):  # fmt: skip
            assert len(picks) == count == len(set(picks.tolist()))
            assert (np.diff(picks) > 0).all() and picks.min() >= 0 and picks.max() < n
    # evenly spaced: the gaps of 10 frames out of 100 are 10 apart, whatever the phase
    for seed in range(5):
        gaps = np.diff(frame_choice.uniform_frames(10, 100, np.random.default_rng(seed)))
        assert set(gaps.tolist()) == {10}


def test_shares_are_proportional_and_capped():
    assert frame_choice.shares(15, [100, 100, 100]) == [5, 5, 5]
    assert frame_choice.shares(10, [300, 100]) == [8, 2]  # 7.5 / 2.5: the first remainder first
    assert frame_choice.shares(5, [2, 100]) == [0, 5]  # 0.1 / 4.9
    assert frame_choice.shares(4, [1, 3]) == [1, 3]
    assert sum(frame_choice.shares(7, [3, 3, 3])) == 7


def frames_folder(tmp_path, video: str, looks: list[int]) -> pd.DataFrame:
    """A video's frames: PNGs of one of a few looks each (a bright block at another place)."""
    (tmp_path / video).mkdir()
    rows = []
    for i, look in enumerate(looks):
        image = np.zeros((40, 60), np.uint8)
        image[5:25, 5 + 10 * look : 15 + 10 * look] = 255
        name = f"{i:06d}.png"
        cv2.imwrite(str(tmp_path / video / name), image)
        rows.append({"video": video, "file": name, "source_frame": i, "frame": i})
    return pd.DataFrame(rows)


def test_kmeans_takes_one_frame_of_each_look(tmp_path):
    # 4 looks, 20 frames of the first and 6 of each other: 4 random picks hold all four in
    # about 1 draw in 17; k-means with 4 clusters takes one of each
    looks = [0] * 20 + [1, 2, 3] * 6
    candidates = frames_folder(tmp_path, "v", looks)
    for seed in range(3):
        picks = frame_choice.choose_frames(
            "kmeans", candidates, 4, np.random.default_rng(seed), tmp_path
        )
        assert sorted(looks[i] for i in picks) == [0, 1, 2, 3]


def test_kmeans_shares_the_budget_over_videos(tmp_path):
    candidates = pd.concat(
        [frames_folder(tmp_path, "a", [0, 1, 2] * 10), frames_folder(tmp_path, "b", [0, 1] * 5)],
        ignore_index=True,
    )
    picks = frame_choice.choose_frames("kmeans", candidates, 4, np.random.default_rng(0), tmp_path)
    assert candidates.iloc[picks]["video"].tolist() == ["a", "a", "a", "b"]


def test_a_budget_past_the_candidates_and_unknown_strategies_are_refused():
    candidates = pd.DataFrame({"video": ["v"] * 3, "file": ["a", "b", "c"]})
    with pytest.raises(ValueError, match="4 frames are to be chosen, but only 3"):
        frame_choice.choose_frames("random", candidates, 4, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="unknown strategy 'active'; expected some of queue"):
        build_params(refine_baseline.Params, "refine-baseline", {"strategies": ("active",)}, {})
    with pytest.raises(ConfigError, match="give each strategy once"):
        build_params(
            refine_baseline.Params, "refine-baseline", {"strategies": ("queue", "queue")}, {}
        )
    with pytest.raises(ConfigError, match="seeds must be at least 1, got 0"):
        build_params(refine_baseline.Params, "refine-baseline", {"seeds": 0}, {})


def test_gross_errors_count_far_poses_swaps_and_missing_frames():
    truth = crawl(10)
    estimate = truth.copy()
    estimate[1] = truth[1, HEAD_TAIL_SWAP]  # head and tail swapped
    a, b = PAIRS[:, 0], PAIRS[:, 1]
    estimate[2][a], estimate[2][b] = truth[2][b], truth[2][a]  # the two sides swapped
    length = body_length(truth)
    estimate[3, :, 0] += 0.06 * length[3]  # every point 0.06 body lengths off
    estimate[4, :, 0] += 0.04 * length[4]  # 0.04: a good pose still
    estimate[5] = np.nan  # no pose
    result = pose_errors(estimate, truth)
    assert GROSS_NMPJPE == 0.05
    assert result["gross_rate"] == pytest.approx(4 / 10)
    assert result["missing"] == 1
    per_frame = result["per_frame"]
    assert result["nmpjpe_p95"] == pytest.approx(np.nanpercentile(per_frame, 95))
    assert result["nmpjpe_p95"] > result["nmpjpe_median"]
    # by behaviour: frames 0-4 in runs (1 to 3 gross), 5-9 in C-bends (5 gross: no pose)
    groups = by_state(result, np.array(["run"] * 5 + ["c_bend"] * 5))
    assert list(groups) == ["run", "c_bend"]
    assert groups["run"]["frames"] == 5 and groups["run"]["gross_rate"] == pytest.approx(3 / 5)
    assert groups["c_bend"]["gross_rate"] == pytest.approx(1 / 5)
    assert groups["c_bend"]["nmpjpe"] == pytest.approx(0.0)  # the four frames with a pose


def test_the_summary_counts_the_seeds_the_queue_beats_both_baselines():
    rows = [{"strategy": "round 0", "seed": -1, "nmpjpe": 0.03, "gross_rate": 0.2}]
    gross = {
        "queue": [0.05, 0.10, 0.02],
        "random": [0.10, 0.08, 0.09],
        "uniform": [0.07, 0.12, 0.05],
    }
    for strategy, values in gross.items():
        for seed, value in enumerate(values):
            rows.append({"strategy": strategy, "seed": seed, "frames": 15, "gross_rate": value,
                         "nmpjpe": value / 5, "nmpjpe_p95": value, "swap_rate": 0.0})  # fmt: skip
    results = pd.DataFrame(rows)
    summary = refine_baseline.summarize(results, ("queue", "random", "uniform"))
    assert summary["refine.queue_wins"] == 2  # seed 1: random's 0.08 is below the queue's 0.10
    assert summary["refine.seeds"] == 3
    assert summary["refine.gross_rate.round1.queue"] == pytest.approx(np.mean(gross["queue"]))
    assert summary["refine.gross_rate.round0"] == 0.2
    table = refine_baseline.table_markdown(results, ("queue", "random", "uniform"), ["larva_03"])
    assert "| queue | 15 | 0.0567 (0.0200-0.1000) |" in table
    # without both baselines there is no win count
    assert "refine.queue_wins" not in refine_baseline.summarize(results, ("queue", "random"))
