"""train-path2pose: the Path2Pose GAN trained on the DLPose windows (paper 2.2, public code).

LSGAN. The discriminator regresses 0.9 for real and 0.1 for synthesized sequences, as in the
public code (the paper writes targets 1 and 0; the softened targets are what produced the
published model, so they are the defaults). The generator's loss is MSE(D(fake), 0.9) plus
alpha times the path loss: the synthesized head's mean distance from the guiding path in body
lengths (trainer.path_loss; the paper's is an MSE in its units, with alpha 0.1). Adam with
betas (0.5, 0.999) (the code; the paper says 0.99), lr 1e-4 (G) and 5e-4 (D), both scaled per
epoch by exp(-0.0005 epoch) * 0.5 + 0.5. Incomplete last batches are skipped, as in the code.

Output artifact `path2pose`: `checkpoint.pt` (both networks, both optimizers, both schedulers,
the AMP scalers, the epoch, model config, params, RNG states, history, and the data facts that
synthesis needs: scale, typical body length, real head speeds, real initial poses) and
`history.csv` (one row per epoch: train losses, validation path error, learning rates).
`resume` (a checkpoint path; `dlpose path2pose-train --resume`) continues a run exactly.

`dlpose path2pose-train --validation F` holds out a share F of the training clips (all their
windows, every quarter turn) and scores the model on them, into `validation.json`: the data
to choose settings on, where the test larva only reports them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.command import Command
from pipeline.config import build_params, parse_set, read_yaml
from pipeline.device import keep_freed_memory
from pipeline.errors import ConfigError, InputError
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


#: The dataset's table of its training windows (video, clip, first frame, quarter turn), row by
#: row as in train.npy (stages/dataset/windows.py).
TRAIN_INDEX = "train_windows.csv"


VALIDATION = "validation.json"


def validation_split(
    dataset: Path, n_windows: int, fraction: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Boolean masks (train, validation) over the training windows and the validation clips: a
    share `fraction` of the clips, drawn with rng, each with all its windows. The validation
    side keeps the unturned windows only, as the test set does."""
    path = Path(dataset) / TRAIN_INDEX
    if not path.is_file():
        raise InputError(path, "missing: --validation splits the training windows by clip")
    index = pd.read_csv(path)
    if len(index) != n_windows or not {"clip", "rotation_deg"} <= set(index.columns):
        raise InputError(
            path, f"expected a clip and rotation_deg for each of train.npy's {n_windows} windows"
        )
    clips = sorted(set(index["clip"].astype(str)))
    n_val = max(1, round(fraction * len(clips)))
    if n_val >= len(clips):
        raise InputError(
            path, f"{len(clips)} training clips: a share {fraction} leaves none to train on"
        )
    chosen = sorted(np.asarray(clips)[rng.permutation(len(clips))[:n_val]])
    held = index["clip"].astype(str).isin(chosen).to_numpy()
    return ~held, held & (index["rotation_deg"] == 0).to_numpy(), chosen


def _configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", type=Path, required=True, help="a `dataset` artifact folder")
    parser.add_argument("--out", type=Path, required=True, help="folder for checkpoint.pt")
    parser.add_argument("--resume", type=Path, default=None, help="checkpoint.pt to continue")
    parser.add_argument("--epochs", type=int, default=None, help="train up to this epoch")
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--config",
        type=Path,
        action="append",
        default=[],
        metavar="FILE",
        help=f"a config YAML whose {SECTION} section is taken (a preset: stages/presets/demo.yaml)",
    )
    parser.add_argument(
        "--validation",
        type=float,
        default=None,
        metavar="SHARE",
        help="hold out this share of the training clips and score on them (validation.json)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="any Params field, as YAML (dec_widths=[16,8])",
    )


def _command_params(args: argparse.Namespace) -> Params:
    """The stored run's params (with --resume) or the defaults, then each --config file's
    section, --epochs, --batch-size and each --set field=value, validated the way the engine
    validates a config section."""
    values, sources = {}, {}
    if args.resume is not None:
        # The resumed run is the stored run's params with the command's changes on top.
        values = dict(load_checkpoint(args.resume)["params"])
        sources = {f"{SECTION}.{key}": str(args.resume) for key in values}
    for path in args.config:
        for key, value in read_yaml(path).get(SECTION, {}).items():
            values[key] = value
            sources[f"{SECTION}.{key}"] = str(path)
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
    if args.validation is not None and not 0 < args.validation < 1:
        raise ConfigError(f"--validation {args.validation}: expected a share in (0, 1)")
    params = _command_params(args)
    keep_freed_memory()
    train_windows, test_windows, facts = load_windows(args.dataset)
    rng = np.random.default_rng(args.seed)
    held_clips = None
    if args.validation is not None:
        keep, held, held_clips = validation_split(
            args.dataset, len(train_windows), args.validation, rng
        )
        # The held-out windows take the test windows' place, in the history too.
        train_windows, test_windows = train_windows[keep], train_windows[held]
    args.out.mkdir(parents=True, exist_ok=True)
    data = data_summary(train_windows, facts, rng)
    trainer, _ = train(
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
    if held_clips is not None:
        scores = evaluate_windows(trainer, test_windows, params.batch_size)
        record = {"share": args.validation, "clips": held_clips, "windows": len(test_windows)}
        (args.out / VALIDATION).write_text(json.dumps({**record, **scores}, indent=2) + "\n")
        print(
            f"validation ({len(test_windows)} windows, clips {', '.join(held_clips)}): path NMPJPE "
            f"{scores['path_nmpjpe']:.4f}, CC {scores['path_cc']:.4f}, body length "
            f"{scores['body_length_ratio']:.3f} of the real; {args.out / VALIDATION}"
        )
    return 0


COMMAND = Command(
    name="path2pose-train",
    help="train Path2Pose on a dataset folder outside the pipeline (with --resume)",
    configure=_configure,
    run=_run_command,
)
