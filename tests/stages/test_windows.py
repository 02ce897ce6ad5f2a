import json
import zipfile

import numpy as np
import pandas as pd
import pytest

from pipeline.errors import InputError
from pipeline.stage import Context
from stages.common.larvaworld import LarvaworldUnavailable
from stages.dataset import windows
from stages.formats import posetable
from tests.stages.peristalsis import crawl

# (video, clip length in frames): lengths around the window edges, and one short clip.
CLIPS = [
    ("larva_00", 40),
    ("larva_00", 75),
    ("larva_01", 39),
    ("larva_01", 120),
    ("larva_02", 61),
    ("larva_03", 90),
    ("larva_04", 50),
]


def dataset_table(clips=CLIPS):
    parts = []
    for k, (video, n) in enumerate(clips):
        kp = crawl(n, phase=0.1 * k, start=(300.0 + 40 * k, 700.0 - 30 * k))
        frame = np.arange(n) + 500 * k
        parts.append(posetable.make_table(video, f"{video}_c{k:02d}", frame, frame / 3.0, kp))
    return pd.concat(parts, ignore_index=True)


def build(tmp_path, table=None, **params):
    out = tmp_path / "dataset"
    p = windows.Params(**params)
    card = windows.build_dataset(
        dataset_table() if table is None else table, p, np.random.default_rng(0), out
    )
    return out, card


def load(out):
    return (
        np.load(out / "train.npy", allow_pickle=False),
        np.load(out / "test.npy", allow_pickle=False),
        pd.read_csv(out / "train_windows.csv", dtype={"video": str, "clip": str}),
        pd.read_csv(out / "test_windows.csv", dtype={"video": str, "clip": str}),
    )


def test_window_counts_match_the_formula_per_clip(tmp_path):
    out, card = build(tmp_path, test_videos=("larva_02",))
    train, test, train_idx, test_idx = load(out)
    rows = pd.concat([train_idx[train_idx["rotation_deg"] == 0], test_idx])
    per_clip = rows.groupby("clip").size().to_dict()
    for k, (video, n) in enumerate(CLIPS):
        expected = (n - 40) // 10 + 1 if n >= 40 else 0
        assert per_clip.get(f"{video}_c{k:02d}", 0) == expected
    assert windows.window_count(75, 40, 10) == 4 and windows.window_count(39, 40, 10) == 0
    assert card["skipped_short_clips"] == ["larva_01_c02"]
    assert card["split"]["train_windows"] == 4 * len(train_idx[train_idx["rotation_deg"] == 0])
    assert train.shape == (len(train_idx), 40, 22, 2) and test.shape == (len(test_idx), 40, 22, 2)
    assert train.dtype == np.float32 and test.dtype == np.float32


def test_no_test_frame_in_a_train_window_and_split_is_seeded(tmp_path):
    out, card = build(tmp_path, test_fraction=0.4)
    _, _, train_idx, test_idx = load(out)

    def frames(index):
        return {(r.clip, r.first_frame + i) for r in index.itertuples() for i in range(40)}

    assert frames(train_idx).isdisjoint(frames(test_idx))
    assert set(train_idx["video"]).isdisjoint(set(test_idx["video"]))
    assert len(card["split"]["test_videos"]) == 2  # round(0.4 x 5 larvae)
    _, again = build(tmp_path / "again", test_fraction=0.4)
    assert again["split"]["test_videos"] == card["split"]["test_videos"]
    by_clip, _ = build(tmp_path / "clip", split_unit="clip", test_fraction=0.3)
    _, _, train_c, test_c = load(by_clip)
    assert set(train_c["clip"]).isdisjoint(set(test_c["clip"]))


def test_head_origin_scale_and_exact_rotations(tmp_path):
    out, card = build(tmp_path, test_videos=("larva_03",))
    train, test, train_idx, _ = load(out)
    scale = json.loads((out / "scale.json").read_text())
    assert scale == {"scale": pytest.approx(card["scale"]), "units": "px"}
    for arr in (train, test):
        assert np.abs(arr).max() <= 1.0
        np.testing.assert_array_equal(arr[:, 0, 11], 0.0)  # head of the first frame at origin
    assert np.abs(np.concatenate([train.ravel(), test.ravel()])).max() == pytest.approx(
        1 / 1.02, rel=1e-6
    )
    n = int((train_idx["rotation_deg"] == 0).sum())
    base = train[:n]
    x, y = base[..., 0], base[..., 1]
    quarter = {90: np.stack([-y, x], -1), 180: np.stack([-x, -y], -1), 270: np.stack([y, -x], -1)}
    for k, deg in enumerate((0, 90, 180, 270)):
        rows = train_idx.iloc[k * n : (k + 1) * n]
        assert (rows["rotation_deg"] == deg).all()
        same = train_idx.iloc[:n][["clip", "first_frame"]].to_numpy()
        np.testing.assert_array_equal(rows[["clip", "first_frame"]].to_numpy(), same)
        if deg:
            np.testing.assert_array_equal(train[k * n : (k + 1) * n], quarter[deg])
    # Scaled back, a test window is the source poses moved by its first head position.
    table = posetable.read(out)
    row = pd.read_csv(out / "test_windows.csv").iloc[0]
    clip = table[table["clip"] == row["clip"]].set_index("frame")
    source = posetable.keypoints(
        clip.loc[row["first_frame"] : row["first_frame"] + 39].reset_index()
    )
    np.testing.assert_allclose(test[0] * scale["scale"], source - source[0, 11], atol=1e-3)


