"""What the vision trainers share (stages/common/training.py): checkpoints, random states, the
chain of round keys and train_rounds' reuse of earlier rounds; and the ledger's one row per
round."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn

from pipeline.errors import InputError
from pipeline.stage import Context
from stages.common import training
from stages.refinement import ledger as ledger_stage
from tests.stages.drawn_larva import draw, labels_table, straight_pose, write_frames, write_labels


def test_checkpoint_round_trip_and_a_wrong_format_tag(tmp_path):
    ckpt = {"format": "dlpose.test/1", "step": 7, "model": {"w": torch.arange(6.0).reshape(2, 3)}}
    path = tmp_path / "checkpoint.pt"
    training.save_checkpoint(path, ckpt)
    assert not (tmp_path / "checkpoint.pt.tmp").exists()
    back = training.load_checkpoint(path, "dlpose.test/1", "test")
    assert back["step"] == 7 and torch.equal(back["model"]["w"], ckpt["model"]["w"])
    with pytest.raises(InputError) as info:
        training.load_checkpoint(path, "dlpose.keypoints/1", "keypoint")
    message = str(info.value)
    assert str(path) in message and "\n" not in message
    assert "not a dlpose keypoint checkpoint" in message and "dlpose.test/1" in message
    with pytest.raises(InputError, match="checkpoint file not found"):
        training.load_checkpoint(tmp_path / "none.pt", "dlpose.test/1", "test")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x80\x04not a checkpoint")
    with pytest.raises(InputError, match="not a readable checkpoint file") as info:
        training.load_checkpoint(junk, "dlpose.test/1", "test")
    assert "\n" not in str(info.value)


def test_random_states_round_trip():
    rng = np.random.default_rng(5)
    rng.normal(size=3)
    state = training.rng_state(torch.device("cpu"), rng)
    expected = (rng.normal(size=4), torch.rand(4))
    other = np.random.default_rng(99)
    training.set_rng_state(state, torch.device("cpu"), other)
    np.testing.assert_array_equal(other.normal(size=4), expected[0])
    assert torch.equal(torch.rand(4), expected[1])


# --- the chain of rounds ----------------------------------------------------------------------
@pytest.fixture
def annotated(tmp_path):
    """Frames of one video and a function making an annotation table of rounds per frame."""
    poses = [straight_pose((64.0, 64.0), a, 60.0, 8.0) for a in (0, 40, 80, 120)]
    frames = tmp_path / "frames"
    write_frames(frames, "vid", [draw(p) for p in poses])

    def table(rounds_: list[int], moved: int | None = None) -> pd.DataFrame:
        kp = np.stack(poses[: len(rounds_)]).copy()
        if moved is not None:
            kp[moved, 3] += 1.0  # a corrected point
        return labels_table("vid", kp, rounds_)

    return frames, table


def test_a_new_round_changes_only_the_later_keys(annotated):
    frames, table = annotated
    params = {"steps": 3}
    two = training.chain_keys(table([0, 0, 1]), params, "seed:0", frames)
    three = training.chain_keys(table([0, 0, 1, 2]), params, "seed:0", frames)
    assert [r for r, _ in three] == [0, 1, 2] and three[:2] == two
    moved = training.chain_keys(table([0, 0, 1, 2], moved=2), params, "seed:0", frames)
    assert moved[0] == three[0] and moved[1][1] != three[1][1] and moved[2][1] != three[2][1]
    # Where round 0 starts from, and the params, are part of every key.
    assert training.chain_keys(table([0]), params, "seed:1", frames) != three[:1]
    assert training.chain_keys(table([0]), {"steps": 4}, "seed:0", frames) != three[:1]
    assert training.reusable(two, three) == 2 and training.reusable(three, moved) == 1


@dataclass(frozen=True)
class FakeConfig:
    width: int = 3


@dataclass(frozen=True)
class FakeParams(FakeConfig):
    steps: int = 4
    refine_steps: int = 2
    weights: str | None = None
    resume: str | None = None

    def model_config(self) -> FakeConfig:
        return FakeConfig(self.width)


class FakeTrainer:
    """train_rounds' trainer interface around one linear layer: trains in microseconds."""

    def __init__(self, params):
        self.device = torch.device("cpu")
        self.model = nn.Linear(params.width, 1)
        self.opt = torch.optim.SGD(self.model.parameters(), lr=0.1)
        self.reset_schedule(params.steps)

    def reset_schedule(self, steps):
        self.sched = training.one_cycle(self.opt, steps)

    def state(self):
        return {
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
        }

    def load_state(self, ckpt, model_only=False):
        self.model.load_state_dict(ckpt["model"])
        if not model_only:
            self.opt.load_state_dict(ckpt["optimizer"])
            self.sched.load_state_dict(ckpt["scheduler"])

    def load_weights(self, path):
        raise AssertionError("not used here")


