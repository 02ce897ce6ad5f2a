"""Pretraining on simulated larvae: fewer annotations for the same accuracy (off unless chosen).

A lab pays most for annotated frames. dlpose can render GCaMP larvae with exact keypoints, so
the keypoint model can first learn on unlimited simulated larvae made to look like the lab's own
recordings, and then fine-tune on the few frames a person annotated.

Stage `pretrain` (`pretrain.enabled: true`; off, it writes only pretrain.json saying so):
1. The target recordings' look, from their kept frames (stages/refinement/target_look.py): the
larva's
   length, signal, background, noise and blur, per video and pooled.
2. `frames` frames of `sequences` procedural larvae rendered around that look, each sequence
   with its body, look and nuisances drawn from the ranges below (stages/simulation/domain.py:
   procedural motion and seeds of its own, never a target video's larvaworld track or seed),
   and `val_frames` frames of other such larvae held out.
3. The keypoint model (train-keypoints' HeatmapNet, its augmentation and loss) trained `steps`
   on crops of them cut as train-keypoints cuts an annotated frame (the axis from the truth's
   mask, one scale per larva), the NMPJPE of the held-out renders every `epoch_steps`.
4. The segmenter (train-segmenter's Mask R-CNN, its augmentation and loss) trained
   `segmenter_steps` on `segmenter_frames` of the same renders (spread over every sequence)
   with the truth's exact body mask, the mask IoU and box AP50 of the held-out renders every
   `epoch_steps`. The renders are reduced by the factor the target frames are reduced by
   (their long side to `segmenter_input_size`), not to the detector's size: the larva is as
   many detector pixels long as in the target frames, whatever the rendered view's size.
Output `pretrained/`: pretrain.json, look.json, keypoints.pt (a keypoint checkpoint: model,
optimizer, scheduler, step, config, params, RNG states, history; `resume` continues it),
history.csv, segmenter.pt (a segmenter checkpoint, the same fields; `segmenter_resume`
continues it), segmenter_history.csv, samples.png (rendered crops beside crops of target
frames). The renders live only in memory, and only what training reads of them: of each
frame, the window its keypoint crops reach (a few times the crop's pixels, not the whole view:
at the paper's 500 px larva a view is 2,000 px square) and, for the segmenter's frames, the
frame reduced to the detector's scale (pretrain.json's held_bytes; `make bench` computes them at
the paper preset's settings). Nothing rendered is written but the picture.

With pretrain on, `train-keypoints` starts round 0 from keypoints.pt and `train-segmenter`
from segmenter.pt instead of random weights (`pretrained_weights` and `pretrained_segmenter`
check that the models are the same: another crop size, backbone or input size is an error).

Stages `pretrain-curve` (stages/scoring/pretrain_curve.py) and `pretrain-segmenter-curve`
(stages/scoring/pretrain_segmenter_curve.py) measure what it is worth.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pandas as pd
import torch

from pipeline import registry
from pipeline.config import load_config
from pipeline.device import keep_freed_memory
from pipeline.errors import ConfigError, InputError
from pipeline.stage import Context, Stage
from stages.common import training
from stages.common.skeleton import body_mask
from stages.common.training import use_threads
from stages.formats.clips import clip_frames
from stages.formats.crops import body_axis, crop_transform, warp
from stages.formats.pretrained import (
    INFO_FILE,
    SEGMENTER_FILE,
    WEIGHTS_FILE,
)
from stages.formats.videos import videos_of
from stages.keypoints import trainer as kp
from stages.keypoints.model import FORMAT as KEYPOINT_FORMAT
from stages.keypoints.model import KeypointConfig
from stages.refinement.target_look import estimate_look
from stages.segmentation import trainer as seg
from stages.segmentation.classical import classical_mask
from stages.segmentation.mask import FrameMask
from stages.segmentation.model import FORMAT as SEGMENTER_FORMAT
from stages.segmentation.model import SegmenterConfig, reduce_factor
from stages.simulation.domain import VIEW_BODY_LENGTHS, Ranges, TargetLook, render_samples

LOOK_FILE, SEGMENTER_HISTORY = "look.json", "segmenter_history.csv"
#: The numpy streams of the training draws (train-keypoints' and train-segmenter's rounds use 17).
STREAM, SEGMENTER_STREAM = 23, 29


@dataclass(frozen=True)
class Params(KeypointConfig):
    """The keypoint model's fields (KeypointConfig: set them as train-keypoints' section sets
    its own, or the weights do not fit it) and the pretraining budget and ranges."""

    enabled: bool = False
    frames: int = 20000  # rendered training frames (the paper preset, on a GPU)
    sequences: int = 400  # procedural larvae they come from, each its own body, look, dish
    val_frames: int = 400  # rendered frames of other larvae, held out
    steps: int = 6000
    epoch_steps: int = 500
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    margin: float = 1.3  # as the crop stage's
    rotate_deg: float = 15.0
    scale_jitter: float = 0.15
    shift_jitter: float = 0.06
    amp: bool = True  # mixed precision on CUDA
    cpu_precision: str = "fp32"  # both models, as train-keypoints' and train-segmenter's
    look_frames: int = 20  # kept frames per target video the look is measured on
    # Domain randomization around the measured look (stages/simulation/domain.py's Ranges)
    size_range: tuple[float, float] = Ranges.size
    width_ratio_range: tuple[float, float] = Ranges.width_ratio
    signal_range: tuple[float, float] = Ranges.signal
    background_range: tuple[float, float] = Ranges.background
    noise_range: tuple[float, float] = Ranges.noise
    gain_range: tuple[float, float] = Ranges.gain
    blur_range: tuple[float, float] = Ranges.blur
    jpeg_range: tuple[float, float] = Ranges.jpeg
    nuisances: tuple[str, ...] = Ranges.nuisances
    resume: str | None = None
    # The segmenter: train-segmenter's model fields (set them as its section sets its own, or
    # the weights do not fit it), and its pretraining budget
    segmenter_backbone: Literal["resnet18", "resnet34", "resnet50"] = SegmenterConfig.backbone
    segmenter_input_size: int = SegmenterConfig.input_size
    segmenter_fpn_channels: int = SegmenterConfig.fpn_channels
    segmenter_box_head: int = SegmenterConfig.box_head
    segmenter_mask_head: int = SegmenterConfig.mask_head
    segmenter_detections: int = SegmenterConfig.detections
    segmenter_group_norm_groups: int = SegmenterConfig.group_norm_groups
    segmenter_frames: int = 4000  # of the rendered training frames, spread over the sequences
    segmenter_steps: int = 4000  # train-segmenter's round 0 from scratch (paper preset)
    segmenter_batch_size: int = 8
    segmenter_crop: int = 384  # training crops at the detector's scale (<= its input size)
    segmenter_lr: float = 1e-3
    segmenter_resume: str | None = None

    def __post_init__(self):
        super().__post_init__()
        training.check_cpu_precision(self.cpu_precision, "pretrain")
        if self.enabled:
            for name in ("steps", "frames", "segmenter_steps", "segmenter_frames"):
                if getattr(self, name) < 1:
                    raise ValueError(
                        f"pretrain.{name} = {getattr(self, name)}: a pretraining budget of zero "
                        "trains nothing; give it steps and frames, or set pretrain.enabled: false"
                    )
        for name in ("sequences", "val_frames", "epoch_steps", "batch_size", "look_frames"):
            if getattr(self, name) < 1:
                raise ValueError(f"pretrain.{name} must be at least 1, got {getattr(self, name)}")
        try:
            self.ranges()
        except ValueError as exc:
            raise ValueError(f"pretrain: {exc}") from None
        if not 32 <= self.segmenter_crop <= self.segmenter_input_size:
            raise ValueError(
                f"pretrain.segmenter_crop must be in [32, segmenter_input_size], got "
                f"{self.segmenter_crop}"
            )
        try:
            self.segmenter_params()
        except ValueError as exc:  # SegmenterConfig's own checks, named as this section's
            raise ValueError(f"pretrain.segmenter_*: {exc}") from None

    def ranges(self) -> Ranges:
        return Ranges(
            size=self.size_range,
            width_ratio=self.width_ratio_range,
            signal=self.signal_range,
            background=self.background_range,
            noise=self.noise_range,
            gain=self.gain_range,
            blur=self.blur_range,
            jpeg=self.jpeg_range,
            nuisances=self.nuisances,
        )

    def keypoint_params(self) -> kp.Params:
        """train-keypoints' Params with this model and these training settings."""
        model = {f.name: getattr(self, f.name) for f in fields(KeypointConfig)}
        shared = ("steps", "epoch_steps", "batch_size", "lr", "weight_decay", "margin")
        shared += ("rotate_deg", "scale_jitter", "shift_jitter", "amp", "cpu_precision")
        return kp.Params(**model, **{name: getattr(self, name) for name in shared})

    def segmenter_params(self) -> seg.Params:
        """train-segmenter's Params with this segmenter and its pretraining settings."""
        model = {f.name: getattr(self, f"segmenter_{f.name}") for f in fields(SegmenterConfig)}
        return seg.Params(
            **model,
            steps=max(1, self.segmenter_steps),  # 0 is refused above when enabled
            batch_size=self.segmenter_batch_size,
            crop=self.segmenter_crop,
            lr=self.segmenter_lr,
            weight_decay=self.weight_decay,
            epoch_steps=self.epoch_steps,
            amp=self.amp,
            cpu_precision=self.cpu_precision,
        )


