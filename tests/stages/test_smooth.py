import json

import numpy as np
import pandas as pd
import pytest

from pipeline.errors import InputError
from pipeline.stage import Context
from stages.dataset import filters, smooth
from stages.formats import posetable
from stages.scoring import score_smooth
from stages.scoring.score_smooth import add_jitter
from tests.stages.peristalsis import crawl
from tests.stages.truthfile import write_truth


def crawl_clips(stride_hz, n_clips=6, n_frames=200):
    """Truth-like 3-FPS clips of a crawling larva and their jittered (1% NMPJPE) versions."""
    rng = np.random.default_rng(0)
    truths = [crawl(n_frames, stride_hz=stride_hz, phase=0.17 * k) for k in range(n_clips)]
    return truths, [add_jitter(t, 0.01, rng).astype(np.float64) for t in truths]


def as_table(clips, video="larva_00", source_frames=False):
    """Clip k's frames are 1000 k + 0, 1, ...; with source_frames, source frame = frame."""
    parts = []
    for k, kp in enumerate(clips):
        frames = np.arange(len(kp)) + 1000 * k
        source = {"source_frame": frames} if source_frames else {}
        parts.append(
            posetable.make_table(video, f"{video}_c{k:02d}", frames, frames / 3.0, kp, **source)
        )
    return pd.concat(parts, ignore_index=True)


@pytest.mark.parametrize("stride_hz", [0.3, 0.5, 0.8])
def test_defaults_lower_error_and_jitter_and_keep_the_wave(stride_hz):
    truths, jittered = crawl_clips(stride_hz)
    table, summary = filters.smooth_table(as_table(jittered), filters.Params())
    smoothed = [posetable.keypoints(rows).astype(np.float64) for _, rows in posetable.clips(table)]
    scores = score_smooth.score(truths, jittered, smoothed)
    assert scores["smooth.nmpjpe_before"] == pytest.approx(0.01, rel=0.05)
    assert scores["smooth.nmpjpe_after"] < 0.75 * scores["smooth.nmpjpe_before"]
    assert scores["smooth.jitter_after"] < scores["smooth.jitter_before"]
    assert 0.9 <= scores["smooth.wave_amplitude_ratio"] <= 1.1
    assert summary["jitter_after"] == pytest.approx(scores["smooth.jitter_after"], rel=1e-4)
    assert summary["shape_components"] == 12


def test_a_wide_savgol_window_flattens_the_wave():
    # Why the defaults are narrow: the measure must catch a filter that flattens the wave.
    truths, jittered = crawl_clips(0.5)
    wide = filters.Params(shape_components=0, method="savgol", window=9, polyorder=2)
    smoothed = [filters.smooth_poses(kp, wide).astype(np.float64) for kp in jittered]
    assert score_smooth.score(truths, jittered, smoothed)["smooth.wave_amplitude_ratio"] < 0.5


def test_short_gaps_filled_long_gaps_split():
    p = filters.Params(shape_components=0, method="savgol", window=5, polyorder=2, max_gap=2)
    x = np.sin(np.arange(40) / 3.0)
    holed = x.copy()
    holed[10:12] = np.nan  # short: interpolated
    holed[25:28] = np.nan  # long: stays missing and splits the series
    out = filters.smooth_series(holed, p)
    assert np.isfinite(out[10:12]).all()
    assert np.isnan(out[25:28]).all()
    # Either side of the long gap is filtered on its own, as if the other side did not exist.
    np.testing.assert_allclose(out[28:], filters.smooth_series(holed[28:], p))
    np.testing.assert_allclose(out[:25], filters.smooth_series(holed[:25], p))


def test_never_across_clip_boundaries_and_missing_frames_become_rows():
    p = filters.Params(shape_components=0)
    _, jittered = crawl_clips(0.5, n_clips=2, n_frames=30)
    table = as_table(jittered)
    table = table.drop(index=[5, 6]).reset_index(drop=True)  # two missing frames in clip 0
    out, summary = filters.smooth_table(table, p)
    first = out[out["clip"] == "larva_00_c00"]
    assert len(first) == 30 and summary["frames_interpolated"] == 2
    np.testing.assert_allclose(first["time_s"].iloc[5:7], (np.arange(5, 7)) / 3.0)
    alone, _ = filters.smooth_table(table[table["clip"] == "larva_00_c01"], p)
    np.testing.assert_array_equal(
        posetable.keypoints(out[out["clip"] == "larva_00_c01"]), posetable.keypoints(alone)
    )


