"""The keypoint model: sub-pixel decoding, the loss, the mirror augmentation and flip test, a
tiny HRNet trained by the train-keypoints stage, and the estimate stage (missing frames stay
missing; a model of other crops or keypoints is a one-line error)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn

from pipeline.errors import InputError
from pipeline.stage import Context
from stages.annotation.import_annotations import contour_orientation
from stages.common import training
from stages.common.skeleton import MIRROR, N_KEYPOINTS, body_mask
from stages.formats import posetable
from stages.formats.crops import AFFINE, body_axis, crop_transform, to_crop, warp
from stages.keypoints import estimate
from stages.keypoints import model as kp_model
from stages.keypoints import train as kp_train
from stages.keypoints import trainer as kp_trainer
from stages.keypoints.model import KeypointConfig, decode, heatmap_targets, probabilities
from tests.stages.drawn_larva import draw, labels_table, straight_pose, write_frames, write_labels

CROP = (64, 32)
CFG = KeypointConfig(backbone="hrnet_w18_small", crop_size=CROP, heatmap_stride=2, sigma=1.5)


def as_distribution(targets: np.ndarray) -> np.ndarray:
    return targets / targets.sum(axis=(-2, -1), keepdims=True)


@pytest.mark.parametrize("stride", [2, 4])
def test_decode_finds_a_gaussian_placed_between_cells(stride):
    cfg = KeypointConfig(crop_size=CROP, heatmap_stride=stride, sigma=1.5)
    rng = np.random.default_rng(0)
    h, w = cfg.heatmap_size
    # Points well inside the heatmap, at arbitrary sub-cell positions (crop pixels).
    points = np.stack(
        [rng.uniform(3, w - 4, N_KEYPOINTS) * stride, rng.uniform(3, h - 4, N_KEYPOINTS) * stride],
        axis=1,
    )
    targets, weights = heatmap_targets(points, cfg)
    assert weights.tolist() == [1.0] * N_KEYPOINTS
    found, conf = decode(as_distribution(targets)[None], stride, cfg.sigma)
    error_cells = np.abs(found[0] - points) / stride
    assert error_cells.max() < 0.05, error_cells.max()
    # The argmax cell alone is up to half a cell off: the refinement is what makes it precise.
    assert conf.shape == (1, N_KEYPOINTS) and ((conf > 0) & (conf <= 1)).all()


def test_confidence_is_low_for_a_flat_heatmap_and_high_for_a_sharp_one():
    h, w = CFG.heatmap_size
    flat = np.full((1, N_KEYPOINTS, h, w), 1.0 / (h * w))
    sharp = np.zeros((1, N_KEYPOINTS, h, w))
    sharp[..., 10, 8] = 1.0
    assert decode(flat, 2, 1.5)[1].max() < 0.02
    assert decode(sharp, 2, 1.5)[1].min() > 0.99


def test_heatmap_loss_is_lowest_at_the_target():
    rng = np.random.default_rng(1)
    points = rng.uniform(8, 24, (N_KEYPOINTS, 2))
    target, weight = heatmap_targets(points, CFG)
    y, wt = torch.from_numpy(target[None]), torch.from_numpy(weight[None])

    def loss(at: np.ndarray) -> float:
        logits = np.log(np.maximum(as_distribution(heatmap_targets(at, CFG)[0]), 1e-30))
        return float(kp_trainer.heatmap_loss(torch.from_numpy(logits[None]), y, wt))

    best = loss(points)
    for shift in ([1.0, 0.0], [0.0, -2.0], [3.0, 3.0]):
        assert loss(points + np.array(shift)) > best + 1e-3
    # A keypoint not annotated (NaN) teaches nothing: its heatmap may say anything.
    missing = points.copy()
    missing[4] = np.nan
    target, weight = heatmap_targets(missing, CFG)
    assert weight[4] == 0 and not target[4].any()
    logits = torch.from_numpy(np.log(np.maximum(as_distribution(target + 1e-12), 1e-30))[None])
    scrambled = logits.clone()
    scrambled[0, 4] = torch.randn_like(scrambled[0, 4]) * 10
    args = (torch.from_numpy(target[None]), torch.from_numpy(weight[None]))
    assert float(kp_trainer.heatmap_loss(scrambled, *args)) == pytest.approx(
        float(kp_trainer.heatmap_loss(logits, *args))
    )


def drawn_example(angle: float = 30.0, marked: int = 5) -> kp_trainer.Example:
    """A drawn larva with a bright spot on keypoint `marked` (instead of the head)."""
    pose = straight_pose((64.0, 64.0), angle, 60.0, 8.0)
    marked_pose = pose.copy()
    marked_pose[[11, marked]] = pose[[marked, 11]]  # draw() puts its spot at the HEAD index
    image = draw(marked_pose, (128, 128))
    centre, axis, length = body_axis(body_mask(pose, 128, 128))
    affine = crop_transform(centre, axis, CROP[0] / (1.3 * length), CROP)
    return kp_trainer.Example("vid", 0, image, pose.astype(np.float32), affine)


def test_mirror_augmentation_swaps_the_sides_with_the_picture():
    """Each augmented crop's keypoints sit on the picture's content, and side A still runs
    clockwise (the annotation convention): a mirrored crop has its sides' labels swapped."""
    import cv2

    params = kp_trainer.Params(**{**CFG.__dict__}, rotate_deg=10, shift_jitter=0.03)
    ex = drawn_example(marked=5)
    augment = kp_trainer.Augment(params, np.random.default_rng(0))
    sides = []
    for _ in range(16):
        image, points = augment(ex)
        assert image.shape == CROP and points.shape == (N_KEYPOINTS, 2)
        assert contour_orientation(points) > 0
        smooth = cv2.GaussianBlur(image, (0, 0), 1.0)
        y, x = np.unravel_index(np.argmax(smooth), smooth.shape)
        near = np.hypot(points[:, 0] - x, points[:, 1] - y)
        # The spot drawn on side A's point 5 is side A's point 5, or (mirrored) side B's 17.
        assert int(np.argmin(near)) in (5, MIRROR[5]) and near.min() < 2.5
        sides.append(int(np.argmin(near)))
    assert set(sides) == {5, int(MIRROR[5])}  # both kinds of crop came up


