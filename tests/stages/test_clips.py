"""clips: still periods longer than 2 s are found within one kept frame and cut out."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from stages.common.video_io import write_video
from stages.scoring import score_clips
from stages.video import clips, downsample, ingest
from stages.video.clips import Params, foreground_mask, mask_change, still_periods
from tests.stages.synthetic_videos import blob_video, run_stage

FPS = 100
N = 2400
# (first, last) source frames of exact stillness: 3.2 s (cut), 1.5 s (kept inside a clip),
# 3.0 s (cut), and 3.0 s at the very end (cut).
PAUSES = [(300, 620), (900, 1050), (1400, 1700), (2100, 2399)]


@pytest.fixture(scope="module")
def blob_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("blob")
    videos = root / "videos"
    videos.mkdir()
    write_video(videos / "blob.avi", blob_video(N, PAUSES), FPS, "mjpeg")
    run_stage(ingest, {"videos": videos}, root / "sources")
    run_stage(downsample, {"sources": root / "sources" / "blob"}, root / "frames" / "blob", "blob")
    ctx = run_stage(clips, {"frames": root / "frames" / "blob"}, root / "clips" / "blob", "blob")
    return root, ctx


def expected_still_frames(source_frame: np.ndarray) -> list[tuple[int, int]]:
    """Kept frames inside each pause longer than 2 s (by the truth's own duration)."""
    periods = []
    for first, last in PAUSES:
        if (last - first) / FPS > 2.0:
            inside = np.flatnonzero((source_frame >= first) & (source_frame <= last))
            periods.append((int(inside[0]), int(inside[-1])))
    return periods


def test_still_periods_match_the_known_pauses(blob_run):
    root, ctx = blob_run
    frames = pd.read_csv(root / "frames" / "blob" / "frames.csv")
    motion = pd.read_csv(root / "clips" / "blob" / "motion.csv")
    found = score_clips.runs(motion["still"].to_numpy(bool))
    expected = expected_still_frames(frames["source_frame"].to_numpy())
    assert len(found) == len(expected) == 3
    for (a, b), (ea, eb) in zip(found, expected, strict=True):
        assert abs(a - ea) <= 1 and abs(b - eb) <= 1
    # the measure separates still from moving pairs (by the truth) by a wide margin
    source = frames["source_frame"].to_numpy()
    paused = np.zeros(N, bool)
    for first, last in PAUSES:
        paused[first : last + 1] = True
    # pair (k-1, k): still if the blob never moved on source frames src[k-1]+1..src[k], moving
    # if it moved on all of them (the pairs that straddle a pause's start or end are neither)
    steps = [paused[source[k - 1] + 1 : source[k] + 1] for k in range(1, len(source))]
    pair_motion = motion["motion"].to_numpy()[1:]
    still = pair_motion[[step.all() for step in steps]]
    moving = pair_motion[[not step.any() for step in steps]]
    assert still.max() < Params().still_threshold
    assert moving.min() > 2 * Params().still_threshold
    assert ctx.warnings == []


def test_clips_table(blob_run):
    root, _ = blob_run
    table = pd.read_csv(root / "clips" / "blob" / "clips.csv")
    motion = pd.read_csv(root / "clips" / "blob" / "motion.csv")
    assert table.columns.tolist() == clips.CLIP_COLUMNS
    assert table["clip"].tolist() == ["blob_c00", "blob_c01", "blob_c02"]
    # clips and removed frames tile the video, in order, without overlap
    covered = np.zeros(len(motion), int)
    for row in table.itertuples():
        covered[row.first_frame : row.last_frame + 1] += 1
        assert row.n_frames == row.last_frame - row.first_frame + 1
        assert row.duration_s == pytest.approx(row.end_s - row.start_s + 1 / 3)
    assert np.array_equal(covered == 1, ~motion["still"].to_numpy())
    # the 1.5 s pause (source 900-1050, kept frames 27-31) stays inside the second clip
    second = table.iloc[1]
    assert second.first_frame < 27 and second.last_frame > 31


def test_score_against_a_truth_file(blob_run, tmp_path):
    root, _ = blob_run
    names = np.array(["run", "pause", "sweep", "turn", "back"])
    state = np.zeros(N, np.int8)
    for first, last in PAUSES:
        state[first : last + 1] = 1
    truth = tmp_path / "truth" / "blob"
    truth.mkdir(parents=True)
    np.savez(truth / "truth.npz", state=state, state_names=names, fps=np.float64(FPS))
    (root / "clips" / "items.json").write_text('["blob"]')  # as the engine lists a stage's videos
    inputs = {"clips": root / "clips", "frames": root / "frames", "truth": truth.parent}
    ctx = run_stage(score_clips, inputs, tmp_path / "scores")
    assert (tmp_path / "scores" / "blob" / "score.json").is_file()
    error = ctx.metrics["clips.boundary_error_frames"]
    assert error <= 1
    # moving the truth's first pause by 3 kept frames (100 source frames) shows up as 3
    state[:] = 0
    for first, last in [(400, 720), *PAUSES[1:]]:
        state[first : last + 1] = 1
    np.savez(truth / "truth.npz", state=state, state_names=names, fps=np.float64(FPS))
    ctx = run_stage(score_clips, inputs, tmp_path / "scores2")
    assert ctx.metrics["clips.boundary_error_frames"] == 3


def test_mask_measure_ignores_brightness_and_sees_shape():
    frames = list(blob_video(200, [(0, 199)]))
    a = foreground_mask(frames[0], 512, 1.5)
    dimmer = foreground_mask((frames[0] * 0.5).astype(np.uint8), 512, 1.5)
    assert mask_change(a, dimmer) < Params().still_threshold
    shifted = np.roll(a, 4, axis=1)
    assert mask_change(a, shifted) > 5 * Params().still_threshold
    assert mask_change(np.zeros_like(a), np.zeros_like(a)) == 0.0


def test_still_period_duration_rule():
    time_s = np.arange(20) / 3
    motion = np.full(20, 0.1)
    motion[0] = np.nan
    motion[3:10] = 0.0  # frames 2..9 still: 7 intervals = 2.33 s > 2 s
    motion[13:19] = 0.0  # frames 12..18 still: 6 intervals = 2.0 s, not longer than 2 s
    assert still_periods(motion, time_s, 0.005, 2.0) == [(2, 9)]


def test_mask_measure_follows_the_larva_among_other_bright_things():
    def frame(larva_x: int, speck_x: int, flicker: int) -> np.ndarray:
        levels = np.zeros((120, 160), np.uint8)
        yy, xx = np.mgrid[0:120, 0:160]
        larva = ((xx - larva_x) / 30.0) ** 2 + ((yy - 60) / 9.0) ** 2 <= 1
        levels[larva] = 1
        levels[larva & (((xx - larva_x) / 24.0) ** 2 + ((yy - 60) / 6.0) ** 2 <= 1)] = 2
        clump = (xx - 130) ** 2 + (yy - 20) ** 2 <= (9 + flicker) ** 2  # dim: no core
        levels[clump] = 1
        levels[(xx - speck_x) ** 2 + (yy - 100) ** 2 <= 4] = 2  # a bright drifting speck
        levels[(yy >= 115 - flicker) & (yy < 118)] = 2  # a thin bright arc along the edge
        return levels

    still = mask_change(frame(60, 20, 0), frame(60, 24, 2))
    assert still < Params().still_threshold
    crawled = mask_change(frame(60, 20, 0), frame(63, 20, 0))
    assert crawled > 3 * Params().still_threshold
