"""ingest: every source probed and recorded; each bad input flagged by name, the rest go on."""

from __future__ import annotations

import json

import av
import cv2
import numpy as np
import pandas as pd
import pytest
import tifffile

from pipeline.errors import InputError
from stages.common.video_io import write_video
from stages.video import ingest, sources
from stages.video.sources import fingerprint
from tests.stages.synthetic_videos import index_frame, run_stage


def test_records_every_kind_of_source(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    write_video(videos / "a.avi", (index_frame(i) for i in range(30)), 100, "mjpeg")
    write_video(videos / "b.mkv", (index_frame(i) for i in range(12)), 30, "ffv1")
    stack = np.stack([index_frame(i) for i in range(7)])
    tifffile.imwrite(videos / "c.tif", stack, imagej=True, metadata={"axes": "TYX", "fps": 50.0})
    (videos / ".DS_Store").write_text("ignored")
    ctx = run_stage(ingest, {"videos": videos}, tmp_path / "sources")
    table = pd.read_csv(tmp_path / "sources" / "sources.csv")
    assert table.columns[:10].tolist() == [
        "video", "path", "fps", "n_frames", "width", "height",
        "codec", "duration_s", "fingerprint", "status",
    ]  # fmt: skip
    assert table["video"].tolist() == ["a", "b", "c"]
    assert table["n_frames"].tolist() == [30, 12, 7]
    assert table["fps"].tolist() == [100, 30, 50]
    assert table["codec"].tolist() == ["mjpeg", "ffv1", "tiff-uint8"]
    assert table["duration_s"].tolist() == pytest.approx([0.3, 0.4, 0.14])
    assert (table["status"] == "ok").all()
    assert json.loads((tmp_path / "sources" / "items.json").read_text()) == ["a", "b", "c"]
    record = json.loads((tmp_path / "sources" / "b" / "source.json").read_text())
    assert record["width"] == 192 and record["fps_exact"] == "30" and record["can_skip"] is True
    assert record["fingerprint"] == fingerprint(videos / "b.mkv")
    assert ctx.warnings == []


def test_bad_sources_are_flagged_and_the_others_go_on(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    write_video(videos / "good.avi", (index_frame(i) for i in range(10)), 100, "mjpeg")
    (videos / "fake.avi").write_text("this is not a video")
    (videos / "notes.txt").write_text("lab notes")
    no_fps = np.zeros((4, 8, 8), np.uint8)  # a plain TIFF stack: no ImageJ frame rate
    tifffile.imwrite(videos / "nofps.tif", no_fps, photometric="minisblack")
    (videos / "empty.mkv").write_bytes(b"")
    mixed = videos / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "0001.png"), np.zeros((8, 8), np.uint8))
    cv2.imwrite(str(mixed / "0002.png"), np.zeros((8, 9), np.uint8))
    ctx = run_stage(ingest, {"videos": videos}, tmp_path / "sources")
    table = pd.read_csv(tmp_path / "sources" / "sources.csv").set_index("video")
    assert table["status"].to_dict() == {
        "empty": "not_a_video",
        "fake": "not_a_video",
        "good": "ok",
        "mixed": "mixed_sizes",
        "nofps": "no_fps",
        "notes": "not_a_video",
    }
    assert json.loads((tmp_path / "sources" / "items.json").read_text()) == ["good"]
    assert sorted((tmp_path / "sources").iterdir())[0].name == "good"
    warned = " ".join(ctx.warnings)
    for name in ("fake.avi", "notes.txt", "nofps.tif", "empty.mkv", "mixed"):
        assert name in warned
    assert "set ingest.fps_override" in warned


def test_zero_frames_and_override(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    tifffile.imwrite(videos / "s.tif", np.zeros((4, 8, 8), np.uint8), photometric="minisblack")
    write_empty_video(videos / "zero.avi")
    run_stage(ingest, {"videos": videos}, tmp_path / "sources", fps_override=29.97)
    table = pd.read_csv(tmp_path / "sources" / "sources.csv").set_index("video")
    assert table.loc["zero", "status"] == "no_frames"
    assert table.loc["s", "status"] == "ok"
    assert table.loc["s", "fps_exact"] == "2997/100" and table.loc["s", "fps_from"] == "override"


def test_fps_override_per_file(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    write_video(videos / "dish_a.avi", (index_frame(i) for i in range(10)), 30, "mjpeg")
    for name in ("dish_b", "dish_c"):  # plain TIFF stacks: no frame rate in them
        tifffile.imwrite(
            videos / f"{name}.tif", np.zeros((4, 8, 8), np.uint8), photometric="minisblack"
        )
    # by file name or by video id; the video it does not name keeps its metadata's rate
    override = {"dish_b.tif": 100.0, "dish_c": 25.0}
    run_stage(ingest, {"videos": videos}, tmp_path / "sources", fps_override=override)
    table = pd.read_csv(tmp_path / "sources" / "sources.csv").set_index("video")
    assert table["fps"].to_dict() == {"dish_a": 30, "dish_b": 100, "dish_c": 25}
    assert table["fps_from"].tolist() == ["metadata", "override", "override"]


def test_fps_override_errors_name_the_key(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    tifffile.imwrite(videos / "dish_b.tif", np.zeros((4, 8, 8), np.uint8), photometric="minisblack")
    with pytest.raises(InputError, match=r"fps_override names 'dish_x.tif', not in this folder "
                       r"\(its entries: dish_b.tif\)"):  # fmt: skip
        run_stage(ingest, {"videos": videos}, tmp_path / "s", fps_override={"dish_x.tif": 100})
    with pytest.raises(ValueError, match=r"fps_override\['dish_b.tif'\] must be > 0, got -5"):
        sources.Params(fps_override={"dish_b.tif": -5})
    # a TIFF the mapping does not name still says how to give it its rate
    ctx = run_stage(ingest, {"videos": videos}, tmp_path / "t", fps_override={"dish_b": 10})
    assert ctx.warnings == []
    tifffile.imwrite(videos / "dish_c.tif", np.zeros((4, 8, 8), np.uint8), photometric="minisblack")
    ctx = run_stage(ingest, {"videos": videos}, tmp_path / "u", fps_override={"dish_b": 10})
    assert (
        "no frame rate in the metadata; set ingest.fps_override ({dish_c.tif: FPS})"
        in (ctx.warnings[0])
    )


def write_empty_video(path):
    """A valid AVI with a video stream header and no frame in it."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mjpeg", rate=100)
        stream.width, stream.height, stream.pix_fmt = 16, 16, "yuvj420p"
        container.start_encoding()


def test_no_usable_video_is_an_input_error(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    with pytest.raises(InputError, match="the videos folder is empty"):
        run_stage(ingest, {"videos": videos}, tmp_path / "s1")
    (videos / "fake.mp4").write_text("nope")
    with pytest.raises(InputError, match=r"no usable video \(fake.mp4: not a readable video"):
        run_stage(ingest, {"videos": videos}, tmp_path / "s2")


def test_fingerprint_sees_a_change_at_either_end(tmp_path):
    path = tmp_path / "big.bin"
    data = bytearray(np.random.default_rng(0).integers(0, 256, 5 << 20, np.uint8).tobytes())
    path.write_bytes(data)
    before = fingerprint(path)
    data[-1] ^= 1
    path.write_bytes(data)
    assert fingerprint(path) != before
    assert fingerprint(path, "full") != fingerprint(path)
