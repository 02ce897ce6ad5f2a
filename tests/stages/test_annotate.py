"""Annotation rounds: export, labelme itself, import and its checks, the simulated annotator,
and that a person's saved work survives everything dlpose does."""

from __future__ import annotations

import base64
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from labelme import LabelFile

from pipeline.cli import main
from stages.annotation.commands import clean
from stages.annotation.import_annotations import contour_orientation, import_rounds
from stages.annotation.picture import head_up, picture_pose
from stages.common.skeleton import KEYPOINT_NAMES, PAIRS, body_length, nmpjpe
from stages.formats import labels as label_table
from stages.formats import rounds
from stages.formats.labelme import read_annotation, write_annotation
from stages.formats.rounds import status_lines
from stages.formats.truth import load_truth
from stages.simulation.annotator import AnnotatorSettings, click, simulate_round

W, H = 96, 64
ROOT = Path(__file__).resolve().parents[2]


# --- a hand-made round ---------------------------------------------------------------------
@pytest.fixture
def round0(tmp_path):
    """A frames artifact of one video (4 kept frames) and round_00 exporting 3 of them."""
    return make_round(tmp_path, kept=4)


def make_round(tmp_path, kept: int):
    """A frames artifact of one video (`kept` frames) and round_00 exporting all but the first."""
    frames = tmp_path / "frames" / "vid"
    frames.mkdir(parents=True)
    rows = []
    for k in range(kept):
        image = np.full((H, W), 10 * k, np.uint8)
        cv2.imwrite(str(frames / f"{k:06d}.png"), image)
        rows.append((k, 100 * k, k, k, f"{k:06d}.png"))
    pd.DataFrame(rows, columns=["frame", "source_frame", "time_s", "target_s", "file"]).to_csv(
        frames / "frames.csv", index=False
    )
    exports = [
        rounds.ExportFrame("vid", 100 * k, k, frames / f"{k:06d}.png", "test")
        for k in range(1, kept)
    ]
    root = tmp_path / "annotations"
    round_ = rounds.export_round(root, 0, exports, "sample", None, lambda p: (W, H))
    return root, tmp_path / "frames", round_


def pose() -> np.ndarray:
    """A larva lying along x (tail left), side A above: the clockwise order on screen."""
    x = np.linspace(20, 76, 12)
    nodes = np.stack([x, np.full(12, 32.0)], axis=1)
    from stages.common.skeleton import contour_from_centerline

    return contour_from_centerline(nodes[None], np.full((1, 10), 6.0))[0].astype(np.float32)


def save(round_, index: int, kp: np.ndarray, **change) -> Path:
    frame = round_.frames[index]
    path = round_.folder / frame.json
    write_annotation(path, frame.image, kp, W, H)
    if change:
        raw = json.loads(path.read_text())
        raw.update(change)
        path.write_text(json.dumps(raw))
    return path


def problems(root, frames_root) -> list[str]:
    _, reports = import_rounds(root, frames_root, None)
    return [f"{p['file']}: {p['problem']}" for r in reports for p in r.problems or []]


def test_exported_files_open_in_labelme_and_are_pending(round0):
    root, _, round_ = round0
    for frame in round_.frames:
        opened = LabelFile(str(round_.folder / frame.json))  # loads the image beside it too
        assert opened.shapes == [] and opened.flags == {rounds.REVIEWED_FLAG: False}
        assert round_.state(frame) == "pending"
    assert (root / "round_00" / "vid_0000100.png").is_file()
    assert "not started" in "\n".join(status_lines(root))
    assert "labelme" in "\n".join(status_lines(root))


