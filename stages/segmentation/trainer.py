"""The Mask R-CNN trainer: the annotated frames as examples, their augmentation, the training
steps and the validation (mask IoU, AP50); train-segmenter and pretrain run it."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pandas as pd
import torch

from stages.common import training
from stages.formats import labels as label_table
from stages.formats.crops import body_axis
from stages.segmentation.classical import mask_iou
from stages.segmentation.mask import FrameMask, box_iou
from stages.segmentation.model import (
    SegmenterConfig,
    as_input,
    build_maskrcnn,
    detect,
    full_mask,
    load_weights,
    reduce_u8,
)


@dataclass(frozen=True)
class Params(SegmenterConfig):
    """Training settings on top of the model's (SegmenterConfig's fields)."""

    method: Literal["maskrcnn", "classical"] = "maskrcnn"
    steps: int = 4000  # round 0, from scratch (the paper preset, on a GPU)
    refine_steps: int = 1000  # each later round, from the round before (0: round 0's stays)
    # A later round retrains only when its corrections show the model was wrong: its mask IoU
    # on one of the round's new frames (against the outline annotated there) below this. None:
    # every round retrains. The demo's round-0 segmenter scores 0.72-0.87 on frames it got
    # right (the annotation's outline is the 22 points' polygon, not the mask's own edge); a
    # detection that took in a food clump at 1.35x the larva's area scores about 0.6, one of
    # another object 0.
    retrain_below: float | None = None
    epoch_steps: int = 100  # validation after every this many steps
    batch_size: int = 8
    crop: int = 384  # training crops at the detector's scale (<= input_size)
    negative_every: int = 8  # one crop in this many shows no larva
    lr: float = 1e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.15  # annotated frames held out for validation
    amp: bool = True  # mixed precision on CUDA
    # On the CPU, "bf16" trains under bfloat16 autocast (training.cpu_autocast: 1.5x faster a
    # step on AMX); "fp32" is plain float32.
    cpu_precision: str = "fp32"
    weights: str | None = None  # a local weights file to start round 0 from (never downloaded)
    resume: str | None = None  # a checkpoint.pt to continue (same config)

    def __post_init__(self):
        super().__post_init__()
        training.check_round_settings(self, "train-segmenter", counts=("negative_every",))
        training.check_cpu_precision(self.cpu_precision, "train-segmenter")
        if self.retrain_below is not None and not 0 < self.retrain_below <= 1:
            raise ValueError(
                f"train-segmenter.retrain_below must be in (0, 1] or null, got {self.retrain_below}"
            )
        if not 32 <= self.crop <= self.input_size:
            raise ValueError(f"train-segmenter.crop must be in [32, input_size], got {self.crop}")

    def model_config(self) -> SegmenterConfig:
        return SegmenterConfig(**{f.name: getattr(self, f.name) for f in fields(SegmenterConfig)})


# --- data ---------------------------------------------------------------------------------
@dataclass
class Example:
    video: str
    source_frame: int
    # the frame at the detector's scale as stored, uint8: a quarter of float32's bytes, which
    # thousands of rendered frames at the paper's scale need (stages/refinement/pretrain.py)
    image: np.ndarray
    mask: np.ndarray  # bool, same shape
    full_mask: FrameMask  # at full resolution (for validation), the patch around the larva
    factor: float

    def pixels(self) -> np.ndarray:
        """The image as the detector reads it, float32 in [0, 1] (model.reduce's values)."""
        return self.image.astype(np.float32) / 255.0


def load_examples(rows: pd.DataFrame, frames_root: Path, input_size: int) -> list[Example]:
    """The annotated frames with a complete mask, at the detector's scale."""
    out = []
    for row, image, mask in label_table.labelled_frames(rows, frames_root):
        if mask is None:  # a keypoint not clicked and no polygon: no mask to learn from
            continue
        out.append(example_of(row["video"], int(row["source_frame"]), image, mask, input_size))
    return out


def example_of(
    video: str, source_frame: int, image: np.ndarray, mask: np.ndarray, input_size: int,
    factor: float | None = None,
) -> Example:  # fmt: skip
    """An example of a full-resolution frame and its larva's mask, at the detector's scale
    (`factor`: reduced by it instead, as model.reduce)."""
    small, factor = reduce_u8(image, input_size, factor)
    small_mask = cv2.resize(
        mask.astype(np.float32), (small.shape[1], small.shape[0]), interpolation=cv2.INTER_AREA
    )
    return Example(video, source_frame, small, small_mask > 0.5, FrameMask.from_full(mask), factor)


class Augment:
    """Random training crops of examples (see the module docstring), at the detector's scale."""

    def __init__(self, params: Params, rng: np.random.Generator):
        self.p, self.rng = params, rng

    def __call__(self, ex: Example) -> tuple[np.ndarray, np.ndarray]:
        rng, size = self.rng, self.p.crop
        image, mask = ex.pixels(), ex.mask
        k = int(rng.integers(4))
        image, mask = np.rot90(image, k), np.rot90(mask, k)
        if rng.uniform() < 0.5:
            image, mask = image[:, ::-1], mask[:, ::-1]
        image, mask = np.ascontiguousarray(image), np.ascontiguousarray(mask)
        ys, xs = np.nonzero(mask)
        centre = np.array([xs.mean(), ys.mean()])
        if rng.integers(self.p.negative_every) == 0:  # a crop of the dish away from the larva
            h, w = image.shape
            centre = np.array([rng.uniform(0, w), rng.uniform(0, h)])
        m = cv2.getRotationMatrix2D(
            (float(centre[0]), float(centre[1])), rng.uniform(-180, 180), rng.uniform(0.85, 1.2)
        )
        m[:, 2] += size / 2 + rng.uniform(-0.3, 0.3, 2) * size - centre
        image = cv2.warpAffine(
            image, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101
        )
        mask = (
            cv2.warpAffine(
                mask.astype(np.float32),
                m,
                (size, size),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
            )
            > 0.5
        )
        gain = rng.uniform(0.6, 1.4)  # bleaching, a dimmer or brighter larva and dish
        noise = rng.normal(0.0, rng.uniform(0.0, 0.012), image.shape).astype(np.float32)
        return np.clip(image * gain + noise, 0.0, 1.0), mask


def target_of(mask: np.ndarray) -> dict:
    """A torchvision detection target for one crop: one larva, or none."""
    ys, xs = np.nonzero(mask)
    if len(xs) < 4:
        return {
            "boxes": torch.zeros((0, 4)),
            "labels": torch.zeros(0, dtype=torch.int64),
            "masks": torch.zeros((0, *mask.shape), dtype=torch.uint8),
        }
    box = torch.tensor([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], dtype=torch.float32)
    return {
        "boxes": box,
        "labels": torch.ones(1, dtype=torch.int64),
        "masks": torch.from_numpy(mask.astype(np.uint8))[None],
    }


# --- validation ---------------------------------------------------------------------------
@torch.inference_mode()
def best_detections(
    model, examples: list[Example], device, cpu_precision: str = "fp32"
) -> list[tuple[float, dict]]:
    """Per example, the mask IoU of its best-scoring detection against its annotated mask (0
    when there is none), and the detections; the model runs in eval mode, then trains on."""
    model.eval()
    found = []
    for ex in examples:
        size = ex.full_mask.shape
        out = detect(model, [ex.pixels()], [size], device, cpu_precision)[0]
        iou = 0.0
        if len(out["scores"]):
            best = int(np.argmax(out["scores"].cpu().numpy()))
            iou = mask_iou(full_mask(out, best, size), ex.full_mask.full())
        found.append((iou, out))
    model.train()
    return found


def validate(
    model, examples: list[Example], device: torch.device, cpu_precision: str = "fp32"
) -> dict[str, float]:
    """Mask IoU of the best detection (0 when none) and box AP50 over the held-out frames."""
    ious, detections = [], []
    for ex, (iou, out) in zip(
        examples, best_detections(model, examples, device, cpu_precision), strict=True
    ):
        ious.append(iou)
        truth_box = ex.full_mask.box()
        scores, boxes = out["scores"].cpu().numpy(), out["boxes"].cpu().numpy()
        detections += [
            (float(s), box_iou(b, truth_box), len(ious)) for s, b in zip(scores, boxes, strict=True)
        ]
    return {"val_mask_iou": float(np.mean(ious)), "val_box_ap50": ap50(detections, len(examples))}


def ap50(detections: list[tuple[float, float, int]], n_truth: int) -> float:
    """Average precision at IoU 0.5 with one true larva per frame: detections (score, IoU with
    its frame's larva, frame) ranked by score; all-points interpolation (as VOC 2010 and COCO)."""
    if n_truth == 0:
        return float("nan")
    # A frame's second detection on the same larva is a false positive: keep the first match.
    ranked = sorted(detections, key=lambda d: -d[0])
    matched: set[int] = set()
    hits = np.zeros(len(ranked))
    for i, (_, iou, frame) in enumerate(ranked):
        if iou >= 0.5 and frame not in matched:
            matched.add(frame)
            hits[i] = 1.0
    tp = np.cumsum(hits)
    precision = tp / np.arange(1, len(ranked) + 1)
    recall = tp / n_truth
    precision = np.maximum.accumulate(precision[::-1])[::-1] if len(ranked) else precision
    recall = np.concatenate([[0.0], recall])
    return float(np.sum((recall[1:] - recall[:-1]) * precision)) if len(ranked) else 0.0


# --- training -----------------------------------------------------------------------------
class Trainer:
    def __init__(self, params: Params, device: str, total_steps: int):
        self.params, self.device = params, torch.device(device)
        self.model = build_maskrcnn(params.model_config()).to(self.device)
        self.opt = torch.optim.AdamW(
            self.model.parameters(), lr=params.lr, weight_decay=params.weight_decay
        )
        self.reset_schedule(total_steps)
        self.autocast, self.scaler = training.autocast(
            self.device, params.amp, params.cpu_precision
        )
        self.larva_length: float | None = None  # set by fit from its examples

    def reset_schedule(self, total_steps: int) -> None:
        """One cycle per round: warm up over the first tenth, then cosine down."""
        for group in self.opt.param_groups:
            group["lr"] = self.params.lr
        self.sched = training.one_cycle(self.opt, total_steps)

    def step(self, images: list[np.ndarray], masks: list[np.ndarray]) -> dict[str, float]:
        batch = [as_input(i, self.device) for i in images]
        targets = [{k: v.to(self.device) for k, v in target_of(m).items()} for m in masks]
        with self.autocast:
            losses = self.model(batch, targets)
            loss = sum(losses.values())
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.opt)
        self.scaler.update()
        self.sched.step()
        return {k: v.item() for k, v in losses.items()}

    def state(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "scaler": self.scaler.state_dict(),
            "larva_length": self.larva_length,
        }

    def load_weights(self, path) -> list[str]:
        return load_weights(self.model, path)

    def load_state(self, ckpt: dict, model_only: bool = False) -> None:
        self.model.load_state_dict(ckpt["model"])
        self.larva_length = ckpt.get("larva_length")
        if not model_only:
            self.opt.load_state_dict(ckpt["optimizer"])
            self.sched.load_state_dict(ckpt["scheduler"])
            self.scaler.load_state_dict(ckpt["scaler"])


