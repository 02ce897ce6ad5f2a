"""Segmentation: a tiny Mask R-CNN trained by the train-segmenter stage finds a drawn larva it
never saw, at full resolution; bad weights, too few annotated frames, empty frames and a second
bright object are handled as the stages say."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from pipeline.errors import InputError, Waiting
from pipeline.stage import Context
from stages.common import training
from stages.common.skeleton import body_mask
from stages.formats import labels as label_table
from stages.formats import posetable, segments
from stages.segmentation import model as seg_model
from stages.segmentation import segment, segmenters
from stages.segmentation import train as seg_train
from stages.segmentation import trainer as seg_trainer
from stages.segmentation.classical import mask_iou
from stages.segmentation.mask import FrameMask, box_iou
from stages.segmentation.model import (
    SegmenterConfig,
    build_maskrcnn,
    detect,
    full_mask,
    load_weights,
    reduce,
)
from stages.segmentation.segmenters import MaskRCNNSegmenter
from tests.stages.drawn_larva import draw, labels_table, straight_pose, write_frames, write_labels

SIZE = 64  # frames of 64 x 64 px, a larva 40 px long: the detector sees them unreduced
TINY = dict(backbone="resnet18", input_size=SIZE, box_head=64, mask_head=32, crop=SIZE)


def random_poses(rng, n: int, scale: float = 1.0) -> list[np.ndarray]:
    return [
        straight_pose(
            centre=scale * rng.uniform(26, 38, 2),
            angle_deg=rng.uniform(-180, 180),
            length=40 * scale,
            half_width=6 * scale,
        )
        for _ in range(n)
    ]


def truth_box(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64)


def train_context(tmp_path, poses, **params) -> Context:
    frames = tmp_path / "frames"
    write_frames(frames, "vid", [draw(p, (SIZE, SIZE), seed=i) for i, p in enumerate(poses)])
    labels = write_labels(tmp_path / "labels", labels_table("vid", np.stack(poses)))
    out = tmp_path / "segmenter"
    out.mkdir()
    pretrained = tmp_path / "pretrained"  # the pretrain stage's output when it is off
    pretrained.mkdir()
    (pretrained / "pretrain.json").write_text('{"enabled": false}')
    return Context(
        stage="train-segmenter",
        params=seg_trainer.Params(**{**TINY, "amp": False, "val_fraction": 0.3, **params}),
        inputs={"labels": labels, "frames": frames, "pretrained": pretrained},
        outputs={"segmenter": out},
        device="cpu",
        seed=0,
        show_progress=False,
    )


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """train-segmenter on 10 drawn frames, 200 steps (about 50 s on one core; at 100 the boxes
    were right only by the luck of the seed): the model."""
    torch.set_num_threads(1)
    torch.manual_seed(1)  # as the runner seeds each stage
    tmp = tmp_path_factory.mktemp("segmenter")
    poses = random_poses(np.random.default_rng(1), 10)
    ctx = train_context(tmp, poses, steps=200, epoch_steps=200, batch_size=2, lr=2e-3)
    seg_train.run(ctx)
    return ctx


def test_a_trained_mask_rcnn_finds_a_larva_it_never_saw(trained):
    out = trained.out
    info = json.loads((out / seg_train.MODEL_FILE).read_text())
    assert info["method"] == "maskrcnn" and info["round"] == 0
    assert (out / seg_train.CHECKPOINT).is_file() and (out / training.round_file(0)).is_file()
    history = pd.read_csv(out / training.HISTORY)
    assert history["step"].tolist() == [200]
    assert 0.0 <= info["rounds"]["0"]["val_box_ap50"] <= 1.0  # one larva per frame: AP <= 1
    assert "segmenter.val_mask_iou.round0" in trained.metrics
    # New larvae, drawn with other noise: the best detection (any score; 200 steps leave the
    # classifier unsure) covers each larva.
    segmenter = MaskRCNNSegmenter.load(out / seg_train.CHECKPOINT, "cpu", score_threshold=0.0)
    poses = random_poses(np.random.default_rng(7), 6)
    found = segmenter([draw(p, (SIZE, SIZE), seed=50 + i) for i, p in enumerate(poses)])
    boxes, masks = [], []
    for pose, result in zip(poses, found, strict=True):
        truth = body_mask(pose, SIZE, SIZE)
        assert result is not None
        mask, score, box, _ = result
        assert mask.shape == (SIZE, SIZE) and 0 < score <= 1
        boxes.append(box_iou(box, truth_box(truth)))
        masks.append(mask_iou(mask.full(), truth))
    # measured: box IoU 0.35-0.63 (median 0.55), mask IoU 0.67-0.79 (mean 0.74); a box or mask
    # off the larva scores 0
    assert min(boxes) > 0.25 and np.median(boxes) > 0.45, boxes
    assert np.mean(masks) > 0.6, masks


def test_a_larger_frame_is_reduced_to_the_models_size_and_answered_at_full_size(trained):
    """The detector sees every frame reduced to input_size on its long side (never enlarged):
    a frame twice the training size showing a larva twice as long is found where it is, with
    the mask and box at the frame's own resolution."""
    model, cfg = seg_model.load_model(trained.out / seg_train.CHECKPOINT, "cpu")
    poses = random_poses(np.random.default_rng(7), 3, scale=2.0)
    frames = [draw(p, (2 * SIZE, 2 * SIZE), seed=70 + i) for i, p in enumerate(poses)]
    reduced = [reduce(f, cfg.input_size) for f in frames]
    assert all(r.shape == (SIZE, SIZE) and factor == 0.5 for r, factor in reduced)
    outputs = detect(model, [r for r, _ in reduced], [f.shape for f in frames], "cpu")
    as_seen = detect(model, [r for r, _ in reduced], [r.shape for r, _ in reduced], "cpu")
    ious = []
    for pose, out, seen in zip(poses, outputs, as_seen, strict=True):
        # The model's own detections on the reduced frame, at twice the scale: the same scores,
        # boxes twice as large, the best mask the reduced one's at full resolution.
        torch.testing.assert_close(out["scores"], seen["scores"])
        torch.testing.assert_close(out["boxes"], 2 * seen["boxes"], rtol=1e-5, atol=1e-3)
        best = int(out["scores"].argmax())
        full = full_mask(out, best, (2 * SIZE, 2 * SIZE))
        assert full.shape == (2 * SIZE, 2 * SIZE)
        small = full_mask(seen, best, (SIZE, SIZE))
        assert mask_iou(full, small.repeat(2, axis=0).repeat(2, axis=1)) > 0.8
        ious.append(box_iou(out["boxes"][best].numpy(), truth_box(body_mask(pose, 128, 128))))
    # Found where the larva is: how well is the other test's business (the model is the same,
    # and what it finds depends on the machine's arithmetic: median box IoU 0.55 on a Xeon,
    # 0.31 (0.28-0.63) on an AVX2 EPYC); a box elsewhere in the frame scores 0.
    assert min(ious) > 0.1, ious
    # A smaller frame is not enlarged: it goes in as it is.
    small, factor = reduce(np.zeros((40, 30), np.uint8), cfg.input_size)
    assert small.shape == (40, 30) and factor == 1.0