def test_files_labelme_saves_import(round0):
    root, frames_root, round_ = round0
    kp = pose()
    truth = kp.copy()
    # 1: saved by labelme with the image embedded (labelme without --nodata)
    frame = round_.frames[0]
    shapes = [
        {"label": n, "points": [[float(x), float(y)]], "group_id": None, "description": "",
         "shape_type": "point", "flags": {}, "mask": None}
        for n, (x, y) in zip(KEYPOINT_NAMES, kp, strict=True)
    ]  # fmt: skip
    image_bytes = (round_.folder / frame.image).read_bytes()
    LabelFile().save(str(round_.folder / frame.json), shapes, frame.image, H, W, image_bytes)
    assert json.loads((round_.folder / frame.json).read_text())["imageData"]
    # 2: without the image (--nodata), one point moved and one deleted
    frame = round_.frames[1]
    moved = [dict(s) for s in shapes if s["label"] != "side_b_03"]
    moved[5] = {**moved[5], "points": [[float(kp[5, 0]) + 2.0, float(kp[5, 1])]]}
    LabelFile().save(str(round_.folder / frame.json), moved, frame.image, H, W)
    table, reports = import_rounds(root, frames_root, None)
    assert reports[0].imported == 2 and reports[0].pending == 1 and not reports[0].problems
    assert reports[0].state == "in progress"
    got = label_table.keypoints(table)
    np.testing.assert_allclose(got[0], truth, atol=1e-5)
    expected = truth.copy()
    expected[5, 0] += 2.0
    expected[KEYPOINT_NAMES.index("side_b_03")] = np.nan  # missing, not zero
    np.testing.assert_allclose(got[1], expected, atol=1e-5)
    assert table["frame"].tolist() == [1, 2] and table["annotator"].tolist() == ["person"] * 2


def _swap(kp):
    out = kp.copy()
    out[PAIRS[:, 0]], out[PAIRS[:, 1]] = kp[PAIRS[:, 1]], kp[PAIRS[:, 0]]
    return out


def _damaged(raw: dict, damage: str) -> str:
    """The text of a labelme file with one kind of damage."""
    shapes = raw["shapes"]
    if damage == "invalid":
        return "{not json"
    if damage == "empty":
        return ""
    if damage == "unknown":
        shapes.append({**shapes[0], "label": "nose"})
    elif damage == "twice":
        shapes.append({**shapes[11]})
    elif damage == "line":
        shapes[0] = {**shapes[0], "shape_type": "line", "points": [[1, 2], [3, 4]]}
    elif damage == "outside":
        shapes[11]["points"] = [[500.0, 32.0]]
    elif damage == "size":
        raw["imageWidth"] = 200
    elif damage == "escape":
        raw["imagePath"] = "../../secret.png"
    elif damage == "nan":  # json.dumps writes NaN, and Infinity for inf: both valid to json
        shapes[11]["points"] = [[float("nan"), 10.0]]
    elif damage == "inf":
        shapes[11]["points"] = [[12.0, float("inf")]]
    return json.dumps(raw)


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("invalid", "not a readable labelme JSON file"),
        ("empty", "not a readable labelme JSON file"),
        ("unknown", "unknown label 'nose'"),
        ("twice", "label 'head' appears twice"),
        ("outside", "point 'head' at (500.0, 32.0) lies outside the 96 x 64 image"),
        ("size", "imageWidth x imageHeight 200 x 64 do not match the image (96 x 64)"),
        ("line", "label 'tail' must be a single point shape, got a 'line'"),
        ("swapped", "the two sides are swapped"),
        ("escape", "imagePath '../../secret.png' points outside the round folder (not followed)"),
        ("nan", "label 'head': point [nan, 10.0] is not a finite position"),
        ("inf", "label 'head': point [12.0, inf] is not a finite position"),
    ],
)
def test_a_bad_file_is_named_with_its_problem_and_the_rest_imported(round0, damage, message):
    root, frames_root, round_ = round0
    kp = pose()
    save(round_, 0, kp)  # a good one
    path = round_.folder / round_.frames[1].json
    if damage == "swapped":
        save(round_, 1, _swap(kp))
    else:
        save(round_, 1, kp)
        path.write_text(_damaged(json.loads(path.read_text()), damage))
    table, reports = import_rounds(root, frames_root, None)
    found = [p for p in reports[0].problems]
    assert len(found) == 1 and found[0]["file"] == f"round_00/{path.name}"
    assert message in found[0]["problem"]
    assert len(table) == 1 and reports[0].imported == 1 and reports[0].rejected == 1
    assert np.isfinite(label_table.keypoints(table)).all()  # the good file, whole