def larva_length(examples: list[Example]) -> float:
    """The median length of the larvae the detector learns on, in detector pixels: the size
    `segment` brings a larva of another magnification to (segmenters.MaskRCNNSegmenter)."""
    return float(np.median([body_axis(e.mask)[2] for e in examples]))


def fit(trainer, train_set, val_set, steps, round_, first_step, rng, history, save, progress):
    """Train steps first_step..steps on random crops of train_set; after every `epoch_steps`
    (and the last) validate on val_set (skipped when empty), append to history and call
    save(step). Shared by the annotation rounds and pretraining on rendered larvae."""
    p = trainer.params
    augment = Augment(p, rng)
    trainer.larva_length = larva_length(train_set)
    for step in progress(range(first_step, steps), f"round {round_} steps"):
        picks = rng.integers(len(train_set), size=p.batch_size)
        crops = [augment(train_set[i]) for i in picks]
        losses = trainer.step([c[0] for c in crops], [c[1] for c in crops])
        if (step + 1) % p.epoch_steps == 0 or step + 1 == steps:
            scores = (
                validate(trainer.model, val_set, trainer.device, p.cpu_precision) if val_set else {}
            )
            history.append(
                {
                    "round": round_,
                    "step": step + 1,
                    **losses,
                    **scores,
                    "lr": trainer.opt.param_groups[0]["lr"],
                }
            )
            save(step + 1)
