"""The HRNet heatmap trainer: annotated frames as body-aligned crop examples, their augmentation,
the heatmap loss, training steps and validation; train-keypoints, pretrain and the rounds' baselines
run it."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F

from pipeline.errors import InputError
from stages.common import training
from stages.common.skeleton import MIRROR, N_KEYPOINTS, nmpjpe_of
from stages.formats import labels as label_table
from stages.formats.crops import body_axis, crop_transform, to_crop, to_frame, warp
from stages.keypoints.model import (
    HeatmapNet,
    KeypointConfig,
    heatmap_targets,
    is_validation,
    load_weights,
    predict,
)


@dataclass(frozen=True)
class Params(KeypointConfig):
    """Training settings on top of the model's (KeypointConfig's fields)."""

    steps: int = 6000  # round 0 (the paper preset, on a GPU)
    refine_steps: int = 2000  # each later round, from the round before (0: round 0's stays)
    epoch_steps: int = 200
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    margin: float = 1.3  # as the crop stage's: the median body length times this fills the crop
    rotate_deg: float = 15.0
    scale_jitter: float = 0.15
    shift_jitter: float = 0.06  # of the crop's size
    val_fraction: float = 0.15
    amp: bool = True  # mixed precision on CUDA
    # On the CPU, "bf16" trains under bfloat16 autocast (training.cpu_autocast: 1.7x faster a
    # step on AMX); "fp32" is plain float32.
    cpu_precision: str = "fp32"
    weights: str | None = None
    resume: str | None = None

    def __post_init__(self):
        super().__post_init__()
        training.check_round_settings(self, "train-keypoints")
        training.check_cpu_precision(self.cpu_precision, "train-keypoints")

    def model_config(self) -> KeypointConfig:
        return KeypointConfig(**{f.name: getattr(self, f.name) for f in fields(KeypointConfig)})


# --- data ---------------------------------------------------------------------------------
@dataclass
class Example:
    video: str
    source_frame: int
    image: np.ndarray  # the frame (or the window of it its crops reach: `window`), uint8
    keypoints: np.ndarray  # (22, 2) frame px, NaN where not annotated
    affine: np.ndarray  # the crop transform, as the crop stage would make it


def load_examples(rows: pd.DataFrame, frames_root: Path, params: Params) -> list[Example]:
    """The annotated frames with a mask to find the body axis from, with their crop transforms
    (one scale per video, from the median length of its annotated masks)."""
    found = []
    for row, image, mask in label_table.labelled_frames(rows, frames_root):
        axis = body_axis(mask) if mask is not None else None
        if axis is None:
            continue
        kp = label_table.row_keypoints(row)
        found.append((row["video"], int(row["source_frame"]), image, kp, axis))
    lengths: dict[str, list[float]] = {}
    for video, _, _, _, (_, _, length) in found:
        lengths.setdefault(video, []).append(length)
    out = []
    for video, source_frame, image, kp, (centre, angle, _) in found:
        scale = params.crop_size[0] / (params.margin * float(np.median(lengths[video])))
        affine = crop_transform(centre, angle, scale, params.crop_size)
        out.append(Example(video, source_frame, image, kp, affine))
    return out


def _about_centre(m2: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A 2 x 2 linear map applied about the crop's centre, as a 3 x 3 matrix."""
    h, w = size
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    out = np.eye(3)
    out[:2, :2] = m2
    out[:2, 2] = c - m2 @ c
    return out


class Augment:
    """One random augmented crop (image, crop keypoints) of an example."""

    def __init__(self, params: Params, rng: np.random.Generator):
        self.p, self.rng = params, rng

    def __call__(self, ex: Example) -> tuple[np.ndarray, np.ndarray]:
        p, rng = self.p, self.rng
        h, w = p.crop_size
        order = np.arange(N_KEYPOINTS)
        t = np.eye(3)
        if rng.uniform() < 0.5:  # mirror: side A would run counter-clockwise, so swap sides
            t = _about_centre(np.diag([-1.0, 1.0]), p.crop_size) @ t
            order = MIRROR
        if rng.uniform() < 0.5:  # head up or down: learn which end is which from its look
            t = _about_centre(-np.eye(2), p.crop_size) @ t
        angle = np.radians(rng.uniform(-p.rotate_deg, p.rotate_deg))
        scale = np.exp(rng.uniform(-p.scale_jitter, p.scale_jitter))
        rot = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        t = _about_centre(rot, p.crop_size) @ t
        t[:2, 2] += rng.uniform(-p.shift_jitter, p.shift_jitter, 2) * np.array([w, h])
        affine = (t @ np.vstack([ex.affine, [0, 0, 1]]))[:2]
        image = warp(ex.image, affine, p.crop_size).astype(np.float32)
        sigma = rng.uniform(0.0, 1.0)
        if sigma > 0.3:
            image = cv2.GaussianBlur(image, (0, 0), sigma)
        image = image * rng.uniform(0.6, 1.4) + rng.normal(0, rng.uniform(0, 4), image.shape)
        points = to_crop(ex.keypoints, affine)[order]
        return np.clip(image / 255.0, 0.0, 1.0).astype(np.float32), points