def test_shape_projection_is_exact_on_low_rank_shapes_and_skipped_when_too_few():
    kp = crawl(300, stride_hz=0.4)
    # A noise-free crawl has few shape degrees of freedom: 12 components reproduce it to within
    # 0.2% of its 200 px body length (the jitter it is meant to remove is 1%).
    assert np.abs(filters.project_shapes(kp, 12) - kp).max() < 0.002 * 200
    assert filters.project_shapes(kp[: filters.MIN_SHAPE_FRAMES - 1], 12) is None
    with_nan = kp.copy()
    with_nan[7, 3, 0] = np.nan
    projected = filters.project_shapes(with_nan, 12)
    np.testing.assert_array_equal(projected[7], with_nan[7])  # left to the temporal step


def test_params_are_checked():
    for bad in (
        {"window": 4},
        {"polyorder": 5},
        {"sigma": 0},
        {"max_gap": -1},
        {"shape_components": 45},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            filters.Params(**bad)


def _stage_inputs(tmp_path, video="larva_00"):
    truths, jittered = crawl_clips(0.5, n_clips=2, n_frames=120)
    poses = tmp_path / "poses" / video
    clips = tmp_path / "clips" / video
    poses.mkdir(parents=True)
    clips.mkdir(parents=True)
    table = as_table(jittered, video, source_frames=True)
    posetable.write(table, poses / "poses.csv")
    true_poses = np.zeros((1000 * len(truths), 22, 2), np.float32)
    for k, kp in enumerate(truths):
        true_poses[1000 * k : 1000 * k + len(kp)] = kp
    write_truth(tmp_path / "truth" / video, true_poses)
    ranges = [(c, int(r["frame"].min()), int(r["frame"].max())) for c, r in posetable.clips(table)]
    pd.DataFrame(ranges, columns=["clip", "first_frame", "last_frame"]).to_csv(
        clips / "clips.csv", index=False
    )
    return poses, clips


def test_run_writes_smoothed_table_and_summary_then_scores(tmp_path):
    poses, clips = _stage_inputs(tmp_path)
    out = tmp_path / "smoothed" / "larva_00"
    out.mkdir(parents=True)
    ctx = Context(
        stage="smooth",
        params=filters.Params(),
        inputs={"poses": poses, "clips": clips},
        outputs={"smoothed": out},
        device="cpu",
        seed=0,
        item="larva_00",
        show_progress=False,
    )
    smooth.run(ctx)
    summary = json.loads((out / "smooth.json").read_text())
    assert summary["jitter_after"] < summary["jitter_before"]
    assert len(posetable.read(out)) == 240

    scores_out = tmp_path / "smooth_scores"
    scores_out.mkdir()
    ctx = Context(
        stage="score-smooth",
        params=None,
        inputs={
            "poses": tmp_path / "poses",
            "smoothed": tmp_path / "smoothed",
            "truth": tmp_path / "truth",
        },
        outputs={"smooth_scores": scores_out},
        device="cpu",
        seed=0,
        show_progress=False,
    )
    score_smooth.run(ctx)
    for key in (
        "nmpjpe_before",
        "nmpjpe_after",
        "jitter_before",
        "jitter_after",
        "wave_amplitude_ratio",
    ):
        assert f"smooth.{key}" in ctx.metrics
    assert ctx.metrics["smooth.nmpjpe_after"] < ctx.metrics["smooth.nmpjpe_before"]
    assert json.loads((scores_out / "scores.json").read_text()) == pytest.approx(ctx.metrics)


def test_clip_missing_from_clips_csv_is_an_input_error(tmp_path):
    poses, clips = _stage_inputs(tmp_path)
    ranges = pd.read_csv(clips / "clips.csv").iloc[:1]
    ranges.to_csv(clips / "clips.csv", index=False)
    out = tmp_path / "smoothed"
    out.mkdir()
    ctx = Context(
        stage="smooth",
        params=filters.Params(),
        inputs={"poses": poses, "clips": clips},
        outputs={"smoothed": out},
        device="cpu",
        seed=0,
        item="larva_00",
        show_progress=False,
    )
    with pytest.raises(InputError, match=r"poses\.csv.*larva_00_c01.*not in clips\.csv"):
        smooth.run(ctx)
