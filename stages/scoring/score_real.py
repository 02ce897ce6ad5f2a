"""Stage `score-real`: the pose path on real frames with reference keypoints, the figures every
simulated one answers to.

The frames of `inputs.real_frames` (stages/formats/real_frames.py: a lab's own annotated frames,
or the 40 DLPose frames of shared/reference that `make demo` binds when they are there) go
through the pipeline as a lab's video would, with the settings of `segment`, `crop` and `estimate`:
the segmenter on the frames as they are (nothing padded or rescaled by hand), one crop scale from
the median body length of the masks found, the keypoint model of every round of the `keypoint_model`
chain (and the pretrained segmenter and keypoint model, when pretrain is on), the flip and turn
tests as `estimate` sets them. Then the same frames turned to other headings, shrunk, and set into a
larger dish-like field (`turns`, `scales`, `fields`) go through it with the last round's models: a
model that reads a real larva must read it at any heading and size.

Figures (the reference's outline is skeleton.body_mask of its 22 points; a frame with no larva
found counts as mask IoU 0 and is left out of the pose means, counted in `real.found`):
`real.frames`, `real.found`, `real.mask_iou`, `real.mask_iou_classical` (the threshold on the
same frames), `real.{nmpjpe,pck05,swap_rate,side_swap_rate}.round<r>`, and for the pretrained
models `real.*.pretrained`; per view `real.found.<view>`, `real.mask_iou.<view>`,
`real.nmpjpe.<view>` (views turn035, scale030, field250, ...); `real.nmpjpe.k<k>`, the last
round's model fine-tuned on k of the first frames and scored on the later ones (a lab's first
round on its own larvae; Params.first_*); the frames' look
(stages/common/appearance.py) as `real.look.*`, beside the renders' `simulate.look.*`. Without
reference keypoints only
`real.frames` and `real.found` are scored, and the stage says so.

Output `real_scores/`: scores.json (the figures), frames.csv (per view, model and frame: found,
mask IoU, NMPJPE, head/tail swap), keypoints.csv (per keypoint, last round, as the frames are),
poses.npy (that model's poses, (n, 22, 2) frame px, NaN where not found), real.png (frames with
the reference's points and the model's side by side).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline.stage import Context, Stage
from stages.common.appearance import LOOK_FIGURES, look
from stages.common.skeleton import HEAD, TAIL, body_mask, nmpjpe_of
from stages.common.training import warn_cpu_precision
from stages.formats import model_record, real_frames
from stages.formats.crops import body_axis, crop_transform, to_crop, to_frame, video_scale, warp
from stages.formats.pretrained import INFO_FILE, SEGMENTER_FILE, WEIGHTS_FILE
from stages.keypoints import trainer as kp
from stages.keypoints.accuracy import pose_errors
from stages.keypoints.model import load_checkpoint_model, load_model
from stages.keypoints.reading import read_keypoints, recut
from stages.segmentation.classical import mask_iou
from stages.segmentation.segmenters import (
    ClassicalSegmenter,
    MaskRCNNSegmenter,
    border_pixels,
    load_segmenter,
    sample_frames,
)

POSE_FIGURES = ("nmpjpe", "pck05", "swap_rate", "side_swap_rate")
AS_IS = "as_is"  # the view of the frames as they are


@dataclass(frozen=True)
class Params:
    frames: str = ""  # the folder's frame source, when it holds several (else the only one)
    keypoints: str = ""  # the folder's .npy of reference keypoints, when it holds several
    # The views the last round's models are also scored on: the frames turned by these angles
    # (degrees, counter-clockwise, the canvas grown to hold them), shrunk by these factors, and
    # set into a field this many times their size (background level and noise of their border).
    turns: tuple[float, ...] = (35.0, 90.0, 180.0, 270.0)
    scales: tuple[float, ...] = (0.6, 0.3)
    fields: tuple[float, ...] = (2.5,)
    # A lab's first frames: the last round's keypoint model fine-tuned on k of the real frames
    # (k = each of `first_frames`, spread over the first `first_pool` frames), as a round
    # fine-tunes (train-keypoints' settings and augmentation), `first_steps` steps, then scored
    # on the frames from `first_scored_from` on: real.nmpjpe.k<k> (k = 0: the model as it is).
    first_frames: tuple[int, ...] = (0, 2, 5)
    first_pool: int = 10
    first_scored_from: int = 20
    first_steps: int = 100

    def __post_init__(self):
        if any(k < 0 or k > self.first_pool for k in self.first_frames):
            raise ValueError(
                f"score-real.first_frames must each be in 0..first_pool ({self.first_pool}), "
                f"got {self.first_frames}"
            )
        if self.first_scored_from < self.first_pool:
            raise ValueError(
                f"score-real.first_scored_from ({self.first_scored_from}) must not be below "
                f"first_pool ({self.first_pool}): the frames trained on are not scored"
            )
        if self.first_steps < 1:
            raise ValueError(f"score-real.first_steps must be at least 1, got {self.first_steps}")
        if any(not 0 < s <= 1 for s in self.scales):
            raise ValueError(f"score-real.scales must each be in (0, 1], got {self.scales}")
        if any(not f >= 1 for f in self.fields):
            raise ValueError(f"score-real.fields must each be at least 1, got {self.fields}")


@dataclass(frozen=True)
class View:
    """The real frames as they are, or transformed, with the reference moved along."""

    name: str
    frames: list[np.ndarray]
    keypoints: np.ndarray | None


@dataclass(frozen=True)
class Found:
    """What the segmenter found in a view: per frame the mask (full frame) and body axis."""

    masks: list[np.ndarray | None]
    axes: list[tuple[np.ndarray, float, float] | None]

    @property
    def count(self) -> int:
        return sum(a is not None for a in self.axes)


# --- views --------------------------------------------------------------------------------------
def field_level(frames: list[np.ndarray]) -> tuple[float, float]:
    """Median and spread (1.4826 MAD) of the frames' outermost pixels: the field around them."""
    edge = np.concatenate([border_pixels(f) for f in frames]).astype(float)
    median = float(np.median(edge))
    return median, 1.4826 * float(np.median(np.abs(edge - median)))