def _degenerate(kp: np.ndarray, damage: str) -> np.ndarray:
    out = kp.copy()
    if damage == "cluster":  # 12 of the 22 points dropped on one pixel
        out[3:15] = [40.0, 30.0]
    elif damage == "crossing":  # side_a_05 clicked on the other side, below side_b_05
        out[5] = kp[17] + [0.0, 3.0]
    elif damage == "far":  # the head dropped 28 px off the body
        out[11] = kp[11] + [0.0, 28.0]
    return out


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("cluster", "12 points lie on one spot near (40.0, 30.0): 'side_a_03', 'side_a_04'"),
        ("crossing", "the outline crosses itself: side_a_04-side_a_05 crosses side_b_05-side_b_04"),
        ("far", "the outline from 'side_a_10' to 'head' is 4.4x as long as the other files'"),
    ],
)
def test_a_pose_no_larva_has_is_named_and_the_others_imported(tmp_path, damage, message):
    # Seven files: the outline's pieces are judged against the others' (five at the least).
    root, frames_root, round_ = make_round(tmp_path, kept=8)
    kp = pose()
    paths = [save(round_, i, kp + 0.3 * i) for i in range(7)]
    save(round_, 3, _degenerate(kp, damage))
    table, reports = import_rounds(root, frames_root, None)
    assert [p["file"] for p in reports[0].problems] == [f"round_00/{paths[3].name}"]
    assert message in reports[0].problems[0]["problem"]
    assert len(table) == 6 and reports[0].rejected == 1 and reports[0].state == "done"


def test_the_outline_check_needs_five_complete_files_and_skips_hidden_points(tmp_path):
    root, frames_root, round_ = make_round(tmp_path, kept=7)
    kp = pose()
    for i in range(3):
        save(round_, i, kp)
    save(round_, 3, _degenerate(kp, "far"))
    assert problems(root, frames_root) == []  # 4 complete files: too few to say what a larva is
    save(round_, 3, kp)
    save(round_, 4, kp)
    hidden = kp.copy()
    hidden[3:6] = np.nan  # the outline's long gap over hidden points is no long piece
    save(round_, 5, hidden)
    table, reports = import_rounds(root, frames_root, None)
    assert reports[0].problems == [] and len(table) == 6


def test_a_fixed_file_imports(round0):
    root, frames_root, round_ = round0
    save(round_, 0, _swap(pose()))
    assert "swapped" in problems(root, frames_root)[0]
    save(round_, 0, pose())  # the person swaps the labels back
    assert problems(root, frames_root) == []


def test_files_for_frames_that_do_not_exist_are_reported(round0):
    root, frames_root, round_ = round0
    stray = round_.folder / "vid_0009999.json"
    write_annotation(stray, "vid_0009999.png", pose(), W, H)
    save(round_, 2, pose())
    table = pd.read_csv(frames_root / "vid" / "frames.csv")
    table[table["source_frame"] != 300].to_csv(frames_root / "vid" / "frames.csv", index=False)
    found = problems(root, frames_root)
    assert any("vid_0009999.json: not a frame of this round" in p for p in found)
    assert any("source frame 300) is not among the kept frames" in p for p in found)


def test_a_body_polygon_gives_the_mask(round0):
    root, frames_root, round_ = round0
    path = save(round_, 0, pose())
    raw = json.loads(path.read_text())
    outline = [[30.0, 20.0], [70.0, 20.0], [70.0, 44.0], [30.0, 44.0]]
    raw["shapes"].append({**raw["shapes"][0], "label": "body", "shape_type": "polygon",
                          "points": outline})  # fmt: skip
    path.write_text(json.dumps(raw))
    table, _ = import_rounds(root, frames_root, None)
    mask = label_table.mask(table.iloc[0], H, W)
    assert mask.sum() == 41 * 25 and mask[30, 50]  # the pixel centres on its edges count


def test_a_later_round_supersedes_and_both_stay(round0):
    root, frames_root, round_ = round0
    save(round_, 0, pose())
    again = rounds.ExportFrame("vid", 100, 1, frames_root / "vid" / "000001.png", "outlier")
    round1 = rounds.export_round(root, 1, [again], "outliers", "m1", lambda p: (W, H))
    save(round1, 0, pose() + 1.0)
    table, _ = import_rounds(root, frames_root, None)
    assert len(table) == 2 and table["superseded"].tolist() == [1, 0]
    assert label_table.current(table)["round"].tolist() == [1]


