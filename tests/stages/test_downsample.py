"""downsample: the kept source frames are exactly the nearest to k / target_fps."""

from __future__ import annotations

import json
from fractions import Fraction

import cv2
import pandas as pd
import pytest

from pipeline.errors import InputError
from stages.common.video_io import write_video
from stages.video import downsample, ingest
from stages.video.downsample import Params, kept_source_frames
from tests.stages.synthetic_videos import index_frame, read_index, run_stage


def nearest_by_search(n_frames: int, source_fps: Fraction, target_fps: Fraction) -> list[int]:
    """The definition, by brute force: argmin_i |i / source - k / target|, ties to smaller i."""
    kept = []
    k = 0
    while True:
        target = k / target_fps
        # candidates around the target: searching a window avoids an O(n^2) test
        guess = int(target * source_fps)
        window = range(max(0, guess - 2), guess + 3)
        best = min(window, key=lambda i: (abs(Fraction(i) / source_fps - target), i))
        if best >= n_frames:
            return kept
        kept.append(best)
        k += 1


@pytest.mark.parametrize(
    "source_fps", [Fraction(100), Fraction(30), Fraction(30000, 1001), Fraction(2997, 100)]
)
def test_selection_is_the_nearest_frame(source_fps):
    n = 3001
    kept = kept_source_frames(n, source_fps, Fraction(3))
    assert kept == nearest_by_search(n, source_fps, Fraction(3))
    if source_fps == 100:
        assert kept[:4] == [0, 33, 67, 100] and kept[-1] == 3000 and len(kept) == 91
    if source_fps == 30:
        assert kept == list(range(0, n, 10))


def test_exact_tie_goes_to_the_earlier_frame():
    # 29.97 -> 3: k = 50 aims at 50 * 9.99 = 499.5, halfway between frames 499 and 500
    assert kept_source_frames(1000, Fraction(2997, 100), Fraction(3))[50] == 499


def test_target_above_source_is_refused():
    with pytest.raises(ValueError, match="above the source"):
        kept_source_frames(10, Fraction(2), Fraction(3))


def ingested(tmp_path, make, **ingest_params):
    videos = tmp_path / "videos"
    videos.mkdir()
    make(videos)
    run_stage(ingest, {"videos": videos}, tmp_path / "sources", **ingest_params)
    return tmp_path / "sources"


@pytest.mark.parametrize(
    ("fps", "codec", "suffix", "override"),
    [
        (100, "mjpeg", ".avi", None),
        (30, "mjpeg", ".avi", None),
        (Fraction(30000, 1001), "libx264", ".mp4", None),
        (25, "mjpeg", ".avi", 29.97),  # wrong metadata, corrected by the user's FPS
    ],
)
def test_stored_frames_trace_to_their_source_frame(tmp_path, fps, codec, suffix, override):
    n = 250

    def make(videos):
        write_video(videos / f"v{suffix}", (index_frame(i) for i in range(n)), fps, codec)

    sources = ingested(tmp_path, make, fps_override=override)
    out = tmp_path / "frames" / "v"
    ctx = run_stage(downsample, {"sources": sources / "v"}, out, item="v")
    table = pd.read_csv(out / "frames.csv")
    source_fps = Fraction(str(override)) if override else Fraction(fps)
    expected = nearest_by_search(n, source_fps, Fraction(3))
    assert table["source_frame"].tolist() == expected
    assert table["frame"].tolist() == list(range(len(expected)))
    assert table["time_s"].tolist() == pytest.approx([float(i / source_fps) for i in expected])
    for row in table.itertuples():
        image = cv2.imread(str(out / row.file), cv2.IMREAD_UNCHANGED)
        assert read_index(image) == row.source_frame
    meta = json.loads((out / "frames.json").read_text())
    assert meta["status"] == "ok" and meta["source_fps"] == str(source_fps)
    assert ctx.warnings == []


def test_scale_and_layout(tmp_path):
    def make(videos):
        write_video(videos / "v.avi", (index_frame(i, 64, 192) for i in range(40)), 100, "mjpeg")

    sources = ingested(tmp_path, make)
    out = tmp_path / "frames" / "v"
    run_stage(downsample, {"sources": sources / "v"}, out, item="v", scale=0.5)
    table = pd.read_csv(out / "frames.csv")
    assert table["file"].tolist() == ["000000.png", "000001.png"]
    assert cv2.imread(str(out / "000001.png"), cv2.IMREAD_UNCHANGED).shape == (32, 96)
    assert json.loads((out / "frames.json").read_text())["scale"] == 0.5


def test_truncated_video_keeps_the_frames_read(tmp_path):
    def make(videos):
        write_video(videos / "v.avi", (index_frame(i) for i in range(300)), 100, "mjpeg")
        data = (videos / "v.avi").read_bytes()
        (videos / "v.avi").write_bytes(data[: len(data) // 2])

    sources = ingested(tmp_path, make)
    out = tmp_path / "frames" / "v"
    ctx = run_stage(downsample, {"sources": sources / "v"}, out, item="v")
    meta = json.loads((out / "frames.json").read_text())
    table = pd.read_csv(out / "frames.csv")
    assert meta["status"] == "truncated" and meta["n_planned"] == 9
    assert 2 <= meta["n_kept"] < 9 and len(table) == meta["n_kept"]
    assert meta["last_good_source_frame"] == table["source_frame"].iloc[-1]
    assert len(ctx.warnings) == 1
    assert "v.avi: truncated or corrupt after source frame" in ctx.warnings[0]


def test_bad_requests_are_input_errors(tmp_path):
    def make(videos):
        write_video(videos / "v.avi", (index_frame(i) for i in range(20)), 2, "mjpeg")

    sources = ingested(tmp_path, make)
    with pytest.raises(InputError, match=r"v.avi: downsample.target_fps 3.0 is above the source"):
        run_stage(downsample, {"sources": sources / "v"}, tmp_path / "f1", item="v")
    # the file changed after ingest: refused, not silently mixed
    video = tmp_path / "videos" / "v.avi"
    write_video(video, (index_frame(i + 1) for i in range(20)), 2, "mjpeg")
    with pytest.raises(InputError, match="changed since `ingest`"):
        run_stage(downsample, {"sources": sources / "v"}, tmp_path / "f2", item="v", target_fps=1)


def test_params_are_checked():
    with pytest.raises(ValueError, match=r"downsample\.scale"):
        Params(scale=1.5)
    with pytest.raises(ValueError, match=r"downsample\.target_fps"):
        Params(target_fps=0)