def _filled(image: np.ndarray, inside: np.ndarray, level, rng) -> np.ndarray:
    """`image` with the pixels outside `inside` drawn from the field's level and noise."""
    field = rng.normal(level[0], max(level[1], 0.5), image.shape)
    out = np.where(inside, image, field)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def turned(view: View, degrees: float, level, rng) -> View:
    """The view turned counter-clockwise on screen by `degrees`, on a canvas that holds it."""
    h, w = view.frames[0].shape
    m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), degrees, 1.0)
    cos, sin = abs(m[0, 0]), abs(m[0, 1])
    width, height = int(np.ceil(w * cos + h * sin)), int(np.ceil(w * sin + h * cos))
    m[:, 2] += np.array([(width - 1) / 2, (height - 1) / 2]) - np.array([(w - 1) / 2, (h - 1) / 2])
    return _warped(view, m, (height, width), f"turn{round(degrees) % 360:03d}", level, rng)


def shrunk(view: View, factor: float, level, rng) -> View:
    """The view reduced `factor` times (OpenCV's area interpolation, as a coarser camera)."""
    h, w = view.frames[0].shape
    width, height = max(round(w * factor), 1), max(round(h * factor), 1)
    frames = [cv2.resize(f, (width, height), interpolation=cv2.INTER_AREA) for f in view.frames]
    sx, sy = width / w, height / h  # pixel centres: x' + 0.5 = s (x + 0.5)
    keypoints = None
    if view.keypoints is not None:
        keypoints = (view.keypoints + 0.5) * np.array([sx, sy]) - 0.5
    return View(f"scale{round(100 * factor):03d}", frames, keypoints)


def in_field(view: View, factor: float, level, rng) -> View:
    """The view set into a field `factor` times its size, off its centre (a dish around it)."""
    h, w = view.frames[0].shape
    height, width = round(h * factor), round(w * factor)
    m = np.array([[1.0, 0, 0.3 * (width - w)], [0, 1.0, 0.6 * (height - h)]])
    m[:, 2] = np.round(m[:, 2])
    return _warped(view, m, (height, width), f"field{round(100 * factor):03d}", level, rng)