def test_training_lowers_the_loss(trained):
    # The same model's loss on a fixed batch, before training (random weights) and after.
    params = trained.params
    rng = np.random.default_rng(3)
    poses = random_poses(rng, 4)
    images = [reduce(draw(p, (SIZE, SIZE), seed=90 + i), SIZE)[0] for i, p in enumerate(poses)]
    masks = [body_mask(p, SIZE, SIZE) for p in poses]

    def loss(model) -> float:
        torch.manual_seed(0)  # the same proposals sampled for both
        model.train()
        batch = [seg_model.as_input(i, "cpu") for i in images]
        with torch.no_grad():
            losses = model(batch, [seg_trainer.target_of(m) for m in masks])
        return float(sum(losses.values()))

    torch.manual_seed(1)
    fresh = build_maskrcnn(params.model_config())
    after, _ = seg_model.load_model(trained.out / seg_train.CHECKPOINT, "cpu")
    assert loss(after) < 0.7 * loss(fresh)


def test_weights_of_another_architecture_are_a_one_line_error(tmp_path):
    model = build_maskrcnn(SegmenterConfig(**{k: TINY[k] for k in TINY if k != "crop"}))
    other = build_maskrcnn(SegmenterConfig(backbone="resnet18", input_size=SIZE, mask_head=16))
    path = tmp_path / "other.pt"
    torch.save(other.state_dict(), path)
    with pytest.raises(InputError) as info:
        load_weights(model, path)
    message = str(info.value)
    assert str(path) in message and "another architecture" in message
    assert "\n" not in message and "torch.Size" not in message
    # Not a weights file at all: also one line, naming it.
    junk = tmp_path / "junk.pt"
    junk.write_text("not weights\n" * 5)
    with pytest.raises(InputError) as info:
        load_weights(model, junk)
    assert str(junk) in str(info.value) and "\n" not in str(info.value)
    # Its own weights load, nothing left random.
    own = tmp_path / "own.pt"
    torch.save({"model": model.state_dict()}, own)
    assert load_weights(model, own) == []