def test_nan_windows_dropped_and_counted(tmp_path):
    table = dataset_table()
    first = table.index[(table["clip"] == "larva_00_c01")][0]
    table.loc[first + 45, "x03"] = np.nan  # frame 45 of a 75-frame clip: in windows 1..3
    out, card = build(tmp_path, table=table, test_videos=("larva_02",))
    _, _, train_idx, _ = load(out)
    assert card["dropped_nan_windows"] == 3
    kept = train_idx[(train_idx["clip"] == "larva_00_c01") & (train_idx["rotation_deg"] == 0)]
    assert list(kept["first_frame"] - 500) == [0]
    assert np.isfinite(np.load(out / "train.npy")).all()


def test_empty_test_set_and_no_training_data_are_input_errors(tmp_path):
    with pytest.raises(InputError, match=r"test set empty.*windows\.test_fraction"):
        build(tmp_path, test_fraction=0.0)
    short_test = dataset_table([("larva_00", 60), ("larva_01", 30)])
    with pytest.raises(
        InputError, match=r"test set empty.*\['larva_01'\].*\(the videos with windows: larva_00\)"
    ):
        build(tmp_path, table=short_test, test_videos=("larva_01",))
    with pytest.raises(InputError, match="split_unit=clip"):
        build(tmp_path, table=dataset_table([("larva_00", 60), ("larva_00", 80)]))
    with pytest.raises(InputError, match="nosuch"):
        build(tmp_path, test_videos=("nosuch",))


def test_card_and_path2pose_export(tmp_path):
    out, card = build(tmp_path, test_videos=("larva_02",))
    saved = json.loads((out / "card.json").read_text())
    assert saved["videos"] == 5 and saved["clips"] == 7
    assert saved["annotated_frames_per_round"] == "not yet"
    assert saved["split"]["test_windows"] == 3 and saved["split"]["test_videos"] == ["larva_02"]
    assert saved["frames"] == len(posetable.read(out))
    assert "| test windows | 3 |" in (out / "card.md").read_text()
    # The export for the authors' code: an .npz with full_dict (a pickled dict) and rate. Only
    # `rate` is read here, without pickle; full_dict is checked by name only.
    with zipfile.ZipFile(out / windows.PATH2POSE_EXPORT) as archive:
        assert sorted(archive.namelist()) == ["full_dict.npy", "rate.npy"]
    with np.load(out / windows.PATH2POSE_EXPORT, allow_pickle=False) as data:
        assert float(data["rate"]) == pytest.approx(card["scale"])


def test_run_reads_all_videos_and_records_metrics(tmp_path):
    root = tmp_path / "smoothed"
    table = dataset_table()
    for video, rows in table.groupby("video"):
        (root / video).mkdir(parents=True)
        posetable.write(rows, root / video / "poses.csv")
    (root / ".manifest").mkdir()
    out = tmp_path / "dataset"
    out.mkdir()
    ctx = Context(
        stage="windows",
        params=windows.Params(test_fraction=0.2),
        inputs={"smoothed": root},
        outputs={"dataset": out},
        device="cpu",
        seed=3,
        show_progress=False,
    )
    windows.run(ctx)
    train, test, _, _ = load(out)
    assert ctx.metrics["dataset.windows_train"] == len(train)
    assert ctx.metrics["dataset.windows_test"] == len(test) > 0
    assert any("larva_01_c02" in w for w in ctx.warnings)


def test_params_are_checked():
    for bad in ({"window": 1}, {"step": 0}, {"test_fraction": 1.0}, {"rotations": (45,)}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            windows.Params(**bad)


def test_larvaworld_dataset(tmp_path):
    # The one test that uses the real tracks (a 62 MB download on first use, then cached).
    try:
        card = windows.larvaworld_dataset(tmp_path, fps=4.0)
    except LarvaworldUnavailable as exc:
        pytest.skip(f"larvaworld wheel unavailable (no network?): {exc}")
    split = card["split"]
    assert len(split["train_videos"]) == 18 and len(split["test_videos"]) == 20
    assert all(v.startswith("dish01") for v in split["train_videos"])
    assert all(v.startswith("dish02") for v in split["test_videos"])
    assert card["fps"] == pytest.approx(4.0) and card["units"] == "mm"
    train = np.load(tmp_path / "train.npy", allow_pickle=False)
    assert len(train) == split["train_windows"] > 0 and np.abs(train).max() <= 1.0