class MirrorPairedModel(nn.Module):
    """A stand-in keypoint model whose output for a mirrored crop is its output for the crop,
    mirrored, with each side's channel in the other's place: what a model that learnt the
    mirror augmentation does. Average-pooled to the heatmap stride (exactly mirror-symmetric
    for widths that are multiples of it), then a 5 x 5 filter per keypoint; keypoint MIRROR[k]'s
    filter is keypoint k's flipped left-right."""

    def __init__(self, stride: int):
        super().__init__()
        self.pool = nn.AvgPool2d(stride)
        self.conv = nn.Conv2d(1, N_KEYPOINTS, 5, padding=2, bias=False)
        g = torch.Generator().manual_seed(0)
        w = torch.randn(N_KEYPOINTS, 1, 5, 5, generator=g) * 3
        for k in range(N_KEYPOINTS):
            m = int(MIRROR[k])
            if m == k:
                w[k] = 0.5 * (w[k] + torch.flip(w[k], dims=[-1]))
            elif m > k:
                w[m] = torch.flip(w[k], dims=[-1])
        self.conv.weight.data = w

    def forward(self, x):
        return self.conv(self.pool(x))


def test_the_flip_test_agrees_with_a_model_that_learnt_the_mirror():
    crops = np.random.default_rng(2).uniform(0, 1, (3, *CROP)).astype(np.float32)
    model = MirrorPairedModel(CFG.heatmap_stride)
    plain, c_plain = kp_model.predict(model, crops, CFG, "cpu", flip_test=False)
    flipped, c_flip = kp_model.predict(model, crops, CFG, "cpu", flip_test=True)
    np.testing.assert_allclose(flipped, plain, atol=1e-3)
    np.testing.assert_allclose(c_flip, c_plain, atol=1e-4)
    # The test can tell: without the side swap, the mirrored heatmaps land on the wrong side.
    with torch.no_grad():
        x = torch.from_numpy(crops[:, None])
        heat = probabilities(model(x))
        unswapped = 0.5 * (heat + torch.flip(probabilities(model(torch.flip(x, [-1]))), [-1]))
    wrong, _ = decode(unswapped.numpy(), CFG.heatmap_stride, CFG.sigma)
    assert np.abs(wrong - plain).max() > 1.0


@pytest.mark.parametrize("flip_test", [False, True])
def test_the_turn_test_gives_a_crop_and_its_turn_the_same_pose(flip_test):
    torch.manual_seed(3)
    model = kp_model.HeatmapNet(CFG)  # untrained: it reads nothing, so only the test can agree
    crops = np.random.default_rng(3).uniform(0, 1, (4, *CROP)).astype(np.float32)
    turned = np.ascontiguousarray(crops[:, ::-1, ::-1])
    corner = np.array([CROP[1] - 1, CROP[0] - 1], np.float64)  # (w - 1, h - 1)

    def poses(views_of, turn_test):
        return kp_model.predict(model, views_of, CFG, "cpu", 2, flip_test, "fp32", turn_test)

    points, conf = poses(crops, True)
    turned_points, turned_conf = poses(turned, True)
    # The turned crop's pose, turned back, is the crop's own: pixel x -> (w - 1) - x, y likewise.
    np.testing.assert_allclose(corner - turned_points, points, atol=1e-3)
    np.testing.assert_allclose(turned_conf, conf, atol=1e-5)
    # The test can tell: without the turn test the model puts the points where its weights say.
    plain, _ = poses(crops, False)
    plain_turned, _ = poses(turned, False)
    assert np.abs(corner - plain_turned - plain).max() > 1.0


