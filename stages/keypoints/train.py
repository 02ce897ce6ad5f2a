"""train-keypoints: HRNet heatmaps trained on crops of the annotated frames, one model per round.

Training crops are cut the way the `crop` stage cuts them at inference (stages/segmentation/
crop.py: the body axis vertical, one scale per video), here from the annotation's own mask, so
this stage needs no segmenter. Augmentation composes one affine per sample with the crop's, so
keypoints stay exact: a left-right mirror that swaps the two body sides (pairs (i, 22 - i):
mirrored, side A would run counter-clockwise), a 180-degree turn (the crop does not know which
end is up, so head and tail must be told apart by their look: the mouth hooks, the pointed
end), a rotation of up to `rotate_deg`, scale and shift (what an imperfect mask does to the
crop), gain, blur and camera noise. Keypoints not annotated teach nothing (weight 0).

A share of the annotated frames (by a hash of video and source frame, stable across rounds) is
held out: their NMPJPE (the paper's: mean keypoint error over the annotated body length) is
measured after every epoch of `epoch_steps` steps (history.csv). Rounds and their reuse as in
stages/common/training.py: round 0 trains `steps` from random weights (or `weights`), each later
round `refine_steps` from the round before; with `pretrain` on, round 0 starts from the weights it
pretrained on simulated larvae (stages/refinement/pretrain.py).

Output `keypoint_model/`: model.json, checkpoint.pt (model, optimizer, scheduler, step,
config, params, RNG states, history; `resume` continues it), history.csv.
"""

from __future__ import annotations

from pipeline.errors import ConfigError
from pipeline.stage import Context, Stage
from stages.common import training
from stages.formats.pretrained import pretrained_weights
from stages.keypoints.model import (
    FORMAT,
)
from stages.keypoints.trainer import Params, Trainer, fit_round


def run(ctx: Context) -> None:
    params: Params = ctx.params
    training.warn_cpu_precision(ctx, params.cpu_precision)
    pretrained = pretrained_weights(ctx.inputs["pretrained"], params.model_config(), ctx.stage)
    if pretrained is not None and params.weights:
        raise ConfigError(
            f"train-keypoints.weights = {params.weights!r} and pretrain.enabled: round 0 starts "
            "from one of them; unset train-keypoints.weights or set pretrain.enabled: false"
        )
    info = training.train_annotated(
        ctx,
        artifact="keypoint_model",
        fmt=FORMAT,
        what="keypoint",
        new_trainer=lambda: Trainer(params, ctx.device, params.steps),
        fit_round=fit_round,
        pretrained=pretrained,
    )
    last = info["rounds"][str(info["round"])]
    ctx.metric(f"keypoints.val_nmpjpe.round{info['round']}", last["val_nmpjpe"])


STAGE = Stage(
    name="train-keypoints",
    run=run,
    inputs=("labels", "frames", "pretrained"),
    outputs=("keypoint_model",),
    params=Params,
    doc="HRNet heatmaps on crops of the annotated frames, one model per annotation round",
    gpu=True,
)
