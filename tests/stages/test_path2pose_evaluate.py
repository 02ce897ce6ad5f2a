"""evaluate: the stage on tiny trained models, its tables and files, the command, bad input."""

import json

import numpy as np
import pandas as pd
import pytest
import torch

from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.stage import Context
from stages.path2pose import evaluate as ev
from tests.stages.path2pose_fixtures import FAST_EVALUATION, make_dataset, train_tiny

FAST = FAST_EVALUATION


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(dataset, path2pose checkpoint, baselines folder) after 1 epoch each; test clips of 120
    frames (long enough for 2-piece sequences)."""
    root = tmp_path_factory.mktemp("evaluate")
    dataset = make_dataset(root / "dataset", n_test_clips=2, frames_per_clip=120)
    checkpoint = train_tiny(dataset, root / "path2pose")
    train_tiny(dataset, root / "baselines" / "cnn", "cnn")
    return dataset, checkpoint, root / "baselines"


@pytest.fixture(scope="module")
def evaluated(trained, tmp_path_factory):
    dataset, checkpoint, baselines = trained
    out = tmp_path_factory.mktemp("evaluation")
    ctx = Context(
        stage="evaluate",
        params=ev.Params(**FAST, rotations=(0, 90)),
        inputs={"dataset": dataset, "path2pose": checkpoint.parent, "baselines": baselines},
        outputs={"evaluation": out},
        device="cpu",
        seed=0,
        show_progress=False,
    )
    ev.run(ctx)
    return ctx, out


def test_stage_scores_every_model_and_writes_the_tables(evaluated):
    ctx, out = evaluated
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["models"]) == {"path2pose", "cnn"}
    for model in ("path2pose", "cnn"):
        for key in ("accuracy", "fp_rate", "fdd"):
            assert np.isfinite(ctx.metrics[f"eval.{model}.{key}"]), (model, key)
        assert 0 <= ctx.metrics[f"eval.{model}.accuracy"] <= 1
    assert {"eval.long.anova_p_path", "eval.long.body_length_ratio_piece2"} <= set(ctx.metrics)
    table1 = (out / "table1.md").read_text()
    assert "| Path2Pose |" in table1 and "74.81" in table1 and "90.82" in table1
    assert "| RNN (Fragkiadaki et al., 2015) | not trained |" in table1
    table2 = (out / "table2.md").read_text()
    assert "Variant GCN | not trained" in table2
    # Table 2 has only Path2Pose: its orderings cannot be judged.
    assert summary["orderings"]["table2.path2pose_best_fdd"] is None
    assert isinstance(summary["orderings"]["table1.path2pose_best_fdd"], bool)
    with np.load(out / "examples.npz") as examples:
        assert examples["real"].shape[1:] == (40, 22, 2) and "cnn" in examples
        assert examples["ew_real"].shape[-1] == 4
    with np.load(out / "long.npz") as long:
        assert long["synth"].shape[1] == 5 + 2 * 35


def test_test_windows_are_turned_and_grouped(evaluated, trained):
    _, out = evaluated
    summary = json.loads((out / "summary.json").read_text())
    n_test = len(np.load(trained[0] / "test.npy"))
    assert summary["windows"] == 2 * n_test and summary["rotations"] == [0, 90]
    table = pd.DataFrame({"clip": ["a"] * 4 + ["b"], "first_frame": [0, 10, 40, 50, 0]})
    assert list(ev.test_groups(table, 40)) == [0, 0, 1, 1, 2]


def test_long_sequence_anova_counts_each_sequence_once_not_each_of_its_turns(evaluated):
    _, out = evaluated
    summary = json.loads((out / "summary.json").read_text())["long"]
    pieces = pd.read_csv(out / "long_pieces.csv")
    assert summary["cases"] == 2 * summary["sequences"]  # two quarter turns of each
    assert pieces.groupby(["piece", "sequence"]).size().eq(2).all()
    per_sequence = pieces.groupby(["piece", "sequence"])["path_nmpjpe"].mean()
    by_piece = [per_sequence.loc[k].to_numpy() for k in range(1, summary["pieces"] + 1)]
    assert summary["anova_p"]["path_nmpjpe"] == pytest.approx(ev.anova_p(by_piece))
    every_case = [pieces.loc[pieces["piece"] == k, "path_nmpjpe"] for k in (1, 2)]
    assert summary["anova_p"]["path_nmpjpe"] != pytest.approx(ev.anova_p(every_case))


def test_command_prints_tables_1_and_2(trained, tmp_path, capsys):
    dataset, checkpoint, _ = trained
    sets = [
        f"--set={k}={json.dumps(list(v) if isinstance(v, tuple) else v)}" for k, v in FAST.items()
    ]
    code = main(
        [
            "evaluate",
            "--dataset",
            str(dataset),
            "--checkpoint",
            str(checkpoint),
            "--out",
            str(tmp_path),
            *sets,
        ]
    )
    assert code == 0
    out = capsys.readouterr().out
    assert "**Table 1**" in out and "**Table 2**" in out and "paper: 0.9311" in out
    assert (tmp_path / "summary.json").is_file()


def test_windows_of_another_length_are_refused(trained, tmp_path):
    dataset, checkpoint, _ = trained
    short = tmp_path / "short"
    short.mkdir()
    for name in ("train.npy", "test.npy"):
        np.save(short / name, np.load(dataset / name)[:, :30])
    with pytest.raises(
        InputError, match="5 \\+ 35 = 40-frame windows; the dataset's windows have 30"
    ):
        ev.evaluate(short, {"path2pose": checkpoint}, ev.Params(**FAST), tmp_path)


def test_fewer_test_windows_than_folds_is_refused(trained, tmp_path):
    dataset, checkpoint, _ = trained
    with pytest.raises(InputError, match=r"fewer than evaluate\.folds = 50 classifier folds"):
        ev.evaluate(
            dataset, {"path2pose": checkpoint}, ev.Params(**{**FAST, "folds": 50}), tmp_path
        )


def test_a_missing_or_corrupt_model_file_is_named(trained, tmp_path):
    dataset, _, _ = trained
    with pytest.raises(InputError, match=r"nothing\.pt: checkpoint file not found"):
        ev.evaluate(dataset, {"path2pose": tmp_path / "nothing.pt"}, ev.Params(**FAST), tmp_path)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match=r"corrupt\.pt: not a readable checkpoint"):
        ev.evaluate(dataset, {"path2pose": corrupt}, ev.Params(**FAST), tmp_path)
    code = main(
        [
            "evaluate",
            "--dataset",
            str(dataset),
            "--checkpoint",
            str(corrupt),
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 2


def test_a_model_for_another_keypoint_count_is_refused(trained, tmp_path):
    dataset, checkpoint, _ = trained
    ckpt = torch.load(checkpoint, weights_only=True)
    ckpt["config"]["n_keypoints"] = 18
    other = tmp_path / "other.pt"
    torch.save(ckpt, other)
    with pytest.raises(InputError, match="trained for 18 keypoints; the dataset's windows have 22"):
        ev.evaluate(dataset, {"path2pose": other}, ev.Params(**FAST), tmp_path)
    with pytest.raises(InputError, match="holds a path2pose model, expected cnn"):
        ev.load_models({"cnn": checkpoint}, 40, 22)
