"""export-poses: the .slp files load back with sleap-io with the same coordinates and scores,
the 22 nodes named as annotations/labels.txt, one track per larva; missing poses are left out.
The DeepLabCut CSV and COCO JSON load back through sleap-io with their frames' images, the NWB
files through pynwb with each pose at its source frame's time."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import sleap_io as sio
from pynwb import NWBHDF5IO

from pipeline.stage import Context
from stages.common.skeleton import KEYPOINT_NAMES, PAIRS
from stages.formats import label_files, posetable
from stages.keypoints import export
from tests.stages.peristalsis import crawl

ROOT = Path(__file__).resolve().parents[2]


def write_video(tmp_path, video: str, poses: np.ndarray, conf: np.ndarray, offset: int):
    """poses, smoothed, frames and sources artifacts of one video (kept frame i = source
    frame offset + 3 i)."""
    n = len(poses)
    frames = np.arange(n)
    source = offset + 3 * frames
    table = posetable.make_table(video, "c0", frames, frames / 3.0, poses, conf, source)
    for artifact, kp in (("poses", poses), ("smoothed", poses + 0.5)):
        folder = tmp_path / artifact / video
        folder.mkdir(parents=True)
        posetable.write(posetable.with_keypoints(table, kp), folder / posetable.FILE_NAME)
    folder = tmp_path / "frames" / video
    folder.mkdir(parents=True)
    files = [f"{k:06d}.png" for k in frames]
    for k, file in zip(frames, files, strict=True):
        cv2.imwrite(str(folder / file), np.full((48, 64), k, np.uint8))
    pd.DataFrame(
        {"frame": frames, "source_frame": source, "time_s": source / 9.0, "file": files}
    ).to_csv(folder / "frames.csv", index=False)
    (folder / "frames.json").write_text(json.dumps({"width": 64, "height": 48, "scale": 1.0}))
    folder = tmp_path / "sources" / video
    folder.mkdir(parents=True)
    record = {"path": f"/data/{video}.avi", "n_frames": 500, "width": 64, "height": 48, "fps": 9.0}
    (folder / "source.json").write_text(json.dumps(record))
    return source


def test_exported_poses_load_back_with_sleap_io(tmp_path):
    rng = np.random.default_rng(0)
    made = {}
    for i, video in enumerate(["larva_00", "larva_01"]):
        poses = crawl(6, start=(300.0 + 100 * i, 400.0)).astype(np.float32)
        conf = rng.uniform(0.2, 1.0, (6, 22)).astype(np.float32)
        poses[2] = np.nan  # a frame with no larva found: no instance
        source = write_video(tmp_path, video, poses, conf, offset=100 * i)
        made[video] = (poses, conf, source)
    out = tmp_path / "exports"
    out.mkdir()
    ctx = Context(
        stage="export-poses",
        params=None,
        inputs={a: tmp_path / a for a in ("poses", "smoothed", "frames", "sources")},
        outputs={"exports": out},
        device="cpu",
        seed=0,
        show_progress=False,
    )
    export.run(ctx)

    names = (ROOT / "annotations" / "labels.txt").read_text().split()
    names = [n for n in names if n != "body"]  # the outline label, not a keypoint
    for file, shift in (("poses.slp", 0.0), ("smoothed.slp", 0.5)):
        labels = sio.load_file(str(out / file))
        (skeleton,) = labels.skeletons
        assert skeleton.node_names == names and len(names) == 22
        symmetric = {frozenset(n.name for n in s.nodes) for s in skeleton.symmetries}
        assert symmetric == {frozenset((names[a], names[b])) for a, b in PAIRS}
        assert sorted(t.name for t in labels.tracks) == ["larva_00", "larva_01"]
        assert sorted(Path(v.filename).name for v in labels.videos) == [
            "larva_00.avi",
            "larva_01.avi",
        ]
        assert len(labels.labeled_frames) == 10  # 2 x 6 frames, less the 2 missing
        for lf in labels.labeled_frames:
            video = Path(lf.video.filename).stem
            (instance,) = lf.instances
            assert instance.track.name == video  # one track per larva
            poses, conf, source = made[video]
            i = int(np.flatnonzero(source == lf.frame_idx)[0])
            assert i != 2
            np.testing.assert_allclose(instance.numpy(), poses[i] + shift, atol=1e-4)
            np.testing.assert_allclose(instance.numpy(scores=True)[:, 2], conf[i], atol=1e-6)
            assert np.isclose(instance.score, conf[i].mean(), atol=1e-6)

    # the same poses through the other formats (by node name: DLC's reader sorts the nodes)
    for file, reader in (("poses.csv", sio.load_dlc), ("poses.coco.json", sio.load_coco)):
        labels = reader(str(out / file))
        assert len(labels.labeled_frames) == 10
        for lf in labels.labeled_frames:
            video, frame = label_files.frame_of_image(lf.video.filename[lf.frame_idx], made)
            assert cv2.imread(lf.video.filename[lf.frame_idx]).shape[:2] == (48, 64)
            poses, _, source = made[video]
            i = int(np.flatnonzero(source == frame)[0])
            names = lf.instances[0].skeleton.node_names
            order = [names.index(k) for k in KEYPOINT_NAMES]
            np.testing.assert_allclose(lf.instances[0].numpy()[order], poses[i], atol=1e-4)
    for video, (poses, _, source) in made.items():
        with NWBHDF5IO(str(out / f"poses.{video}.nwb"), "r") as io:
            nwb = io.read()
            (module,) = [m for m in nwb.processing.values() if m.name != "behavior"]
            (estimation,) = module.data_interfaces.values()
            head = estimation.pose_estimation_series["head"]
            kept = np.isfinite(poses[:, 11, 0])
            np.testing.assert_allclose(head.data[:], poses[kept, 11], atol=1e-4)
            times = (  # sleap-io writes a rate where the frames are evenly spaced
                head.timestamps[:]
                if head.timestamps is not None
                else head.starting_time + np.arange(len(head.data)) / head.rate
            )
            np.testing.assert_allclose(times, source[kept] / 9.0)