def test_fewer_annotated_frames_than_the_split_needs_is_an_error_naming_the_number(tmp_path):
    # 3 frames at val_fraction 0.05: none falls on the held-out side (by their hash)
    poses = random_poses(np.random.default_rng(0), 3)
    ctx = train_context(tmp_path, poses, steps=1, val_fraction=0.05)
    expected = r"round 0 has 3 annotated frames .*: 3 to train on and 0 held out"
    with pytest.raises(InputError, match=expected) as info:
        seg_train.run(ctx)
    assert "val_fraction" in str(info.value) and "\n" not in str(info.value)


def test_no_annotation_yet_waits(tmp_path):
    ctx = train_context(tmp_path, random_poses(np.random.default_rng(0), 1), steps=1)
    label_table.write(label_table.empty(), ctx.inputs["labels"] / label_table.FILE_NAME)
    with pytest.raises(Waiting, match="no annotated frame yet"):
        seg_train.run(ctx)


def test_ap50_counts_one_match_per_larva():
    # Two detections on the one larva of frame 0: the second is a false positive.
    assert seg_trainer.ap50([(0.9, 0.8, 0), (0.8, 0.7, 0)], 1) == pytest.approx(1.0)
    assert seg_trainer.ap50([(0.9, 0.8, 0), (0.8, 0.7, 0), (0.7, 0.9, 1)], 2) == pytest.approx(
        0.5 + 0.5 * 2 / 3
    )
    assert seg_trainer.ap50([(0.9, 0.2, 0)], 1) == 0.0


# --- the segment stage, with the classical segmenter ----------------------------------------
def segment_inputs(tmp_path, images):
    frames = write_frames(tmp_path / "frames", "vid", images)
    clips = tmp_path / "clips"
    clips.mkdir()
    pd.DataFrame(
        [("vid", "c0", 0, len(images) - 1, 0.0, len(images) / 3.0)],
        columns=["video", "clip", "first_frame", "last_frame", "start_s", "end_s"],
    ).to_csv(clips / "clips.csv", index=False)
    model = tmp_path / "segmenter"
    model.mkdir()
    (model / "model.json").write_text(json.dumps({"method": "classical", "model": "classical"}))
    return {"frames": frames, "clips": clips, "segmenter": model}


def run_segment(tmp_path, images) -> tuple[Context, pd.DataFrame]:
    out = tmp_path / "segments"
    out.mkdir()
    ctx = Context(
        stage="segment",
        params=segmenters.Params(),
        inputs=segment_inputs(tmp_path, images),
        outputs={"segments": out},
        device="cpu",
        seed=0,
        item="vid",
        show_progress=False,
    )
    segment.run(ctx)
    return ctx, pd.read_csv(out / segments.SEGMENTS_FILE)


def test_an_empty_frame_is_recorded_as_missing_not_an_error(tmp_path):
    pose = straight_pose((32.0, 32.0), 30.0, 40.0, 6.0)
    images = [draw(pose, (SIZE, SIZE)), np.zeros((SIZE, SIZE), np.uint8), draw(pose, (SIZE, SIZE))]
    ctx, table = run_segment(tmp_path, images)
    assert table["status"].tolist() == ["ok", "missing", "ok"]
    assert table.loc[1, ["score", "x0", "cx", "angle"]].isna().all()
    meta = json.loads((ctx.out / segments.META_FILE).read_text())
    assert meta["missing"] == 1 and meta["frames"] == 3
    assert ctx.metrics["segment.missing.vid"] == 1 and any("missing" in w for w in ctx.warnings)
    assert segments.read_mask(ctx.out, table.iloc[1], (SIZE, SIZE)) is None
    # The stored mask of a found frame is the larva's, at full resolution.
    mask = segments.read_mask(ctx.out, table.iloc[0], (SIZE, SIZE))
    assert mask_iou(mask, body_mask(pose, SIZE, SIZE)) > 0.8