# --- a tiny HRNet trained by the stage -------------------------------------------------------
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """train-keypoints, hrnet_w18_small on 64 x 32 crops of 10 drawn frames, 30 steps."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    tmp = tmp_path_factory.mktemp("keypoints")
    rng = np.random.default_rng(0)
    poses = [
        straight_pose(rng.uniform(50, 78, 2), rng.uniform(-180, 180), 60.0, 8.0) for _ in range(10)
    ]
    frames = write_frames(tmp / "frames", "vid", [draw(p, (128, 128), seed=i) for i, p in
                                                  enumerate(poses)])  # fmt: skip
    labels = write_labels(tmp / "labels", labels_table("vid", np.stack(poses)))
    out = tmp / "keypoint_model"
    out.mkdir()
    pretrained = tmp / "pretrained"  # the pretrain stage's output when it is off
    pretrained.mkdir()
    (pretrained / "pretrain.json").write_text('{"enabled": false}')
    params = kp_trainer.Params(
        **{**CFG.__dict__},
        steps=30,
        epoch_steps=10,
        batch_size=4,
        lr=2e-3,
        val_fraction=0.3,
        amp=False,
    )
    ctx = Context(
        stage="train-keypoints",
        params=params,
        inputs={"labels": labels, "frames": tmp / "frames", "pretrained": pretrained},
        outputs={"keypoint_model": out},
        device="cpu",
        seed=0,
        show_progress=False,
    )
    kp_train.run(ctx)
    return ctx, frames, poses


def test_a_few_steps_lower_the_loss(trained):
    ctx, _, _ = trained
    history = pd.read_csv(ctx.out / training.HISTORY)
    assert history["step"].tolist() == [10, 20, 30]
    # 30 steps take the epoch loss to 0.90-0.91 of the first epoch's (seeds 0-3); at lr 1e-8,
    # which learns nothing, it stays at 1.000 +- 0.002.
    assert history["loss"].iloc[-1] < 0.95 * history["loss"].iloc[0]
    info = json.loads((ctx.out / "model.json").read_text())
    assert np.isfinite(info["rounds"]["0"]["val_nmpjpe"])
    assert "keypoints.val_nmpjpe.round0" in ctx.metrics


def crops_folder(tmp_path, frames, poses, found: list[bool], size=CROP):
    """A crops artifact of the frames, as the crop stage writes it; frames not `found` missing."""
    folder = tmp_path / "crops"
    folder.mkdir()
    table = pd.read_csv(frames / "frames.csv")
    stack = np.zeros((len(found), *size), np.uint8)
    rows = []
    for i, (pose, ok) in enumerate(zip(poses, found, strict=False)):
        affine = np.full((2, 3), np.nan)
        if ok:
            centre, angle, length = body_axis(body_mask(pose, 128, 128))
            affine = crop_transform(centre, angle, size[0] / (1.3 * length), size)
            image = draw(pose, (128, 128), seed=i)
            stack[i] = warp(image, affine, size)
        status = "ok" if ok else "missing"
        rows.append((i, int(table["source_frame"][i]), status, *affine.ravel()))
    np.save(folder / "crops.npy", stack)
    pd.DataFrame(rows, columns=["frame", "source_frame", "status", *AFFINE]).to_csv(
        folder / "crops.csv", index=False
    )
    (folder / "crop.json").write_text(json.dumps({"size": list(size), "scale": 1, "margin": 1.3}))
    clips = tmp_path / "clips"
    clips.mkdir()
    pd.DataFrame(
        [("vid", "c0", 0, len(found) - 1, 0.0, 1.0)],
        columns=["video", "clip", "first_frame", "last_frame", "start_s", "end_s"],
    ).to_csv(clips / "clips.csv", index=False)
    return folder, clips


def run_estimate(tmp_path, model_dir, frames, crops, clips, **settings) -> Context:
    out = tmp_path / "poses"
    out.mkdir(parents=True)
    ctx = Context(
        stage="estimate",
        params=estimate.Params(batch_size=2, **settings),
        inputs={"crops": crops, "frames": frames, "clips": clips, "keypoint_model": model_dir},
        outputs={"poses": out},
        device="cpu",
        seed=0,
        item="vid",
        show_progress=False,
    )
    estimate.run(ctx)
    return ctx


def test_a_frame_with_no_larva_gets_a_missing_pose_never_zeros(trained, tmp_path):
    ctx, frames, poses = trained
    found = [True, False, True, True]
    crops, clips = crops_folder(tmp_path, frames, poses, found)
    result = run_estimate(tmp_path, ctx.out, frames, crops, clips)
    table = posetable.read(result.out)
    kp = posetable.keypoints(table)
    assert len(table) == 4 and table["frame"].tolist() == [0, 1, 2, 3]
    assert np.isnan(kp[1]).all()
    assert np.isfinite(kp[[0, 2, 3]]).all()
    info = json.loads((result.out / "estimate.json").read_text())
    assert info["missing"] == 1 and info["frames"] == 4
    assert result.metrics["estimate.missing.vid"] == 1
    # The poses are in frame coordinates: near the drawn larva (30 steps teach little more).
    centre = np.nanmean(kp[0], axis=0)
    assert np.hypot(*(centre - poses[0].mean(axis=0))) < 20


def test_with_recut_on_the_stage_reads_the_frames_again_and_counts_the_recuts(trained, tmp_path):
    ctx, frames, poses = trained
    crops, clips = crops_folder(tmp_path, frames, poses, [True, False, True, True])
    # A recut at an offset this small takes every frame whose read the model is as sure of.
    result = run_estimate(
        tmp_path, ctx.out, frames, crops, clips, recut_passes=1, recut_offset=1e-6
    )
    kp = posetable.keypoints(posetable.read(result.out))
    assert np.isnan(kp[1]).all() and np.isfinite(kp[[0, 2, 3]]).all()
    info = json.loads((result.out / "estimate.json").read_text())
    assert 0 <= info["recut"] <= 3
    assert result.metrics["estimate.recut.vid"] == info["recut"]
    # The recut reads the stored frames: one that cannot be read is named.
    gone = frames / pd.read_csv(frames / "frames.csv")["file"][2]
    saved = gone.read_bytes()
    gone.write_bytes(b"")
    try:
        with pytest.raises(InputError, match=f"{gone.name}.*cannot read the stored frame"):
            run_estimate(tmp_path / "again", ctx.out, frames, crops, clips, recut_passes=1,
                         recut_offset=1e-6)  # fmt: skip
    finally:
        gone.write_bytes(saved)


def test_crops_of_another_size_than_the_model_read_are_refused(trained, tmp_path):
    ctx, frames, poses = trained
    crops, clips = crops_folder(tmp_path, frames, poses, [True, True], size=(64, 64))
    with pytest.raises(InputError) as info:
        run_estimate(tmp_path, ctx.out, frames, crops, clips)
    message = str(info.value)
    assert "(64, 64)" in message and "(64, 32)" in message and "\n" not in message


def test_a_checkpoint_of_another_keypoint_count_is_refused(trained, tmp_path):
    ctx, _, _ = trained
    ckpt = torch.load(ctx.out / training.CHECKPOINT, weights_only=True)
    ckpt["model"]["out.weight"] = ckpt["model"]["out.weight"][:17]
    ckpt["model"]["out.bias"] = ckpt["model"]["out.bias"][:17]
    folder = tmp_path / "other"
    folder.mkdir()
    torch.save(ckpt, folder / training.CHECKPOINT)
    with pytest.raises(InputError) as info:
        kp_model.load_model(folder, "cpu")
    message = str(info.value)
    assert "17 keypoints" in message and "22" in message and "\n" not in message
    assert str(folder / training.CHECKPOINT) in message


def test_resuming_with_another_crop_size_names_both(trained):
    ctx, _, _ = trained
    ckpt = torch.load(ctx.out / training.CHECKPOINT, weights_only=True)
    wanted = {**ckpt["config"], "crop_size": (128, 64)}
    with pytest.raises(
        InputError, match=r"crop_size \(checkpoint \(64, 32\), requested \(128, 64\)"
    ):
        training.check_config(ckpt, wanted, ctx.out / training.CHECKPOINT)


def test_to_crop_of_the_training_example_matches_the_augment_without_jitter():
    # No random change at all but the mirror / turn: the keypoints are the crop's exactly.
    params = kp_trainer.Params(**{**CFG.__dict__}, rotate_deg=0, scale_jitter=0, shift_jitter=0)
    ex = drawn_example()
    base = to_crop(ex.keypoints, ex.affine)
    h, w = CROP
    augment = kp_trainer.Augment(params, np.random.default_rng(4))
    seen = set()
    for _ in range(12):
        _, points = augment(ex)
        for name, expected in (
            ("plain", base),
            ("mirror", np.stack([w - 1 - base[:, 0], base[:, 1]], 1)[MIRROR]),
            ("turn", np.stack([w - 1 - base[:, 0], h - 1 - base[:, 1]], 1)),
            ("both", np.stack([base[:, 0], h - 1 - base[:, 1]], 1)[MIRROR]),
        ):
            if np.abs(points - expected).max() < 1e-6:
                seen.add(name)
                break
        else:
            pytest.fail(f"an augmented crop is none of the four: {points[:3]}")
    assert seen == {"plain", "mirror", "turn", "both"}