def _warped(view: View, m: np.ndarray, size, name: str, level, rng) -> View:
    height, width = size
    ones = np.ones(view.frames[0].shape, np.float32)
    inside = cv2.warpAffine(ones, m, (width, height), flags=cv2.INTER_LINEAR) > 0.5
    frames = [
        _filled(cv2.warpAffine(f, m, (width, height), flags=cv2.INTER_LINEAR), inside, level, rng)
        for f in view.frames
    ]
    keypoints = None if view.keypoints is None else to_crop(view.keypoints, m)
    return View(name, frames, keypoints)


# --- the pose path ------------------------------------------------------------------------------
def segment_frames(segmenter, frames: list[np.ndarray], batch_size: int) -> Found:
    """The segmenter over consecutive frames (one video: it may follow the larva)."""
    segmenter.reset([frames[i] for i in sample_frames(len(frames))])
    masks, axes = [], []
    for start in range(0, len(frames), batch_size):
        for found in segmenter(frames[start : start + batch_size]):
            axis = found[0].axis() if found is not None else None
            masks.append(found[0].full() if axis is not None else None)
            axes.append(axis)
    return Found(masks, axes)


def estimate_poses(model, cfg, frames, found: Found, margin: float, device, settings) -> np.ndarray:
    """The keypoint model on the crops `crop` cuts from the masks found, recut as `estimate`
    recuts (stages/keypoints/reading.py): poses (n, 22, 2) in frame px, NaN where no larva was
    found."""
    size = tuple(cfg.crop_size)
    lengths = np.array([a[2] for a in found.axes if a is not None])
    scale = video_scale(lengths, size, margin)
    poses = np.full((len(frames), 22, 2), np.nan)
    rows = [i for i, a in enumerate(found.axes) if a is not None]
    if not rows:
        return poses
    affines = np.stack([crop_transform(*found.axes[i][:2], scale, size) for i in rows])
    crops = np.stack([warp(frames[i], a, size) for i, a in zip(rows, affines, strict=True)])
    points, conf = read_keypoints(model, cfg, crops, device, settings)
    read = np.stack([to_frame(p, a) for p, a in zip(points, affines, strict=True)])
    image_of = [frames[i] for i in rows].__getitem__
    recut(model, cfg, device, settings, read, conf, affines, image_of, scale, margin)
    poses[rows] = read
    return poses


def mask_ious(found: Found, keypoints: np.ndarray | None, shape) -> np.ndarray | None:
    """Each frame's mask IoU against its reference outline (0 where no larva was found; NaN
    where the reference lacks a point)."""
    if keypoints is None:
        return None
    ious = np.full(len(found.masks), np.nan)
    for i, (mask, points) in enumerate(zip(found.masks, keypoints, strict=True)):
        if np.isfinite(points).all():
            ious[i] = 0.0 if mask is None else mask_iou(mask, body_mask(points, *shape))
    return ious


