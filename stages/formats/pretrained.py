"""The `pretrained` artifact: pretrain.json (on or off), the pretrained keypoint weights and
segmenter, and the checks that they fit the model a stage trains."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from pipeline.errors import InputError
from stages.common import training
from stages.keypoints.model import FORMAT as KEYPOINT_FORMAT
from stages.keypoints.model import KeypointConfig
from stages.segmentation.model import FORMAT as SEGMENTER_FORMAT
from stages.segmentation.model import SegmenterConfig

WEIGHTS_FILE = "keypoints.pt"
SEGMENTER_FILE = "segmenter.pt"
INFO_FILE = "pretrain.json"


def pretrained_weights(folder: Path, model: KeypointConfig, stage: str) -> Path | None:
    """The pretrain stage's keypoint weights, when pretrain is on (None when off), after checking
    that they are of the model `stage` trains: another crop size (or any other model field) is
    an InputError naming the file and both values."""
    folder = Path(folder)
    info = json.loads((folder / INFO_FILE).read_text())
    if not info.get("enabled"):
        return None
    path = folder / WEIGHTS_FILE
    ckpt = training.load_checkpoint(path, KEYPOINT_FORMAT, "keypoint")
    stored = tuple(ckpt["config"]["crop_size"])
    if stored != tuple(model.crop_size):
        raise InputError(
            path,
            f"weights pretrained on {stored} crops (pretrain.crop_size) but {stage}.crop_size "
            f"is {tuple(model.crop_size)}: set the two sections' crop_size the same",
        )
    training.check_config(ckpt, asdict(model), path)
    return path


def pretrained_segmenter(folder: Path, model: SegmenterConfig, stage: str) -> Path | None:
    """The pretrain stage's segmenter weights, when pretrain is on (None when off), after checking
    that they are of the model `stage` trains: another backbone or input size (or any other
    model field) is an InputError naming the file and both sections' values."""
    folder = Path(folder)
    info = json.loads((folder / INFO_FILE).read_text())
    if not info.get("enabled"):
        return None
    path = folder / SEGMENTER_FILE
    ckpt = training.load_checkpoint(path, SEGMENTER_FORMAT, "segmenter")
    stored = (ckpt["config"]["backbone"], int(ckpt["config"]["input_size"]))
    wanted = (model.backbone, int(model.input_size))
    if stored != wanted:
        raise InputError(
            path,
            f"a segmenter pretrained as {stored[0]} at input_size {stored[1]} "
            f"(pretrain.segmenter_backbone, pretrain.segmenter_input_size) but {stage} has "
            f"backbone {wanted[0]}, input_size {wanted[1]}: set the two sections the same",
        )
    training.check_config(ckpt, asdict(model), path)
    return path