# --- the target's frames ----------------------------------------------------------------------
def target_frames(frames_root: Path, clips_root: Path, per_video: int) -> dict[Path, list]:
    """{the video's frames folder: up to `per_video` of its kept frames in clips, spread evenly}."""
    out = {}
    for video in videos_of(frames_root):
        folder = Path(frames_root) / video
        kept = clip_frames(folder, Path(clips_root) / video)
        picks = np.unique(np.linspace(0, len(kept) - 1, per_video).round().astype(int))
        images = []
        for i in picks if len(kept) else []:
            path = folder / kept["file"].iloc[i]
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise InputError(path, "cannot read the stored frame")
            images.append(image)
        out[folder] = images
    return out


# --- rendered examples ------------------------------------------------------------------------
def rendered_sets(
    samples, frames: int, params: kp.Params, segmenter_frames: int, input_size: int,
    factor: float, name: str,
) -> tuple[list[kp.Example], list[seg.Example]]:  # fmt: skip
    """The training examples of rendered sequences (render_samples', `frames` frames in all),
    made as each sequence is rendered, so that of a frame only what training reads of it is
    kept, never the whole view:

    - keypoints: every frame with the larva in view, cut as train-keypoints cuts an annotated
      frame (the body axis of the truth's mask, one scale per larva from its median mask
      length), held as the window of the frame its crops reach (kp.window: the same crops, to
      OpenCV's rounding);
    - segmenter: `segmenter_frames` frames spread over all sequences (every sequence's frames in
      turn, evenly), each the frame reduced by `factor` (the target frames') with the truth's
      body mask (as score-segment scores a mask)."""
    picks = np.linspace(0, frames - 1, min(segmenter_frames, frames)).round().astype(int)
    picks = set(picks.tolist())
    keypoint_set: list[kp.Example] = []
    segmenter_set: list[seg.Example] = []
    first = 0  # the sequence's first frame, counted over all sequences
    for index, (images, keypoints, _) in enumerate(samples):
        larva = f"{name}_{index:04d}"
        height, width = images.shape[1:]
        axes = []
        for t, points in enumerate(keypoints):
            mask = body_mask(points, height, width)
            axes.append(body_axis(mask))
            if first + t in picks and mask.sum() >= 4:
                # a copy: unreduced (factor 1), the frame would keep the sequence's stack alive
                image = images[t].copy()
                example = seg.example_of(larva, t, image, mask, input_size, factor)
                segmenter_set.append(example)
        first += len(images)
        lengths = [a[2] for a in axes if a is not None]
        if not lengths:  # the larva out of view all along
            continue
        scale = params.crop_size[0] / (params.margin * float(np.median(lengths)))
        for t, (image, points, axis) in enumerate(zip(images, keypoints, axes, strict=True)):
            if axis is None:  # the larva wholly out of view
                continue
            affine = crop_transform(axis[0], axis[1], scale, params.crop_size)
            example = kp.Example(larva, t, image, points.astype(np.float64), affine)
            keypoint_set.append(kp.window(example, params))
    return keypoint_set, segmenter_set