def test_the_larva_wins_over_a_second_bright_object_which_is_reported(tmp_path):
    pose = straight_pose((40.0, 40.0), 20.0, 60.0, 8.0)
    image = draw(pose, (96, 96)).astype(np.float64)
    yy, xx = np.mgrid[0:96, 0:96]
    image[(xx - 14) ** 2 + (yy - 14) ** 2 <= 7**2] = 120  # debris: a small bright disc
    ctx, table = run_segment(tmp_path, [image.astype(np.uint8), draw(pose, (96, 96))])
    assert table["status"].tolist() == ["ok", "ok"]
    assert table["others"].tolist() == [1, 0]
    mask = segments.read_mask(ctx.out, table.iloc[0], (96, 96))
    assert mask_iou(mask, body_mask(pose, 96, 96)) > 0.8 and not mask[14, 14]
    assert json.loads((ctx.out / segments.META_FILE).read_text())["others"] == 1
    assert any("another bright object" in w for w in ctx.warnings)


@pytest.mark.parametrize("box", [(10.0, 20.0, 30.0, 25.0), (10.3, 19.8, 30.4, 25.2)])
def test_a_mask_is_pasted_where_its_box_is_to_the_sub_pixel(box):
    from stages.segmentation.model import paste_mask

    # a mask head's output of all ones over a box covers exactly the pixels whose centres lie
    # in the box (torchvision's paste rounds the box and widens it by a pixel)
    pasted = paste_mask(np.ones((28, 28), np.float32), np.array(box), (40, 50)) > 0.5
    ys, xs = np.mgrid[:40, :50] + 0.5
    inside = (xs > box[0]) & (xs < box[2]) & (ys > box[1]) & (ys < box[3])
    np.testing.assert_array_equal(pasted, inside)
    # a box reaching past the frame's edge is clipped, not an error
    assert paste_mask(np.ones((28, 28), np.float32), np.array([-5.0, 30, 12, 45]), (40, 50)).any()


