import numpy as np
import pandas as pd
import pytest

from pipeline.errors import InputError
from pipeline.stage import Context
from stages import posetable, truth_poses
from stages.skeleton import nmpjpe
from tests.stages.peristalsis import crawl


def write_truth_video(root, video="larva_00", n_source=3000, keep_every=33, seed=0):
    """A 100-FPS truth.npz, a 3-FPS frames.csv and two clips, as the upstream stages write."""
    truth_kp = crawl(n_source, fps=100.0, phase=seed * 0.1).astype(np.float32)
    folders = {name: root / name / video for name in ("truth", "frames", "clips")}
    for folder in folders.values():
        folder.mkdir(parents=True)
    np.savez(
        folders["truth"] / "truth.npz",
        keypoints=truth_kp,
        frame=np.arange(n_source),
        time_s=np.arange(n_source) / 100.0,
        fps=100.0,
    )
    source = np.arange(0, n_source, keep_every)
    pd.DataFrame(
        {
            "frame": np.arange(len(source)),
            "source_frame": source,
            "time_s": source / 100.0,
            "file": [f"{i:06d}.png" for i in source],
        }
    ).to_csv(folders["frames"] / "frames.csv", index=False)
    n = len(source)
    clips = pd.DataFrame(
        {
            "video": video,
            "clip": [f"{video}_c00", f"{video}_c01"],
            "first_frame": [2, n // 2 + 3],
            "last_frame": [n // 2, n - 1],
        }
    )
    clips.to_csv(folders["clips"] / "clips.csv", index=False)
    return truth_kp, source, clips, folders


def run_stage(folders, out, jitter=0.01, seed=0):
    out.mkdir(parents=True)
    ctx = Context(
        stage="truth-poses",
        params=truth_poses.Params(jitter=jitter),
        inputs=dict(folders),
        outputs={"poses": out},
        device="cpu",
        seed=seed,
        item="larva_00",
        show_progress=False,
    )
    truth_poses.run(ctx)
    return ctx


def test_truth_at_source_frames_and_jitter_level(tmp_path):
    truth_kp, source, clips, folders = write_truth_video(tmp_path)
    run_stage(folders, tmp_path / "poses")
    truth = posetable.read(tmp_path / "poses" / "truth.csv")
    poses = posetable.read(tmp_path / "poses")
    expected_frames = np.concatenate(
        [np.arange(r.first_frame, r.last_frame + 1) for r in clips.itertuples()]
    )
    np.testing.assert_array_equal(truth["frame"], expected_frames)
    np.testing.assert_array_equal(poses["frame"], expected_frames)
    np.testing.assert_array_equal(posetable.keypoints(truth), truth_kp[source[expected_frames]])
    np.testing.assert_allclose(truth["time_s"], source[expected_frames] / 100.0)
    assert set(truth["clip"]) == set(clips["clip"])
    error = nmpjpe(posetable.keypoints(poses), posetable.keypoints(truth))
    # Expected NMPJPE equals the jitter param (sigma = jitter L / sqrt(pi / 2)).
    assert error.mean() == pytest.approx(0.01, rel=0.05)


def test_jitter_is_independent_across_frames_and_seeded():
    kp = np.repeat(crawl(1)[None, 0], 2000, axis=0)
    a = truth_poses.add_jitter(kp, 0.02, np.random.default_rng(1)) - kp
    b = truth_poses.add_jitter(kp, 0.02, np.random.default_rng(1)) - kp
    np.testing.assert_array_equal(a, b)
    lag1 = np.corrcoef(a[1:, 3, 0], a[:-1, 3, 0])[0, 1]
    assert abs(lag1) < 0.1
    assert nmpjpe(kp + a, kp).mean() == pytest.approx(0.02, rel=0.05)


def test_source_frame_without_truth_is_an_input_error(tmp_path):
    _, _, _, folders = write_truth_video(tmp_path, n_source=3000)
    frames = pd.read_csv(folders["frames"] / "frames.csv")
    frames.loc[5, "source_frame"] = 99999
    frames.to_csv(folders["frames"] / "frames.csv", index=False)
    with pytest.raises(InputError, match="source frame 99999"):
        run_stage(folders, tmp_path / "poses")


def test_params_are_checked():
    with pytest.raises(ValueError, match="jitter"):
        truth_poses.Params(jitter=-0.1)