def swaps(poses: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per frame: the estimated head nearer the reference's tail than its head."""
    head = np.linalg.norm(poses[:, HEAD] - reference[:, HEAD], axis=-1)
    crossed = np.linalg.norm(poses[:, HEAD] - reference[:, TAIL], axis=-1)
    return crossed < head


# --- the stage ----------------------------------------------------------------------------------
def run(ctx: Context) -> None:
    params: Params = ctx.params
    segment, crop, estimate = (ctx.settings[s] for s in ("segment", "crop", "estimate"))
    warn_cpu_precision(ctx, estimate.cpu_precision)
    real = real_frames.read(ctx.inputs["real_frames"], params.frames, params.keypoints)
    reference = real.keypoints
    if reference is None:
        ctx.warn(
            f"{real.frames_path.parent}: no reference keypoints (.npy): only the frames the "
            "larva is found in are counted; mask IoU and pose errors are not scored"
        )
    as_is = View(AS_IS, real.frames, reference)
    segmenter, _ = load_segmenter(ctx.inputs["segmenter"], ctx.device, segment)
    kp_folder = ctx.inputs["keypoint_model"]
    rounds = [int(r) for r, _ in model_record.read(kp_folder)["chain"]]
    figures: dict[str, float] = {"real.frames": len(real.frames)}
    rows: list[pd.DataFrame] = []

    def score(view: View, seg, models: dict[str, tuple], suffix: str = ""):
        """Segment `view`, run each model on its crops; figures real.found<suffix>,
        real.mask_iou<suffix> and each model's pose figures real.<figure><suffix or .label>
        (all of them as the frames are, NMPJPE alone in a transformed view). Returns what the
        segmenter found and each model's poses."""
        found = segment_frames(seg, view.frames, segment.batch_size)
        figures[f"real.found{suffix}"] = found.count
        ious = mask_ious(found, view.keypoints, view.frames[0].shape)
        if ious is not None:
            figures[f"real.mask_iou{suffix}"] = float(np.nanmean(ious))
        results = {}
        for label, (model, cfg) in models.items():
            poses = estimate_poses(
                model, cfg, view.frames, found, crop.margin, ctx.device, estimate
            )
            results[label] = poses
            table = {"view": view.name, "model": label, "frame": range(len(poses))}
            table["found"] = [a is not None for a in found.axes]
            if ious is not None:
                errors = pose_errors(poses, view.keypoints)
                names = POSE_FIGURES if view.name == AS_IS else ("nmpjpe",)
                for name in names:
                    figures[f"real.{name}{suffix or '.' + label}"] = errors[name]
                table |= {"mask_iou": ious, "nmpjpe": errors["per_frame"]}
                table["swap"] = swaps(poses, view.keypoints)
            rows.append(pd.DataFrame(table))
        return found, results

    models = {f"round{r}": load_model(kp_folder, ctx.device, r) for r in rounds}
    last = f"round{rounds[-1]}"
    found_as_is, results = score(as_is, segmenter, models)
    poses = results[last]
    classical = segment_frames(ClassicalSegmenter(), real.frames, segment.batch_size)
    if reference is not None:
        ious = mask_ious(classical, reference, real.size)
        figures["real.mask_iou_classical"] = float(np.nanmean(ious))
        errors = pose_errors(poses, reference)
        errors["per_keypoint"].round(5).to_csv(ctx.out / "keypoints.csv", index=False)
        measured = look(real.frames, reference)  # to hold the renders to (simulate.look.*)
        for name in LOOK_FIGURES:
            figures[f"real.look.{name}"] = measured[name]
        figures.update(first_frames(ctx, real, found_as_is, models[last], estimate, crop.margin))
    pretrained = ctx.inputs["pretrained"]
    if json.loads((pretrained / INFO_FILE).read_text()).get("enabled"):
        seg = MaskRCNNSegmenter.load(
            pretrained / SEGMENTER_FILE,
            ctx.device,
            segment.score_threshold,
            segment.refine_margin,
            segment.cpu_precision,
            segment.track_margin,
            segment.turn_test,
        )
        pre = {"pretrained": load_checkpoint_model(pretrained / WEIGHTS_FILE, ctx.device)}
        score(as_is, seg, pre, ".pretrained")
    else:
        ctx.log.info("score-real: pretrain is off; no real.*.pretrained figures")
    level = field_level(real.frames)
    views = [
        *(turned(as_is, t, level, ctx.rng) for t in params.turns),
        *(shrunk(as_is, s, level, ctx.rng) for s in params.scales),
        *(in_field(as_is, f, level, ctx.rng) for f in params.fields),
    ]
    for view in ctx.progress(views, desc="views"):
        score(view, segmenter, {last: models[last]}, f".{view.name}")

    np.save(ctx.out / "poses.npy", poses)
    pd.concat(rows, ignore_index=True).to_csv(ctx.out / "frames.csv", index=False)
    (ctx.out / "scores.json").write_text(json.dumps(figures, indent=1))
    if reference is not None:
        write_picture(ctx.out / "real.png", real.frames, reference, poses)
    for name, value in figures.items():
        ctx.metric(name, value)


def first_frames(ctx: Context, real, found: Found, model, settings, margin: float) -> dict:
    """real.nmpjpe.k<k>: the model fine-tuned on k of the first frames (Params.first_*), on
    the later frames. The k frames' crops are cut as train-keypoints cuts an annotated frame
    (the axis of the reference's outline, one scale from their median length); the scored
    frames go through the segmenter's crops, as every other figure here."""
    params: Params = ctx.params
    trained_model, cfg = model
    info = json.loads((ctx.inputs["keypoint_model"] / "model.json").read_text())
    stored = {k: tuple(v) if isinstance(v, list) else v for k, v in info["params"].items()}
    train = kp.Params(**{**stored, "steps": params.first_steps})
    scored = np.arange(params.first_scored_from, len(real.frames))
    if not len(scored):
        ctx.warn(f"no frame from {params.first_scored_from} on: no real.nmpjpe.k* figures")
        return {}
    later = Found([found.masks[i] for i in scored], [found.axes[i] for i in scored])
    frames = [real.frames[i] for i in scored]
    figures = {}
    for k in params.first_frames:
        chosen = np.unique(np.linspace(0, params.first_pool - 1, k).round().astype(int))
        net = trained_model
        if k:
            trainer = kp.Trainer(train, ctx.device, params.first_steps)
            trainer.model.load_state_dict(trained_model.state_dict())
            examples = reference_examples([real.frames[i] for i in chosen],
                                          real.keypoints[chosen], train)  # fmt: skip
            rng = np.random.default_rng([ctx.seed, k])
            kp.fit(
                trainer, examples, [], params.first_steps, 0, 0, rng, [], lambda step: None,
                lambda it, desc, k=k: ctx.progress(it, desc=f"{k} first frames"),
            )  # fmt: skip
            net = trainer.model.eval()
        poses = estimate_poses(net, cfg, frames, later, margin, ctx.device, settings)
        figures[f"real.nmpjpe.k{k}"] = pose_errors(poses, real.keypoints[scored])["nmpjpe"]
    return figures


def reference_examples(frames, keypoints: np.ndarray, params) -> list:
    """Training examples of frames with reference keypoints, cut as train-keypoints cuts an
    annotated frame: the body axis of the keypoints' outline, one scale for them all."""
    axes = [body_axis(body_mask(points, *frame.shape)) for frame, points in
            zip(frames, keypoints, strict=True)]  # fmt: skip
    scale = video_scale(np.array([a[2] for a in axes]), params.crop_size, params.margin)
    return [
        kp.Example("real", i, frame, points, crop_transform(a[0], a[1], scale, params.crop_size))
        for i, (frame, points, a) in enumerate(zip(frames, keypoints, axes, strict=True))
    ]


def write_picture(path: Path, frames, reference: np.ndarray, poses: np.ndarray) -> None:
    """Six of the frames (the best and the worst two and two between, by NMPJPE), each twice:
    with the reference's points, and with the model's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    errors = np.where(np.isfinite(poses).all(axis=(1, 2)), 0.0, np.inf)
    found = np.isfinite(errors)
    errors[found] = nmpjpe_of(poses[found], reference[found])
    order = np.argsort(errors, kind="stable")
    picks = order[np.unique(np.linspace(0, len(order) - 1, 6).round().astype(int))]
    fig, axes = plt.subplots(2, len(picks), figsize=(2.2 * len(picks), 7), dpi=100, squeeze=False)
    for column, i in enumerate(picks):
        for row, (points, label, colour) in enumerate(
            ((reference[i], "reference", "#40ff40"), (poses[i], "model", "#ff40ff"))
        ):
            ax = axes[row, column]
            ax.imshow(frames[i], cmap="gray", vmin=0, vmax=255)
            if np.isfinite(points).all():
                ring = np.vstack([points, points[:1]])
                ax.plot(*ring.T, "-", color=colour, lw=0.6)
                ax.plot(*points.T, "o", ms=2.5, color=colour)
                ax.plot(*points[HEAD], "o", ms=5, color="#ff3030")
                ax.plot(*points[TAIL], "o", ms=5, color="#30a0ff")
            title = f"frame {i}: {label}"
            if row == 1:
                title += f"\nNMPJPE {errors[i]:.3f}" if np.isfinite(errors[i]) else "\nnot found"
            ax.set_title(title, fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


STAGE = Stage(
    name="score-real",
    run=run,
    inputs=("real_frames", "segmenter", "keypoint_model", "pretrained"),
    outputs=("real_scores",),
    params=Params,
    reads_settings=("segment", "crop", "estimate"),
    doc="the pose path on real frames with reference keypoints: found, mask IoU, NMPJPE by "
    "round, at other headings and sizes",
    gpu=True,
)
