"""Other tools' label files (stages/formats/label_files.py, skeleton_map.py) and
`import-labels` (stages/annotation/import_labels.py): dlpose -> SLEAP / DeepLabCut / COCO ->
dlpose gives the same keypoints; files that sleap-io's own writers make with another skeleton
import through a map; every bad input is one sentence naming the file."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import sleap_io as sio

from pipeline.errors import InputError
from stages.annotation.import_annotations import import_rounds
from stages.annotation.import_labels import import_labels
from stages.common.skeleton import KEYPOINT_NAMES
from stages.formats import label_files, rounds
from stages.formats import labels as label_table
from tests.stages.test_annotate import H, W, pose

KEPT = (0, 100, 200, 300, 400, 500)  # source frames of the kept frames (1 in 100)


def make_work(tmp_path: Path, video: str = "vid", scale: float = 1.0) -> Path:
    """frames and sources artifacts of one video: 6 kept frames of W x H, source frame 100 k."""
    frames = tmp_path / "frames" / video
    frames.mkdir(parents=True)
    for k in range(len(KEPT)):
        cv2.imwrite(str(frames / f"{k:06d}.png"), np.full((H, W), 20 * k, np.uint8))
    pd.DataFrame(
        {
            "frame": range(len(KEPT)),
            "source_frame": KEPT,
            "time_s": np.array(KEPT) / 100,
            "target_s": np.arange(len(KEPT)),
            "file": [f"{k:06d}.png" for k in range(len(KEPT))],
        }
    ).to_csv(frames / "frames.csv", index=False)
    (frames / "frames.json").write_text(json.dumps({"width": W, "height": H, "scale": scale}))
    source = tmp_path / "sources" / video
    source.mkdir(parents=True)
    record = {
        "path": f"/data/{video}.avi",
        "n_frames": 600,
        "width": round(W / scale),
        "height": round(H / scale),
        "fps": 100.0,
    }
    (source / "source.json").write_text(json.dumps(record))
    return tmp_path


def poses_of(tmp_path: Path, video: str = "vid") -> list[label_files.FramePose]:
    """A pose on kept frames 1..4 (shifted each frame), the last with two points hidden."""
    out = []
    for k in range(1, 5):
        kp = pose() + np.float32(k)
        if k == 4:
            kp[[3, 15]] = np.nan
        image = tmp_path / "frames" / video / f"{k:06d}.png"
        out.append(label_files.FramePose(video, KEPT[k], kp, image=image))
    return out


def imported_table(work: Path) -> pd.DataFrame:
    table, _ = import_rounds(work / "annotations", work / "frames", None)
    return table.sort_values("source_frame").reset_index(drop=True)


def videos(work: Path, names=("vid",)) -> dict[str, label_files.SourceVideo]:
    return label_files.source_videos(work / "sources", work / "frames", names)


@pytest.mark.parametrize(
    "fmt,name", [("slp", "labels.slp"), ("dlc", "CollectedData_lab.csv"), ("coco", "coco.json")]
)
def test_labels_go_out_and_come_back_as_a_round_with_the_same_keypoints(tmp_path, fmt, name):
    work = make_work(tmp_path)
    poses = poses_of(work)
    out = tmp_path / "out" / name
    label_files.write(poses, videos(work), out, fmt)
    if fmt != "slp":  # the frames it names, beside it, as DeepLabCut keeps them
        image = tmp_path / "out" / "labeled-data" / "vid" / "img0100.png"
        assert cv2.imread(str(image), cv2.IMREAD_GRAYSCALE).mean() == 20
    round_, refused = import_labels(out, None, None, work / "annotations", work / "frames")
    assert refused == [] and round_.number == 0 and len(round_.frames) == 4
    assert all(round_.state(f) == "saved" for f in round_.frames)  # labels, not pre-fills
    assert round_.source["format"] == fmt and round_.source["file"] == str(out.resolve())
    assert round_.source["nodes"] == {k: k for k in KEYPOINT_NAMES}
    table = imported_table(work)
    assert list(table["source_frame"]) == list(KEPT[1:5]) and list(table["frame"]) == [1, 2, 3, 4]
    expected = np.stack([p.keypoints for p in poses]).astype(np.float32)
    np.testing.assert_array_equal(label_table.keypoints(table), expected)  # to float32, NaN too
    provenance = json.loads(table["provenance"][0])
    assert provenance["format"] == fmt and provenance["sha256"] == rounds.sha256(out)
    assert set(table["annotator"]) == {"person"}


def test_an_imported_round_follows_the_last_and_is_kept_by_clean(tmp_path):
    from stages.annotation.commands import clean

    work = make_work(tmp_path)
    first = rounds.export_round(
        work / "annotations", 0, [], "sample", None, lambda p: (W, H)
    )  # an exported round nobody worked on
    out = tmp_path / "out" / "labels.slp"
    label_files.write(poses_of(work), videos(work), out, "slp")
    round_, _ = import_labels(out, None, None, work / "annotations", work / "frames")
    assert first.number == 0 and round_.number == 1 and round_.saved_by_a_person()
    _, kept = clean(work)
    assert kept == [round_.folder.resolve()]


def test_scale_puts_the_files_in_the_source_videos_pixels(tmp_path):
    """Stored frames at half the source's size: the files hold source pixels, their images
    are at the source's size, and the labels come back in the stored frames' pixels."""
    work = make_work(tmp_path, scale=0.5)
    poses = poses_of(work)
    out = tmp_path / "out" / "coco.json"
    label_files.write(poses, videos(work), out, "coco")
    coco = json.loads(out.read_text())
    assert (coco["images"][0]["width"], coco["images"][0]["height"]) == (2 * W, 2 * H)
    x0 = coco["annotations"][0]["keypoints"][0]
    assert x0 == pytest.approx(2 * float(poses[0].keypoints[0, 0]), abs=1e-4)
    image = cv2.imread(str(tmp_path / "out" / "labeled-data" / "vid" / "img0100.png"))
    assert image.shape[:2] == (2 * H, 2 * W)
    import_labels(out, None, None, work / "annotations", work / "frames")
    got = label_table.keypoints(imported_table(work))
    np.testing.assert_allclose(got, np.stack([p.keypoints for p in poses]), atol=1e-4)


def other_skeleton_labels(work: Path, frames: dict | None = None) -> sio.Labels:
    """Labels another lab made in SLEAP: 4 nodes of its own names, on the source videos
    (`frames`: video -> source frames labelled)."""
    skel = sio.Skeleton(["Tail", "Mid", "Head", "Extra"])
    kp = pose()
    points = np.stack([kp[0], kp[5], kp[11], [1.0, 1.0]]).astype(np.float64)
    clips, lfs = [], []
    for video, labelled in (frames or {"vid": KEPT[1:3]}).items():
        clip = sio.Video(filename=f"/data/{video}.avi", open_backend=False)
        clips.append(clip)
        for frame in labelled:
            instance = sio.Instance.from_numpy(points, skel)
            lfs.append(sio.LabeledFrame(video=clip, frame_idx=frame, instances=[instance]))
    return sio.Labels(labeled_frames=lfs, videos=clips, skeletons=[skel])


def write_map(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "map.yaml"
    path.write_text(text)
    return path


def test_another_skeleton_maps_what_it_has_and_the_rest_is_hidden(tmp_path):
    work = make_work(tmp_path)
    path = tmp_path / "theirs.slp"
    sio.save_slp(other_skeleton_labels(work), str(path))  # sleap-io's own writer
    mapping = write_map(tmp_path, "tail: Tail\nside_a_05: Mid\nhead: Head\n")
    round_, refused = import_labels(path, "slp", mapping, work / "annotations", work / "frames")
    assert refused == [] and round_.source["nodes"] == {
        "tail": "Tail",
        "side_a_05": "Mid",
        "head": "Head",
    }
    got = label_table.keypoints(imported_table(work))
    kp = pose()
    for index in range(22):
        if index in (0, 5, 11):
            np.testing.assert_array_equal(got[:, index], np.stack([kp[index]] * 2))
        else:
            assert np.isnan(got[:, index]).all()


@pytest.mark.parametrize(
    "map_text,message",
    [
        (None, "its skeleton's nodes (Tail, Mid, Head, Extra) are not dlpose's keypoints"),
        ("tail: Tail\nhead: Tail\n", "node 'Tail' is mapped twice (to tail, head)"),
        ("tail: Tail\ntail: Head\n", "keypoint 'tail' is mapped twice"),
        ("tail: Tail\nsnout: Head\n", "'snout' is not one of dlpose's keypoints"),
        ("tail: Tail\nhead: Nose\n", "the skeleton map names node 'Nose', which its skeleton"),
        ("- tail\n- head\n", "a skeleton map is lines 'keypoint: node'"),
    ],
)
def test_a_bad_or_missing_map_is_one_sentence(tmp_path, map_text, message):
    work = make_work(tmp_path)
    path = tmp_path / "theirs.slp"
    sio.save_slp(other_skeleton_labels(work), str(path))
    mapping = write_map(tmp_path, map_text) if map_text is not None else None
    with pytest.raises(InputError) as caught:
        import_labels(path, None, mapping, work / "annotations", work / "frames")
    assert message in str(caught.value)
    if map_text is None:
        assert "tail: <node>" in str(caught.value)  # the map's format is shown
    assert not (work / "annotations").exists() or not rounds.round_folders(work / "annotations")


def test_frames_dlpose_does_not_keep_or_videos_it_has_not_ingested_are_refused_by_name(tmp_path):
    work = make_work(tmp_path)
    labels = other_skeleton_labels(work, {"vid": (100, 150), "other": (100,)})
    path = tmp_path / "theirs.slp"
    sio.save_slp(labels, str(path))
    mapping = write_map(tmp_path, "tail: Tail\nside_a_05: Mid\nhead: Head\n")
    round_, refused = import_labels(path, None, mapping, work / "annotations", work / "frames")
    assert len(round_.frames) == 1 and round_.frames[0].source_frame == 100
    assert refused == [
        "vid.avi frame 150: source frame 150 of vid is not a kept frame (the kept frames "
        "nearest it: 100, 200); dlpose labels only the kept frames (downsample.target_fps)",
        "other.avi frame 100: it names no video dlpose has ingested (ingested: vid)",
    ]
    only_strangers = tmp_path / "strangers.slp"
    sio.save_slp(other_skeleton_labels(work, {"other": (100,)}), str(only_strangers))
    with pytest.raises(InputError, match=r"none of its 1 labelled frame\(s\) can be imported"):
        import_labels(only_strangers, None, mapping, work / "annotations", work / "frames")


def test_a_point_outside_the_image_is_refused_by_the_importer_as_any_file(tmp_path):
    work = make_work(tmp_path)
    poses = poses_of(work)
    poses[0].keypoints[7] = (W + 30.0, 10.0)
    out = tmp_path / "out" / "labels.slp"
    label_files.write(poses, videos(work), out, "slp")
    import_labels(out, None, None, work / "annotations", work / "frames")
    table, reports = import_rounds(work / "annotations", work / "frames", None)
    assert len(table) == 3
    (problem,) = reports[0].problems
    assert "point 'side_a_07'" in problem["problem"] and "lies outside" in problem["problem"]


@pytest.mark.parametrize(
    "fmt,name,message",
    [
        ("dlc", "CollectedData_lab.csv", "2 of its 4 labelled images are not beside it"),
        ("coco", "coco.json", "2 of 4 images in"),
    ],
)
def test_labels_without_their_images_are_refused_not_read_as_fewer(tmp_path, fmt, name, message):
    work = make_work(tmp_path)
    out = tmp_path / "out" / name
    label_files.write(poses_of(work), videos(work), out, fmt)
    for image in (tmp_path / "out" / "labeled-data" / "vid").glob("img0[12]*.png"):
        image.unlink()
    with pytest.raises(InputError, match=message):
        import_labels(out, None, None, work / "annotations", work / "frames")
    assert not rounds.round_folders(work / "annotations")


@pytest.mark.parametrize(
    "name,content,message",
    [
        ("labels.txt", "x", "no label format has the suffix '.txt'"),
        ("CollectedData.h5", "x", "give the CollectedData CSV DeepLabCut writes beside it"),
        ("broken.slp", "not hdf5", "sleap-io cannot read it as SLEAP (.slp)"),
        ("broken.json", "{}", "sleap-io cannot read it as COCO keypoints (.json)"),
        ("missing.slp", None, "label file not found"),
    ],
)
def test_a_file_sleap_io_cannot_read_is_named(tmp_path, name, content, message):
    work = make_work(tmp_path)
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    with pytest.raises(InputError) as caught:
        import_labels(path, None, None, work / "annotations", work / "frames")
    assert message in str(caught.value) and str(path) in str(caught.value)


def test_image_names_give_video_and_source_frame():
    videos_ = {"larva_1", "larva_10", "vid"}
    assert label_files.frame_of_image("labeled-data/larva_10/img0450.png", videos_) == (
        "larva_10",
        450,
    )
    assert label_files.frame_of_image("x/larva_10_0000450.png", videos_) == ("larva_10", 450)
    assert label_files.frame_of_image("larva_1_frame_000033.png", videos_) == ("larva_1", 33)
    assert label_files.frame_of_image("larva_100.png", videos_) == (None, None)
    assert label_files.frame_of_image("C:\\dlc\\vid\\img7.png", videos_) == ("vid", 7)


def test_a_deeplabcut_project_imports_every_video_folder(tmp_path):
    """A project folder (config.yaml, labeled-data/<video>/CollectedData_<scorer>.csv and the
    images), as DeepLabCut lays it out, read through sleap-io's project reader."""
    for video in ("vid", "vid2"):
        make_work(tmp_path, video)
    project = tmp_path / "larva-lab-2026-12-22"
    for video in ("vid", "vid2"):
        csv = project / "labeled-data" / video / "CollectedData_lab.csv"
        label_files.write(poses_of(tmp_path, video), videos(tmp_path, (video,)), csv, "dlc")
        images = csv.parent / "labeled-data" / video  # DLC keeps them beside the CSV
        for image in images.iterdir():
            image.rename(csv.parent / image.name)
    config = {"Task": "larva", "scorer": "lab", "bodyparts": list(KEYPOINT_NAMES)}
    (project / "config.yaml").write_text(json.dumps(config))  # JSON is YAML
    round_, refused = import_labels(
        project, None, None, tmp_path / "annotations", tmp_path / "frames"
    )
    assert refused == [] and len(round_.frames) == 8
    assert {f.video for f in round_.frames} == {"vid", "vid2"}
    assert round_.source["sha256"] == label_files.digest(project)
    table = imported_table(tmp_path)
    assert len(table) == 8 and np.isfinite(label_table.keypoints(table)).sum() == 8 * 44 - 4 * 2
