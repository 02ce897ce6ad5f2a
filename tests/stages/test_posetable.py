import numpy as np
import pandas as pd
import pytest

from pipeline.errors import InputError
from stages.formats import posetable


def _table(n=6, conf=True, seed=0):
    rng = np.random.default_rng(seed)
    kp = (rng.normal(size=(n, 22, 2)) * 300 + 500).astype(np.float32)
    kp[2, 5] = np.nan
    c = rng.uniform(size=(n, 22)).astype(np.float32) if conf else None
    clip = np.array(["007"] * (n // 2) + ["larva_00_c01"] * (n - n // 2), dtype=object)
    return posetable.make_table("larva_00", clip, np.arange(n), np.arange(n) / 3, kp, c), kp, c


def test_round_trip_is_exact(tmp_path):
    table, kp, conf = _table()
    path = posetable.write(table, tmp_path)
    assert path == tmp_path / "poses.csv"
    back = posetable.read(tmp_path)
    np.testing.assert_array_equal(posetable.keypoints(back), kp)  # NaN in the same place
    np.testing.assert_array_equal(posetable.confidences(back), conf)
    assert list(back["clip"].unique()) == ["007", "larva_00_c01"]  # ids stay strings
    assert back["frame"].dtype == np.int64
    assert list(back.columns[:6]) == ["video", "clip", "frame", "time_s", "x00", "y00"]
    header = (tmp_path / "poses.csv").read_text().splitlines()[0].split(",")
    assert header[4:8] == ["x00", "y00", "x01", "y01"] and header[-1] == "conf21"


def test_without_confidences_and_array_conversion():
    table, kp, _ = _table(conf=False)
    assert posetable.confidences(table) is None
    assert posetable.keypoints(table).shape == (6, 22, 2)
    moved = posetable.with_keypoints(table, kp + 1)
    np.testing.assert_array_equal(posetable.keypoints(moved), kp + 1)
    assert [c for c, _ in posetable.clips(table)] == ["007", "larva_00_c01"]


def test_missing_column_names_file_and_column(tmp_path):
    table, _, _ = _table(conf=False)
    path = tmp_path / "poses.csv"
    table.drop(columns=["y07"]).to_csv(path, index=False)
    with pytest.raises(InputError, match=r"poses\.csv.*'y07'"):
        posetable.read(path)


def test_non_numeric_value_names_column(tmp_path):
    table, _, _ = _table(conf=False)
    table = table.astype({"x03": object})
    table.loc[1, "x03"] = "oops"
    path = tmp_path / "poses.csv"
    table.to_csv(path, index=False)
    with pytest.raises(InputError, match=r"'x03'.*'oops'"):
        posetable.read(path)


def test_bad_confidence_duplicate_frame_unknown_column(tmp_path):
    table, _, _ = _table()
    bad = table.copy()
    bad.loc[0, "conf04"] = 1.5
    with pytest.raises(InputError, match="conf04"):
        posetable.validate(bad, "p.csv")
    dup = table.copy()
    dup.loc[1, "frame"] = 0
    with pytest.raises(InputError, match="listed twice"):
        posetable.validate(dup, "p.csv")
    with pytest.raises(InputError, match="unknown column 'extra'"):
        posetable.validate(table.assign(extra=1), "p.csv")


def test_missing_or_unreadable_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        posetable.read(tmp_path / "nothing.csv")
    (tmp_path / "poses.csv").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InputError, match=r"poses\.csv"):
        posetable.read(tmp_path)


def test_empty_table_round_trip(tmp_path):
    empty = posetable.make_table("v", "c", np.zeros(0), np.zeros(0), np.zeros((0, 22, 2)))
    posetable.write(empty, tmp_path)
    assert len(posetable.read(tmp_path)) == 0
    assert isinstance(posetable.read(tmp_path), pd.DataFrame)