def run_rounds(
    tmp_path, name, frames, table, previous=None, fits=None, fmt="dlpose.fake/1", needs=None
):
    """train_rounds into tmp_path/name; `fits` collects (round, its rows, starting weights);
    `needs`, when given, is train_rounds' needs_round."""
    out = tmp_path / name
    out.mkdir()
    ctx = Context(
        stage="train-fake",
        params=FakeParams(),
        inputs={},
        outputs={"model": out},
        device="cpu",
        seed=0,
        previous={"model": previous},
        show_progress=False,
    )

    def fit(trainer, rows, steps, round_, first_step, rng, history, save):
        start = trainer.model.weight.detach().clone()
        if fits is not None:
            fits.append((round_, len(rows), start))
        x = torch.from_numpy(rng.normal(size=(8, 3)).astype(np.float32))
        for _ in range(first_step, steps):
            loss = (trainer.model(x) - 1).pow(2).mean()
            trainer.opt.zero_grad()
            loss.backward()
            trainer.opt.step()
            trainer.sched.step()
        history.append({"round": round_, "step": steps, "loss": loss.item()})
        save(steps)
        return {"frames": len(rows)}

    torch.manual_seed(0)
    info = training.train_rounds(
        ctx,
        artifact="model",
        table=table,
        params=FakeParams(),
        fmt=fmt,
        what="fake",
        frames_root=frames,
        new_trainer=lambda: FakeTrainer(FakeParams()),
        fit=fit,
        needs_round=needs,
    )
    return out, info


def weights(path) -> torch.Tensor:
    return torch.load(path, weights_only=True)["model"]["weight"]


def test_train_rounds_reuses_the_earlier_rounds_and_warm_starts_the_new_one(tmp_path, annotated):
    frames, table = annotated
    fits: list = []
    first, info1 = run_rounds(tmp_path, "a", frames, table([0, 0]), fits=fits)
    assert [f[0] for f in fits] == [0] and info1["round"] == 0
    fits.clear()
    second, info2 = run_rounds(tmp_path, "b", frames, table([0, 0, 1]), first, fits)
    # Only the new round trained, from round 0's model, on every frame's latest annotation.
    assert [(r, n) for r, n, _ in fits] == [(1, 3)]
    assert torch.equal(fits[0][2], weights(first / training.round_file(0)))
    assert torch.equal(
        weights(second / training.round_file(0)), weights(first / training.round_file(0))
    )
    assert info2["chain"][0] == info1["chain"][0] and len(info2["chain"]) == 2
    assert set(info2["rounds"]) == {"0", "1"}
    assert pd.read_csv(second / training.HISTORY)["round"].tolist() == [0, 1]
    # Nothing new: nothing trains, the output is the previous one.
    fits.clear()
    third, info3 = run_rounds(tmp_path, "c", frames, table([0, 0, 1]), second, fits)
    assert fits == [] and info3 == info2
    assert torch.equal(weights(third / training.CHECKPOINT), weights(second / training.CHECKPOINT))


def test_rounds_of_another_checkpoint_format_train_again(tmp_path, annotated):
    # A new format version is a model of another architecture: its old rounds' weights would
    # not load into it, so none is reused, and none is read (the old files are not of /2).
    frames, table = annotated
    first, _ = run_rounds(tmp_path, "a", frames, table([0, 0, 1]))
    fits: list = []
    _, info = run_rounds(tmp_path, "b", frames, table([0, 0, 1]), first, fits, "dlpose.fake/2")
    assert [f[0] for f in fits] == [0, 1] and info["round"] == 1


def test_a_corrected_round_retrains_from_the_round_before_it(tmp_path, annotated):
    frames, table = annotated
    first, _ = run_rounds(tmp_path, "a", frames, table([0, 0, 1, 2]))
    fits: list = []
    run_rounds(tmp_path, "b", frames, table([0, 0, 1, 2], moved=2), first, fits)
    # Round 1 changed: rounds 1 and 2 train again; round 1 from round 0's model (not from the
    # previous output's last checkpoint, which is round 2's).
    assert [f[0] for f in fits] == [1, 2]
    assert torch.equal(fits[0][2], weights(first / training.round_file(0)))
    assert not torch.equal(fits[0][2], weights(first / training.CHECKPOINT))