def test_a_coarse_mask_is_redrawn_to_the_larvas_edge_and_debris_stays_out():
    from stages.segmentation.classical import refined_mask

    pose = straight_pose(centre=(40.0, 30.0), angle_deg=20.0, length=40.0, half_width=6.0)
    image = draw(pose, (64, 96))
    true = body_mask(pose, 64, 96)
    image[5:15, 80:90] = 255  # debris far from the larva
    coarse = cv2.dilate(true.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # a pixel too fat
    refined = refined_mask(image, FrameMask.from_full(coarse), margin_px=3).full()
    assert mask_iou(refined, true) > mask_iou(coarse, true) + 0.05
    assert not refined[5:15, 80:90].any()
    # a mask the threshold cannot confirm (nothing bright near it) is kept as the detector drew it
    empty_region = np.zeros_like(true)
    empty_region[40:50, 5:15] = True
    kept = refined_mask(image, FrameMask.from_full(empty_region), 3)
    np.testing.assert_array_equal(kept.full(), empty_region)
    # a mask at the frame's edge: the margin is cut to the frame, the larva's edge still found
    edge = straight_pose(centre=(20.0, 30.0), angle_deg=0.0, length=36.0, half_width=6.0)
    at_edge = draw(edge, (64, 96))
    coarse = cv2.dilate(body_mask(edge, 64, 96).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    redrawn = refined_mask(at_edge, FrameMask.from_full(coarse), margin_px=5).full()
    assert mask_iou(redrawn, body_mask(edge, 64, 96)) > mask_iou(coarse, body_mask(edge, 64, 96))


def test_a_dim_end_of_the_body_is_kept_and_only_the_edge_is_redrawn():
    """A real larva's front end is dimmer than its tail: one threshold over the mask's
    neighbourhood falls between them and cut the end off (the rest within the area
    tolerance). The redraw moves the edge by at most the margin; the detector's mask deeper
    inside than that stays larva."""
    from stages.segmentation.classical import refined_mask

    pose = straight_pose(centre=(48.0, 32.0), angle_deg=0.0, length=80.0, half_width=9.0)
    image = draw(pose, (64, 96), head_spot=False).astype(np.float32)
    image[:, 64:] = 12 + (image[:, 64:] - 12) * 0.3  # the front quarter, a third as bright
    image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    true = body_mask(pose, 64, 96)
    refined = refined_mask(image, FrameMask.from_full(true), margin_px=2).full()
    deep = cv2.erode(true.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert refined[deep].all()  # nothing deeper than the margin is given up (before: 77 %)
    assert refined[true & (np.arange(96) >= 64)].mean() > 0.5  # the dim end is larva (before: 0)
    assert mask_iou(refined, true) > 0.85  # before: 0.74


def test_the_larva_is_followed_through_a_near_tie_and_a_clear_preference_wins(monkeypatch, trained):
    """One larva per dish: a second object the detector scores about as high (within
    segment.track_margin), far from where the larva was a frame before, does not take its place;
    one it scores clearly higher does (following whatever the score locks onto a food clump);
    the first frame takes the best score."""
    larva = body_mask(straight_pose(centre=(20.0, 20.0), length=20.0, half_width=4.0), 64, 64)
    clump = np.zeros((64, 64), bool)
    clump[45:60, 45:60] = True
    # (larva, clump) scores frame by frame: the larva first, then a near tie, then the clump
    scores = iter([[0.95, 0.6], [0.93, 0.96], [0.93, 0.97], [0.6, 0.96]])

    def fake_detect(model, reduced, sizes, device, cpu_precision):
        boxes = torch.tensor(np.stack([truth_box(larva), truth_box(clump)]), dtype=torch.float32)
        masks = torch.ones((2, 1, 28, 28))  # the mask head's: its whole box
        return [
            {"scores": torch.tensor(next(scores)), "boxes": boxes, "masks": masks} for _ in reduced
        ]

    monkeypatch.setattr(segmenters, "detect", fake_detect)
    segmenter = MaskRCNNSegmenter.load(
        trained.out / seg_train.CHECKPOINT, "cpu", score_threshold=0.3, track_margin=0.05
    )
    found = segmenter([np.zeros((64, 64), np.uint8)] * 4)
    on_larva = [bool(mask.full()[20, 20]) for mask, *_ in found]
    assert on_larva == [True, True, True, False]
    assert [others for *_, others in found] == [1, 1, 1, 1]
    segmenter.reset()  # a new video: nothing to follow, the best score wins
    scores = iter([[0.6, 0.9]])
    mask = segmenter([np.zeros((64, 64), np.uint8)])[0][0].full()
    assert mask[52, 52] and not mask[20, 20]


@pytest.mark.parametrize("turn_test", [False, True])
def test_the_quarter_turned_reading_keeps_a_larva_the_detector_cuts_short_across_the_frame(
    monkeypatch, trained, turn_test
):
    """A detector that finds only the tail half of a larva lying across the frame, and all of
    it lying along: with the turn test the whole larva, back in the frame's own orientation."""

    def fake_detect(model, reduced, sizes, device, cpu_precision):
        out = []
        for height, width in sizes:
            # the larva spans x 20-76, y 30-38 of the 64 x 96 frame; turned a quarter
            # counter-clockwise it spans x 30-38, y 20-76 of the 96 x 64 one
            box = [20.0, 30.0, 48.0, 38.0] if width > height else [30.0, 20.0, 38.0, 76.0]
            out.append({
                "scores": torch.tensor([0.9]),
                "boxes": torch.tensor([box]),
                "masks": torch.ones((1, 1, 28, 28)),  # the mask head's: its whole box
            })  # fmt: skip
        return out

    monkeypatch.setattr(segmenters, "detect", fake_detect)
    segmenter = MaskRCNNSegmenter.load(
        trained.out / seg_train.CHECKPOINT, "cpu", 0.3, turn_test=turn_test
    )
    mask, score, box, others = segmenter([np.zeros((64, 96), np.uint8)])[0]
    full = mask.full()
    assert full.shape == (64, 96) and full[34, 25] and score == pytest.approx(0.9)
    assert full[34, 70] == turn_test  # the head end, past the half the detector reads across
    wanted = [20, 30, 76, 38] if turn_test else [20, 30, 48, 38]
    assert np.allclose(box, wanted, atol=1) and others == 0


@pytest.mark.parametrize(
    ("scores", "last", "margin", "chosen"),
    [
        ([0.9, 0.7], None, 0.05, 0),  # nothing to follow: the best score
        ([0.7, 0.9], ((10.0, 10.0), 5.0), 0.05, 1),  # the near one 0.2 below: the detector's
        ([0.88, 0.9], ((10.0, 10.0), 5.0), 0.05, 0),  # within the margin: the near one
        ([0.7, 0.9], ((10.0, 10.0), 5.0), 1.0, 0),  # a margin of 1: always the near one
        ([0.88, 0.9], ((10.0, 10.0), 5.0), 0.0, 1),  # a margin of 0: always the best score
        ([0.9, 0.7], ((50.0, 50.0), 5.0), 0.05, 0),  # none near: the best score
        ([0.2, 0.1], None, 0.05, None),  # none at the threshold: no larva
    ],
)
def test_choose_detection(scores, last, margin, chosen):
    boxes = np.array([[5.0, 5.0, 15.0, 15.0], [40.0, 40.0, 60.0, 60.0]])
    last = None if last is None else (np.array(last[0]), last[1])
    assert segmenters.choose_detection(np.array(scores), boxes, last, 0.3, margin) == chosen


def test_a_track_margin_outside_0_1_is_refused():
    with pytest.raises(ValueError, match=r"segment.track_margin must be in \[0, 1\], got -0.1"):
        segmenters.Params(track_margin=-0.1)


def test_the_checkpoint_records_the_larva_length_the_detector_learned(trained):
    ckpt = training.load_checkpoint(trained.out / seg_train.CHECKPOINT, seg_model.FORMAT, "seg")
    # the drawn larvae are 40 px long and the detector sees the 64 px frames unreduced
    assert 38 <= ckpt["larva_length"] <= 43
    assert MaskRCNNSegmenter.load(trained.out / seg_train.CHECKPOINT, "cpu", 0.3).larva_length


def fake_detector(seen_at):
    """A stand-in for `detect`: `seen_at(factor)` gives the detections in a frame scaled by
    `factor` (detector px per frame px), best first: (length, score), as wide as a larva of
    that length (0.27 of it), or (length, width, score), in frame px, the box's top left
    corner at (100, 100), or (length, width, score, (x, y)) with its corner at (x, y)."""

    def fake_detect(model, reduced, sizes, device, cpu_precision):
        out = []
        for image, full in zip(reduced, sizes, strict=True):
            factor = image.shape[1] / full[1]
            seen = [(d[0], 0.27 * d[0], d[1]) if len(d) == 2 else d for d in seen_at(factor)]
            seen = [d if len(d) == 4 else (*d, (100, 100)) for d in seen]
            boxes = [[x, y, x + length, y + width] for length, width, _, (x, y) in seen]
            out.append({
                "scores": torch.tensor([score for _, _, score, _ in seen]),
                "boxes": torch.tensor(np.reshape(boxes, (-1, 4)), dtype=torch.float32),
                "masks": torch.ones((len(seen), 1, 28, 28)),
            })  # fmt: skip
        return out

    return fake_detect


def measured_factor(monkeypatch, trained, seen_at, learned: float = 40.0) -> float | None:
    """The factor a segmenter that learned larvae `learned` px long (detector px) measures on
    1,000 px frames (the default reduction: 0.064)."""
    monkeypatch.setattr(segmenters, "detect", fake_detector(seen_at))
    segmenter = MaskRCNNSegmenter.load(trained.out / seg_train.CHECKPOINT, "cpu", 0.3)
    segmenter.larva_length = learned
    segmenter.reset([np.zeros((1000, 1000), np.uint8)] * 3)
    factor = segmenter.factor
    segmenter.reset()
    assert segmenter.factor is None  # a new video is measured anew
    return factor


@pytest.mark.parametrize("larva_px", [100.0, 600.0, 900.0])
def test_a_larva_of_another_size_is_brought_to_the_size_the_detector_learned(
    monkeypatch, trained, larva_px
):
    """A detector that learned 40 px larvae finds a larva whole while it looks at most 1.3
    times that long, and a 40 px piece of one that looks longer (what the demo's detector does
    on a real larva filling the frame). The coarse-to-fine search measures the larva where it
    is whole and scales the video to bring it to 40 px; near 40 px it keeps the default."""

    def seen_at(factor):
        seen = larva_px * factor  # the larva's length in detector px
        if seen < 8:  # too small to see
            return []
        return [((larva_px if seen <= 1.3 * 40 else 40.0 / factor), 0.9)]  # whole, or a piece

    factor = measured_factor(monkeypatch, trained, seen_at)
    default = 64 / 1000
    if 40 / 1.5 <= larva_px * default <= 40 * 1.5:
        assert factor is None  # the default reduction: the larva is about 40 px
    else:
        # measured at the coarsest scale that finds it (a box's length to a pixel or two)
        assert factor * larva_px == pytest.approx(40, rel=0.08)


@pytest.mark.parametrize("blob_score, taken", [(0.7, False), (0.99, True)])
def test_a_coarse_blob_is_taken_for_the_larva_only_where_the_detector_is_surer_of_it(
    monkeypatch, trained, blob_score, taken
):
    """A larva of the learned size (a detector that learned 20 px larvae; 312 px at the
    default 0.064), which the detector seen coarser than it ever learned reads as a blob twice
    its length. The blob is self-consistent (brought to 20 px it is read again at 20 px), so
    only the detector's own confidence tells it apart: taken (the video halved) only where it
    is surer of it than of the larva at the default scale (0.85) by the margin (0.1)."""

    def seen_at(factor):
        return [(625.0, blob_score) if factor < 0.04 else (312.0, 0.85)]

    factor = measured_factor(monkeypatch, trained, seen_at, learned=20.0)
    assert factor == (pytest.approx(20 / 625, rel=0.08) if taken else None)


def test_a_round_object_is_not_taken_for_the_larva_however_sure_the_detector_is(
    monkeypatch, trained
):
    """A food clump 200 px across (a third of the larva's length) that the detector scores
    0.9998 in coarse and fine views, beside a 600 px larva of the learned size (38 detector px
    at the default 0.064, score 0.85 there). Read as the larva, the clump would scale the
    video to fit it (by three, and surer there than of the larva by more than the margin);
    the search reads the larva's length off the elongated detection alone and keeps the
    default. A clump alone gives no reading at all."""

    def seen_at(factor):
        clump = (200.0, 200.0, 0.9998)
        if factor < 0.04:
            return [clump]
        return [clump, (600.0, 0.85)] if factor >= 0.09 else [(600.0, 0.85)]

    assert measured_factor(monkeypatch, trained, seen_at) is None
    assert measured_factor(monkeypatch, trained, lambda factor: [(200.0, 200.0, 0.9998)]) is None


def test_an_object_read_at_the_learned_length_elsewhere_is_not_taken_unless_clearly_surer(
    monkeypatch, trained
):
    """A 600 px larva of the learned size, found at the default scale (0.064) with score 0.995,
    and a 400 px object beside it (a food clump cut by the frame's edge: elongated) that the
    detector, shown coarse views, reads as the larva, and at 0.1, where the object is 40
    detector px long, scores 0.999: as sure as of the larva, not surer by the margin, and the
    larva is not inside it, so the video stays at the default (the code before the margin
    scaled it to 0.1)."""

    clump = (400.0, 108.0)  # in the frame's lower half, away from the larva

    def seen_at(factor):
        if factor < 0.04:
            return [(*clump, 0.9, (100, 600))]
        if factor >= 0.09:
            return [(*clump, 0.999, (100, 600)), (600.0, 0.9)]
        return [(600.0, 0.995)]

    assert measured_factor(monkeypatch, trained, seen_at) is None


@pytest.mark.parametrize(
    "piece_at, whole_score, taken",
    [((250, 120), 0.92, True), ((100, 600), 0.92, False), ((250, 120), 0.9, False)],
)
def test_pieces_are_given_up_for_the_whole_larva_the_detector_is_surer_of(
    monkeypatch, trained, piece_at, whole_score, taken
):
    """A 600 px larva, twice the length a detector that learned 20 px larvae finds whole at the
    default scale (0.064, where it finds a 312 px piece of it, score 0.91, as the demo's did
    on the real frames turned 35 degrees), found whole at coarser scales. Not surer of the
    whole by SCORE_MARGIN, the search still takes it where the default's piece lies inside it
    and it is surer of the whole at all; a piece elsewhere, or a whole no surer, keeps the
    default."""

    def seen_at(factor):
        seen = 600.0 * factor
        if seen < 8:
            return []
        if seen <= 1.3 * 20:
            return [(600.0, 162.0, whole_score, (100, 100))]
        return [(312.0, 84.0, 0.91, piece_at)]

    factor = measured_factor(monkeypatch, trained, seen_at, learned=20.0)
    assert factor == (pytest.approx(20 / 600, rel=0.08) if taken else None)


def test_a_frame_shrunk_below_the_detectors_size_is_set_into_a_field_of_its_border():
    image = np.full((100, 60), 30, np.uint8)
    image[40:60, 20:40] = 200
    scaled, full = segmenters.scaled_input(image, 0.5, 64, segmenters.border_level(image))
    assert scaled.shape == (64, 64)
    assert full == (128, 128)  # detector px / 0.5 = frame px, per axis
    assert scaled[63, 63] == pytest.approx(30 / 255) and scaled[25, 15] == pytest.approx(200 / 255)
    same, full = segmenters.scaled_input(image, 1.0, 64, 0.0)
    assert same.shape == (100, 60) and full == (100, 60)


def test_the_pyramid_width_is_a_setting_and_256_is_torchvisions_backbone():
    from torch import nn
    from torchvision.models.detection.backbone_utils import resnet_fpn_backbone

    # 256 wide: torchvision's own backbone, name for name and shape for shape, so checkpoints
    # of the detector as it was built before the setting existed load into it
    built = seg_model.build_maskrcnn(seg_model.SegmenterConfig(backbone="resnet18"))
    theirs = resnet_fpn_backbone(
        backbone_name="resnet18",
        weights=None,
        trainable_layers=5,
        norm_layer=lambda channels: nn.GroupNorm(8, channels),
    )
    ours = {k: tuple(v.shape) for k, v in built.backbone.state_dict().items()}
    assert ours == {k: tuple(v.shape) for k, v in theirs.state_dict().items()}
    narrow = seg_model.build_maskrcnn(
        seg_model.SegmenterConfig(backbone="resnet18", input_size=128, fpn_channels=64)
    ).eval()
    assert narrow.backbone.out_channels == 64
    assert narrow.backbone.fpn.layer_blocks[0][0].out_channels == 64
    assert sum(p.numel() for p in narrow.parameters()) < sum(p.numel() for p in built.parameters())
    with torch.inference_mode():
        (out,) = narrow([torch.rand(3, 128, 128)])
    assert set(out) >= {"boxes", "scores", "masks"}
    with pytest.raises(ValueError, match="fpn_channels must be at least 8, got 4"):
        seg_model.SegmenterConfig(fpn_channels=4)


def test_a_round_retrains_the_segmenter_only_where_its_frames_show_it_wrong(trained, tmp_path):
    # the trained model on frames it segments right (mask IoU 0.7-0.8 against their outlines):
    # the round needs no training; one frame whose annotated outline lies across the larva the
    # model found (the person drew another object: turned 90 degrees, IoU ~0.2) shows it wrong
    poses = random_poses(np.random.default_rng(1), 10)  # the frames `trained` learned from
    ctx = train_context(tmp_path, poses, retrain_below=0.5)
    trainer = seg_trainer.Trainer(ctx.params, "cpu", 1)
    ckpt = training.load_checkpoint(trained.out / seg_train.CHECKPOINT, seg_model.FORMAT, "x")
    trainer.load_state(ckpt, model_only=True)
    rows = label_table.read(ctx.inputs["labels"]).iloc[:4].assign(round=1)
    assert not seg_train.wrong_on(ctx, trainer, rows)
    assert ctx.metrics["segmenter.new_frames_wrong.round1"] == 0
    turned = posetable.keypoints(rows)[2]
    centre = turned.mean(axis=0)
    turned = (turned - centre) @ np.array([[0.0, 1.0], [-1.0, 0.0]]) + centre
    rows.loc[rows.index[2], list(posetable.COORD_COLUMNS)] = turned.ravel().astype(np.float32)
    assert seg_train.wrong_on(ctx, trainer, rows)
    assert ctx.metrics["segmenter.new_frames_wrong.round1"] == 1
    with pytest.raises(ValueError, match=r"retrain_below must be in \(0, 1\] or null, got 1.5"):
        seg_trainer.Params(**{**TINY, "retrain_below": 1.5})
