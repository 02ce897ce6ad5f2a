"""The segmenter: torchvision's Mask R-CNN on a ResNet-FPN backbone, sized for one larva a frame.

Defaults are the paper preset's (ResNet-50); the demo preset takes ResNet-18. What differs from
torchvision's defaults, and why:
- GroupNorm in the backbone and FPN instead of frozen BatchNorm: the model trains from
  scratch (no download) on batches of a few frames, where BatchNorm's statistics are noise and
  frozen BatchNorm without pretrained statistics is no normalization at all.
- The detector runs on the frame reduced to `input_size` px on its long side (the demo's larva
  is ~96 px long in 384 px frames, the paper's ~1,000 px in 2,000 px frames); boxes and masks
  are mapped back to full resolution. Training feeds crops at the same scale, so the model
  never sees a scale it is not used on.
- The feature pyramid's width a setting (`fpn_channels`; torchvision fixes 256): its 3 x 3
  convolutions and the RPN head's are most of a small backbone's detector (the demo's
  ResNet-18 at 192 px: 256 wide, 0.85 s a training step and 115 ms a frame on one CPU core;
  128 wide, 0.52 s and 55 ms, the masks as good).
- One larva per dish: proposal counts cut from 2,000 / 1,000 to 300 / 100 (train / test RPN
  pre-NMS), 64 RPN and 16 box samples per image (a quarter positive: 4 views of the one
  larva for the mask head), a 256-wide box head (1,024 in torchvision: for two classes a
  quarter is plenty), a mask head of four 128-wide convolutions (256: the mask head's
  convolutions on every positive box were six times the backbone's cost in training), and 3
  detections kept (the best is the larva; the others are reported as other bright objects).
- Anchors from 16 px, since a reduced frame shows the larva small, and the frame's single gray
  channel repeated three times (the backbone's first layer, and any ImageNet weights a user
  names, expect RGB).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from torch import nn

from pipeline.errors import InputError
from stages.common import training
from stages.common.training import cpu_autocast, read_torch_file
from stages.segmentation.mask import FrameMask

#: Gray level statistics of GCaMP frames (a dark field, a bright larva): the input normalization.
IMAGE_MEAN = 0.05
IMAGE_STD = 0.2


@dataclass(frozen=True)
class SegmenterConfig:
    backbone: Literal["resnet18", "resnet34", "resnet50"] = "resnet50"
    input_size: int = 512  # long side of the reduced frame the detector sees (px)
    fpn_channels: int = 256  # width of the feature pyramid, the RPN head and the heads' input
    box_head: int = 256  # width of the box head's two fully connected layers
    mask_head: int = 128  # width of the mask head's four convolutions
    detections: int = 3  # kept per frame: the best is the larva
    group_norm_groups: int = 8

    def __post_init__(self):
        if self.input_size < 64:
            raise ValueError(f"input_size must be at least 64 px, got {self.input_size}")
        if self.fpn_channels < 8:
            raise ValueError(f"fpn_channels must be at least 8, got {self.fpn_channels}")
        if self.detections < 1:
            raise ValueError(f"detections must be at least 1, got {self.detections}")


def build_maskrcnn(cfg: SegmenterConfig) -> nn.Module:
    """A Mask R-CNN (background + larva) as the module docstring describes, weights random."""
    from torchvision.models import resnet
    from torchvision.models.detection import MaskRCNN
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.backbone_utils import BackboneWithFPN
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
    from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

    # torchvision only where a detector is built: it imports torch._dynamo, 1.5 s of every
    # `dlpose` command's start (fixed_scale.py's docstring)
    from stages.segmentation.fixed_scale import FixedScale

    groups = cfg.group_norm_groups
    # torchvision's resnet_fpn_backbone, all layers trained, with the pyramid's width a setting
    # (it fixes 256): the same modules and parameter names, so its checkpoints load here
    body = getattr(resnet, cfg.backbone)(
        weights=None, norm_layer=lambda channels: nn.GroupNorm(groups, channels)
    )
    stage_channels = [body.inplanes // 8 * 2**k for k in range(4)]  # layer1..layer4's outputs
    backbone = BackboneWithFPN(
        body,
        {f"layer{k + 1}": str(k) for k in range(4)},
        stage_channels,
        cfg.fpn_channels,
        extra_blocks=LastLevelMaxPool(),
    )
    anchors = AnchorGenerator(((16,), (32,), (64,), (128,), (256,)), ((0.5, 1.0, 2.0),) * 5)
    box_head = TwoMLPHead(backbone.out_channels * 7 * 7, cfg.box_head)
    model = MaskRCNN(
        backbone,
        num_classes=None,
        min_size=cfg.input_size,
        max_size=cfg.input_size,
        image_mean=[IMAGE_MEAN] * 3,
        image_std=[IMAGE_STD] * 3,
        rpn_anchor_generator=anchors,
        rpn_pre_nms_top_n_train=300,
        rpn_post_nms_top_n_train=100,
        rpn_pre_nms_top_n_test=100,
        rpn_post_nms_top_n_test=10,
        rpn_batch_size_per_image=64,
        box_batch_size_per_image=16,
        box_detections_per_img=cfg.detections,
        box_head=box_head,
        box_predictor=FastRCNNPredictor(cfg.box_head, 2),
        mask_head=MaskRCNNHeads(backbone.out_channels, [cfg.mask_head] * 4, 1),
        mask_predictor=MaskRCNNPredictor(cfg.mask_head, cfg.mask_head, 2),
    )
    # The frames are reduced by the caller (training feeds crops at the detector's scale,
    # `segment` brings each video's larva to it): torchvision's own resizing would undo both.
    model.transform = FixedScale(model.transform)
    return model


def load_weights(model: nn.Module, path: str | Path) -> list[str]:
    """Load a local weights file the user names: a whole dlpose/torchvision Mask R-CNN state
    dict (a `model` entry of a checkpoint, or the bare dict), or an ImageNet ResNet of the same
    depth for the backbone. Returns what stayed random; InputError when the file fits neither."""
    path = Path(path)
    state = read_torch_file(path, "weights")
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError(path, "not a state dict of tensors")
    own = model.state_dict()
    if any(k.startswith("backbone.") for k in state):
        target, prefix = own, ""
    else:  # a plain ResNet: its layers go into the backbone's body, its fc is not needed
        target, prefix = own, "backbone.body."
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    matched = {prefix + k: v for k, v in state.items() if prefix + k in target}
    wrong = [k for k, v in matched.items() if v.shape != target[k].shape]
    if not matched or wrong or len(matched) < 0.5 * len(state):
        detail = f"{len(wrong)} tensors of another shape" if wrong else "few names match"
        raise InputError(
            path,
            f"weights of another architecture ({detail}); expected a Mask R-CNN or an ImageNet "
            f"ResNet like this model's backbone",
        )
    model.load_state_dict(matched, strict=False)
    return sorted(set(target) - set(matched))


def reduce_factor(shape: tuple[int, ...], input_size: int) -> float:
    """Reduced px per frame px of a frame of `shape`: its long side becomes input_size."""
    return min(1.0, input_size / max(shape[:2]))


def reduce(
    image: np.ndarray, input_size: int, factor: float | None = None
) -> tuple[np.ndarray, float]:
    """A gray frame reduced so its long side is `input_size` (never enlarged; OpenCV's area
    interpolation), float32 in [0, 1], and the factor (reduced px per frame px). `factor` given
    (at most 1): reduced by it instead (a rendered frame brought to the target frames' scale)."""
    small, factor = reduce_u8(image, input_size, factor)
    return small.astype(np.float32) / 255.0, factor


def reduce_u8(
    image: np.ndarray, input_size: int, factor: float | None = None
) -> tuple[np.ndarray, float]:
    """reduce's frame before its conversion: the stored gray levels (uint8), reduced."""
    factor = reduce_factor(image.shape, input_size) if factor is None else min(1.0, factor)
    small = image
    if factor < 1:  # on the stored 8 bits: converting a 2,000 px frame first cost 6 ms more
        small = cv2.resize(image, None, fx=factor, fy=factor, interpolation=cv2.INTER_AREA)
    return small, factor


def as_input(image: np.ndarray, device) -> torch.Tensor:
    """A gray frame (h, w) in [0, 1] as the 3-channel tensor the backbone takes."""
    return torch.from_numpy(np.ascontiguousarray(image)).to(device)[None].expand(3, -1, -1)


def paste_region(
    probability: np.ndarray, box: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, int, int]:
    """The mask head's (m, m) probabilities over `box` (x0, y0, x1, y1; pixel i spans [i, i + 1))
    resampled onto the frame's pixels, bilinear at exact sub-pixel positions, within the part
    of a frame of `size` (h, w) the box touches: (probabilities there, its left, its top).

    Written here because torchvision's paste_masks_in_image truncates the box to whole pixels
    and widens it by one (Detectron's legacy "+ 1" box width): masks land up to a pixel off and
    a pixel wide, which on the demo's 20 px wide larva is a tenth of its width."""
    height, width = size
    m = probability.shape[0]
    x0, y0, x1, y1 = (float(v) for v in box)
    sx, sy = (x1 - x0) / m, (y1 - y0) / m
    # the region of the frame the box touches, one pixel of margin for the interpolation
    left, top = max(int(np.floor(x0)) - 1, 0), max(int(np.floor(y0)) - 1, 0)
    right, bottom = min(int(np.ceil(x1)) + 1, width), min(int(np.ceil(y1)) + 1, height)
    if right <= left or bottom <= top or sx <= 0 or sy <= 0:
        return np.zeros((0, 0), np.float32), 0, 0
    # frame pixel centre x = i + 0.5 lies at mask coordinate u with x = x0 + (u + 0.5) sx
    # (cv2's pixel centres are the integers): i = sx u + x0 + sx / 2 - 1 / 2, in the region
    to_frame = np.array(
        [[sx, 0, x0 + sx / 2 - 0.5 - left], [0, sy, y0 + sy / 2 - 0.5 - top]], np.float64
    )
    region = cv2.warpAffine(
        probability.astype(np.float32),
        to_frame,
        (right - left, bottom - top),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )
    return region, left, top


def paste_mask(probability: np.ndarray, box: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """paste_region's probabilities as a full-frame (h, w) map (zero outside the box)."""
    region, left, top = paste_region(probability, box, size)
    out = np.zeros(size, np.float32)
    out[top : top + region.shape[0], left : left + region.shape[1]] = region
    return out


@torch.inference_mode()
def detect(
    model: nn.Module,
    reduced: list[np.ndarray],
    full_sizes: list[tuple[int, int]],
    device,
    cpu_precision: str = "fp32",
):
    """Detections of reduced frames, mapped to their full sizes: torchvision's detection dicts
    (boxes, scores, masks) with boxes in full-resolution pixels and `masks` the mask head's
    (n, 1, m, m) probabilities over their boxes; `detection_mask` pastes one into the frame
    (only the detection a caller keeps: at 2000 x 2000 pasting all of them cost most of the
    time). The network runs at `cpu_precision` on the CPU (training.cpu_autocast); the
    detections come back in float32 (box decoding adds the bfloat16 deltas to float32
    anchors, so boxes keep float32's resolution)."""
    from torchvision.models.detection.transform import resize_boxes

    images, _ = model.transform([as_input(r, device) for r in reduced])
    with cpu_autocast(device, cpu_precision):
        features = model.backbone(images.tensors)
        proposals, _ = model.rpn(images, features)
        detections, _ = model.roi_heads(features, proposals, images.image_sizes)
    for det, small, full in zip(detections, images.image_sizes, full_sizes, strict=True):
        for key, value in det.items():
            if value.is_floating_point():
                det[key] = value.float()
        det["boxes"] = resize_boxes(det["boxes"], small, full)
    return detections


def detection_mask(detection: dict, index: int, size: tuple[int, int]) -> FrameMask:
    """Detection `index`'s mask in a frame of `size` (h, w), held as the patch of its box."""
    probability = detection["masks"][index, 0].float().cpu().numpy()
    box = detection["boxes"][index].float().cpu().numpy()
    region, left, top = paste_region(probability, box, size)
    return FrameMask(region > 0.5, left, top, (int(size[0]), int(size[1])))


def full_mask(detection: dict, index: int, size: tuple[int, int]) -> np.ndarray:
    """Detection `index`'s mask as a full-frame (h, w) boolean array."""
    return detection_mask(detection, index, size).full()


FORMAT = "dlpose.segmenter/1"


def load_model(path: Path, device: str):
    """The trained model of a checkpoint, in eval mode, and its config."""
    return model_of(training.load_checkpoint(path, FORMAT, "segmenter"), device)


def model_of(ckpt: dict, device: str):
    """The trained model of a loaded checkpoint, in eval mode, and its config."""
    cfg = SegmenterConfig(**ckpt["config"])
    model = build_maskrcnn(cfg)
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), cfg