def held_bytes(example) -> int:
    """The bytes of the arrays an example (keypoint or segmenter) holds."""
    arrays = [getattr(example, f.name) for f in fields(example)]
    arrays = [a.patch if isinstance(a, FrameMask) else a for a in arrays]
    return sum(a.nbytes for a in arrays if isinstance(a, np.ndarray))


def target_factor(targets: dict, input_size: int) -> float:
    """The detector's reduction of the target frames (the median over videos): reduced px per
    frame px of a frame reduced to `input_size` on its long side."""
    factors = [reduce_factor(images[0].shape, input_size) for images in targets.values() if images]
    return float(np.median(factors))


def samples_picture(path: Path, rendered: list[kp.Example], targets: dict, size) -> None:
    """Rendered crops (top rows) beside crops of target frames (bottom row, cut along the
    classical segmenter's axis): what to look at when the sizes or looks seem off."""
    picks = np.linspace(0, len(rendered) - 1, min(16, len(rendered))).round().astype(int)
    tiles = [warp(rendered[i].image, rendered[i].affine, size) for i in picks]
    target_tiles = []
    for images in targets.values():
        for image in images[:2]:
            axis = body_axis(classical_mask(image))
            if axis is not None:
                scale = size[0] / (1.3 * axis[2])
                affine = crop_transform(axis[0], axis[1], scale, size)
                target_tiles.append(warp(image, affine, size))
    blank = np.zeros(size, np.uint8)
    rows = [tiles[i : i + 8] for i in range(0, len(tiles), 8)] + [target_tiles[:8]]
    rows = [r + [blank] * (8 - len(r)) for r in rows if r]
    cv2.imwrite(str(path), np.vstack([np.hstack(r) for r in rows]))


