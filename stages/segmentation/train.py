"""train-segmenter: Mask R-CNN trained on the annotated frames, one model per annotation round.

Data: the annotation table's frames (the latest annotation of each), their masks from the 22
keypoints (or the polygon a person drew: stages/formats/labels.py), the frames reduced to the
detector's scale. A share of the frames, chosen by a hash of (video, source frame) so that a
frame stays on its side as rounds are added, is held out: the mask IoU and box AP50 on them
are measured after every epoch of `epoch_steps` steps (history.csv).

Augmentation, because round 0 has only tens of frames: 90-degree turns, flips, a free rotation
about the larva, scale, a crop of `crop` px at the detector's scale with the larva anywhere in
it (one in `negative_every` crops shows the dish away from the larva: debris and food clumps
are not larvae), gain (bleaching and a dimmer larva), and camera noise. Training on crops at
the same scale as inference costs a fraction of full frames: the backbone is convolutional.

Rounds: round r's model starts from round r - 1's (warm start) and trains `refine_steps`;
round 0 starts from random weights (or `weights`, a local file, or with `pretrain` on the
segmenter it pretrained on simulated larvae: stages/refinement/pretrain.py) and trains `steps`. The
output keeps the last round's checkpoint and the chain of round keys (stages/common/training.py):
when only a new round of annotations arrived, the earlier rounds are not trained again. With
`retrain_below`, a later round trains only when the model before it was wrong on one of the
frames the round annotated (its mask IoU there below the bar): the queue sends frames whose
detection is not the larva alone (outliers' `segment` signal), and their corrected outlines
teach the segmenter; a round whose frames it already gets right leaves the model, and every
output made from it, as they were (no frame is segmented again).

Output `segmenter/`: model.json (method, the model's config and key, the chain, validation
figures per round), checkpoint.pt (model, optimizer, scheduler, step, config, params, RNG
states, history; `resume` continues it), history.csv. With method `classical` only model.json.
"""

from __future__ import annotations

import hashlib
import json
from functools import partial

from pipeline.errors import ConfigError, InputError
from pipeline.stage import Context, Stage
from stages.common import training
from stages.formats.pretrained import pretrained_segmenter
from stages.segmentation.model import (
    FORMAT,
)
from stages.segmentation.trainer import Params, Trainer, best_detections, fit, load_examples

CHECKPOINT, MODEL_FILE = training.CHECKPOINT, training.MODEL_FILE


def is_validation(video: str, source_frame: int, fraction: float) -> bool:
    """A frame's side, fixed by a hash of its identity, so it keeps it as rounds are added."""
    digest = hashlib.sha256(f"{video}/{int(source_frame)}".encode()).digest()
    return int.from_bytes(digest[:4], "little") / 2**32 < fraction


def fit_round(
    trainer, rows, steps, round_, first_step, rng, history, save, *, frames_root, progress
) -> dict:
    """Train one round on its annotated rows; returns the round's figures."""
    p = trainer.params
    examples = load_examples(rows, frames_root, p.input_size)
    held = [is_validation(e.video, e.source_frame, p.val_fraction) for e in examples]
    val_set = [e for e, h in zip(examples, held, strict=True) if h]
    train_set = [e for e, h in zip(examples, held, strict=True) if not h]
    if not val_set or not train_set:
        raise InputError(
            frames_root,
            f"round {round_} has {len(examples)} annotated frames with a complete mask: "
            f"{len(train_set)} to train on and {len(val_set)} held out; "
            "train-segmenter.val_fraction cannot split them: annotate more frames, or change it",
        )
    fit(trainer, train_set, val_set, steps, round_, first_step, rng, history, save, progress)
    last = history[-1]
    return {
        "frames": len(train_set),
        "held_out": len(val_set),
        "val_mask_iou": last["val_mask_iou"],
        "val_box_ap50": last["val_box_ap50"],
    }


def wrong_on(ctx: Context, trainer: Trainer, rows) -> bool:
    """Whether a round's newly annotated frames (`rows`) show the model before it wrong: its
    mask IoU on one of them below `retrain_below`. Says so in the log and the metrics."""
    bar = trainer.params.retrain_below
    examples = load_examples(rows, ctx.inputs["frames"], trainer.params.input_size)
    if not examples:
        return False
    found = best_detections(trainer.model, examples, trainer.device, trainer.params.cpu_precision)
    ious = [iou for iou, _ in found]
    round_ = int(rows["round"].iloc[0])
    wrong = sum(iou < bar for iou in ious)
    ctx.metric(f"segmenter.new_frames_wrong.round{round_}", wrong)
    ctx.log.info(
        "%s: round %d's %d new frames: the model's mask IoU %.3f at least, %d below %.2f: %s",
        ctx.stage, round_, len(ious), min(ious), wrong, bar,
        "retrained" if wrong else "kept (no frame is segmented again)",
    )  # fmt: skip
    return wrong > 0


def run(ctx: Context) -> None:
    params: Params = ctx.params
    training.warn_cpu_precision(ctx, params.cpu_precision)
    if params.method == "classical":
        info = {"method": "classical", "model": "classical"}
        (ctx.out / training.MODEL_FILE).write_text(json.dumps(info, indent=1))
        return

    pretrained = pretrained_segmenter(ctx.inputs["pretrained"], params.model_config(), ctx.stage)
    if pretrained is not None and params.weights:
        raise ConfigError(
            f"train-segmenter.weights = {params.weights!r} and pretrain.enabled: round 0 starts "
            "from one of them; unset train-segmenter.weights or set pretrain.enabled: false"
        )
    info = training.train_annotated(
        ctx,
        artifact="segmenter",
        fmt=FORMAT,
        what="segmenter",
        new_trainer=lambda: Trainer(params, ctx.device, params.steps),
        fit_round=fit_round,
        pretrained=pretrained,
        needs_round=None if params.retrain_below is None else partial(wrong_on, ctx),
    )
    info = {"method": "maskrcnn", **info}
    (ctx.out / training.MODEL_FILE).write_text(json.dumps(info, indent=1))
    last = info["rounds"][str(info["round"])]
    ctx.metric(f"segmenter.val_mask_iou.round{info['round']}", last["val_mask_iou"])
    ctx.metric(f"segmenter.val_box_ap50.round{info['round']}", last["val_box_ap50"])


STAGE = Stage(
    name="train-segmenter",
    run=run,
    inputs=("labels", "frames", "pretrained"),
    outputs=("segmenter",),
    params=Params,
    doc="Mask R-CNN on the annotated frames' masks, one model per annotation round",
    gpu=True,
)