def reach(params: Params) -> float:
    """How far from the crop's centre, in crop px of the example's own affine, a crop of
    Augment's (or validate's: no jitter) can sample: the crop's half diagonal plus the largest
    shift, over the smallest scale (the mirror, the turn and the rotation keep distances to the
    centre)."""
    h, w = params.crop_size
    half_diagonal = np.hypot((w - 1) / 2, (h - 1) / 2)
    shift = params.shift_jitter * np.hypot(w, h)
    return float((half_diagonal + shift) * np.exp(params.scale_jitter))


def window(ex: Example, params: Params) -> Example:
    """The example with its image cut to the square of its frame that its crops can reach
    (`reach`, and two pixels each side for the bilinear interpolation's neighbours and
    OpenCV's 1/32 px rounding), its keypoints and affine moved with it. Warped, it gives the
    crops its frame gives (beyond the frame, black, as warp's border), but for OpenCV's 8-bit
    rounding: a gray level in one pixel in a thousand or fewer (tests/stages/
    test_pretrain_memory.py). A frame far larger than the larva, as a rendered view is, then
    holds a few times the crop's pixels, not the whole view's."""
    linear = ex.affine[:, :2]
    scale = float(np.sqrt(abs(np.linalg.det(linear))))  # crop px per frame px
    h, w = params.crop_size
    centre = to_frame(np.array([(w - 1) / 2, (h - 1) / 2]), ex.affine)
    radius = reach(params) / scale + 2.0
    x0, y0 = (int(np.floor(v - radius)) for v in centre)
    side = int(np.ceil(2 * radius)) + 1
    image = np.zeros((side, side), ex.image.dtype)
    height, width = ex.image.shape
    top, left = max(y0, 0), max(x0, 0)
    bottom, right = min(y0 + side, height), min(x0 + side, width)
    if bottom > top and right > left:
        image[top - y0 : bottom - y0, left - x0 : right - x0] = ex.image[top:bottom, left:right]
    offset = np.array([x0, y0], np.float64)
    affine = ex.affine.copy()
    affine[:, 2] += linear @ offset  # window px u is frame px u + offset
    return Example(ex.video, ex.source_frame, image, ex.keypoints - offset, affine)