def test_import_time_is_kept_for_unchanged_files(round0):
    root, frames_root, round_ = round0
    save(round_, 0, pose())
    first, _ = import_rounds(root, frames_root, None)
    first.loc[0, "imported_at"] = "2020-01-01T00:00:00"
    again, _ = import_rounds(root, frames_root, first)
    assert again["imported_at"].tolist() == ["2020-01-01T00:00:00"]


def test_a_round_with_saved_files_is_never_exported_again(round0):
    root, frames_root, round_ = round0
    path = save(round_, 0, pose())
    before = path.read_bytes()
    other = [rounds.ExportFrame("vid", 0, 0, frames_root / "vid" / "000000.png", "changed")]
    back = rounds.export_round(root, 0, other, "sample", None, lambda p: (W, H))
    assert back.frames == round_.frames and path.read_bytes() == before
    # A round nobody has saved in is replaced by a new export; the same export leaves it be.
    fresh = rounds.export_round(root, 1, other, "sample", None, lambda p: (W, H))
    stamp = (fresh.folder / rounds.ROUND_FILE).stat().st_mtime_ns
    assert rounds.export_round(root, 1, other, "sample", None, lambda p: (W, H)).frames
    assert (fresh.folder / rounds.ROUND_FILE).stat().st_mtime_ns == stamp


def test_clean_keeps_a_persons_rounds_and_removes_the_rest(round0, tmp_path):
    root, frames_root, round_ = round0
    person = save(round_, 0, pose())
    simulated = rounds.export_round(
        root, 1, [rounds.ExportFrame("vid", 0, 0, frames_root / "vid" / "000000.png", "x")],
        "sample", None, lambda p: (W, H),
    )  # fmt: skip
    f = simulated.frames[0]
    write_annotation(simulated.folder / f.json, f.image, pose(), W, H, simulated=True)
    _, kept = clean(tmp_path)
    assert kept == [round_.folder.resolve()]
    assert person.is_file() and (round_.folder / rounds.ROUND_FILE).is_file()
    assert not simulated.folder.exists() and not frames_root.exists()


# --- through the engine, on simulated videos -----------------------------------------------
TINY = [
    "--set", "simulate.larvae=2", "--set", "simulate.seconds=30",
    "--set", "simulate.size=[192, 192]", "--set", "sample.rate=10",
]  # fmt: skip


def run(work: Path, *args: str) -> int:
    return main(["run", "--workdir", str(work), "-q", *TINY, *args])


@pytest.fixture(scope="module")
def demo_round(tmp_path_factory):
    """Simulated videos to round_00, filled by the simulated annotator (swaps made likely)."""
    work = tmp_path_factory.mktemp("annotate") / "work"
    assert run(work, "export-round") == 0
    round_ = rounds.read_rounds(work / "annotations")[0]
    settings = AnnotatorSettings(swap_rate=0.5, misplace_rate=0.02)
    assert simulate_round(round_, work / "truth", seed=0, settings=settings) == len(round_.frames)
    return work, round_, settings


def test_the_imported_labels_are_the_truth_plus_exactly_the_annotators_noise(demo_round):
    work, round_, settings = demo_round
    assert run(work, "import-annotations") == 0
    table = label_table.read(work / "labels")
    report = json.loads((work / "labels" / "report.json").read_text())[0]
    swapped = set()
    for frame in round_.frames:
        truth = load_truth(work / "truth" / frame.video).keypoints[frame.source_frame]
        rng = np.random.default_rng([0, 0, frame.source_frame, *map(ord, frame.video)])
        clicked, slips = click(truth, (frame.width, frame.height), rng, settings)
        row = table[(table["video"] == frame.video) & (table["source_frame"] == frame.source_frame)]
        if any(kind == "swap_sides" for kind, _ in slips):
            swapped.add(f"round_00/{frame.json}")
            assert row.empty  # rejected by import, and named in the report
            continue
        np.testing.assert_allclose(label_table.keypoints(row)[0], clicked, atol=1e-4)
        assert float(nmpjpe(clicked, truth)) < 0.05 or slips  # noise is ~1 % of the body
    rejected = {p["file"] for p in report["problems"] if "swapped" in p["problem"]}
    assert swapped and rejected == swapped
    assert body_length(label_table.keypoints(table)).min() > 30