def test_a_round_taken_away_leaves_the_model_of_the_last_round_kept(tmp_path, annotated):
    # rounds 1 and 2 deleted: the output is round 0's model again, not the previous output's
    # checkpoint (round 2's); round 0 trains again from its own seeded streams, to the same
    # weights
    frames, table = annotated
    first, _ = run_rounds(tmp_path, "a", frames, table([0, 0]))
    second, _ = run_rounds(tmp_path, "b", frames, table([0, 0, 1, 2]), first)
    fits: list = []
    third, info = run_rounds(tmp_path, "c", frames, table([0, 0]), second, fits)
    assert [f[0] for f in fits] == [0] and info["round"] == 0 and len(info["chain"]) == 1
    assert torch.equal(weights(third / training.CHECKPOINT), weights(first / training.CHECKPOINT))
    assert not (third / training.round_file(2)).exists()
    # round 2 alone taken away: round 1 trains again, from round 0's model
    fits.clear()
    fourth, info = run_rounds(tmp_path, "d", frames, table([0, 0, 1]), second, fits)
    assert [f[0] for f in fits] == [1] and info["round"] == 1
    assert torch.equal(fits[0][2], weights(second / training.round_file(0)))
    assert torch.equal(
        weights(fourth / training.CHECKPOINT), weights(second / training.round_file(1))
    )


def test_a_round_the_model_gets_right_is_not_trained_and_changes_no_byte(tmp_path, annotated):
    frames, table = annotated
    first, info1 = run_rounds(tmp_path, "a", frames, table([0, 0]))
    asked: list = []

    def needs(trainer, rows, wanted):
        # asked with the model as it stands and the round's new frames alone
        asked.append((int(rows["round"].iloc[0]), len(rows), trainer.model.weight.detach().clone()))
        return int(rows["round"].iloc[0]) in wanted

    fits: list = []
    second, info2 = run_rounds(
        tmp_path, "b", frames, table([0, 0, 1]), first, fits, needs=lambda t, r: needs(t, r, {2})
    )
    # round 1 not needed: nothing trains, every file is the previous output's
    assert fits == [] and [(r, n) for r, n, _ in asked] == [(1, 1)]
    assert torch.equal(asked[0][2], weights(first / training.round_file(0)))
    assert info2 == info1
    for name in (training.CHECKPOINT, training.MODEL_FILE, training.HISTORY):
        assert (second / name).read_bytes() == (first / name).read_bytes()
    # round 2 needed: it trains from round 0's model (the last trained), on all latest labels;
    # round 1 is asked again (the previous output does not record it) and left out again
    asked.clear()
    third, info3 = run_rounds(
        tmp_path,
        "c",
        frames,
        table([0, 0, 1, 2]),
        second,
        fits,
        needs=lambda t, r: needs(t, r, {2}),
    )
    assert [r for r, _, _ in asked] == [1, 2] and [(r, n) for r, n, _ in fits] == [(2, 4)]
    assert torch.equal(fits[0][2], weights(first / training.round_file(0)))
    assert [c[0] for c in info3["chain"]] == [0, 2] and info3["round"] == 2
    assert set(info3["rounds"]) == {"0", "2"}
    # the same annotations again: round 2 was trained, so it is reused without asking; round 1
    # is asked (it lies before it) but nothing trains
    asked.clear()
    fits.clear()
    _, info4 = run_rounds(
        tmp_path, "d", frames, table([0, 0, 1, 2]), third, fits, needs=lambda t, r: needs(t, r, {2})
    )
    assert fits == [] and info4 == info3
    # round 2 taken away again: the output is round 0's model once more
    fits.clear()
    fifth, info5 = run_rounds(
        tmp_path, "e", frames, table([0, 0, 1]), third, fits, needs=lambda t, r: needs(t, r, {2})
    )
    assert fits == [] and [c[0] for c in info5["chain"]] == [0]
    assert torch.equal(weights(fifth / training.CHECKPOINT), weights(first / training.CHECKPOINT))