def pretrain_segmenter(ctx: Context, p: Params, train_set, val_set, factor: float):
    """Step 4 of the module docstring, on rendered_sets' segmenter examples: segmenter.pt,
    segmenter_history.csv; the last figures."""
    params = p.segmenter_params()
    if not train_set or not val_set:
        raise ConfigError(
            f"pretrain: no rendered larva in view for the segmenter ({len(train_set)} training "
            f"and {len(val_set)} held-out frames); raise pretrain.segmenter_frames"
        )
    # seeded before the model is built: its random weights are drawn from torch's generator
    stream = np.random.SeedSequence([ctx.seed, SEGMENTER_STREAM])
    torch.manual_seed(int(stream.generate_state(1)[0]))
    rng = np.random.default_rng([ctx.seed, SEGMENTER_STREAM])
    trainer = seg.Trainer(params, ctx.device, params.steps)
    history: list[dict] = []
    first_step = 0
    if p.segmenter_resume:
        ckpt = training.load_checkpoint(p.segmenter_resume, SEGMENTER_FORMAT, "segmenter")
        training.check_config(ckpt, asdict(params.model_config()), p.segmenter_resume)
        trainer.load_state(ckpt)
        training.set_rng_state(ckpt["rng"], trainer.device, rng)
        history, first_step = list(ckpt["history"]), int(ckpt["step"])

    def save(step: int) -> None:
        ckpt = {
            "format": SEGMENTER_FORMAT,
            "round": -1,  # before round 0
            "step": step,
            "config": asdict(params.model_config()),
            "params": {k: v for k, v in asdict(p).items() if not k.endswith("resume")},
            **trainer.state(),
            "rng": training.rng_state(trainer.device, rng),
            "history": history,
        }
        training.save_checkpoint(ctx.out / SEGMENTER_FILE, ckpt)
        pd.DataFrame(history).to_csv(ctx.out / SEGMENTER_HISTORY, index=False)

    seg.fit(
        trainer, train_set, val_set, params.steps, -1, first_step, rng, history, save,
        lambda it, desc: ctx.progress(it, desc="segmenter pretraining steps"),
    )  # fmt: skip
    last = history[-1]
    return {
        "frames": len(train_set),
        "held_out": len(val_set),
        "steps": params.steps,
        "reduce_factor": factor,
        "val_mask_iou_sim": last["val_mask_iou"],
        "val_box_ap50_sim": last["val_box_ap50"],
    }


