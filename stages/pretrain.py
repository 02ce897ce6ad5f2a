"""Pretraining on simulated larvae: fewer annotations for the same accuracy (off unless chosen).

A lab pays most for annotated frames. dlpose can render GCaMP larvae with exact keypoints, so
the keypoint model can first learn on unlimited simulated larvae made to look like the lab's own
recordings, and then fine-tune on the few frames a person annotated.

Stage `pretrain` (`pretrain.enabled: true`; off, it writes only pretrain.json saying so):
1. The target recordings' look, from their kept frames (stages/target_look.py): the larva's
   length, signal, background, noise and blur, per video and pooled.
2. `frames` frames of `sequences` procedural larvae rendered around that look, each sequence
   with its body, look and nuisances drawn from the ranges below (stages/simulation/domain.py:
   procedural motion and seeds of its own, never a target video's larvaworld track or seed),
   and `val_frames` frames of other such larvae held out.
3. The keypoint model (train-keypoints' HeatmapNet, its augmentation and loss) trained `steps`
   on crops of them cut as train-keypoints cuts an annotated frame (the axis from the truth's
   mask, one scale per larva), the NMPJPE of the held-out renders every `epoch_steps`.
Output `pretrained/`: pretrain.json, look.json, keypoints.pt (a keypoint checkpoint: model,
optimizer, scheduler, step, config, params, RNG states, history; `resume` continues it),
history.csv, samples.png (rendered crops beside crops of target frames). The renders live only
in memory; nothing rendered is written but the picture.

With pretrain on, `train-keypoints` starts round 0 from keypoints.pt instead of random weights
(`pretrained_weights` checks that the two models are the same: another crop size is an error).
The segmenter is not pretrained (yet): train-segmenter starts as before.

Stage `pretrain-curve` (stages/pretrain_curve.py) measures what it is worth.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch

from pipeline.errors import ConfigError, InputError
from pipeline.stage import Context, Stage
from stages import training
from stages.keypoints import train as kp
from stages.keypoints.model import KeypointConfig
from stages.sample import clip_frames, videos_of
from stages.segmentation.crop import body_axis, crop_transform, warp
from stages.simulation.domain import Ranges, render_samples
from stages.skeleton import body_mask
from stages.target_look import estimate_look

INFO_FILE, LOOK_FILE, WEIGHTS_FILE = "pretrain.json", "look.json", "keypoints.pt"
#: The numpy stream of the training draws (train-keypoints' rounds use 17).
STREAM = 23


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
    amp: bool = True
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

    def __post_init__(self):
        super().__post_init__()
        if self.enabled:
            for name in ("steps", "frames"):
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
        shared += ("rotate_deg", "scale_jitter", "shift_jitter", "amp")
        return kp.Params(**model, **{name: getattr(self, name) for name in shared})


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
def rendered_examples(samples, params: kp.Params, name: str) -> list[kp.Example]:
    """Training examples of rendered sequences, cut as train-keypoints cuts annotated frames:
    the body axis of the (truth's) mask, one scale per larva from its median mask length."""
    out = []
    for index, (images, keypoints, _) in enumerate(samples):
        height, width = images.shape[1:]
        axes = [body_axis(body_mask(k, height, width)) for k in keypoints]
        lengths = [a[2] for a in axes if a is not None]
        if not lengths:
            continue
        scale = params.crop_size[0] / (params.margin * float(np.median(lengths)))
        for t, (image, points, axis) in enumerate(zip(images, keypoints, axes, strict=True)):
            if axis is None:  # the larva wholly out of view
                continue
            affine = crop_transform(axis[0], axis[1], scale, params.crop_size)
            larva = f"{name}_{index:04d}"
            out.append(kp.Example(larva, t, image, points.astype(np.float64), affine))
    return out


def samples_picture(path: Path, rendered: list[kp.Example], targets: dict, size) -> None:
    """Rendered crops (top rows) beside crops of target frames (bottom row, cut along the
    classical segmenter's axis): what to look at when the sizes or looks seem off."""
    from stages.segmentation.classical import classical_mask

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


# --- the stage --------------------------------------------------------------------------------
def pretrained_weights(folder: Path, model: KeypointConfig, stage: str) -> Path | None:
    """The pretrain stage's keypoint weights, when pretrain is on (None when off), after checking
    that they are of the model `stage` trains: another crop size (or any other model field) is
    an InputError naming the file and both values."""
    folder = Path(folder)
    info = json.loads((folder / INFO_FILE).read_text())
    if not info.get("enabled"):
        return None
    path = folder / WEIGHTS_FILE
    ckpt = training.load_checkpoint(path, kp.FORMAT, "keypoint")
    stored = tuple(ckpt["config"]["crop_size"])
    if stored != tuple(model.crop_size):
        raise InputError(
            path,
            f"weights pretrained on {stored} crops (pretrain.crop_size) but {stage}.crop_size "
            f"is {tuple(model.crop_size)}: set the two sections' crop_size the same",
        )
    training.check_config(ckpt, asdict(model), path)
    return path


def run(ctx: Context) -> None:
    from stages.path2pose.train import use_threads

    p: Params = ctx.params
    out = ctx.out
    if not p.enabled:
        (out / INFO_FILE).write_text(json.dumps({"enabled": False}, indent=1))
        return
    use_threads()  # at most $DLPOSE_TORCH_THREADS: minutes of training on a shared machine
    targets = target_frames(ctx.inputs["frames"], ctx.inputs["clips"], p.look_frames)
    look, report = estimate_look(targets, ctx.seed)
    report["videos"] = {Path(k).name: v for k, v in report["videos"].items()}
    (out / LOOK_FILE).write_text(json.dumps(report, indent=1))
    for name, value in asdict(look).items():
        ctx.metric(f"pretrain.look.{name}", value)

    params = p.keypoint_params()
    ranges = p.ranges()
    ctx.log.info("pretrain: rendering %d + %d frames around %s", p.frames, p.val_frames, look)
    train_set = rendered_examples(
        render_samples(look, ranges, p.sequences, p.frames, ctx.seed), params, "sim"
    )
    val_sequences = max(1, p.sequences * p.val_frames // p.frames)
    val_set = rendered_examples(
        render_samples(look, ranges, val_sequences, p.val_frames, ctx.seed, first=p.sequences),
        params,
        "sim_val",
    )
    if not train_set or not val_set:
        raise ConfigError(
            f"pretrain: no rendered larva in view ({len(train_set)} training and "
            f"{len(val_set)} held-out frames); raise pretrain.frames"
        )
    samples_picture(out / "samples.png", train_set, targets, params.crop_size)

    trainer = kp.Trainer(params, ctx.device, p.steps)
    rng = np.random.default_rng([ctx.seed, STREAM])
    torch.manual_seed(int(np.random.SeedSequence([ctx.seed, STREAM]).generate_state(1)[0]))
    history: list[dict] = []
    first_step = 0
    if p.resume:
        ckpt = training.load_checkpoint(p.resume, kp.FORMAT, "keypoint")
        training.check_config(ckpt, asdict(params.model_config()), p.resume)
        trainer.load_state(ckpt)
        training.set_rng_state(ckpt["rng"], trainer.device, rng)
        history, first_step = list(ckpt["history"]), int(ckpt["step"])

    def save(step: int) -> None:
        ckpt = {
            "format": kp.FORMAT,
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
    info = {
        "enabled": True,
        "frames": len(train_set),
        "held_out": len(val_set),
        "sequences": p.sequences,
        "steps": p.steps,
        "look": asdict(look),
        "val_nmpjpe_sim": history[-1]["val_nmpjpe"],
    }
    (out / INFO_FILE).write_text(json.dumps(info, indent=1))
    ctx.metric("pretrain.val_nmpjpe_sim", info["val_nmpjpe_sim"])


STAGE = Stage(
    name="pretrain",
    run=run,
    inputs=("frames", "clips"),
    outputs=("pretrained",),
    params=Params,
    code=(
        "stages.target_look",
        "stages.segmentation.classical",
        "stages.segmentation.crop",
        "stages.simulation.domain",
        "stages.simulation.render",
        "stages.simulation.behaviour",
        "stages.simulation.nuisance",
        "stages.keypoints.train",
        "stages.keypoints.model",
        "stages.training",
    ),
    doc="off unless chosen: the keypoint model pretrained on simulated larvae that look like "
    "the target recordings",
    gpu=True,
)
