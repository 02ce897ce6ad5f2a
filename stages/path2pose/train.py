"""train-path2pose: the Path2Pose GAN trained on the DLPose windows (paper 2.2, public code).

LSGAN. The discriminator regresses 0.9 for real and 0.1 for synthesized sequences, as in the
public code (the paper writes targets 1 and 0; the softened targets are what produced the
published model, so they are the defaults). The generator's loss is MSE(D(fake), 0.9) plus
alpha = 0.1 times the MSE between its synthesized head path and the guiding path. Adam with
betas (0.5, 0.999) (the code; the paper says 0.99), lr 1e-4 (G) and 5e-4 (D), both scaled per
epoch by exp(-0.0005 epoch) * 0.5 + 0.5. Incomplete last batches are skipped, as in the code.

Output artifact `path2pose`: `checkpoint.pt` (both networks, both optimizers, both schedulers,
the AMP scalers, the epoch, model config, params, RNG states, history, and the data facts that
synthesis needs: scale, typical body length, real head speeds, real initial poses) and
`history.csv` (one row per epoch: train losses, validation path error, learning rates).
`resume` (a checkpoint path; `dlpose path2pose-train --resume`) continues a run exactly.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pipeline.command import Command
from pipeline.config import build_params, parse_set
from pipeline.device import keep_freed_memory
from pipeline.stage import Context, Stage
from stages.common.training import use_threads
from stages.path2pose.trainer import (
    CHECKPOINT,
    Params,
    data_summary,
    evaluate_windows,
    load_checkpoint,
    load_windows,
    train,
)

#: The stage name, also its config section (the command validates --set against it).
SECTION = "train-path2pose"

# ----------------------------------------------------------------------------------- data


# ------------------------------------------------------------------------------- training


# ---------------------------------------------------------------------------- checkpoints


# ------------------------------------------------------------------------------ the loop


def run(ctx: Context) -> None:
    params: Params = ctx.params
    keep_freed_memory()
    use_threads()
    train_windows, test_windows, facts = load_windows(ctx.inputs["dataset"])
    data = data_summary(train_windows, facts, ctx.rng)
    ctx.log.info(
        "train-path2pose: %d train / %d test windows on %s",
        len(train_windows),
        len(test_windows),
        ctx.device,
    )
    trainer, history = train(
        train_windows,
        test_windows,
        params,
        ctx.out,
        device=ctx.device,
        seed=ctx.seed,
        data=data,
        progress=lambda it, n, desc: ctx.progress(it, total=n, desc=desc),
        warn=ctx.warn,
    )
    # The paper's path figures, on all test windows: real first 5 frames + real head path.
    scores = evaluate_windows(trainer, test_windows, params.batch_size)
    ctx.metric("path2pose.path_nmpjpe", scores["path_nmpjpe"])
    ctx.metric("path2pose.path_cc", scores["path_cc"])
    ctx.metric("path2pose.epochs", history[-1]["epoch"])


STAGE = Stage(
    name=SECTION,
    run=run,
    inputs=("dataset",),
    outputs=("path2pose",),
    params=Params,
    scope="once",
    doc="train the Path2Pose GAN (LSGAN + path loss) on the dataset's windows",
    gpu=True,
)


# ------------------------------------------------------------------ command (with --resume)


def _configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", type=Path, required=True, help="a `dataset` artifact folder")
    parser.add_argument("--out", type=Path, required=True, help="folder for checkpoint.pt")
    parser.add_argument("--resume", type=Path, default=None, help="checkpoint.pt to continue")
    parser.add_argument("--epochs", type=int, default=None, help="train up to this epoch")
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="any Params field, as YAML (dec_widths=[16,8])",
    )


def _command_params(args: argparse.Namespace) -> Params:
    """The stored run's params (with --resume) or the defaults, then --epochs, --batch-size and
    each --set field=value, validated the way the engine validates a config section."""
    values, sources = {}, {}
    if args.resume is not None:
        # The resumed run is the stored run's params with the command's changes on top.
        values = dict(load_checkpoint(args.resume)["params"])
        sources = {f"{SECTION}.{key}": str(args.resume) for key in values}
    for text in args.set:
        _, key, value = parse_set(f"{SECTION}.{text}")
        values[key] = value
        sources[f"{SECTION}.{key}"] = "--set"
    for key, value in (("epochs", args.epochs), ("batch_size", args.batch_size)):
        if value is not None:
            values[key] = value
            sources[f"{SECTION}.{key}"] = f"--{key.replace('_', '-')}"
    if args.resume is not None:
        values["resume"] = str(args.resume)
    return build_params(Params, SECTION, values, sources)


def _run_command(args: argparse.Namespace) -> int:
    params = _command_params(args)
    keep_freed_memory()
    args.out.mkdir(parents=True, exist_ok=True)
    train_windows, test_windows, facts = load_windows(args.dataset)
    data = data_summary(train_windows, facts, np.random.default_rng(args.seed))
    train(
        train_windows,
        test_windows,
        params,
        args.out,
        device=args.device,
        seed=args.seed,
        data=data,
        warn=print,
    )
    print(f"wrote {args.out / CHECKPOINT}")
    return 0


COMMAND = Command(
    name="path2pose-train",
    help="train Path2Pose on a dataset folder outside the pipeline (with --resume)",
    configure=_configure,
    run=_run_command,
)
