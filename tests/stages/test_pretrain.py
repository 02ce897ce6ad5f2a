"""Pretraining on simulated larvae (stages/pretrain.py, target_look.py, simulation/domain.py):
the look measured on frames of a known look, the bad inputs the issue names, the renders."""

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
from stages import pretrain
from stages.keypoints import train as kp
from stages.keypoints.model import KeypointConfig
from stages.simulation.domain import Ranges, TargetLook, render_samples
from stages.target_look import estimate_look


def test_the_look_of_frames_rendered_at_known_settings_comes_back():
    known = TargetLook(length_px=70.0, signal=90.0, background=8.0, read_noise=2.0, blur_px=1.6)
    # other larvae (other sequence numbers) than the calibration's own
    samples = render_samples(known, None, 6, 30, seed=5, first=100)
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
    good = render_samples(TargetLook(60.0, 120.0, 4.0, 1.0, 1.0), None, 1, 4, seed=1)[0][0]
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
    (folder / pretrain.INFO_FILE).write_text(json.dumps({"enabled": True}))
    config = asdict(KeypointConfig(backbone="hrnet_w18_small", crop_size=crop_size))
    torch.save({"format": kp.FORMAT, "config": config}, folder / pretrain.WEIGHTS_FILE)
    return folder


def test_weights_pretrained_on_another_crop_size_are_refused(tmp_path):
    folder = _pretrained_folder(tmp_path / "pretrained", (64, 32))
    wanted = KeypointConfig(backbone="hrnet_w18_small", crop_size=(128, 64))
    with pytest.raises(InputError) as info:
        pretrain.pretrained_weights(folder, wanted, "train-keypoints")
    message = str(info.value)
    assert "keypoints.pt" in message and "(64, 32)" in message and "(128, 64)" in message
    assert "train-keypoints.crop_size" in message and "\n" not in message
    same = KeypointConfig(backbone="hrnet_w18_small", crop_size=(64, 32))
    assert pretrain.pretrained_weights(folder, same, "train-keypoints") == (
        folder / pretrain.WEIGHTS_FILE
    )
    off = tmp_path / "off"
    off.mkdir()
    (off / pretrain.INFO_FILE).write_text(json.dumps({"enabled": False}))
    assert pretrain.pretrained_weights(off, same, "train-keypoints") is None


def test_renders_are_procedural_larvae_of_their_own_seeds_with_keypoints_on_the_larva():
    from stages.simulate import video_ids
    from stages.simulation.domain import DOMAIN_STREAM, sequence_params

    look = TargetLook(60.0, 120.0, 4.0, 1.0, 1.0)
    params = sequence_params(look, Ranges(), np.random.default_rng(0))
    assert params.drive == "procedural" and params.size[0] >= 4 * 0.85 * 60
    samples = render_samples(look, Ranges(), 2, 6, seed=0)
    again = render_samples(look, Ranges(), 2, 6, seed=0)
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
    examples = pretrain.rendered_examples(samples, kp.Params(crop_size=(64, 32)), "sim")
    assert len(examples) == 6 and examples[0].affine.shape == (2, 3)


def test_train_keypoints_refuses_a_weights_file_beside_pretraining(tmp_path):
    from pipeline.stage import Context

    folder = _pretrained_folder(tmp_path / "pretrained", (64, 32))
    params = kp.Params(backbone="hrnet_w18_small", crop_size=(64, 32), weights="mine.pt")
    ctx = Context("train-keypoints", params, {"pretrained": folder}, {}, "cpu", 0)
    with pytest.raises(ConfigError, match=r"train-keypoints\.weights = 'mine\.pt' and pretrain"):
        kp.run(ctx)