def test_score_and_metrics_of_the_round(demo_round):
    work, _, _ = demo_round
    assert run(work, "score-annotations") == 0
    metrics = json.loads((work / "metrics.json").read_text())
    scores = json.loads((work / "annotation_scores" / "scores.json").read_text())
    assert scores["swaps_caught_exactly"] is True
    # 1 % click noise per coordinate: the expected NMPJPE is 0.01 * sqrt(pi / 2) = 0.0125
    assert 0.009 < metrics["annotation.label_nmpjpe_without_slips"] < 0.016
    assert metrics["annotation.frames_round0"] > 0 and metrics["annotation.fraction_annotated"] > 0


def test_a_saved_file_survives_force_reexport_and_changed_params(demo_round):
    work, round_, _ = demo_round
    frame = round_.frames[0]
    path = round_.folder / frame.json
    kp = read_annotation(path).keypoints
    write_annotation(path, frame.image, kp + 0.5, frame.width, frame.height)  # a person's edit
    before = path.read_bytes()
    assert run(work, "export-round", "--force") == 0
    assert run(work, "export-round", "--set", "sample.rate=7") == 0
    assert main(["annotate", "export", "--workdir", str(work), "-q", *TINY]) == 0
    assert path.read_bytes() == before
    assert rounds.read_round(round_.folder).frames == round_.frames
    _, kept = clean(work)
    assert kept == [round_.folder.resolve()] and path.read_bytes() == before
    assert not (work / "frames").exists()


def test_the_repositorys_labels_file_is_the_skeleton():
    lines = (ROOT / "annotations" / "labels.txt").read_text().split()
    assert lines[:22] == list(KEYPOINT_NAMES) and lines[22:] == ["body"]


def test_embedded_image_data_is_not_needed_to_read(round0):
    _, _, round_ = round0
    frame = round_.frames[0]
    path = save(round_, 0, pose(), imageData=base64.b64encode(b"junk").decode())
    assert read_annotation(path).keypoints.shape == (22, 2)
    assert frame.json == path.name


def test_a_head_up_larva_has_side_a_on_its_left():
    """The guide's rule as the import check reads it: facing up, side A is the left edge."""
    pose = head_up(picture_pose(), 900)
    assert pose[11, 1] < pose[0, 1]  # the head is up
    side_a, side_b = pose[1:11], pose[12:]
    assert side_a[:, 0].mean() < side_b[:, 0].mean()
    assert contour_orientation(pose) > 0  # accepted
    mirrored = pose.copy()
    mirrored[:, 0] = 900 - mirrored[:, 0]  # side A on the right: refused as swapped
    assert contour_orientation(mirrored) < 0


@pytest.mark.parametrize("fmt,name", [("dlc", "CollectedData_lab.csv"), ("coco", "round0.json")])
def test_round_0_out_as_another_tools_labels_and_back_is_the_same_table(
    demo_round, tmp_path, capsys, fmt, name
):
    """`annotate export-labels` then `annotate import-labels`: a new round, imported, whose
    keypoints are round 0's exactly; only its provenance differs."""
    original, _, _ = demo_round
    work = tmp_path / "work"
    shutil.copytree(original, work)
    out = tmp_path / fmt / name
    common = ["--workdir", str(work), "-q", *TINY]
    assert main(["annotate", "export-labels", "--format", fmt, "--out", str(out), *common]) == 0
    assert main(["annotate", "import-labels", str(out), *common]) == 0
    printed = capsys.readouterr().out
    table = label_table.read(work / "labels")
    exported = int((table["round"] == 0).sum())  # round 0's files that imported
    assert f"round_01: {exported} labelled frame(s) of {out} ({fmt})" in printed
    first, back = (
        table[table["round"] == r].sort_values(["video", "source_frame"]).reset_index(drop=True)
        for r in (0, 1)
    )
    assert len(back) == len(first) > 0
    assert (
        (back[["video", "source_frame", "frame"]] == first[["video", "source_frame", "frame"]])
        .all()
        .all()
    )
    np.testing.assert_array_equal(label_table.keypoints(back), label_table.keypoints(first))
    assert set(first["provenance"]) == {""}
    assert {json.loads(p)["format"] for p in back["provenance"]} == {fmt}