# --- the ledger -------------------------------------------------------------------------------
def ledger_inputs(
    tmp_path, table: pd.DataFrame, round_: int, chain: list, segmenter: dict | None = None
) -> dict:
    inputs = {}
    for name in ("labels", "keypoint_model", "segmenter", "queue", "pose_evaluation"):
        inputs[name] = tmp_path / f"{name}{round_}"
        inputs[name].mkdir()
    write_labels(inputs["labels"], table)
    rounds_info = {str(r): {"key": k, "val_nmpjpe": 0.1 / (r + 1)} for r, k in chain}
    model = {"model": chain[-1][1], "round": round_, "chain": chain, "rounds": rounds_info}
    (inputs["keypoint_model"] / "model.json").write_text(json.dumps(model))
    (inputs["segmenter"] / "model.json").write_text(
        json.dumps(segmenter or {"method": "classical", "model": "classical"})
    )
    queue = {"flagged": 3 + round_, "queued": 2, "queued_flagged": 1, "flagged_by": {"pca": 2}}
    (inputs["queue"] / "queue.json").write_text(json.dumps(queue))
    (inputs["pose_evaluation"] / "scores.json").write_text(json.dumps({"nmpjpe": 0.05}))
    return inputs


def run_ledger(out, inputs: dict, previous):
    """The ledger stage into `out` on `inputs`, after the `previous` output; returns `out`."""
    out.mkdir()
    ctx = Context(
        stage="ledger",
        params=None,
        inputs=inputs,
        outputs={"ledger": out},
        device="cpu",
        seed=0,
        previous={"ledger": previous},
        show_progress=False,
    )
    ledger_stage.run(ctx)
    return out


def test_the_ledger_has_one_row_per_round(tmp_path, annotated):
    _, table = annotated
    chain = [[0, "aaaa"], [1, "bbbb"]]
    previous = None
    for round_ in (0, 1):
        labels = table([0, 0, 1][: 2 + round_])
        inputs = ledger_inputs(tmp_path, labels, round_, chain[: round_ + 1])
        previous = run_ledger(tmp_path / f"ledger{round_}", inputs, previous)
    ledger = pd.read_csv(previous / "ledger.csv")
    assert ledger["round"].tolist() == [0, 1]
    assert ledger["annotated_in_round"].tolist() == [2, 1]
    assert ledger["annotated_total"].tolist() == [2, 3]
    assert ledger["keypoint_model"].tolist() == ["aaaa", "bbbb"]
    assert ledger["flagged_for_next"].tolist() == [3, 4]
    assert ledger["queued_flagged_for_next"].tolist() == [1, 1]
    assert ledger["keypoints_val_nmpjpe"].tolist() == pytest.approx([0.1, 0.05])
    assert (previous / "ledger.png").is_file()


def test_a_round_that_kept_the_segmenter_names_the_one_it_used(tmp_path, annotated):
    # the segmenter trained in rounds 0 and 2 only (round 1's corrections showed it right):
    # round 1 used round 0's, and its row stays when round 2 brings a new segmenter
    _, table = annotated
    chain = [[0, "aaaa"], [1, "bbbb"], [2, "cccc"]]
    trained_by_round = {0: [[0, "s0"]], 1: [[0, "s0"]], 2: [[0, "s0"], [2, "s2"]]}
    previous = None
    for round_, trained in trained_by_round.items():
        rounds_info = {str(r): {"key": k, "val_mask_iou": 0.8 + r / 100} for r, k in trained}
        segmenter = {"model": trained[-1][1], "chain": trained, "rounds": rounds_info}
        inputs = ledger_inputs(
            tmp_path, table([0, 0, 1, 2][: 2 + round_]), round_, chain[: round_ + 1], segmenter
        )
        previous = run_ledger(tmp_path / f"ledger{round_}", inputs, previous)
    ledger = pd.read_csv(previous / "ledger.csv")
    assert ledger["round"].tolist() == [0, 1, 2]
    assert ledger["segmenter_model"].tolist() == ["s0", "s0", "s2"]
    assert ledger["segmenter_trained_in_round"].tolist() == [0, 0, 2]
    assert ledger["segmenter_val_mask_iou"].tolist() == pytest.approx([0.8, 0.8, 0.82])


@pytest.mark.parametrize(
    ("stage", "bad", "message"),
    [
        ("keypoints", {"refine_steps": -1}, "train-keypoints.refine_steps must be >= 0, got -1"),
        ("keypoints", {"epoch_steps": 0}, "train-keypoints.epoch_steps must be at least 1"),
        ("keypoints", {"val_fraction": 1.0}, r"train-keypoints.val_fraction must be in \(0, 1\)"),
        ("segmenter", {"negative_every": 0}, "train-segmenter.negative_every must be at least 1"),
        ("segmenter", {"batch_size": 0}, "train-segmenter.batch_size must be at least 1"),
    ],
)
def test_round_settings_are_checked_and_named(stage, bad, message):
    from stages.keypoints.trainer import Params as KeypointParams
    from stages.segmentation.trainer import Params as SegmenterParams

    params = KeypointParams if stage == "keypoints" else SegmenterParams
    with pytest.raises(ValueError, match=message):
        params(**bad)
    assert params(refine_steps=0).refine_steps == 0  # later rounds keep round 0's model