def run(ctx: Context) -> None:
    p: Params = ctx.params
    out = ctx.out
    if not p.enabled:
        (out / INFO_FILE).write_text(json.dumps({"enabled": False}, indent=1))
        return
    use_threads()  # at most $DLPOSE_TORCH_THREADS: minutes of training on a shared machine
    keep_freed_memory()
    training.warn_cpu_precision(ctx, p.cpu_precision)
    targets = target_frames(ctx.inputs["frames"], ctx.inputs["clips"], p.look_frames)
    look, report = estimate_look(targets, ctx.seed)
    report["videos"] = {Path(k).name: v for k, v in report["videos"].items()}
    (out / LOOK_FILE).write_text(json.dumps(report, indent=1))
    for name, value in asdict(look).items():
        ctx.metric(f"pretrain.look.{name}", value)

    params = p.keypoint_params()
    ranges = p.ranges()
    factor = target_factor(targets, p.segmenter_input_size)
    ctx.log.info("pretrain: rendering %d + %d frames around %s", p.frames, p.val_frames, look)
    samples = render_samples(look, ranges, p.sequences, p.frames, ctx.seed)
    train_set, segmenter_train = rendered_sets(
        samples, p.frames, params, p.segmenter_frames, p.segmenter_input_size, factor, "sim"
    )
    val_sequences = max(1, p.sequences * p.val_frames // p.frames)
    samples = render_samples(look, ranges, val_sequences, p.val_frames, ctx.seed, first=p.sequences)
    val_set, segmenter_val = rendered_sets(
        samples, p.val_frames, params, p.val_frames, p.segmenter_input_size, factor, "sim_val"
    )
    if not train_set or not val_set:
        raise ConfigError(
            f"pretrain: no rendered larva in view ({len(train_set)} training and "
            f"{len(val_set)} held-out frames); raise pretrain.frames"
        )
    held = {
        "keypoints": sum(map(held_bytes, train_set + val_set)),
        "segmenter": sum(map(held_bytes, segmenter_train + segmenter_val)),
    }
    ctx.log.info("pretrain: the rendered examples hold %.1f MB", sum(held.values()) / 1e6)
    samples_picture(out / "samples.png", train_set, targets, params.crop_size)

    trainer = kp.Trainer(params, ctx.device, p.steps)
    rng = np.random.default_rng([ctx.seed, STREAM])
    torch.manual_seed(int(np.random.SeedSequence([ctx.seed, STREAM]).generate_state(1)[0]))
    history: list[dict] = []
    first_step = 0
    if p.resume:
        ckpt = training.load_checkpoint(p.resume, KEYPOINT_FORMAT, "keypoint")
        training.check_config(ckpt, asdict(params.model_config()), p.resume)
        trainer.load_state(ckpt)
        training.set_rng_state(ckpt["rng"], trainer.device, rng)
        history, first_step = list(ckpt["history"]), int(ckpt["step"])

    def save(step: int) -> None:
        ckpt = {
            "format": KEYPOINT_FORMAT,
            "round": -1,  # before round 0
            "step": step,
            "config": asdict(params.model_config()),
            "params": {k: v for k, v in asdict(p).items() if k != "resume"},
            **trainer.state(),
            "rng": training.rng_state(trainer.device, rng),
            "history": history,
        }
        training.save_checkpoint(out / WEIGHTS_FILE, ckpt)
        pd.DataFrame(history).to_csv(out / training.HISTORY, index=False)

    kp.fit(
        trainer,
        train_set,
        val_set,
        p.steps,
        -1,
        first_step,
        rng,
        history,
        save,
        lambda it, desc: ctx.progress(it, desc=desc.replace("round -1", "pretraining")),
    )
    # after the keypoint model, seeded on its own: the keypoint model's training is what it
    # was before the segmenter was pretrained too, and the segmenter's does not depend on it
    counts = len(train_set), len(val_set)
    del train_set, val_set
    segmenter = pretrain_segmenter(ctx, p, segmenter_train, segmenter_val, factor)
    info = {
        "enabled": True,
        "frames": counts[0],
        "held_out": counts[1],
        "sequences": p.sequences,
        "steps": p.steps,
        "look": asdict(look),
        "held_bytes": held,  # of the rendered examples, while training
        "val_nmpjpe_sim": history[-1]["val_nmpjpe"],
        "segmenter": segmenter,
    }
    (out / INFO_FILE).write_text(json.dumps(info, indent=1))
    ctx.metric("pretrain.val_nmpjpe_sim", info["val_nmpjpe_sim"])
    ctx.metric("pretrain.segmenter.val_mask_iou_sim", segmenter["val_mask_iou_sim"])
    ctx.metric("pretrain.segmenter.val_box_ap50_sim", segmenter["val_box_ap50_sim"])


# --- what the renders hold --------------------------------------------------------------------
def frame_bytes(p: Params, length_px: float, view_px: int, factor: float) -> dict[str, float]:
    """The bytes one rendered training frame holds, computed by making its examples of a blank
    view (nothing rendered): a larva `length_px` long (its mask's extent along its axis) in a
    view `view_px` square, reduced by `factor` for the segmenter. {"frame": the view's bytes
    (what the stage held of every frame before it kept windows), "keypoints": its window's,
    "segmenter": its segmenter example's (the reduced frame, its mask, the full-resolution
    mask's patch; the larva on a diagonal: the largest patch), "segmenter_before": the same
    example as it was held before (the reduced frame in float32, the full mask in full)}."""
    params = p.keypoint_params()
    frame = np.zeros((view_px, view_px), np.uint8)
    centre = np.array([view_px / 2, view_px / 2])
    scale = params.crop_size[0] / (params.margin * length_px)
    affine = crop_transform(centre, 45.0, scale, params.crop_size)
    window = kp.window(kp.Example("", 0, frame, np.zeros((22, 2)), affine), params)
    mask = np.zeros_like(frame)
    axes = (round(length_px / 2), round(0.27 * length_px / 2))  # the simulator's width ratio
    cv2.ellipse(mask, (view_px // 2, view_px // 2), axes, 45.0, 0, 360, 1, -1)
    example = seg.example_of("", 0, frame, mask > 0, p.segmenter_input_size, factor)
    reduced = example.image.size
    return {
        "frame": float(frame.nbytes),
        "keypoints": float(held_bytes(window)),
        "segmenter": float(held_bytes(example)),
        "segmenter_before": float(4 * reduced + example.mask.nbytes + frame.nbytes),
    }


def benchmark() -> dict[str, float]:
    """The memory the stage's renders hold at the paper preset's settings, computed (the paper's
    view is 2,000 px square: rendering 20,000 of them is a GPU machine's job), before (every
    frame whole) and after (windows and reduced frames), in GB; and, measured, the bytes one
    demo-sized rendered frame holds over its view's."""
    stages = registry.load(registry.DEFAULT)
    config = load_config(stages.param_types(), stages.preset("paper"))
    p, simulate = config.sections["pretrain"], config.sections["simulate"]
    # the target's larva, as simulate draws it (body length in mm at its px per mm), rendered
    # at the middle of the size range
    length = simulate.body_length_mm * simulate.scale
    view = int(np.ceil(VIEW_BODY_LENGTHS * length))
    factor = reduce_factor(simulate.size[::-1], p.segmenter_input_size)
    each = frame_bytes(p, length, view, factor)
    frames, segmenter_frames = p.frames + p.val_frames, p.segmenter_frames + p.val_frames
    before = frames * each["frame"] + segmenter_frames * each["segmenter_before"]
    after = frames * each["keypoints"] + segmenter_frames * each["segmenter"]
    # measured: two demo-sized larvae (the demo's 96 px), their examples' bytes over the views'
    look = TargetLook(96.0, 120.0, 4.0, 1.0, 1.0)
    samples = list(render_samples(look, None, 2, 8, seed=0))
    keypoint_set, _ = rendered_sets(samples, 8, p.keypoint_params(), 0, 192, 0.5, "bench")
    views = sum(images.nbytes for images, _, _ in samples)
    return {
        "pretrain.paper.view_px": view,
        "pretrain.paper.frame_mb": each["frame"] / 1e6,
        "pretrain.paper.keypoint_window_mb": each["keypoints"] / 1e6,
        "pretrain.paper.segmenter_example_mb.before": each["segmenter_before"] / 1e6,
        "pretrain.paper.segmenter_example_mb": each["segmenter"] / 1e6,
        "pretrain.paper.held_gb.before": before / 1e9,
        "pretrain.paper.held_gb": after / 1e9,
        "pretrain.demo_size.window_over_view": sum(map(held_bytes, keypoint_set)) / views,
    }


STAGE = Stage(
    name="pretrain",
    run=run,
    inputs=("frames", "clips"),
    outputs=("pretrained",),
    params=Params,
    doc="off unless chosen: the keypoint model and the segmenter pretrained on simulated larvae "
    "that look like the target recordings",
    gpu=True,
)
