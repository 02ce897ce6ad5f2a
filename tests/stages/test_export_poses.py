"""export-poses: the .slp files load back with sleap-io with the same coordinates and scores,
the 22 nodes named as annotations/labels.txt, one track per larva; missing poses are left out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import sleap_io as sio

from pipeline.stage import Context
from stages.common.skeleton import PAIRS
from stages.formats import posetable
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
    pd.DataFrame(
        {"frame": frames, "source_frame": source, "time_s": frames / 3.0, "file": "x.png"}
    ).to_csv(folder / "frames.csv", index=False)
    folder = tmp_path / "sources" / video
    folder.mkdir(parents=True)
    (folder / "source.json").write_text(json.dumps({"path": f"/data/{video}.avi"}))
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