# --- bfloat16 on the CPU --------------------------------------------------------------------
native_bf16 = pytest.mark.skipif(
    not training.cpu_bf16_native(), reason="this CPU has no native bfloat16"
)


@pytest.mark.parametrize("section", ["train-keypoints", "train-segmenter", "segment", "estimate"])
def test_cpu_precision_is_checked_and_named(section):
    from stages.keypoints.estimate import Params as EstimateParams
    from stages.keypoints.trainer import Params as KeypointParams
    from stages.segmentation.segmenters import Params as SegmentParams
    from stages.segmentation.trainer import Params as SegmenterParams

    params = {
        "train-keypoints": KeypointParams,
        "train-segmenter": SegmenterParams,
        "segment": SegmentParams,
        "estimate": EstimateParams,
    }[section]
    with pytest.raises(
        ValueError, match=f"{section}.cpu_precision must be 'fp32' or 'bf16', got 'fp16'"
    ):
        params(cpu_precision="fp16")
    assert params(cpu_precision="bf16").cpu_precision == "bf16"


@native_bf16
def test_bf16_runs_convolutions_in_bfloat16_and_fp32_does_not():
    conv = nn.Conv2d(1, 4, 3)
    x = torch.rand(2, 1, 8, 8)
    with training.cpu_autocast("cpu", "bf16"):
        assert conv(x).dtype == torch.bfloat16
    with training.cpu_autocast("cpu", "fp32"):
        assert conv(x).dtype == torch.float32
    context, scaler = training.autocast(torch.device("cpu"), amp=True, cpu_precision="bf16")
    with context:
        assert conv(x).dtype == torch.bfloat16
    assert not scaler.is_enabled()  # bfloat16 has float32's range: no loss scaling


def test_without_native_bf16_it_runs_float32_and_the_stage_says_so(monkeypatch):
    monkeypatch.setattr(training, "cpu_bf16_native", lambda: False)
    conv = nn.Conv2d(1, 4, 3)
    with training.cpu_autocast("cpu", "bf16"):
        assert conv(torch.rand(1, 1, 8, 8)).dtype == torch.float32
    warnings = []

    @dataclass
    class FakeContext:
        device: str = "cpu"
        stage: str = "estimate"

        def warn(self, message):
            warnings.append(message)

    training.warn_cpu_precision(FakeContext(), "bf16")
    training.warn_cpu_precision(FakeContext(), "fp32")
    training.warn_cpu_precision(FakeContext(device="cuda"), "bf16")
    assert warnings == [
        "estimate.cpu_precision bf16: this CPU has no native bfloat16 (AVX512-BF16 or AMX), "
        "where it would be emulated and slower; running in float32"
    ]


@native_bf16
def test_keypoints_and_detections_in_bf16_come_back_float32_and_close_to_fp32():
    from stages.keypoints.model import HeatmapNet, KeypointConfig, predict
    from stages.segmentation.model import SegmenterConfig, build_maskrcnn, detect

    torch.manual_seed(0)
    cfg = KeypointConfig(backbone="hrnet_w18_small", crop_size=(64, 32), heatmap_stride=2)
    model = HeatmapNet(cfg).eval()
    crops = np.random.default_rng(0).random((3, 64, 32), dtype=np.float32)
    points, conf = predict(model, crops, cfg, "cpu", flip_test=True, cpu_precision="bf16")
    assert points.dtype == conf.dtype == np.float32 and np.isfinite(points).all()
    x = torch.from_numpy(crops[:, None])
    with torch.inference_mode():
        logits32 = model(x)
        with training.cpu_autocast("cpu", "bf16"):
            logits16 = model(x).float()
    # bfloat16 keeps 8 bits of mantissa: the heatmaps agree to about a percent of their spread
    assert (logits16 - logits32).abs().mean() < 0.02 * logits32.std()

    detector = build_maskrcnn(SegmenterConfig(backbone="resnet18", input_size=64)).eval()
    frame = np.zeros((64, 64), np.float32)
    frame[20:30, 10:50] = 0.9
    with torch.inference_mode():
        (out,) = detect(detector, [frame], [(128, 128)], "cpu", "bf16")
    assert all(v.dtype in (torch.float32, torch.int64) for v in out.values())