# --- training -----------------------------------------------------------------------------
def heatmap_loss(
    logits: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """Cross-entropy between each keypoint's heatmap, as a distribution over the cells (softmax)
    and its Gaussian target normalized to sum 1; keypoints weighted (0: not annotated).

    Each keypoint is in exactly one place, which a distribution says directly. The usual MSE on
    raw heatmaps first learns to output zeros (most cells are 0) and only slowly the peaks: on
    round 0 of the demo it had not left that plateau after 600 steps, where this loss places
    the peaks within the first hundred.
    """
    b, k = logits.shape[:2]
    logp = F.log_softmax(logits.reshape(b, k, -1), dim=-1)
    target = targets.reshape(b, k, -1)
    target = target / target.sum(dim=-1, keepdim=True).clamp_min(1e-12)
    per_keypoint = -(target * logp).sum(dim=-1)
    w = weights.reshape(b, k)
    return (per_keypoint * w).sum() / w.sum().clamp_min(1.0)


class Trainer:
    def __init__(self, params: Params, device: str, total_steps: int):
        self.params, self.device = params, torch.device(device)
        self.cfg = params.model_config()
        self.model = HeatmapNet(self.cfg).to(self.device)
        self.opt = torch.optim.AdamW(
            self.model.parameters(), lr=params.lr, weight_decay=params.weight_decay
        )
        self.reset_schedule(total_steps)
        self.autocast, self.scaler = training.autocast(
            self.device, params.amp, params.cpu_precision
        )

    def reset_schedule(self, total_steps: int) -> None:
        for group in self.opt.param_groups:
            group["lr"] = self.params.lr
        self.sched = training.one_cycle(self.opt, total_steps)

    def step(self, images: np.ndarray, points: np.ndarray) -> float:
        targets, weights = zip(*(heatmap_targets(p, self.cfg) for p in points), strict=True)
        x = torch.from_numpy(images[:, None]).to(self.device)
        y = torch.from_numpy(np.stack(targets)).to(self.device)
        wt = torch.from_numpy(np.stack(weights)).to(self.device)
        with self.autocast:
            logits = self.model(x).float()
        loss = heatmap_loss(logits, y, wt)
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.opt)
        self.scaler.update()
        self.sched.step()
        return loss.item()

    def load_weights(self, path) -> list[str]:
        return load_weights(self.model, path)

    def state(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "scaler": self.scaler.state_dict(),
        }

    def load_state(self, ckpt: dict, model_only: bool = False) -> None:
        self.model.load_state_dict(ckpt["model"])
        if not model_only:
            self.opt.load_state_dict(ckpt["optimizer"])
            self.sched.load_state_dict(ckpt["scheduler"])
            self.scaler.load_state_dict(ckpt["scaler"])


def validate(trainer: Trainer, examples: list[Example]) -> float:
    """Mean NMPJPE of the held-out annotated frames, in frame pixels."""
    cfg = trainer.cfg
    crops = np.stack([warp(e.image, e.affine, cfg.crop_size) for e in examples]) / 255.0
    points, _ = predict(
        trainer.model,
        crops.astype(np.float32),
        cfg,
        trainer.device,
        cpu_precision=trainer.params.cpu_precision,
    )
    frame_points = np.stack([to_frame(p, e.affine) for p, e in zip(points, examples, strict=True)])
    reference = np.stack([e.keypoints for e in examples])
    trainer.model.train()
    return float(np.nanmean(nmpjpe_of(frame_points, reference)))


def fit_round(
    trainer, rows, steps, round_, first_step, rng, history, save, *, frames_root, progress
) -> dict:
    p = trainer.params
    examples = load_examples(rows, frames_root, p)
    held = [is_validation(e.video, e.source_frame, p.val_fraction) for e in examples]
    val_set = [e for e, h in zip(examples, held, strict=True) if h]
    train_set = [e for e, h in zip(examples, held, strict=True) if not h]
    if not val_set or not train_set:
        raise InputError(
            frames_root,
            f"round {round_} has {len(examples)} annotated frames: {len(train_set)} to train on "
            f"and {len(val_set)} held out; train-keypoints.val_fraction cannot split them: "
            "annotate more frames, or change it",
        )
    fit(trainer, train_set, val_set, steps, round_, first_step, rng, history, save, progress)
    return {
        "frames": len(train_set),
        "held_out": len(val_set),
        "val_nmpjpe": history[-1]["val_nmpjpe"],
    }


def fit(trainer, train_set, val_set, steps, round_, first_step, rng, history, save, progress):
    """Train steps first_step..steps on augmented crops of `train_set`; every `epoch_steps`
    (and at the end) a history row (mean loss, NMPJPE of `val_set`, NaN when it is empty) and
    save(step). Shared by the annotation rounds and pretraining on rendered larvae."""
    p = trainer.params
    augment = Augment(p, rng)
    losses = []
    for step in progress(range(first_step, steps), f"round {round_} steps"):
        picks = rng.integers(len(train_set), size=p.batch_size)
        batch = [augment(train_set[i]) for i in picks]
        losses.append(
            trainer.step(np.stack([b[0] for b in batch]), np.stack([b[1] for b in batch]))
        )
        if (step + 1) % p.epoch_steps == 0 or step + 1 == steps:
            history.append(
                {
                    "round": round_,
                    "step": step + 1,
                    "loss": float(np.mean(losses)),
                    "val_nmpjpe": validate(trainer, val_set) if val_set else float("nan"),
                    "lr": trainer.opt.param_groups[0]["lr"],
                }
            )
            losses = []
            save(step + 1)
