"""Pretraining on simulated larvae (stages/refinement/pretrain.py, target_look.py,
simulation/domain.py): the look measured on frames of a known look, the bad inputs the issue names,
the renders."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline import registry
from pipeline.config import load_config
from pipeline.errors import ConfigError, InputError
from stages.formats import pretrained
from stages.keypoints import train as train_keypoints
from stages.keypoints import trainer as kp
from stages.keypoints.model import FORMAT as KEYPOINT_FORMAT
from stages.keypoints.model import KeypointConfig
from stages.refinement import pretrain
from stages.refinement.target_look import estimate_look
from stages.segmentation import train as train_segmenter
from stages.segmentation.model import FORMAT as SEGMENTER_FORMAT
from stages.simulation.domain import Ranges, TargetLook, render_samples


def test_the_look_of_frames_rendered_at_known_settings_comes_back():
    known = TargetLook(length_px=70.0, signal=90.0, background=8.0, read_noise=2.0, blur_px=1.6)
    # other larvae (other sequence numbers) than the calibration's own
    samples = list(render_samples(known, None, 6, 30, seed=5, first=100))
    frames = {"dish_a": [im for ims, _, _ in samples for im in ims]}
    look, report = estimate_look(frames, seed=0)
    assert report["videos"]["dish_a"]["frames_with_larva"] == 30
    # each larva's rest length is the look's +-10 % (simulate's spread between larvae), and how
    # much shorter than at rest it looks depends on its behaviour (0.83-0.99 here): what comes
    # back is the look's, to the spread of six larvae
    assert look.length_px == pytest.approx(known.length_px, rel=0.06)
    assert look.signal == pytest.approx(known.signal, rel=0.1)
    assert look.background == pytest.approx(known.background, rel=0.1)
    assert look.read_noise == pytest.approx(known.read_noise, rel=0.25)
    assert look.blur_px == pytest.approx(known.blur_px, abs=0.25)


def test_frames_without_a_larva_name_the_video():
    rng = np.random.default_rng(0)
    empty = [np.clip(rng.normal(5, 1.5, (128, 128)), 0, 255).astype(np.uint8) for _ in range(4)]
    good = next(render_samples(TargetLook(60.0, 120.0, 4.0, 1.0, 1.0), None, 1, 4, seed=1))[0]
    frames = {Path("frames/dish_a"): list(good), Path("frames/dish_b"): empty}
    with pytest.raises(InputError, match=r"dish_b: no larva found in any of its 4 kept frames"):
        estimate_look(frames, seed=0)


def test_a_pretraining_budget_of_zero_is_a_config_error():
    stages = registry.load("stages.registry")
    for field in ("steps", "frames"):
        sets = ("pretrain.enabled=true", f"pretrain.{field}=0")
        with pytest.raises(ConfigError, match=rf"pretrain\.{field} = 0: a pretraining budget of"):
            load_config(stages.param_types(), sets=sets)
    # off, nothing is trained and nothing is asked of the budget
    load_config(stages.param_types(), sets=("pretrain.enabled=false", "pretrain.steps=0"))
    with pytest.raises(ValueError, match="nuisances"):
        pretrain.Params(nuisances=("stormy",))


def _pretrained_folder(folder: Path, crop_size) -> Path:
    folder.mkdir()
    (folder / pretrained.INFO_FILE).write_text(json.dumps({"enabled": True}))
    config = asdict(KeypointConfig(backbone="hrnet_w18_small", crop_size=crop_size))
    torch.save({"format": KEYPOINT_FORMAT, "config": config}, folder / pretrained.WEIGHTS_FILE)
    return folder


def test_weights_pretrained_on_another_crop_size_are_refused(tmp_path):
    folder = _pretrained_folder(tmp_path / "pretrained", (64, 32))
    wanted = KeypointConfig(backbone="hrnet_w18_small", crop_size=(128, 64))
    with pytest.raises(InputError) as info:
        pretrained.pretrained_weights(folder, wanted, "train-keypoints")
    message = str(info.value)
    assert "keypoints.pt" in message and "(64, 32)" in message and "(128, 64)" in message
    assert "train-keypoints.crop_size" in message and "\n" not in message
    same = KeypointConfig(backbone="hrnet_w18_small", crop_size=(64, 32))
    assert pretrained.pretrained_weights(folder, same, "train-keypoints") == (
        folder / pretrained.WEIGHTS_FILE
    )
    off = tmp_path / "off"
    off.mkdir()
    (off / pretrained.INFO_FILE).write_text(json.dumps({"enabled": False}))
    assert pretrained.pretrained_weights(off, same, "train-keypoints") is None


def test_renders_are_procedural_larvae_of_their_own_seeds_with_keypoints_on_the_larva():
    from stages.simulation.domain import DOMAIN_STREAM, sequence_params
    from stages.simulation.world import video_ids

    look = TargetLook(60.0, 120.0, 4.0, 1.0, 1.0)
    params = sequence_params(look, Ranges(), np.random.default_rng(0))
    assert params.drive == "procedural" and params.size[0] >= 4 * 0.85 * 60
    samples = list(render_samples(look, Ranges(), 2, 6, seed=0))
    again = list(render_samples(look, Ranges(), 2, 6, seed=0))
    assert [len(ims) for ims, _, _ in samples] == [3, 3]
    for (images, keypoints, _), (images2, _, _) in zip(samples, again, strict=True):
        assert np.array_equal(images, images2)  # seeded: the same renders every time
        for image, points in zip(images, keypoints, strict=True):
            inside = np.round(points).astype(int)
            ok = (inside >= 0).all(axis=1) & (inside < image.shape[0]).all(axis=1)
            # the body is brighter than the frame around it where the keypoints say it is
            values = image[inside[ok, 1], inside[ok, 0]]
            assert values.mean() > np.median(image) + 10
    assert len(video_ids(100)) < DOMAIN_STREAM  # never one of simulate's (seed, video) streams
    examples, _ = pretrain.rendered_sets(samples, 6, kp.Params(crop_size=(64, 32)), 1, 192, 1, "s")
    assert len(examples) == 6 and examples[0].affine.shape == (2, 3)


def test_train_keypoints_refuses_a_weights_file_beside_pretraining(tmp_path):
    from pipeline.stage import Context

    folder = _pretrained_folder(tmp_path / "pretrained", (64, 32))
    params = kp.Params(backbone="hrnet_w18_small", crop_size=(64, 32), weights="mine.pt")
    ctx = Context("train-keypoints", params, {"pretrained": folder}, {}, "cpu", 0)
    with pytest.raises(ConfigError, match=r"train-keypoints\.weights = 'mine\.pt' and pretrain"):
        train_keypoints.run(ctx)


# --- the segmenter ----------------------------------------------------------------------------
def _pretrained_segmenter_folder(folder: Path, backbone: str, input_size: int) -> Path:
    from stages.segmentation.model import SegmenterConfig

    folder.mkdir()
    (folder / pretrained.INFO_FILE).write_text(json.dumps({"enabled": True}))
    config = asdict(SegmenterConfig(backbone=backbone, input_size=input_size))
    torch.save({"format": SEGMENTER_FORMAT, "config": config}, folder / pretrained.SEGMENTER_FILE)
    return folder


def test_a_segmenter_pretrained_at_another_input_size_or_backbone_is_refused(tmp_path):
    from stages.segmentation.model import SegmenterConfig

    folder = _pretrained_segmenter_folder(tmp_path / "pretrained", "resnet18", 192)
    for wanted in (SegmenterConfig("resnet18", 512), SegmenterConfig("resnet50", 192)):
        with pytest.raises(InputError) as info:
            pretrained.pretrained_segmenter(folder, wanted, "train-segmenter")
        message = str(info.value)
        assert "segmenter.pt" in message and "\n" not in message
        assert "as resnet18 at input_size 192 (pretrain.segmenter_backbone" in message
        has = f"train-segmenter has backbone {wanted.backbone}, input_size {wanted.input_size}"
        assert has in message
    # any other model field: check_config's line names it
    with pytest.raises(InputError, match=r"mask_head \(checkpoint 128, requested 64\)"):
        pretrained.pretrained_segmenter(
            folder, SegmenterConfig("resnet18", 192, mask_head=64), "train-segmenter"
        )
    same = SegmenterConfig("resnet18", 192)
    found = pretrained.pretrained_segmenter(folder, same, "train-segmenter")
    assert found == folder / pretrained.SEGMENTER_FILE
    off = tmp_path / "off"
    off.mkdir()
    (off / pretrained.INFO_FILE).write_text(json.dumps({"enabled": False}))
    assert pretrained.pretrained_segmenter(off, same, "train-segmenter") is None


def test_train_segmenter_refuses_a_weights_file_beside_pretraining(tmp_path):
    from pipeline.stage import Context
    from stages.segmentation import trainer as seg

    folder = _pretrained_segmenter_folder(tmp_path / "pretrained", "resnet18", 192)
    params = seg.Params(backbone="resnet18", input_size=192, crop=128, weights="mine.pt")
    ctx = Context("train-segmenter", params, {"pretrained": folder}, {}, "cpu", 0)
    with pytest.raises(ConfigError, match=r"train-segmenter\.weights = 'mine\.pt' and pretrain"):
        train_segmenter.run(ctx)


def test_the_segmenter_settings_are_checked_as_the_pretrain_sections():
    with pytest.raises(ValueError, match=r"pretrain\.segmenter_crop must be in \[32, segmen"):
        pretrain.Params(segmenter_input_size=192, segmenter_crop=384)
    with pytest.raises(ValueError, match=r"pretrain\.segmenter_\*: input_size must be at least"):
        pretrain.Params(segmenter_input_size=48, segmenter_crop=40)
    stages = registry.load("stages.registry")
    for field in ("segmenter_steps", "segmenter_frames"):
        sets = ("pretrain.enabled=true", f"pretrain.{field}=0")
        with pytest.raises(ConfigError, match=rf"pretrain\.{field} = 0: a pretraining budget"):
            load_config(stages.param_types(), sets=sets)


def test_the_segmenter_learns_the_truths_masks_at_the_target_frames_scale():
    from stages.common.skeleton import body_mask

    look = TargetLook(60.0, 120.0, 4.0, 1.0, 1.0)
    samples = list(render_samples(look, None, 2, 6, seed=0))
    _, examples = pretrain.rendered_sets(samples, 6, kp.Params(), 4, 192, 0.5, "sim")
    assert len(examples) == 4 and {e.video for e in examples} == {"sim_0000", "sim_0001"}
    # spread over all the frames: frames 0, 2, 3, 5 of the six (three a sequence)
    assert [(e.video, e.source_frame) for e in examples] == [
        ("sim_0000", 0), ("sim_0000", 2), ("sim_0001", 0), ("sim_0001", 2)
    ]  # fmt: skip
    for ex in examples:
        i, t = int(ex.video[-4:]), ex.source_frame
        images, keypoints, _ = samples[i]
        # the exact truth, and the frame at half its size whatever the detector's input size
        assert np.array_equal(ex.full_mask.full(), body_mask(keypoints[t], *images.shape[1:]))
        assert ex.factor == 0.5 and ex.image.shape == tuple(round(s / 2) for s in images.shape[1:])
        assert ex.mask.sum() == pytest.approx(ex.full_mask.area / 4, rel=0.15)
        image = ex.pixels()
        assert image[ex.mask].mean() > np.median(image) + 20 / 255  # on the larva
    # the factor is the target frames' (the median over videos), not the renders' own
    targets = {"a": [np.zeros((384, 384), np.uint8)], "b": [np.zeros((1000, 500), np.uint8)]}
    assert pretrain.target_factor(targets, 192) == pytest.approx((0.5 + 0.192) / 2)
    assert pretrain.target_factor({"a": [np.zeros((100, 80), np.uint8)]}, 192) == 1.0


def test_the_pretrained_segmenter_is_seeded_on_its_own(tmp_path):
    """The same seed gives the same segmenter whatever ran before it in the process (the
    keypoint model's pretraining), and its checkpoint is what train-segmenter starts from."""
    from pipeline.stage import Context
    from stages.segmentation.model import SegmenterConfig

    look = TargetLook(40.0, 120.0, 4.0, 1.0, 1.0)
    samples = list(render_samples(look, Ranges(), 2, 4, seed=0))
    _, examples = pretrain.rendered_sets(samples, 4, kp.Params(), 2, 64, 0.4, "sim")
    params = pretrain.Params(
        enabled=True, segmenter_backbone="resnet18", segmenter_input_size=64, segmenter_crop=48,
        segmenter_steps=1, segmenter_batch_size=1, segmenter_frames=2, val_frames=1,
        epoch_steps=2,
    )  # fmt: skip
    states = []
    for before in (1, 2):
        out = tmp_path / f"run{before}"
        out.mkdir()
        torch.manual_seed(before)
        ctx = Context("pretrain", params, {}, {"pretrained": out}, "cpu", seed=7)
        figures = pretrain.pretrain_segmenter(ctx, params, examples, examples[:1], 0.4)
        assert figures["frames"] == 2 and figures["held_out"] == 1 and figures["steps"] == 1
        assert 0 <= figures["val_mask_iou_sim"] <= 1
        (out / pretrained.INFO_FILE).write_text(json.dumps({"enabled": True}))
        wanted = SegmenterConfig(backbone="resnet18", input_size=64)
        path = pretrained.pretrained_segmenter(out, wanted, "train-segmenter")
        ckpt = torch.load(path, weights_only=True)
        assert ckpt["round"] == -1 and ckpt["step"] == 1 and len(ckpt["history"]) == 1
        assert {"optimizer", "scheduler", "rng"} <= set(ckpt)  # resumable
        states.append(ckpt["model"])
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
